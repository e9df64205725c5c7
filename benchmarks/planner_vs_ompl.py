"""needle-opt's RRT against OMPL's control-based planner on the same needle problem, in one run.

Both search backwards from the target of ``dbs_scene()`` towards the entry zone with the same
needle model (our ``move`` as OMPL's state propagator: controls = bevel angle and curvature
<= kmax, duration = inserted length), the same validity rule (exact clearance >= needle radius +
1 mm margin, inside the workspace) and the same wall-clock budget per run.

Limits of the peer, measured and reported rather than hidden: the ompl 2.0.1 Python wheels expose
no constructors for ``ompl.control.RRT``/``SST`` or for SE(3) states, so the peer is the planner
``SimpleSetup`` allocates by default for control problems (KPIECE1), on a 7-D real-vector state
``[p, q]``; its goal test is OMPL's distance to the entry-zone centre state in that space, so a
"solution" must end within the zone radius of the centre (quaternion part included, which makes it
stricter than ours), and its start heading is fixed (towards the entry-zone centre). OMPL is a
benchmark-only dependency: ``pip install "needle-opt[bench]"``.

Run: ``python benchmarks/planner_vs_ompl.py [--runs 20] [--budget 5]``. Prints figures only.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from needle_opt import dbs_scene
from needle_opt.kinematics import move_arrays
from rrt import RRTOptions, RRTPlanner


def ours(runs: int, budget: float) -> tuple[float, float]:
    planner = RRTPlanner(dbs_scene(), RRTOptions(time_limit=budget))
    results = [planner.plan(np.random.default_rng(seed)) for seed in range(runs)]
    times = [r.seconds for r in results if r.success]
    return len(times) / runs, statistics.median(times) if times else float("nan")


def ompl_peer(runs: int, budget: float) -> tuple[float, float, str]:
    from ompl import base as ob
    from ompl import control as oc
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_ERROR)
    scene = dbs_scene()
    kmax, need = 1 / 25, scene.needle_radius + 1.0
    space = ob.RealVectorStateSpace(7)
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
    cbounds.setLow(0, -np.pi)
    cbounds.setHigh(0, np.pi)
    cbounds.setLow(1, 0.0)
    cbounds.setHigh(1, kmax)
    controls.setBounds(cbounds)

    def valid(state) -> bool:
        p = np.array([state[0], state[1], state[2]])
        return bool(scene.workspace.contains(p)) and float(scene.clearance(p)) >= need

    def propagate(start, control, duration, result) -> None:
        p = np.array([start[i] for i in range(3)])
        q = np.array([start[i] for i in range(3, 7)])
        q = q / np.linalg.norm(q)
        p2, q2 = move_arrays(p, q, control[0], duration, control[1])
        for i in range(3):
            result[i] = float(p2[i])
        for i in range(4):
            result[3 + i] = float(q2[i])

    from needle_opt import Pose

    heading = Pose.looking_along(scene.target, scene.entry_center - scene.target).quaternion
    successes, times = 0, []
    for _ in range(runs):
        setup = oc.SimpleSetup(controls)
        setup.setStateValidityChecker(valid)
        setup.setStatePropagator(propagate)
        start, goal = space.allocState(), space.allocState()
        for i in range(3):
            start[i], goal[i] = float(scene.target[i]), float(scene.entry_center[i])
        for i in range(4):
            start[3 + i] = goal[3 + i] = float(heading[i])
        setup.setStartAndGoalStates(start, goal, float(scene.entry_zone.radius))
        info = setup.getSpaceInformation()
        info.setPropagationStepSize(1.0)
        info.setMinMaxControlDuration(1, 10)
        t0 = time.perf_counter()
        setup.solve(budget)
        elapsed = time.perf_counter() - t0
        if setup.haveExactSolutionPath():
            successes += 1
            times.append(elapsed)
        name = type(setup.getPlanner()).__name__
    return successes / runs, statistics.median(times) if times else float("nan"), name


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--budget", type=float, default=5.0, help="seconds per run for both planners")
    args = parser.parse_args()
    rate_ours, med_ours = ours(args.runs, args.budget)
    try:
        rate_peer, med_peer, name = ompl_peer(args.runs, args.budget)
    except ImportError:
        print("ompl is not installed: pip install 'needle-opt[bench]'")
        return
    print(f"dbs_scene, kmax = 1/25, margin 1 mm, budget {args.budget:g} s per run, {args.runs} runs")
    print(f"  needle-opt RRT : success {100 * rate_ours:5.1f} %, median time to solution {med_ours:.3f} s")
    print(f"  OMPL {name:<10}: success {100 * rate_peer:5.1f} %, median time to solution {med_peer:.3f} s")
    if rate_peer > 0:
        print(f"  time ratio ours/theirs: {med_ours / med_peer:.3g}; success ratio ours/theirs: {rate_ours / rate_peer:.3g}")
    else:
        print("  OMPL found no exact solution within the budget; success ratio ours/theirs: inf")


if __name__ == "__main__":
    main()
