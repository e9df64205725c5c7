"""The mid-insertion shift of the true tip (``PlantOptions(shift_depth, shift)``): where and how it
happens, how the judge treats the jump, and the study's aim and independent reach check."""

import math

import numpy as np
import pytest

from mpc import LookAheadController
from needle_opt import Box, OptionsError, Path, Pose, Scene, Sphere, dbs_scene
from needle_opt.interfaces import Command
from needle_opt.loop.plant import PlantOptions
from needle_opt.reference_paths import dbs_path, dbs_plan
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig, simulate

ENTRY = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
STRAIGHT = Path.from_triplets(ENTRY, [(0.0, 1.0, 0.0)] * 50)


class Straight:
    """Always inserts 1 mm straight ahead (so the true tip's track is a closed form)."""

    name = "straight"

    def reset(self, plan):
        pass

    def step(self, estimate, inserted):
        return Command(0.0, 1.0, 0.0)


def _config(**shift):
    return SimConfig(
        plant=PlantOptions(model="ideal", **shift),
        sensor=SensorOptions(noise=0.0),
        initial_position_sigma=0.0,
        initial_heading_sigma=0.0,
        initial_roll_sigma=0.0,
    )


def _scene(obstacles=()):
    return Scene(Box([-20.0, -60.0, -60.0], [120.0, 60.0, 60.0]), tuple(obstacles), Sphere([0.0, 0.0, 0.0], 3.0), (50.0, 0.0, 0.0))


def _rodrigues(rotvec):
    """Rotation matrix of a rotation vector (independent of the package's quaternions)."""
    angle = float(np.linalg.norm(rotvec))
    k = np.asarray(rotvec) / angle
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * cross + (1.0 - math.cos(angle)) * cross @ cross


def test_the_tip_jumps_at_the_shift_depth_by_the_shift():
    depth, d, r = 20.5, np.array([0.4, 2.0, -1.0]), np.array([0.02, -0.05, 0.07])
    trial = simulate(_scene(), STRAIGHT, Straight(), _config(shift_depth=depth, shift=(*d, *r)), rng=np.random.default_rng(0))
    rows = np.flatnonzero(np.isclose(trial.inserted, depth, rtol=0.0, atol=1e-9))
    assert rows.size == 1  # the step across the depth was cut short to end there
    j = rows[0]
    assert trial.inserted[j - 1] == pytest.approx(20.0, abs=1e-9) and trial.inserted[j + 1] == pytest.approx(21.5, abs=1e-9)
    # before: straight along x; at the jump: (depth, 0, 0) + d, frame turned by r about the tip
    np.testing.assert_allclose(trial.true_poses[:j, :3], np.c_[trial.inserted[:j], np.zeros((j, 2))], atol=1e-9)
    np.testing.assert_allclose(trial.true_poses[j, :3], [depth + d[0], d[1], d[2]], atol=1e-9)
    frame = Pose(trial.true_poses[j, :3], trial.true_poses[j, 3:]).rotation_matrix
    np.testing.assert_allclose(frame, _rodrigues(r), atol=1e-9)
    # after: straight along the turned tangent from the displaced tip
    after = trial.true_poses[j:, :3]
    expected = trial.true_poses[j, :3] + np.outer(trial.inserted[j:] - depth, _rodrigues(r)[:, 0])
    np.testing.assert_allclose(after, expected, atol=1e-9)
    assert not trial.metrics.collided


