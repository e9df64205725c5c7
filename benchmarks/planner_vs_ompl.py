"""needle-opt's RRT against OMPL's control-based planners on the same needle problem, in one run.

Same problem for both:

* search backwards from the target of ``dbs_scene()`` (κmax = 1/25 mm⁻¹) towards the entry zone;
* the same needle model: OMPL's state propagator calls our exact ``move`` with controls (bevel
  angle θ ∈ [-π, π], curvature κ ∈ [0, κmax]) and duration = inserted length (1–5 mm, the same as
  our segment length);
* the same validity rule: OMPL checks states every 1 mm of propagation, so a state is valid when
  its exact clearance is ≥ needle radius + 1 mm margin + 0.5 mm (half the check spacing: signed
  distances are 1-Lipschitz, so the arc between checks is then clear too; ours uses the same bound
  at 0.5 mm spacing) and it lies inside the workspace;
* the same goal: a state inside the entry zone whose forward heading is within 60° of the
  entry→target direction (a Python ``GoalSampleableRegion``, so control RRT's goal bias of 0.1
  draws entry-zone states as our λ = 0.1 draws entry-zone points);
* a free needle heading at the target: OMPL gets 24 start states with headings spread over the
  60° cone around the target→entry direction (ours leaves it free);
* the same wall-clock budget per run, and every OMPL solution is replayed forward and checked by
  our independent ``verify_plan``.

Peers: ``ompl.control`` RRT (goal bias 0.1), EST and KPIECE1. SST and PDST have no Python
constructors in the ompl 2.0.1 wheels (``no constructor defined``), so they cannot run. OMPL is a
benchmark-only dependency: ``pip install "needle-opt[bench]"``.

Run: ``python benchmarks/planner_vs_ompl.py [--runs 20] [--budget 5]``. Prints figures only.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from needle_opt import Needle, Pose, dbs_scene
from needle_opt.model.kinematics import move_arrays, triplets_arrays
from needle_opt.model.rotations import quat_about_x, quat_about_z, quat_multiply, quat_rotate
from needle_opt.world.verify import verify_plan
from rrt import RRTOptions, RRTPlanner

KMAX = 1 / 25
MARGIN = 1.0
CONE = math.radians(60.0)
STEP = 1.0  # mm per propagation step
MAX_STEPS = 5  # longest control duration: 5 mm (our segment length)


def ours(runs: int, budget: float) -> dict:
    planner = RRTPlanner(dbs_scene(), Needle(max_curvature=KMAX), RRTOptions(clearance_margin=MARGIN, time_limit=budget))
    results = [planner.plan(np.random.default_rng(seed)) for seed in range(runs)]
    times = [r.seconds for r in results if r.success]
    return {"name": "needle-opt RRT", "found": len(times), "verified": len(times), "runs": runs, "times": times}


def _cone_headings(axis: np.ndarray, n: int, cone: float) -> list[np.ndarray]:
    """``n`` unit vectors spread (golden-angle spiral) over the cone of half-angle ``cone`` around ``axis``."""
    axis = axis / np.linalg.norm(axis)
    frame = Pose.looking_along(np.zeros(3), axis).rotation_matrix
    out = []
    for k in range(n):
        polar = math.acos(1 - (k + 0.5) / n * (1 - math.cos(cone)))
        azimuth = k * math.pi * (3 - math.sqrt(5))
        local = np.array([math.cos(polar), math.sin(polar) * math.cos(azimuth), math.sin(polar) * math.sin(azimuth)])
        out.append(frame @ local)
    return out


def ompl_peer(planner_name: str, runs: int, budget: float) -> dict:
    from ompl import base as ob
    from ompl import control as oc
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_NONE) if hasattr(ou.LogLevel, "LOG_NONE") else None
    scene = dbs_scene()
    need = Needle().radius + MARGIN + 0.5 * STEP
    to_target = (scene.target - scene.entry_center) / np.linalg.norm(scene.target - scene.entry_center)
    ex = np.array([1.0, 0.0, 0.0])

    space = ob.RealVectorStateSpace(7)  # [p, q]: the wheels give SE(3) states no constructor
    bounds = ob.RealVectorBounds(7)
    for i in range(3):
        bounds.setLow(i, float(scene.workspace.lower[i]))
        bounds.setHigh(i, float(scene.workspace.upper[i]))
    for i in range(3, 7):
        bounds.setLow(i, -1.0)
        bounds.setHigh(i, 1.0)
    space.setBounds(bounds)
    controls = oc.RealVectorControlSpace(space, 2)
    cbounds = ob.RealVectorBounds(2)
    cbounds.setLow(0, -math.pi)
    cbounds.setHigh(0, math.pi)
    cbounds.setLow(1, 0.0)
    cbounds.setHigh(1, KMAX)
    controls.setBounds(cbounds)

    def position(state) -> np.ndarray:
        return np.array([state[0], state[1], state[2]])

    def quaternion(state) -> np.ndarray:
        q = np.array([state[3], state[4], state[5], state[6]])
        return q / np.linalg.norm(q)

    def valid(state) -> bool:
        p = position(state)
        return bool(scene.workspace.contains(p, margin=0.5 * STEP)) and float(scene.clearance(p)) >= need

    def propagate(start, control, duration, result) -> None:
        # OMPL calls this once per 1 mm step with the same control, so the frame must not keep the
        # bevel roll: bend towards angle theta, then roll back (a roll-free, parallel-transported
        # frame). Repeated steps of one control are then exactly one arc, as our replay assumes.
        theta = control[0]
        p2, q2 = move_arrays(position(start), quaternion(start), theta, duration, control[1])
        q2 = quat_multiply(q2, quat_about_x(-theta))
        for i in range(3):
            result[i] = float(p2[i])
        for i in range(4):
            result[3 + i] = float(q2[i])

    sampler = np.random.default_rng(0)

    class EntryGoal(ob.GoalSampleableRegion):
        """In the entry zone, with the forward heading within the entry cone; sampleable, so
        control RRT's goal bias draws entry-zone states exactly as our λ draws entry-zone points."""

        def sampleGoal(self, state) -> None:
            p = scene.entry_zone.sample(sampler)
            heading = _cone_headings(-to_target, 64, CONE)[int(sampler.integers(64))]
            q = Pose.looking_along(p, heading).quaternion
            for i in range(3):
                state[i] = float(p[i])
            for i in range(4):
                state[3 + i] = float(q[i])

        def maxSampleCount(self) -> int:
            return 1 << 30

        def distanceGoal(self, state) -> float:
            outside = max(0.0, float(scene.entry_zone.distance(position(state))))
            forward = -quat_rotate(quaternion(state), ex)
            angle = math.acos(float(np.clip(forward @ to_target, -1.0, 1.0)))
            return outside + 10.0 * max(0.0, angle - CONE)

    found = verified = 0
    times, reasons = [], []
    starts = _cone_headings(-to_target, 24, CONE)
    for run in range(runs):
        ou.RNG.setSeed(run + 1)
        setup = oc.SimpleSetup(controls)
        setup.setStateValidityChecker(valid)
        setup.setStatePropagator(propagate)
        info = setup.getSpaceInformation()
        info.setPropagationStepSize(STEP)
        info.setMinMaxControlDuration(1, MAX_STEPS)
        for heading in starts:
            s = space.allocState()
            q = Pose.looking_along(scene.target, heading).quaternion
            for i in range(3):
                s[i] = float(scene.target[i])
            for i in range(4):
                s[3 + i] = float(q[i])
            setup.addStartState(s)
        goal = EntryGoal(info)
        goal.setThreshold(1e-9)
        setup.setGoal(goal)
        planner = getattr(oc, planner_name)(info)
        if planner_name == "RRT":
            planner.setGoalBias(0.1)
        setup.setPlanner(planner)
        t0 = time.perf_counter()
        setup.solve(budget)
        elapsed = time.perf_counter() - t0
        if not setup.haveExactSolutionPath():
            continue
        found += 1
        times.append(elapsed)
        path = setup.getSolutionPath()
        states = [path.getState(i) for i in range(path.getStateCount())]
        verdict = _verify_backward(scene, [position(s) for s in states], quaternion(states[-1]))
        if verdict.ok:
            verified += 1
        else:
            reasons.append("; ".join(verdict.reasons))
    return {"name": f"OMPL control {planner_name}", "found": found, "verified": verified, "runs": runs, "times": times, "rejected": reasons}


