"""Planning + smoothing time on dbs_scene() with and without the control reserve (paired seeds).

Run: ``python benchmarks/reserve.py [--seeds 20] [--reserve 0.15] [--trials 2]``. The reserve-free needle runs
exactly the search and smoothing NLP of a planner without a reserve, so the ratio is the reserve's
cost. Each seed runs both needles back to back (interleaved: machine load hits both alike); the NLPs
are built before timing. Prints medians and their ratio; never fails on time. Each smoothed plan is
then followed by look-ahead L=6 (``--trials`` seeded trials, the same seeds for both needles): reached
share and final error median / max, so "not worse on the DBS scene" is measured on the same seeds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mpc import LookAheadController
from needle_opt import Needle, dbs_scene
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.smoothing import smooth
from rrt import RRTOptions, RRTPlanner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--reserve", type=float, default=Needle().control_reserve)
    parser.add_argument("--trials", type=int, default=2, help="closed-loop trials per smoothed plan (default: %(default)s)")
    parser.add_argument("--kappa", type=float, default=25.0, help="needle as 1/kappa_max, mm (default: %(default)s)")
    args = parser.parse_args()
    scene = dbs_scene()
    needles = {"no reserve": Needle(max_curvature=1 / args.kappa, control_reserve=0.0), f"reserve {args.reserve:g}": Needle(max_curvature=1 / args.kappa, control_reserve=args.reserve)}
    planners = {name: RRTPlanner(scene, needle, RRTOptions()) for name, needle in needles.items()}
    for planner in planners.values():  # warm-up: arc checker and the smoothing NLP
        smooth(planner.plan(np.random.default_rng(10_000)).plan)
    rows = {name: [] for name in needles}
    for seed in range(args.seeds):
        for name, planner in planners.items():
            t0 = time.perf_counter()
            result = planner.plan(np.random.default_rng(seed))
            smoothed = smooth(result.plan)
            seconds = time.perf_counter() - t0
            plan = smoothed.plan
            finals = [simulate(None, plan, LookAheadController(lookahead=6.0, needle=plan.needle), SimConfig(), rng=np.random.default_rng([seed, t])).metrics for t in range(args.trials)]
            rows[name].append((seconds, result.verification.max_curvature / planner.needle.max_curvature, smoothed.max_curvature / planner.needle.max_curvature, smoothed.success, finals))
    base = None
    for name, r in rows.items():
        t = np.array([x[0] for x in r])
        median = float(np.median(t))
        base = median if base is None else base
        print(f"{name:>14}: plan + smooth median {median:.3f} s (p90 {np.percentile(t, 90):.3f} s), ratio {median / base:.2f}; "
              f"RRT peak {np.median([x[1] for x in r]):.2f} kappa_max, smoothed peak {np.median([x[2] for x in r]):.2f} (max {max(x[2] for x in r):.2f}), smoothed {sum(x[3] for x in r)}/{len(r)}")
        metrics = [m for x in r for m in x[4]]
        final = np.array([m.final_error for m in metrics])
        print(f"{'':>14}  look-ahead L=6 on the smoothed plans: reached {sum(m.reached for m in metrics)}/{len(metrics)}, "
              f"collisions {sum(m.collided for m in metrics)}, final error median {np.median(final):.2f} mm (max {final.max():.2f} mm)")


if __name__ == "__main__":
    main()
