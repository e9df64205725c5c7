"""Kinematics against independent references: the needle ODE (solve_ivp), brute force, closed forms."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.spatial.transform import Rotation

from needle_opt import (
    InvalidInputError,
    Pose,
    curvature_from_duty_cycle,
    duty_cycle_from_curvature,
    duty_cycled_insertion,
    get_triplet,
    get_triplets,
    is_reachable,
    move,
    move_many,
    reachable_many,
)
from needle_opt.model.rotations import quat_angle, quat_multiply, quat_rotate, quat_to_matrix, slerp

from .conftest import random_pose


def _needle_ode(omega_body):
    """Webster's unicycle model: dp/ds = R e_x, dq/ds = q ⊗ (omega, 0) / 2 (x-forward convention)."""

    def rhs(_s, state):
        q = state[3:] / np.linalg.norm(state[3:])
        dp = Rotation.from_quat(q).apply([1.0, 0.0, 0.0])
        dq = 0.5 * quat_multiply(q, np.array([*omega_body, 0.0]))
        return np.concatenate([dp, dq])

    return rhs


def _integrate(position, quaternion, omega_body, length):
    sol = solve_ivp(_needle_ode(omega_body), (0.0, length), np.concatenate([position, quaternion]), method="DOP853", rtol=1e-12, atol=1e-12)
    end = sol.y[:, -1]
    return end[:3], end[3:] / np.linalg.norm(end[3:])


def _roll(pose, theta):
    return quat_multiply(pose.quaternion, np.array([math.sin(theta / 2), 0, 0, math.cos(theta / 2)]))


@pytest.mark.parametrize("seed", range(8))
def test_move_matches_solve_ivp(seed):
    rng = np.random.default_rng(seed)
    pose = random_pose(rng)
    theta = rng.uniform(-math.pi, math.pi)
    length = rng.uniform(1.0, 60.0)
    curvature = rng.uniform(0.0, 0.1)
    end = move(pose, theta, length, curvature)
    p_ref, q_ref = _integrate(pose.position, _roll(pose, theta), (0.0, 0.0, curvature), length)
    assert np.linalg.norm(end.position - p_ref) < 1e-6
    assert quat_angle(end.quaternion, q_ref) < 1e-8


