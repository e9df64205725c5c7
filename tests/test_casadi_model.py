"""The shared CasADi needle model against independent references: the closed-form move(), numpy distances."""

import math

import casadi as ca
import numpy as np
import pytest

from needle_opt import Box, Pose, dbs_scene, move
from needle_opt.model.casadi_model import ARC_ANGLE_LIMIT, arc, distance_function, quat_to_matrix, skew, soft_min
from needle_opt.model.rotations import quat_to_matrix as quat_to_matrix_np
from needle_opt.world.scene import random_scene

_ARC = None


def _arc_function():
    global _ARC
    if _ARC is None:
        u, s = ca.SX.sym("u", 2), ca.SX.sym("s")
        _ARC = ca.Function("arc", [u, s], list(arc(u, s)))
    return _ARC


def test_arc_equals_the_closed_form_move_up_to_the_arc_angle_limit():
    f = _arc_function()
    rng = np.random.default_rng(0)
    for _ in range(200):
        length = rng.uniform(0.05, 8.0)
        kappa = rng.uniform(0.0, ARC_ANGLE_LIMIT / length)  # arc angle up to the documented limit
        theta = rng.uniform(-math.pi, math.pi)
        quaternion = rng.normal(size=4)
        start = Pose(rng.normal(size=3), quaternion / np.linalg.norm(quaternion))
        r, d = (np.array(v) for v in f([kappa * math.cos(theta), kappa * math.sin(theta)], length))
        frame = quat_to_matrix_np(start.quaternion)
        end = move(start, theta, length, kappa)
        np.testing.assert_allclose(start.position + frame @ d.ravel(), end.position, atol=1e-9)
        # same tangent and bending plane; the roll-free frame is the rolled one rotated back by theta
        rolled = quat_to_matrix_np(end.quaternion)
        np.testing.assert_allclose((frame @ r)[:, 0], rolled[:, 0], atol=1e-9)
        # a rotation up to the series' truncation (1e-10 relative at the arc angle limit)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-10)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-10)


def test_arc_is_exact_and_smooth_at_zero_curvature():
    f = _arc_function()
    r, d = (np.array(v) for v in f([0.0, 0.0], 3.0))
    np.testing.assert_allclose(d.ravel(), [3.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(r, np.eye(3), atol=1e-15)
    u, s = ca.SX.sym("u", 2), ca.SX.sym("s")
    jac = ca.Function("j", [u, s], [ca.jacobian(arc(u, s)[1], u)])(ca.DM([0.0, 0.0]), 3.0)
    # d(displacement)/du at u = 0: bending by u_y moves the end along y by s^2/2 (finite, no 0/0)
    np.testing.assert_allclose(np.array(jac), [[0, 0], [4.5, 0], [0, 4.5]], atol=1e-12)


def test_skew_and_quaternion_matrix():
    rng = np.random.default_rng(1)
    v, w = ca.SX.sym("v", 3), ca.SX.sym("w", 3)
    cross = ca.Function("c", [v, w], [skew(v) @ w])
    q = ca.SX.sym("q", 4)
    matrix = ca.Function("m", [q], [quat_to_matrix(q)])
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(np.array(cross(a, b)).ravel(), np.cross(a, b), atol=1e-12)
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        np.testing.assert_allclose(np.array(matrix(quat)), quat_to_matrix_np(quat), atol=1e-12)


@pytest.mark.parametrize("which", ["dbs", "random 1", "random 2", "boxes"])
def test_distances_equal_the_numpy_signed_distances(which):
    if which == "dbs":
        scene = dbs_scene()
    elif which == "boxes":
        scene = random_scene(np.random.default_rng(3))
        scene = type(scene)(scene.workspace, (Box([20, -5, -5], [30, 5, 6]), Box([40, 8, -20], [44, 20, 20])), scene.entry_zone, scene.target)
    else:
        scene = random_scene(np.random.default_rng(int(which[-1])))
    rng = np.random.default_rng(7)
    points = rng.uniform(scene.workspace.lower, scene.workspace.upper, (300, 3))
    # and points on and near the surfaces (where kinks and the inside/outside switch live)
    for obstacle in scene.obstacles:
        lo, hi = obstacle.bounds()
        points = np.vstack([points, rng.uniform(lo - 1.0, hi + 1.0, (40, 3))])
    f = distance_function(scene.obstacles)
    values = np.array(f.map(points.shape[0])(points.T)).T  # (M, J)
    reference = np.stack([o._sdf(points) for o in scene.obstacles], axis=1)
    assert np.any(reference < 0) and np.any(reference > 0)
    # a box's CasADi norm is sqrt(|.|^2 + 1e-12) (differentiable at 0): 1e-6 mm high inside a box
    tolerance = 1.01e-6 if which == "boxes" else 1e-9
    np.testing.assert_allclose(values, reference, rtol=0, atol=tolerance)


def test_soft_min_is_a_tight_lower_bound():
    rng = np.random.default_rng(2)
    x = ca.SX.sym("x", 5)
    for sharpness in (4.0, 8.0):
        f = ca.Function("f", [x], [soft_min([x[i] for i in range(5)], sharpness)])
        for _ in range(50):
            v = rng.uniform(-3.0, 10.0, 5)
            value = float(f(v))
            assert value <= v.min() + 1e-12
            assert value >= v.min() - math.log(5) / sharpness - 1e-12
        far = np.array([1.0, 1e4, 1e4, 1e4, 1e4])  # far values drop out exactly (the smoother's relaxation)
        assert float(f(far)) == pytest.approx(1.0, abs=1e-12)