def test_a_shift_beyond_the_insertion_changes_nothing_bit_for_bit():
    scene, path = dbs_scene(), dbs_path("B")
    base = simulate(scene, path, LookAheadController(), rng=np.random.default_rng(5))
    never = SimConfig(plant=PlantOptions(shift_depth=1e3, shift=(3.0, 0.0, 0.0, 0.0, 0.1, 0.0)))
    other = simulate(scene, path, LookAheadController(), never, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(base.true_poses, other.true_poses)
    np.testing.assert_array_equal(base.estimated_poses, other.estimated_poses)
    np.testing.assert_array_equal(base.commands, other.commands)
    timing = ("controller_seconds", "controller_seconds_max")  # wall times differ run to run
    assert {k: v for k, v in base.metrics.as_dict().items() if k not in timing} == {k: v for k, v in other.metrics.as_dict().items() if k not in timing}


def test_a_tip_displaced_into_an_obstacle_collides_at_the_jump():
    blob = Sphere([20.0, 3.5, 0.0], 1.0)
    trial = simulate(_scene([blob]), STRAIGHT, Straight(), _config(shift_depth=20.0, shift=(0.0, 3.5, 0.0, 0.0, 0.0, 0.0)), rng=np.random.default_rng(0))
    m = trial.metrics
    assert m.collided and not m.reached and m.stop_reason == "collision"
    assert m.inserted_length == pytest.approx(20.0, abs=1e-9)  # stopped at the jump, not later
    assert m.min_clearance <= -1.0 - 0.5 + 1e-9  # the tip is at the centre: clearance -(1 + radius)


def test_the_motion_after_the_jump_is_judged():
    # undisplaced the needle passes 4 mm from the centre (clearance 2.5 - 0.5); displaced it runs through
    blob = Sphere([25.0, 4.0, 0.0], 1.5)
    free = simulate(_scene([blob]), STRAIGHT, Straight(), _config(), rng=np.random.default_rng(0))
    assert not free.metrics.collided and free.metrics.min_clearance == pytest.approx(2.0, abs=1e-3)
    hit = simulate(_scene([blob]), STRAIGHT, Straight(), _config(shift_depth=20.0, shift=(0.0, 3.5, 0.0, 0.0, 0.0, 0.0)), rng=np.random.default_rng(0))
    assert hit.metrics.collided and hit.metrics.stop_reason == "collision"
    # first contact where the surface comes within the radius: x = 25 - sqrt((1.5 + 0.5)^2 - 0.5^2)
    assert 25.0 - math.sqrt(3.75) - 1e-9 <= hit.metrics.inserted_length <= 25.0 - math.sqrt(3.75) + 1.0 + 1e-9


def test_the_jump_itself_cuts_nothing():
    # the straight segment between the two tip positions crosses the sphere; neither the tip before,
    # the tip after, nor any motion comes within the radius: the tissue moved, the needle cut nothing
    blob = Sphere([20.0, 1.75, 0.0], 0.6)
    trial = simulate(_scene([blob]), STRAIGHT, Straight(), _config(shift_depth=20.0, shift=(0.0, 3.5, 0.0, 0.0, 0.0, 0.0)), rng=np.random.default_rng(0))
    assert not trial.metrics.collided
    assert 1.75 - 0.6 - 0.5 - 1e-3 <= trial.metrics.min_clearance <= 1.75 - 0.6 - 0.5 + 1e-9


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"shift_depth": 0.0}, "shift_depth"),
        ({"shift_depth": -3.0}, "shift_depth"),
        ({"shift_depth": True}, "shift_depth"),
        ({"shift_depth": "20"}, "shift_depth"),
        ({"shift": (1.0, 2.0, 3.0)}, "shift"),
        ({"shift": (0.0, 0.0, math.nan, 0.0, 0.0, 0.0)}, "shift"),
        ({"shift": (0.0, 0.0, 0.0, 0.0, 0.0, 3.2)}, "shift rotation"),
    ],
)
def test_bad_shift_options_are_refused_by_name(kwargs, word):
    with pytest.raises(OptionsError, match=word):
        PlantOptions(**kwargs)


