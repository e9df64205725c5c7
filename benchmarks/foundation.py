"""Cost per call of the foundation's hot functions on the DBS scene.

Run: ``python benchmarks/foundation.py``. Prints medians; never fails on time.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import fmt, per_call  # noqa: E402

from needle_opt import Pose, dbs_scene, duty_cycled_insertion, get_triplet, get_triplets, move  # noqa: E402


def main() -> None:
    scene = dbs_scene()
    rng = np.random.default_rng(0)
    pose = Pose([1.0, 2.0, 3.0], [0.1, 0.2, 0.3, 0.927])
    point = np.array([30.0, 5.0, -4.0])
    points = rng.uniform(scene.workspace.lower, scene.workspace.upper, size=(1000, 3))
    free_pose = Pose.looking_along([0.0, -3.0, 4.0], [1.0, 0.0, 0.0])
    arc = (0.3, 10.0, 0.03)

    rows = [
        ("move (one arc)", per_call(lambda: move(pose, 0.4, 10.0, 0.03), 5000)),
        ("get_triplet (one point)", per_call(lambda: get_triplet(pose, point), 5000)),
        ("get_triplets (1000 points)", per_call(lambda: get_triplets(pose, points), 500)),
        ("Scene.clearance (1000 points, 11 obstacles)", per_call(lambda: scene.clearance(points), 300)),
        ("Scene.arc_is_free (10 mm arc, free)", per_call(lambda: scene.arc_is_free(free_pose, arc), 1000)),
        ("duty_cycled_insertion (2 mm step, 1 mm spin)", per_call(lambda: duty_cycled_insertion(pose, 0.3, 2.0, 0.02, 1 / 25, 1.0), 2000)),
    ]
    print("needle-opt foundation benchmark (median per call)")
    for name, seconds in rows:
        print(f"  {name:<48s} {fmt(seconds)}")

    print("\nliteral duty cycling vs the effective-curvature arc (10 mm at kappa = kmax/2, kmax = 1/25):")
    ideal = move(Pose([0, 0, 0]), 0.0, 10.0, 0.02)
    for spin in (2.0, 1.0, 0.5, 0.1):
        end = duty_cycled_insertion(Pose([0, 0, 0]), 0.0, 10.0, 0.02, 1 / 25, spin)
        dev = np.linalg.norm(end.position - ideal.position)
        print(f"  spin length {spin:4.1f} mm: end-point deviation {dev:.4f} mm ({100 * dev / 10:.2f} % of the insertion)")


if __name__ == "__main__":
    main()
