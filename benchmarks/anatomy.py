"""Anatomy benchmark: the MNI scene from NIfTI, grid distances, planner, smoother, MPC.

Prints medians; never fails on time. Uses a fresh cache folder for the "first build" figures
(``--cache``, default a temporary folder) and then the same folder for the cached ones.

The MPC is timed with both clearance models in one run, interleaved trial by trial on the same
plan and seeds: ``exact`` (the B-spline interpolants inside the NLP) and ``linearized`` (numpy
distances linearised about the predicted tips each step, the default on label-map scenes).

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/anatomy.py [--seeds 10] [--mpc-only [--plan FILE]] [--mpc-trials 3]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks._timing import fmt, per_call


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--cache", default=None, help="grid cache folder (default: a new temporary folder)")
    parser.add_argument("--mpc-only", action="store_true", help="only the MPC comparison (on one RRT plan; reuses --cache if given)")
    parser.add_argument("--mpc-trials", type=int, default=3, help="closed-loop trials per clearance model (default 3)")
    parser.add_argument("--plan", default=None, help="with --mpc-only: a plan file on the MNI scene to follow (default: an RRT plan, seed 0)")
    args = parser.parse_args()
    cache = args.cache or tempfile.mkdtemp(prefix="needle-opt-bench-")
    os.environ["NEEDLE_OPT_CACHE"] = cache
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

    from needle_opt import Needle
    from needle_opt.world.scenes import mni, mni_dbs_scene

    if args.mpc_only:
        from needle_opt import load_plan

        plan = load_plan(args.plan) if args.plan else _rrt_plan(mni_dbs_scene("left"), np.random.default_rng(0))
        _mpc_comparison(plan.scene, plan, args.mpc_trials)
        return

    start = time.perf_counter()
    scene = mni_dbs_scene("left")
    first = time.perf_counter() - start
    mni._SEGMENTATION.clear()
    start = time.perf_counter()
    scene = mni_dbs_scene("left")
    cached = time.perf_counter() - start
    code = "import time; t = time.perf_counter(); from needle_opt.world.scenes import mni_dbs_scene; mni_dbs_scene('left'); print(time.perf_counter() - t)"
    fresh = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=os.environ).stdout)
    print(f"MNI scene build from NIfTI (segment + 4 distance grids): first {fmt(first)}, cached {fmt(cached)}, new process incl. imports {fmt(fresh)}")
    for o in scene.obstacles:
        g = o.grid
        print(f"  {o.name:42s} grid {g.values.shape} at {g.spacing[0]:.2f} mm, bound {o.distance_error:.3f} mm, reload {fmt(per_call(lambda: type(g).load(_grid_file(cache, o)), number=3, repeat=3))}")

    rng = np.random.default_rng(0)
    lo, hi = scene.workspace.bounds()
    batch = rng.uniform(lo, hi, size=(10, 3))
    print(f"label-map _sdf, 10-point batch (planner inner loop): {fmt(per_call(lambda: scene.obstacles[0]._sdf(batch)))} per obstacle, "
          f"scene clearance (4 obstacles) {fmt(per_call(lambda: scene._clearance(batch)))}")

    # interpolant error against the trilinear voxel distance, near the surfaces (|d| < 5 mm)
    import casadi as ca

    p = ca.SX.sym("p", 3)
    for o in scene.obstacles[:2]:
        f = ca.Function("f", [p], [o.casadi_distance(p)])
        pts = rng.uniform(*o.bounds(), size=(4000, 3))
        d = o.distance(pts)
        pts = pts[np.abs(d) < 5.0][:400]
        spline = np.array([float(f(q)) for q in pts])
        err = np.abs(spline - o.distance(pts))
        print(f"  interpolant vs voxel distance, {o.name}: median {np.median(err):.3f} mm, 95% {np.quantile(err, 0.95):.3f} mm, max {err.max():.3f} mm")

    from needle_opt.smoothing import smooth
    from rrt import RRTOptions, RRTPlanner

    needle = Needle()
    planner_times, plans = [], []
    for seed in range(args.seeds):
        r = np.random.default_rng(seed)
        s = scene.with_target(scene.sample_target(r))
        start = time.perf_counter()
        result = RRTPlanner(s, needle, RRTOptions(time_limit=60.0)).plan(r)
        planner_times.append(time.perf_counter() - start)
        if result.success:
            plans.append(result.plan)
    print(f"RRT on MNI: {len(plans)}/{args.seeds} planned, median {fmt(statistics.median(planner_times))}, max {fmt(max(planner_times))}")
    times = []
    for i, plan in enumerate(plans):
        start = time.perf_counter()
        res = smooth(plan)
        times.append(time.perf_counter() - start)
        if i == 0:
            print(f"smoother first call (NLP build + solve): {fmt(times[0])}, success {res.success}")
    if len(times) > 1:
        print(f"smoother re-solves: median {fmt(statistics.median(times[1:]))}, max {fmt(max(times[1:]))}")

    _mpc_comparison(scene, plans[0], args.mpc_trials)


def _rrt_plan(scene, rng):
    from needle_opt import Needle
    from rrt import RRTOptions, RRTPlanner

    s = scene.with_target(scene.sample_target(rng))
    return RRTPlanner(s, Needle(), RRTOptions(time_limit=60.0)).plan(rng).plan


def _mpc_comparison(scene, plan, trials: int) -> None:
    """MPC step times and closed-loop results of both clearance models, same plan and seeds, and
    of the MPC on the DBS primitive scene (path A) as the baseline; trials interleaved (so the
    machine's load falls on all alike)."""
    from mpc import RecedingHorizonController
    from needle_opt import SimConfig, dbs_scene, simulate
    from needle_opt.reference_paths import dbs_plan

    models = ("exact", "linearized", "DBS primitives")
    controllers, builds, steps, firsts, metrics = {}, {}, {m: [] for m in models}, {m: [] for m in models}, {m: [] for m in models}
    for model in models:
        start = time.perf_counter()
        if model == "DBS primitives":
            controllers[model] = RecedingHorizonController(scene=dbs_scene(), needle=plan.needle)  # exact (auto) on primitives
        else:
            controllers[model] = RecedingHorizonController(scene=scene, needle=plan.needle, clearance_model=model)  # built here
        builds[model] = time.perf_counter() - start
    for seed in range(trials):
        for model in models:
            followed = dbs_plan("A") if model == "DBS primitives" else plan
            trial = simulate(None, followed, controllers[model], SimConfig(), rng=np.random.default_rng([1, seed]))
            steps[model].extend(trial.controller_times[1:])
            firsts[model].append(trial.controller_times[0])
            metrics[model].append(trial.metrics)
    for model in models:
        m = metrics[model]
        print(f"MPC, {'DBS scene, path A' if model == 'DBS primitives' else 'MNI, clearance model ' + model:32s}: step median {fmt(float(np.median(steps[model])))}, max {fmt(float(np.max(steps[model])))}, "
              f"first step median {fmt(float(np.median(firsts[model])))}, NLP build {fmt(builds[model])}; "
              f"mean error {np.mean([x.mean_error for x in m]):.3f} mm, final {np.mean([x.final_error for x in m]):.3f} mm, "
              f"min clearance (judge) {min(x.min_clearance for x in m):.3f} mm, collisions {sum(x.collided for x in m)}, "
              f"reached {sum(x.reached for x in m)}/{len(m)}, fallbacks {sum(x.fallbacks for x in m)}")
    median = {m: float(np.median(steps[m])) for m in models}
    print(f"MPC step median on MNI, exact / linearized: {median['exact'] / median['linearized']:.1f}x; against the DBS scene's: "
          f"exact {median['exact'] / median['DBS primitives']:.1f}x, linearized {median['linearized'] / median['DBS primitives']:.1f}x "
          f"({trials} trials each)")


def _grid_file(cache: str, obstacle) -> str:
    """The cache file of an obstacle's grid (the newest grid file whose values match)."""
    from pathlib import Path

    for file in sorted(Path(cache).glob("grid-*.npz")):
        with np.load(file) as data:
            if data["values"].shape == obstacle.grid.values.shape and np.array_equal(data["affine"], obstacle.grid.affine):
                return str(file)
    raise FileNotFoundError(cache)


if __name__ == "__main__":
    main()