def test_move_closed_form_quarter_circle():
    # a quarter circle of radius 20 mm in the body x-y plane from the identity pose
    end = move(Pose([0, 0, 0]), 0.0, 20 * math.pi / 2, 1 / 20)
    np.testing.assert_allclose(end.position, [20.0, 20.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(end.tangent, [0.0, 1.0, 0.0], atol=1e-12)
    # theta = pi/2 bends towards +z instead
    end = move(Pose([0, 0, 0]), math.pi / 2, 20 * math.pi / 2, 1 / 20)
    np.testing.assert_allclose(end.position, [20.0, 0.0, 20.0], atol=1e-12)


def test_move_is_smooth_as_curvature_vanishes():
    pose = Pose([1, 2, 3], Rotation.from_rotvec([0.3, -0.2, 0.5]).as_quat())
    straight = move(pose, 0.4, 30.0, 0.0)
    np.testing.assert_allclose(straight.position, pose.position + 30.0 * pose.tangent, atol=1e-12)
    for kappa in (1e-14, 1e-10, 1e-7):
        bent = move(pose, 0.4, 30.0, kappa)
        sag = 0.5 * kappa * 30.0**2  # exact lateral offset to first order
        assert abs(np.linalg.norm(bent.position - straight.position) - sag) < 1e-9 + 1e-3 * sag


def _round_trip_error(pose, point):
    t = get_triplet(pose, point)
    return np.linalg.norm(move(pose, *t).position - point), t


@pytest.mark.parametrize("seed", range(20))
def test_get_triplet_round_trip_random(seed):
    rng = np.random.default_rng(100 + seed)
    pose = random_pose(rng)
    body = rng.uniform(-40, 40, size=3)
    point = pose.position + quat_rotate(pose.quaternion, body)
    err, t = _round_trip_error(pose, point)
    assert err < 1e-9
    assert t.length >= np.linalg.norm(body) - 1e-9  # an arc is never shorter than its chord
    assert -math.pi <= t.theta <= math.pi


@pytest.mark.parametrize(
    "body",
    [
        [30.0, 0.0, 0.0],  # straight ahead
        [30.0, 1e-9, 0.0],  # tiny curvature
        [30.0, 0.0, -1e-11],
        [30.0, -5.0, 1e-15],  # theta near +pi
        [30.0, -5.0, -1e-15],  # theta near -pi
        [30.0, -5.0, 0.0],  # theta exactly pi
        [0.0, 20.0, 0.0],  # half circle
        [-10.0, 20.0, 3.0],  # more than half a circle
        [1e-3, 40.0, 0.0],
    ],
)
def test_get_triplet_round_trip_edge_cases(body):
    rng = np.random.default_rng(7)
    pose = random_pose(rng)
    point = pose.position + quat_rotate(pose.quaternion, np.array(body))
    err, t = _round_trip_error(pose, point)
    assert err < 1e-9 * max(1.0, np.linalg.norm(body) / 30)


def test_get_triplet_closed_form():
    # point on a circle of radius 25 mm in the body x-z plane: theta = pi/2, kappa = 1/25, l = r * phi
    phi = 1.1
    point = [25 * math.sin(phi), 0.0, 25 * (1 - math.cos(phi))]
    t = get_triplet(Pose([0, 0, 0]), point)
    assert t.theta == pytest.approx(math.pi / 2, abs=1e-12)
    assert t.curvature == pytest.approx(1 / 25, rel=1e-12)
    assert t.length == pytest.approx(25 * phi, rel=1e-12)


def test_paper_eq2_drops_cross_term():
    """The paper's eq. (2) radius differs from the exact circle when both y and z are non-zero."""
    x, y, z = 30.0, 4.0, 3.0
    theta = math.atan2(z, y)
    r_paper = (x**2 + y**2 * math.cos(theta) ** 2 + z**2 * math.sin(theta) ** 2) / (2 * y * math.cos(theta) + 2 * z * math.sin(theta))
    r_exact = (x**2 + y**2 + z**2) / (2 * math.hypot(y, z))
    t = get_triplet(Pose([0, 0, 0]), [x, y, z])
    assert 1 / t.curvature == pytest.approx(r_exact, rel=1e-12)
    assert abs(r_paper - r_exact) > 0.1  # the cross term matters here (~0.4 mm of radius)


def test_get_triplet_degenerate_points():
    pose = Pose([1, 1, 1])
    assert tuple(get_triplet(pose, [1, 1, 1])) == (0.0, 0.0, 0.0)
    with pytest.raises(InvalidInputError, match="behind"):
        get_triplet(pose, [-5, 1, 1])


def test_vectorised_variants_agree():
    rng = np.random.default_rng(3)
    pose = random_pose(rng)
    points = pose.position + rng.uniform(-30, 30, size=(50, 3))
    theta, length, curvature = get_triplets(pose, points)
    positions, quats = move_many(pose, theta, length, curvature)
    np.testing.assert_allclose(positions, points, atol=1e-9)
    for i in range(5):
        t = get_triplet(pose, points[i])
        assert (t.theta, t.length, t.curvature) == pytest.approx((theta[i], length[i], curvature[i]), rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(move(pose, *t).quaternion, quats[i], atol=1e-12)
    mask = reachable_many(pose, points, 1 / 25)
    assert [is_reachable(pose, p, 1 / 25) for p in points] == mask.tolist()


def _reachable_brute_force(body, kmax, n_kappa=801, n_s=4001):
    """Search arcs (theta from the point, kappa on a grid, length up to a half circle) for the point."""
    theta = math.atan2(body[2], body[1])
    best = np.inf
    for kappa in np.linspace(0.0, kmax, n_kappa):
        s_max = math.pi / kappa if kappa > 0 else 2 * np.linalg.norm(body) + 1
        s = np.linspace(0, s_max, n_s)
        fwd = np.where(kappa > 0, np.sin(kappa * s) / max(kappa, 1e-300), s)
        side = np.where(kappa > 0, (1 - np.cos(kappa * s)) / max(kappa, 1e-300), 0.0)
        pts = np.stack([fwd, side * math.cos(theta), side * math.sin(theta)], axis=1)
        best = min(best, float(np.min(np.linalg.norm(pts - body, axis=1))))
    return best


@pytest.mark.slow
def test_is_reachable_matches_brute_force():
    rng = np.random.default_rng(11)
    kmax = 1 / 25
    pose = Pose([0, 0, 0])
    agree = 0
    for _ in range(60):
        body = np.array([rng.uniform(-5, 40), *rng.uniform(-30, 30, size=2)])
        rho = math.hypot(body[1], body[2])
        exact_r = (body @ body) / (2 * rho)
        margin = abs(exact_r * kmax - 1.0)
        if margin < 0.02:  # too close to the boundary for a grid search
            continue
        found = _reachable_brute_force(body, kmax) < 0.05
        assert is_reachable(pose, body, kmax) == (found and body[0] >= 0)
        agree += 1
    assert agree > 40


def test_eq1_form():
    """Eq. (1) as printed: p_x >= sqrt(2 r_min rho - rho^2)."""
    rmin = 25.0
    for rho in (1.0, 10.0, 30.0, 49.0):
        boundary = math.sqrt(max(0.0, 2 * rmin * rho - rho**2))
        assert is_reachable(Pose([0, 0, 0]), [boundary + 1e-6, rho, 0.0], 1 / rmin)
        if boundary > 1e-3:
            assert not is_reachable(Pose([0, 0, 0]), [boundary - 1e-3, rho, 0.0], 1 / rmin)
    assert not is_reachable(Pose([0, 0, 0]), [-1.0, 60.0, 0.0], 1 / rmin)  # behind: forward only
    assert not is_reachable(Pose([0, 0, 0]), [0.0, 0.0, 0.0], 1 / rmin)


def test_duty_cycle_eq3():
    kmax = 1 / 25
    assert curvature_from_duty_cycle(0.0, kmax) == pytest.approx(kmax)
    assert curvature_from_duty_cycle(1.0, kmax) == 0.0
    assert curvature_from_duty_cycle(0.25, kmax) == pytest.approx(0.75 * kmax)
    for dc in np.linspace(0, 1, 11):
        assert duty_cycle_from_curvature(curvature_from_duty_cycle(dc, kmax), kmax) == pytest.approx(dc, abs=1e-12)
    for bad in (-0.1, 1.1, math.nan):
        with pytest.raises(InvalidInputError, match="duty_cycle"):
            curvature_from_duty_cycle(bad, kmax)
    with pytest.raises(InvalidInputError, match="curvature"):
        duty_cycle_from_curvature(0.05, kmax)
    with pytest.raises(InvalidInputError, match="max_curvature"):
        duty_cycle_from_curvature(0.01, 0.0)


def _duty_cycle_reference(pose, theta, kappa, length, kmax, spin):
    """Integrate the literal motion with solve_ivp, stretch by stretch (independent of the closed form)."""
    duty = 1 - kappa / kmax
    n = max(1, math.ceil(length / (spin / duty) - 1e-9))
    straight, spinning = (1 - duty) * length / n, duty * length / n
    p, q = pose.position, _roll(pose, theta)
    for _ in range(n):
        p, q = _integrate(p, q, (0.0, 0.0, kmax), straight)
        p, q = _integrate(p, q, (2 * math.pi / spinning, 0.0, kmax), spinning)
    return p, q


def test_duty_cycled_insertion_matches_solve_ivp():
    pose = Pose([1, -2, 3], Rotation.from_rotvec([0.1, 0.2, -0.3]).as_quat())
    end = duty_cycled_insertion(pose, 0.7, 12.0, 0.025, 1 / 25, 2.0)
    p_ref, q_ref = _duty_cycle_reference(pose, 0.7, 0.025, 12.0, 1 / 25, 2.0)
    assert np.linalg.norm(end.position - p_ref) < 1e-6
    assert quat_angle(end.quaternion, q_ref) < 1e-7


def test_duty_cycled_insertion_converges_to_effective_arc():
    pose = Pose([0, 0, 0])
    kmax, kappa, length, theta = 1 / 25, 0.02, 10.0, 0.3
    ideal = move(pose, theta, length, kappa)
    errors = []
    for spin in (2.0, 0.5, 0.125, 0.03125):
        end = duty_cycled_insertion(pose, theta, length, kappa, kmax, spin)
        errors.append(np.linalg.norm(end.position - ideal.position))
    assert errors[-1] < 5e-3
    # first-order convergence: each 4x shorter spin cuts the error by ~4x
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all(ratios > 3.0)
    # realistic spin length (2 mm per turn): the deviation over 10 mm is a sizeable fraction of a mm
    assert 0.01 < errors[0] < 0.5


def test_duty_cycled_insertion_extremes_and_samples():
    pose = Pose([0, 0, 0])
    kmax = 1 / 20
    # DC = 0: plain arc at kmax
    end = duty_cycled_insertion(pose, 0.2, 15.0, kmax, kmax, 1.0)
    np.testing.assert_allclose(end.position, move(pose, 0.2, 15.0, kmax).position, atol=1e-12)
    # DC = 1: only spinning. The screw axis tilts by kmax*spin/(2 pi) towards body z (the bevel
    # direction a quarter turn later), so the tip drifts sideways by that angle times the length.
    end, samples = duty_cycled_insertion(pose, 0.0, 10.0, 0.0, kmax, 1.0, samples=True)
    assert abs(end.position[0] - 10.0) < 0.01
    assert abs(end.position[1]) < 1e-6
    assert end.position[2] == pytest.approx(10.0 * kmax * 1.0 / (2 * math.pi), rel=0.02)
    assert samples.shape[1] == 7 and samples.shape[0] > 10
    np.testing.assert_allclose(samples[-1], end.as_vector())
    np.testing.assert_allclose(samples[0], pose.as_vector())
    with pytest.raises(InvalidInputError, match="spin_length"):
        duty_cycled_insertion(pose, 0.0, 10.0, 0.01, kmax, 0.0)
    with pytest.raises(InvalidInputError, match="curvature"):
        duty_cycled_insertion(pose, 0.0, 10.0, 0.06, kmax, 1.0)


def test_pose_validation_and_helpers():
    pose = Pose([0, 0, 0], [0, 0, 0, 1.0005])  # near-unit: normalised
    assert np.linalg.norm(pose.quaternion) == pytest.approx(1.0, abs=1e-15)
    for bad_q in ([0, 0, 0, 0], [np.nan, 0, 0, 1], [0, 0, 0, 2.0], [0, 0, 1]):
        with pytest.raises(InvalidInputError, match="quaternion"):
            Pose([0, 0, 0], bad_q)
    for bad_p in ([0, 0], [np.inf, 0, 0], "abc"):
        with pytest.raises(InvalidInputError, match="position"):
            Pose(bad_p)
    q = Rotation.from_rotvec([0.4, -0.1, 0.9]).as_quat()
    pose = Pose([1, 2, 3], q)
    np.testing.assert_allclose(pose.rotation_matrix, Rotation.from_quat(q).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(pose.tangent, pose.rotation_matrix[:, 0])
    np.testing.assert_allclose(pose.bending_direction, pose.rotation_matrix[:, 1])
    np.testing.assert_allclose(np.cross(pose.tangent, pose.bending_direction), pose.normal, atol=1e-14)
    back = Pose.from_matrix(pose.position, pose.rotation_matrix)
    assert quat_angle(back.quaternion, pose.quaternion) < 1e-12
    np.testing.assert_allclose(Pose.from_vector(pose.as_vector()).as_vector(), pose.as_vector())
    look = Pose.looking_along([0, 0, 0], [1, 1, 0])
    np.testing.assert_allclose(look.tangent, np.array([1, 1, 0]) / math.sqrt(2), atol=1e-14)
    with pytest.raises(AttributeError):
        pose.position = np.zeros(3)
    with pytest.raises(ValueError):
        pose.position[0] = 5.0


def test_move_input_validation():
    pose = Pose([0, 0, 0])
    with pytest.raises(InvalidInputError, match="length"):
        move(pose, 0.0, -1.0, 0.01)
    with pytest.raises(InvalidInputError, match="curvature"):
        move(pose, 0.0, 1.0, math.nan)
    with pytest.raises(InvalidInputError, match="pose"):
        move([0, 0, 0], 0.0, 1.0, 0.0)


def test_quaternion_helpers_match_scipy():
    rng = np.random.default_rng(5)
    q = Rotation.random(20, random_state=5).as_quat()
    v = rng.normal(size=(20, 3))
    np.testing.assert_allclose(quat_rotate(q, v), Rotation.from_quat(q).apply(v), atol=1e-13)
    np.testing.assert_allclose(quat_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-13)
    prod = quat_multiply(q[:10], q[10:])
    expected = (Rotation.from_quat(q[:10]) * Rotation.from_quat(q[10:])).as_quat()
    assert np.all(quat_angle(prod, expected) < 1e-7)


# ------------------------------------------------------------------------------ properties

finite = st.floats(-60, 60, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    q=st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
    body=st.tuples(finite, finite, finite).filter(lambda b: math.hypot(b[1], b[2]) > 1e-6 or b[0] > 1e-6),
)
def test_round_trip_property(q, body):
    pose = Pose([3.0, -1.0, 2.0], np.array(q) / np.linalg.norm(q))
    point = pose.position + quat_rotate(pose.quaternion, np.array(body))
    t = get_triplet(pose, point)
    # points almost straight behind need huge circles: allow rounding relative to the arc length
    tolerance = 1e-9 * max(1.0, np.linalg.norm(body) / 10) + 8 * np.finfo(float).eps * t.length
    assert np.linalg.norm(move(pose, *t).position - point) < tolerance


@settings(max_examples=200, deadline=None)
@given(
    a=st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
    b=st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1),
    t=st.floats(0, 1),
)
def test_slerp_property(a, b, t):
    a = np.array(a) / np.linalg.norm(a)
    b = np.array(b) / np.linalg.norm(b)
    q = slerp(a, b, t)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12
    assert quat_angle(slerp(a, b, 0.0), a) < 1e-7
    assert quat_angle(slerp(a, b, 1.0), b) < 1e-7
    # constant angular speed along the shorter arc
    total = quat_angle(a, b)
    assert quat_angle(a, q) == pytest.approx(t * total, abs=1e-6)


def test_single_rotation_fast_paths_equal_the_vectorised_ones_bit_for_bit():
    """cross, quat_multiply, quat_rotate and quat_to_matrix on one vector take a float path; it
    performs the vectorised path's IEEE operations, so every row agrees exactly."""
    from needle_opt.model import rotations as R

    rng = np.random.default_rng(3)
    q = rng.normal(size=(2000, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    p = rng.normal(size=(2000, 4))
    v = rng.normal(size=(2000, 3)) * rng.choice([1e-9, 1.0, 1e4], size=(2000, 1))
    w = rng.normal(size=(2000, 3))
    many = (R.cross(v, w), R.quat_multiply(q, p), R.quat_rotate(q, v), R.quat_to_matrix(q))
    for i in range(len(q)):
        one = (R.cross(v[i], w[i]), R.quat_multiply(q[i], p[i]), R.quat_rotate(q[i], v[i]), R.quat_to_matrix(q[i]))
        for a, b in zip(one, many):
            assert a.shape == b[i].shape and np.array_equal(a, b[i])
    assert np.array_equal(R.cross(v[0], w[0]), np.cross(v[0], w[0]))
