"""Cost of the certified closed-loop judge (needle_opt.world.judge) per executed command and per trial.

Replays the triplets of DBS paths A and B (84 steps of ~0.83 mm, the closed loop's usual step)
as literal duty-cycled commands, judging each exact motion against the DBS scene, and prints the
median time per command and per trial and the position evaluations spent. Run:
``OPENBLAS_NUM_THREADS=1 PYTHONPATH=. python benchmarks/judge.py``.
"""

from __future__ import annotations

import statistics
import time

from needle_opt import dbs_scene
from needle_opt.world.judge import ClearanceJudge
from needle_opt.model.kinematics import move
from needle_opt.model.motion import Motion
from needle_opt.needle import Needle
from needle_opt.reference_paths import dbs_path

from _timing import fmt


def _trial(scene, path, commands, needle, tolerance):
    judge = ClearanceJudge(scene.workspace, scene.obstacles, needle.radius, tolerance)
    pose = path.entry
    for theta, length, curvature in commands:
        motion, pose = Motion.duty_cycled(pose, theta, length, curvature, needle.max_curvature, needle.spin_length)
        judge.check(motion)
    return judge


def main() -> None:
    scene, needle = dbs_scene(), Needle()
    print(f"{'path':>4} {'tol (mm)':>9} {'commands':>8} {'per command':>12} {'per trial':>11} {'evals/cmd':>9} {'min clearance':>14}")
    for name in "AB":
        path = dbs_path(name)
        commands = list(path.triplets())
        for tolerance in (1e-3, 1e-4):
            times = []
            for _ in range(7):
                start = time.perf_counter()
                judge = _trial(scene, path, commands, needle, tolerance)
                times.append(time.perf_counter() - start)
            t = statistics.median(times)
            print(
                f"{name:>4} {tolerance:9.0e} {len(commands):8d} {fmt(t / len(commands)):>12} {fmt(t):>11} "
                f"{judge.evaluations / len(commands):9.1f} {judge.minimum:14.4f}"
            )


if __name__ == "__main__":
    main()