def _verify_backward(scene, positions: list[np.ndarray], q_last: np.ndarray):
    """Replay a backward solution forward with exact arcs and check it with verify_plan."""
    waypoints = positions[::-1]
    entry = Pose(waypoints[0], quat_multiply(q_last, quat_about_z(math.pi)))
    p, q, triplets = entry.position, entry.quaternion, []
    for point in waypoints[1:]:
        if np.linalg.norm(point - p) < 1e-9:
            continue
        t = tuple(float(v) for v in triplets_arrays(p, q, point))
        triplets.append(t)
        p, q = move_arrays(p, q, *t)
    to_target = scene.target - scene.entry_center
    return verify_plan(scene, entry, triplets, needle=Needle(max_curvature=KMAX), margin=MARGIN, entry_direction=to_target / np.linalg.norm(to_target), entry_cone=CONE)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--budget", type=float, default=5.0, help="seconds per run for every planner")
    args = parser.parse_args()
    rows = [ours(args.runs, args.budget)]
    try:
        for name in ("RRT", "EST", "KPIECE1"):
            rows.append(ompl_peer(name, args.runs, args.budget))
    except ImportError:
        print("ompl is not installed: pip install 'needle-opt[bench]'")
    print(f"dbs_scene, kmax = 1/25 mm^-1, margin 1 mm, budget {args.budget:g} s per run, {args.runs} runs each")
    print(f"{'planner':<22} {'found':>6} {'verified':>9} {'median time':>12}")
    base = rows[0]
    base_median = statistics.median(base["times"]) if base["times"] else math.nan
    for r in rows:
        median = statistics.median(r["times"]) if r["times"] else math.nan
        print(f"{r['name']:<22} {100 * r['found'] / r['runs']:>5.0f}% {100 * r['verified'] / r['runs']:>8.0f}% {median:>10.3f} s")
    for r in rows[1:]:
        for reason in sorted(set(r.get("rejected", [])))[:3]:
            print(f"  {r['name']} solution rejected by verify_plan: {reason}")
        if r["times"]:
            median = statistics.median(r["times"])
            print(f"ours/{r['name']}: time ratio {base_median / median:.3g}, verified-success ratio {base['verified'] / max(r['verified'], 1e-9):.3g}")
        else:
            print(f"ours/{r['name']}: the peer found no solution within {args.budget:g} s in any run")


if __name__ == "__main__":
    main()
