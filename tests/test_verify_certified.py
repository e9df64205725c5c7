"""verify_plan's clearance is a certified lower bound of the exact arcs' clearance (not a sample)."""

import numpy as np

from needle_opt import Box, Needle, Path, Pose, Scene, Sphere, Triplet
from needle_opt.world.verify import CERTIFY_TOLERANCE, verify_plan


def test_verified_clearance_never_exceeds_the_dense_truth_and_is_tight():
    rng = np.random.default_rng(11)
    needle = Needle()
    for _ in range(20):
        entry = Pose([0.0, 0.0, 0.0])
        triplets = [Triplet(float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(4.0, 20.0)), float(rng.uniform(0.0, needle.max_curvature))) for _ in range(3)]
        dense = Path.from_triplets(entry, triplets).interpolate(1e-3, method="arc").positions
        # a sphere grazing the motion at a random point, off the samples
        k = int(rng.integers(len(dense) // 4, 3 * len(dense) // 4))
        normal = np.cross(dense[k + 1] - dense[k - 1], rng.normal(size=3))
        normal /= np.linalg.norm(normal)
        radius = float(rng.uniform(1.0, 6.0))
        gap = float(rng.uniform(0.51, 1.5))  # centre-line distance: shaft clearance gap - 0.5
        sphere = Sphere(dense[k] + normal * (radius + gap), radius)
        target = dense[-1]
        scene = Scene(Box([-200.0, -200.0, -200.0], [200.0, 200.0, 200.0]), (sphere,), Sphere([0.0, 0.0, 0.0], 1.0), target)
        truth = float(np.min(sphere.distance(dense))) - needle.radius
        v = verify_plan(scene, entry, triplets, needle=needle, margin=0.0, target_tolerance=1e-3)
        assert v.min_clearance <= truth + 1e-9
        assert v.min_clearance >= truth - CERTIFY_TOLERANCE - 1e-3  # + the 1e-3 mm resampling of the reference
        assert v.ok == (v.min_clearance >= -0.05)
