"""Fixed-start planning benchmark: success at 1 s and median solve time per problem set, the
lattice planner (:class:`rrt.fixed_start.FixedStartPlanner`) beside ``RRTPlanner.plan(rng,
start=...)``; certified infeasibility on problems with no plan; anytime cost after 1 s and 5 s.

Problem sets (κmax 1/25 mm⁻¹, needle radius 0.5 mm, clearance 1 mm, free arrival heading):

* ``dbs``: the DBS scene, 10 targets drawn in its target region, start at the entry-zone centre
  aimed at the target;
* ``planted``: 10 planted 200-obstacle fields (:func:`needle_opt.planted.crowded_scene`), start at
  the planted entry pose;
* ``planted-centre``: the same fields, start at the entry-zone centre aimed at the target;
* ``mni``: the MNI template scene, both sides (the STN target and draws in its target region).

The figures of the UNC Robotics RCS planner on the same kinds of problems (its solve time, without
its 36–64 s of set-up per query) are printed beside ours for reference. Set-up (the planner's
per-scene structures) is timed separately. Times are wall-clock medians of the successes.

Run: ``python benchmarks/fixed_start.py [--sets dbs,planted,planted-centre,mni] [--no-baseline]
[--no-anytime] [--no-infeasible]``. Set OPENBLAS_NUM_THREADS=1; on a shared machine the absolute
times are noisy (the process CPU time is printed too).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import numpy as np

from needle_opt import Needle, dbs_scene
from needle_opt.model.kinematics import Pose
from needle_opt.world.planted import crowded_scene
from needle_opt.world.scene import Box
from rrt import RRTOptions, RRTPlanner
from rrt.anytime import AnytimePlanner, PathCost, RiskMap
from rrt.fixed_start import FixedStartOptions, FixedStartPlanner

#: UNC Robotics RCS on the same kinds of problems: (solved, problems, median solve s).
UNC_RCS = {"dbs": (10, 10, 0.015), "planted": (10, 10, 0.15), "planted-centre": (6, 10, 0.07), "mni": (5, 5, 0.032)}


def aimed(scene, target) -> Pose:
    """The entry-zone centre, heading at ``target``."""
    return Pose.looking_along(scene.entry_center, np.asarray(target) - scene.entry_center)


def problem_set(name: str) -> list[tuple[object, Pose, np.ndarray]]:
    """``(scene, start, target)`` triples of a named set (see the module docstring)."""
    out = []
    if name == "dbs":
        scene = dbs_scene()
        for i in range(10):
            target = scene.sample_target(np.random.default_rng(i))
            out.append((scene, aimed(scene, target), target))
    elif name in ("planted", "planted-centre"):
        for i in range(10):
            planted = crowded_scene(np.random.default_rng(i), 200)
            scene = planted.scene
            out.append((scene, planted.entry if name == "planted" else aimed(scene, scene.target), scene.target))
    elif name == "mni":
        from needle_opt.world.scenes import mni_dbs_scene

        for side, count in (("left", 3), ("right", 2)):
            scene = mni_dbs_scene(side)
            for i in range(count):
                target = scene.target if i == 0 else scene.sample_target(np.random.default_rng(i))
                out.append((scene, aimed(scene, target), target))
    else:
        raise SystemExit(f"unknown set {name!r}")
    return out


def infeasible_set() -> list[tuple[str, object, Pose, np.ndarray]]:
    """Problems with no plan: target sealed off by a wall, target in a closed box, start aimed at a wall 2 mm ahead."""
    out = []
    for i in range(3):
        planted = crowded_scene(np.random.default_rng(100 + i), 200)
        scene = planted.scene
        x = 0.6 * float(scene.target[0])
        wall = Box([x - 0.5, -45.0, -45.0], [x + 0.5, 45.0, 45.0], name="sealing wall")
        sealed = dataclasses.replace(scene, obstacles=scene.obstacles + (wall,), name="sealed")
        out.append(("wall", sealed, planted.entry, scene.target))
    scene = dbs_scene()
    t = scene.target
    walls = [Box(t + lo, t + hi, name=f"box wall {k}") for k, (lo, hi) in enumerate(_shell(4.0, 1.0))]
    boxed = dataclasses.replace(scene, obstacles=scene.obstacles + tuple(walls), name="boxed")
    out.append(("closed box", boxed, aimed(scene, t), t))
    start = aimed(scene, t)
    # a 30 mm square plate, 1 mm thick, across x 2.2 mm ahead of the start (the heading is 5 deg off x)
    x = float(start.position[0]) + 2.2
    plate = Box([x, -15.0, -15.0], [x + 1.0, 15.0, 15.0], name="plate")
    ahead_scene = dataclasses.replace(scene, obstacles=scene.obstacles + (plate,), name="plate")
    out.append(("wall ahead", ahead_scene, start, t))
    return out


def _shell(inner: float, thickness: float):
    """Six boxes (offsets from the centre) of a closed cubic shell of half-size ``inner`` mm."""
    a, b = inner, inner + thickness
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            lo, hi = np.full(3, -b), np.full(3, b)
            lo[axis], hi[axis] = (a, b) if sign > 0 else (-b, -a)
            faces.append((lo, hi))
    return faces


def run_lattice(problems, options: FixedStartOptions, budget: float) -> dict:
    planners, setup, rows = {}, [], []
    for scene, start, target in problems:
        key = id(scene)
        if key not in planners:
            t = time.perf_counter()
            planners[key] = FixedStartPlanner(scene, Needle(), options)
            planners[key].arcs  # per-scene structures
            setup.append(time.perf_counter() - t)
        t, c = time.perf_counter(), time.process_time()
        result = planners[key].plan(start=start, target=target)
        rows.append((result.success, time.perf_counter() - t, time.process_time() - c, result.status))
    return _summary(rows, setup, budget)


def run_rrt(problems, seconds: float, budget: float) -> dict:
    planners, setup, rows = {}, [], []
    for k, (scene, start, target) in enumerate(problems):
        key = (id(scene), tuple(np.round(target, 9)))
        if key not in planners:
            t = time.perf_counter()
            planners[key] = RRTPlanner(scene.with_target(target), Needle(), RRTOptions(time_limit=seconds))
            setup.append(time.perf_counter() - t)
        t, c = time.perf_counter(), time.process_time()
        result = planners[key].plan(np.random.default_rng(k), start=start)
        rows.append((result.success, time.perf_counter() - t, time.process_time() - c, result.status))
    return _summary(rows, setup, budget)


def _summary(rows, setup, budget: float = 1.0) -> dict:
    # success at the budget counts the process CPU time, which a busy shared machine does not inflate
    ok = [r for r in rows if r[0] and r[2] <= budget]
    return {
        "solved": len(ok),
        "n": len(rows),
        "median": statistics.median(r[1] for r in ok) if ok else float("nan"),
        "median_cpu": statistics.median(r[2] for r in ok) if ok else float("nan"),
        "setup": max(setup) if setup else 0.0,
        "statuses": [r[3] for r in rows],
        "times": [r[1] for r in rows],
        "cpu": [r[2] for r in rows],
    }


def mni_risk_map():
    """Risk per mm from the MNI segmentation: exp(-d / 3 mm) of the distance d to sulcal CSF (label 3), as a NIfTI would hold it."""
    from scipy import ndimage

    from needle_opt.world.scenes import mni_segmentation
    from needle_opt.world.scenes.mni import LABELS

    seg = mni_segmentation()
    csf = seg.labels == LABELS["extra-ventricular CSF (sulci, cisterns)"]
    d = ndimage.distance_transform_edt(~csf, sampling=np.linalg.norm(seg.affine[:3, :3], axis=0))
    return RiskMap(np.exp(-d / 3.0), seg.affine)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", default="dbs,planted,planted-centre,mni")
    parser.add_argument("--no-baseline", action="store_true")
    parser.add_argument("--no-anytime", action="store_true")
    parser.add_argument("--no-infeasible", action="store_true")
    parser.add_argument("--budget", type=float, default=1.0, help="success means a verified plan within this much process CPU time, s")
    parser.add_argument("--wall-factor", type=float, default=5.0, help="wall-clock time limit = budget x this (a loaded machine stretches wall time)")
    args = parser.parse_args()
    args.time_limit = args.budget * args.wall_factor
    options = FixedStartOptions(time_limit=args.time_limit)
    print(
        f"fixed-start planning, success = verified plan within {args.budget:g} s CPU (wall limit {args.time_limit:g} s), kmax 1/25 1/mm, radius 0.5 mm, margin 1 mm;"
        " medians of the successes, CPU and wall"
    )
    print(f"{'set':<15} {'lattice':>8} {'cpu':>9} {'wall':>9} {'set-up':>8} | {'RRT':>6} {'cpu':>9} {'wall':>9} | {'UNC RCS':>8} {'median':>8} | {'cpu ratio':>9}")
    for name in args.sets.split(","):
        problems = problem_set(name)
        ours = run_lattice(problems, options, args.budget)
        base = run_rrt(problems, args.time_limit, args.budget) if not args.no_baseline else None
        unc = UNC_RCS.get(name)
        base_text = f"{base['solved']:>2}/{base['n']:<3} {1e3 * base['median_cpu']:>7.1f}ms {1e3 * base['median']:>7.1f}ms" if base else f"{'-':>6} {'-':>9} {'-':>9}"
        unc_text = f"{unc[0]:>3}/{unc[1]:<4} {1e3 * unc[2]:>6.1f}ms" if unc else ""
        ratio = f"{ours['median_cpu'] / unc[2]:>8.2f}x" if unc else ""
        print(
            f"{name:<15} {ours['solved']:>3}/{ours['n']:<4} {1e3 * ours['median_cpu']:>7.1f}ms {1e3 * ours['median']:>7.1f}ms {1e3 * ours['setup']:>6.1f}ms | "
            f"{base_text} | {unc_text} | {ratio}"
        )
        failed = [s for s in ours["statuses"] if s != "solved"]
        if base:
            print(f"{'':<15} cpu times, lattice: {' '.join(f'{1e3 * t:.0f}' for t in ours['cpu'])} ms; RRT: {' '.join(f'{1e3 * t:.0f}' for t in base['cpu'])} ms")
        if failed:
            print(f"{'':<15} lattice failures: {', '.join(failed)}")
    if not args.no_infeasible:
        print("\nproblems with no plan (certified infeasibility):")
        for label, scene, start, target in infeasible_set():
            planner = FixedStartPlanner(scene, Needle(), FixedStartOptions(time_limit=args.budget))
            t, c = time.perf_counter(), time.process_time()
            result = planner.plan(start=start, target=target)
            seconds, cpu = time.perf_counter() - t, time.process_time() - c
            line = f"  {label:<11} status {result.status:<11} {cpu:6.3f} s cpu {seconds:6.3f} s wall  {result.message[:100]}"
            if not args.no_baseline:
                r = RRTPlanner(scene, Needle(), RRTOptions(time_limit=args.budget)).plan(np.random.default_rng(0), start=start)
                line += f"  | RRT: {'solved' if r.success else 'no plan'} after {r.seconds:.2f} s"
            print(line)
    if not args.no_anytime:
        print("\nanytime: plan cost after 1 s and 5 s against the first plan (3 problems per scene)")
        costs = [("length", "dbs", PathCost()), ("length", "mni", PathCost()), ("length + 2 x clearance", "dbs", PathCost(clearance=2.0))]
        try:
            costs.append(("length + 10 x sulcal risk", "mni", PathCost(risk=mni_risk_map(), risk_weight=10.0)))
        except Exception as error:  # noqa: BLE001 - the anatomy extra may be missing
            print(f"  (no MNI risk map: {error})")
        for label, name, cost in costs:
            for scene, start, target in problem_set(name)[:3]:
                planner = AnytimePlanner(scene, Needle(), options, cost)
                r = planner.plan(start=start, budget=5.0, target=target)
                if not r.success:
                    print(f"  {name:<4} {label:<26} no plan: {r.result.message}")
                    continue
                first = r.history[0][1]
                # the straight line's length bounds every plan's length from below
                bound = f" | straight line {float(np.linalg.norm(np.asarray(target) - start.position)):.2f}" if label == "length" else ""
                print(
                    f"  {name:<4} {label:<26} first {first:8.2f} at {r.history[0][0]:.2f} s | 1 s {r.cost_at(1.0):8.2f} ({100 * (1 - r.cost_at(1.0) / first):4.1f}% lower)"
                    f" | 5 s {r.cost:8.2f} ({100 * (1 - r.cost / first):4.1f}% lower), {len(r.history) - 1} improvements{bound}"
                )


if __name__ == "__main__":
    main()
