"""Closed-loop benchmark: EKF step, look-ahead controller step, plant step, one estimator frame
(predict + update) of each needle estimator, and one full trial with each.

Run: ``python benchmarks/closed_loop.py [--trials 20]``. Prints medians; never fails on time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import fmt, per_call  # noqa: E402

from mpc import LookAheadController  # noqa: E402
from needle_opt import Needle, dbs_scene  # noqa: E402
from needle_opt.estimation import AdaptiveNeedleEKF, AdaptiveOptions, NeedleModelBank  # noqa: E402
from needle_opt.estimation import NeedleEKF  # noqa: E402
from needle_opt.estimation import CurvatureScaleBank  # noqa: E402
from needle_opt.interfaces import Command  # noqa: E402

STEP = Command(0.3, 1.0, 0.02)  # one executed step: bevel turn (rad), length (mm), curvature (1/mm)
from needle_opt.loop.plant import NeedlePlant, PlantOptions  # noqa: E402
from needle_opt.reference_paths import dbs_path  # noqa: E402
from needle_opt.loop.simulate import SimConfig, simulate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trials", type=int, default=20)
    args = parser.parse_args()
    scene, path = dbs_scene(), dbs_path("A")
    entry = path.entry

    ekf = NeedleEKF(entry)
    z = entry.position + 0.3
    predict = per_call(lambda: ekf.predict(0.3, 1.0, 0.02), number=2000)
    ekf = NeedleEKF(entry)
    update = per_call(lambda: ekf.update(z), number=2000)

    controller = LookAheadController(lookahead=6.0)
    controller.reset(path)
    estimate = NeedleEKF(path.pose(20)).estimate
    control = per_call(lambda: controller.step(estimate, 20.0), number=2000)

    plants = {m: NeedlePlant(entry, Needle(), PlantOptions(model=m), np.random.default_rng(0)) for m in ("ideal", "duty_cycled")}
    plant_times = {m: per_call(lambda p=p: p.execute(0.3, 1.0, 0.02, motion=True), number=2000) for m, p in plants.items()}

    frames = {}
    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 1.0, (4096, 3))
    for name, make in (("plain EKF", lambda: NeedleEKF(entry)), ("learning EKF (8 states)", lambda: AdaptiveNeedleEKF(Needle())),
                       ("model bank (2 filters, default)", lambda: NeedleModelBank(Needle())),
                       ("curvature-scale bank (9 filters)", lambda: CurvatureScaleBank(Needle(), AdaptiveOptions(model_selection="grid")))):
        estimator = make()
        estimator.reset(entry)
        count = iter(range(10**9))

        def frame(estimator=estimator, count=count):
            estimator.predict(STEP)
            estimator.update(estimator.estimate.position + noise[next(count) % 4096])

        frames[name] = per_call(frame, number=70, repeat=7)

    walls, steps, medians, plain_walls, grid_walls = [], [], [], [], []
    grid_config = SimConfig(needle_filter=AdaptiveOptions(model_selection="grid"))
    for seed in range(args.trials):
        t0 = time.perf_counter()
        trial = simulate(scene, path, controller, rng=np.random.default_rng(seed))
        walls.append(time.perf_counter() - t0)
        steps.append(trial.metrics.steps)
        medians.append(trial.metrics.controller_seconds)
        t0 = time.perf_counter()  # the same trial with the plain EKF alone (adaptive=False)
        simulate(scene, path, controller, SimConfig(adaptive=False), rng=np.random.default_rng(seed))
        plain_walls.append(time.perf_counter() - t0)
        t0 = time.perf_counter()  # the same trial with the curvature-scale bank
        simulate(scene, path, controller, grid_config, rng=np.random.default_rng(seed))
        grid_walls.append(time.perf_counter() - t0)

    print("closed loop on dbs path A (κmax = 1/25, ds = 1 mm, σ = 1 mm), medians:")
    print(f"  EKF predict (arc model + analytic Jacobians) {fmt(predict)}")
    print(f"  EKF update (gated, filterpy)                 {fmt(update)}")
    print(f"  look-ahead controller step (L = 6)           {fmt(control)}")
    print(f"  plant step, ideal arc (+ samples)            {fmt(plant_times['ideal'])}")
    print(f"  plant step, literal duty cycling (+ samples) {fmt(plant_times['duty_cycled'])}")
    print(f"  controller step inside trials                {fmt(statistics.median(medians))}")
    print(f"  one full trial ({statistics.median(steps):.0f} steps)               {fmt(statistics.median(walls))}"
          f"  ({fmt(statistics.median(walls) / statistics.median(steps)).strip()} per step; default loop: model bank of two filters)")
    print(f"  the same with SimConfig(adaptive=False)  {fmt(statistics.median(plain_walls))}  (plain EKF only)")
    print(f"  the same with model_selection='grid'     {fmt(statistics.median(grid_walls))}  (curvature-scale bank)")
    print("  one estimator frame (predict + update, jump detection on), 70-frame insertions:")
    for name, seconds in frames.items():
        print(f"    {name:34s} {fmt(seconds)}")


if __name__ == "__main__":
    main()
