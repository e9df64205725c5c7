"""Controller step times in closed loop: the look-ahead P-controller and the receding-horizon MPC.

Both run on paths A and B of the DBS scene (nominal conditions, the same seeds). For each, the
benchmark reports the median and p95 of the per-step ``controller.step`` wall time over all steps
of ``--trials`` insertions, plus the MPC's NLP build time, its cold first solve and its SQP
iteration counts. Run: ``python benchmarks/controllers.py [--trials 10]``. Never fails on time.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import fmt  # noqa: E402

from mpc import LookAheadController, RecedingHorizonController  # noqa: E402
from needle_opt import Needle, dbs_scene  # noqa: E402
from needle_opt.reference_paths import dbs_path  # noqa: E402
from needle_opt.loop.simulate import simulate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--horizon", type=int, default=10)
    args = parser.parse_args()
    scene = dbs_scene()
    t0 = time.perf_counter()
    mpc = RecedingHorizonController(scene=scene, horizon=args.horizon, needle=Needle())
    build = time.perf_counter() - t0
    mpc.wait_for_compiled()  # a first compile runs in the background: time the compiled steps
    controllers = {"look-ahead L=6": LookAheadController(lookahead=6.0), f"MPC N={args.horizon} (sqpmethod+qrqp)": mpc}
    iterations = []
    original = mpc.step

    def counted(estimate, inserted):
        command = original(estimate, inserted)
        iterations.append(mpc.last_iterations)
        return command

    mpc.step = counted
    times = {name: [] for name in controllers}
    errors = {name: [] for name in controllers}
    cold = []
    for name, controller in controllers.items():
        for path_name in ("A", "B"):
            for seed in range(args.trials):
                trial = simulate(scene, dbs_path(path_name), controller, rng=np.random.default_rng([7, ord(path_name), seed]))
                times[name].extend(trial.controller_times[1:].tolist())
                if controller is mpc:
                    cold.append(trial.controller_times[0])
                errors[name].append((trial.metrics.mean_error, trial.metrics.final_error))
    print(f"controller step time in closed loop, dbs paths A and B, {args.trials} trials each (medians):")
    for name, values in times.items():
        e = np.array(errors[name])
        print(f"  {name:34s} median {fmt(statistics.median(values))}  p95 {fmt(float(np.percentile(values, 95)))}"
              f"   mean error {e[:, 0].mean():.2f} mm, final {e[:, 1].mean():.2f} mm")
    ratio = statistics.median(times[list(times)[1]]) / statistics.median(times[list(times)[0]])
    print(f"  MPC / look-ahead step-time ratio    {ratio:.1f}")
    print(f"  MPC NLP build (once)                {fmt(build)}")
    print(f"  MPC first (cold) solve of a trial   {fmt(statistics.median(cold))}")
    print(f"  MPC SQP iterations per step         median {statistics.median(iterations):.0f}, p95 {np.percentile(iterations, 95):.0f}, max {max(iterations)}")


if __name__ == "__main__":
    main()