# ---------------------------------------------------------------------------- the study's condition
def test_study_shift_is_3mm_sideways_and_5deg_towards_the_same_side_at_the_depth():
    from studies.compare_controllers import shift_options

    plan = dbs_plan("A")
    options = shift_options(plan, "bend", remaining=25.0)
    path = plan.path(0.5)
    assert options.shift_depth == pytest.approx(path.length - 25.0, abs=1e-9)
    tangent = path.point_at(options.shift_depth).tangent
    d, r = np.array(options.shift[:3]), np.array(options.shift[3:])
    assert np.linalg.norm(d) == pytest.approx(3.0, abs=1e-9) and abs(d @ tangent) < 1e-9
    assert np.linalg.norm(r) == pytest.approx(math.radians(5.0), abs=1e-12)
    # the turn takes the tangent towards the shift: R t = cos 5° t + sin 5° d / |d|
    np.testing.assert_allclose(_rodrigues(r) @ tangent, math.cos(math.radians(5.0)) * tangent + math.sin(math.radians(5.0)) * d / 3.0, atol=1e-9)


def _one_arc_kappa(pose, target):
    """Closed form of the curvature of the one arc from ``pose`` to ``target`` (1/mm)."""
    body = pose.rotation_matrix.T @ (np.asarray(target) - pose.position)
    rho = math.hypot(body[1], body[2])
    return 2.0 * rho / (body[0] ** 2 + rho**2)


def test_reach_check_flags_a_lost_plan_and_passes_a_kept_one():
    from studies.compare_controllers import reach_check, shift_options

    plan = dbs_plan("A")
    path = plan.path(0.5)
    kmax = plan.needle.max_curvature
    kept = path.point_at(path.length - 25.0)  # on the plan: the target is within reach
    report = reach_check(plan, kept)
    assert not report["plan_infeasible"] and report["reach_target_free"]
    assert report["reach_target_kappa"] == pytest.approx(_one_arc_kappa(kept, plan.target) / kmax, rel=1e-6)
    # 12 mm before the end, 3 mm off and turned 5° against the bend: the target needs > κmax
    options = shift_options(plan, "bend", remaining=12.0)
    pose = path.point_at(options.shift_depth)
    d, r = np.array(options.shift[:3]), np.array(options.shift[3:])
    lost = Pose(pose.position + d, _matrix_quat(_rodrigues(r) @ pose.rotation_matrix))
    assert _one_arc_kappa(lost, plan.target) > 1.05 * kmax  # the constructed case really is out of the cone
    report = reach_check(plan, lost)
    assert report["plan_infeasible"] and not report["reach_target_free"]
    assert report["reach_target_kappa"] == pytest.approx(_one_arc_kappa(lost, plan.target) / kmax, rel=1e-6)


def _matrix_quat(matrix):
    from needle_opt.model.rotations import matrix_to_quat

    return matrix_to_quat(matrix)


@pytest.mark.slow  # ~9 s: a brute force over 120 tips
def test_error_bound_is_a_lower_bound_that_the_in_plane_arc_attains():
    from needle_opt.model.kinematics import move_arrays
    from studies.compare_controllers import error_bound

    kmax, start = 0.04, Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    rng = np.random.default_rng(3)
    theta = np.linspace(0.0, 2.0 * np.pi, 180, endpoint=False)[:, None, None]
    kappa = np.linspace(0.0, kmax, 21)[None, :, None]
    s = np.arange(0.0, 40.0, 0.02)[None, None, :]
    p, _ = move_arrays(start.position, start.quaternion, theta, s, kappa)
    outside = 0
    for target in [np.array([10.0, 4.0, 1.0]), np.array([12.0, 0.0, 5.0]), np.array([30.0, 3.0, 0.0]), *rng.uniform([5, -6, -6], [15, 6, 6], (5, 3))]:
        best = float(np.min(np.linalg.norm(p - target, axis=-1)))  # brute force over one arc
        bound = error_bound(start, target, kmax)
        assert bound <= best + 1e-9
        if bound > 0.0:  # out of the cone: attained (up to the grid) by the κmax arc in the target's plane
            assert best <= bound + 0.03
            outside += 1
    assert outside >= 2  # the attained branch was exercised
    assert error_bound(start, np.array([30.0, 3.0, 0.0]), kmax) == 0.0  # in the cone: 2·3/(900 + 9) < κmax
