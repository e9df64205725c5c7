"""Smoothing benchmark: 100 RRT seeds on dbs_scene() -> CasADi smoothing; success, time, what changes.

Run: ``python benchmarks/smoothing.py [--seeds 100]``. Prints medians; never fails on time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from needle_opt import Needle, dbs_scene
from needle_opt.world.plan_metrics import plan_metrics
from needle_opt.smoothing import Smoother, SmoothingOptions, smooth
from rrt import RRTOptions, RRTPlanner

KEYS = ("length_mm", "max_curvature_per_mm", "min_clearance_mm", "curvature_variation_per_mm", "reorientations")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=100)
    args = parser.parse_args()
    scene = dbs_scene()
    planner = RRTPlanner(scene, Needle(), RRTOptions())
    options = SmoothingOptions()
    plans = [planner.plan(np.random.default_rng(seed)) for seed in range(args.seeds)]
    plans = [p for p in plans if p.success]
    t0 = time.perf_counter()
    smooth(plans[0].plan, options=options)  # builds the NLP once
    build = time.perf_counter() - t0
    builds_before = Smoother.builds
    results = [smooth(p.plan, options=options) for p in plans]
    ok = [(p, r) for p, r in zip(plans, results) if r.success]
    times = np.array([r.seconds for r in results])
    print(f"smoothing benchmark on dbs_scene(), {len(plans)} RRT seeds, kmax = 1/25, margin 1 mm")
    print(f"  success {100 * len(ok) / len(plans):.1f} %   median {1e3 * np.median(times):.0f} ms   p95 {1e3 * np.percentile(times, 95):.0f} ms   "
          f"median iterations {np.median([r.iterations for r in results]):.0f}")
    print(f"  first call (NLP build + solve) {build:.2f} s; NLP builds during the {len(plans)} solves: {Smoother.builds - builds_before}")
    before = [plan_metrics(p.plan) for p, _ in ok]
    after = [plan_metrics(r.plan) for _, r in ok]
    print(f"  {'median':<28} {'RRT seed':>10} {'smoothed':>10}")
    for key in KEYS:
        print(f"  {key:<28} {np.median([m[key] for m in before]):>10.4g} {np.median([m[key] for m in after]):>10.4g}")
    failures = [r.message for r in results if not r.success]
    for message in failures[:5]:
        print("  failure:", message)


if __name__ == "__main__":
    main()
