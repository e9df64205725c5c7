"""The python-fcl swept-needle check against exact clearance sampled densely along each arc."""

import math

import numpy as np
import pytest

from needle_opt import Box, Path, Pose, Scene, Sphere, dbs_scene
from needle_opt.world.collision import CONE_SIDES, arc_samples, sagitta
from needle_opt.model.kinematics import move_arrays


def _exact_min_clearance(scene, pose, theta, length, curvature, step=0.01):
    s = np.linspace(0.0, length, max(2, int(length / step) + 1))
    pts, _ = move_arrays(pose.position, pose.quaternion, theta, s, curvature)
    inside = bool(np.all(scene.in_workspace(pts)))
    return float(scene.clearance(pts).min()), inside, (s[1] - s[0]) / 2


def test_sagitta_closed_form():
    kappa, s = 1 / 25, 4.0
    assert sagitta(s, kappa) == pytest.approx((1 - math.cos(kappa * s / 2)) / kappa, rel=1e-12)
    assert sagitta(s, 0.0) == 0.0
    pts, sag = arc_samples(np.zeros(3), np.array([0, 0, 0, 1.0]), 0.0, 10.0, 1 / 25)
    assert sag <= 0.02 + 1e-12 and len(pts) >= 6


@pytest.mark.parametrize("method", ["fcl", "hybrid"])
@pytest.mark.parametrize("margin", [0.0, 1.0])
@pytest.mark.slow
def test_fcl_agrees_with_exact_clearance_on_random_arcs(margin, method):
    scene = dbs_scene()
    rng = np.random.default_rng(int(margin * 10) + 3)
    centers = np.array([getattr(o, "center", None) if o.kind == "sphere" else 0.5 * (o.start + o.end) for o in scene.obstacles])
    band_cone = max(max(o.start_radius, o.end_radius) for o in scene.obstacles if o.kind == "truncated_cone") * (
        1 / math.cos(math.pi / CONE_SIDES) - 1
    )
    free_count = hit_count = 0
    n = 1000
    for _ in range(n):
        start = centers[rng.integers(len(centers))] + rng.normal(scale=8.0, size=3)
        q = rng.normal(size=4)
        pose = Pose(start, q / np.linalg.norm(q))
        theta, length, curvature = rng.uniform(-math.pi, math.pi), rng.uniform(0.5, 15.0), rng.uniform(0.0, 0.06)
        free = scene.arc_is_free(pose, (theta, length, curvature), margin=margin, method=method)
        clearance, inside, tol = _exact_min_clearance(scene, pose, theta, length, curvature)
        need = 0.5 + margin  # Needle().radius
        chord_points, sag = arc_samples(pose.position, pose.quaternion, theta, length, curvature)
        if free:
            free_count += 1
            # never a false "free"
            assert inside and clearance >= need - tol
        else:
            hit_count += 1
            # a false "collides" only inside the inflation band (sagitta + cone circumscription)
            inside_shrunk = bool(np.all(scene.in_workspace(chord_points, margin=sag)))
            assert (not inside_shrunk) or clearance < need + sag + band_cone + tol
    assert free_count > 0.2 * n and hit_count > 0.2 * n


def test_arc_collisions_with_each_primitive_kind():
    from needle_opt import Cylinder, TruncatedCone

    for obstacle in (
        Sphere([20, 0, 0], 3.0),
        Cylinder([20, -5, 0], [20, 5, 0], 2.0),
        TruncatedCone([20, 0, -5], [20, 0, 5], 1.0, 3.0),
        Box([18, -2, -2], [22, 2, 2]),
    ):
        scene = Scene(Box([-5, -30, -30], [50, 30, 30]), (obstacle,), Sphere([0, 0, 0], 2.0), [40, 0, 0])
        straight = (0.0, 40.0, 0.0)
        assert not scene.arc_is_free(Pose([0, 0, 0]), straight), obstacle.kind
        # shifted sideways by 8 mm: free with margin 0 and 1 mm
        assert scene.arc_is_free(Pose([0, 0, 8.0]), straight), obstacle.kind
        assert scene.arc_is_free(Pose([0, 0, 8.0]), straight, margin=1.0), obstacle.kind
        # the margin matters: passing with 1.2 mm of needle clearance
        top = float(scene.clearance(np.array([[20, 0, 8.0]]))[0])
        assert not scene.arc_is_free(Pose([0, 0, 8.0]), straight, margin=top - 0.5 + 0.3), obstacle.kind


def test_workspace_exit_is_a_collision():
    scene = Scene(Box([-5, -10, -10], [50, 10, 10]), (), Sphere([0, 0, 0], 2.0), [40, 0, 0])
    assert scene.arc_is_free(Pose([0, 0, 0]), (0.0, 40.0, 0.0))
    assert not scene.arc_is_free(Pose([0, 0, 0]), (0.0, 60.0, 0.0))  # leaves through x = 50
    # an arc whose ends are inside but whose bulge leaves the box through y = 10
    assert not scene.arc_is_free(Pose([0, 0, 0]), (0.0, 25 * math.pi, 1 / 25))


def test_path_is_free():
    scene = dbs_scene()
    blocked = Path(np.linspace(scene.entry_center, scene.target, 20), np.tile(Pose.looking_along([0, 0, 0], scene.target).quaternion, (20, 1)))
    assert not scene.path_is_free(blocked)
    entry = Pose.looking_along([0, -3, 4], [1, 0, 0])
    clear = Path.from_triplets(entry, [(0.0, 10.0, 0.0)])
    assert scene.path_is_free(clear)
