"""The arc-based RRT: every success checked independently, failures as results, options validated."""

import math

import numpy as np

from needle_opt.needle import Needle
import pytest

from needle_opt import Box, OptionsError, Path, Scene, Sphere, dbs_scene, move
from needle_opt.world.scene import random_scene
from rrt import RRTOptions, RRTPlanner


def independent_check(scene, result, options):
    """Replay the forward triplets with move() and sample the exact clearance every 0.05 mm."""
    assert result.success, result.message
    assert bool(scene.in_entry_zone(result.entry.position, tolerance=1e-9))
    pose = result.entry
    need = 0.5 + options.clearance_margin  # Needle().radius
    for theta, length, curvature in result.triplets:
        assert curvature <= result.plan.needle.max_curvature * (1 + 1e-9)
        assert length > 0
        arc = Path.from_triplets(pose, [(theta, length, curvature)]).interpolate(0.05, method="arc")
        assert scene.clearance(arc.positions).min() >= need - 1e-9
        assert np.all(scene.in_workspace(arc.positions))
        pose = move(pose, theta, length, curvature)
    # reversing is correct: the forward replay ends at the target
    assert np.linalg.norm(pose.position - scene.target) < 1e-6
    # default entry cone: the needle heads into the brain (within 60 deg of entry -> target)
    if options.entry_cone is not None and isinstance(options.entry_direction, str):
        to_target = (scene.target - scene.entry_center) / np.linalg.norm(scene.target - scene.entry_center)
        assert result.entry.tangent @ to_target >= math.cos(options.entry_cone) - 1e-9
    for _, length, curvature in result.triplets:
        assert curvature * length <= options.max_arc_angle + 1e-9
    np.testing.assert_allclose(result.waypoints[0], result.entry.position)
    np.testing.assert_allclose(result.waypoints[-1], scene.target)
    np.testing.assert_allclose(result.path.positions[0], result.entry.position)
    assert np.linalg.norm(result.path.positions[-1] - scene.target) < 1e-6
    assert np.all(result.path.segment_lengths <= options.path_spacing + 1e-9)
    assert result.verification.ok


@pytest.mark.parametrize("seed", range(12))
def test_dbs_plans_are_feasible(seed):
    scene = dbs_scene()
    options = RRTOptions()
    result = RRTPlanner(scene, options).plan(np.random.default_rng(seed))
    independent_check(scene, result, options)


@pytest.mark.parametrize("seed", range(8))
def test_random_obstacle_fields(seed):
    scene = random_scene(np.random.default_rng(1000 + seed))
    options = RRTOptions(time_limit=20.0)
    result = RRTPlanner(scene, Needle(max_curvature=1 / 30), options).plan(np.random.default_rng(seed))
    independent_check(scene, result, options)


def test_dbs_admits_curved_paths_at_kmax_1_30():
    """The straight line is blocked, yet the scene admits feasible arcs at kmax = 1/30 mm^-1."""
    scene = dbs_scene()
    options = RRTOptions()
    needle = Needle(max_curvature=1 / 30)
    for seed in range(5):
        result = RRTPlanner(scene, needle, options).plan(np.random.default_rng(seed))
        independent_check(scene, result, options)
        # the plan must bend or start off-centre, because the central straight line collides
        assert np.linalg.norm(result.entry.position - scene.entry_center) > 1e-3 or max(t.curvature for t in result.triplets) > 1e-6


def test_random_targets_from_the_target_region():
    scene = dbs_scene()
    rng = np.random.default_rng(4)
    options = RRTOptions()
    for _ in range(6):
        moved = scene.with_target(scene.sample_target(rng))
        independent_check(moved, RRTPlanner(moved, options).plan(rng), options)


def test_entry_cone_is_respected():
    scene = dbs_scene()
    direction = np.array([1.0, 0.05, -0.05])
    options = RRTOptions(entry_direction=direction, entry_cone=math.radians(10))
    result = RRTPlanner(scene, options).plan(np.random.default_rng(3))
    independent_check(scene, result, options)
    angle = math.acos(result.entry.tangent @ direction / np.linalg.norm(direction))
    assert angle <= math.radians(10) + 1e-9


def test_same_seed_same_result():
    scene = dbs_scene()
    planner = RRTPlanner(scene, RRTOptions())
    a = planner.plan(np.random.default_rng(77))
    b = planner.plan(np.random.default_rng(77))
    np.testing.assert_array_equal(a.tree.positions, b.tree.positions)
    assert a.triplets == b.triplets and a.iterations == b.iterations


def test_walled_off_entry_zone_fails_with_a_message():
    wall = Box([15.0, -40.0, -40.0], [18.0, 40.0, 40.0], name="wall")
    scene = Scene(Box([-10, -40, -40], [90, 40, 40]), (wall,), Sphere([0, 0, 0], 5.0), [70.0, 0.0, 0.0])
    result = RRTPlanner(scene, RRTOptions(max_iterations=300)).plan(np.random.default_rng(0))
    assert not result.success
    assert "iteration limit" in result.message
    assert result.path is None and result.triplets == ()
    result = RRTPlanner(scene, RRTOptions(time_limit=0.05)).plan(np.random.default_rng(0))
    assert not result.success and "time limit" in result.message


def test_target_too_close_to_an_obstacle_is_not_reachable():
    scene = Scene(Box([-10, -40, -40], [90, 40, 40]), (Sphere([70, 0, 1.2], 1.0),), Sphere([0, 0, 0], 5.0), [70.0, 0.0, 0.0])
    result = RRTPlanner(scene, RRTOptions()).plan(np.random.default_rng(0))
    assert not result.success and "target not reachable" in result.message


@pytest.mark.slow
def test_paper_variant_plans_are_feasible_when_found():
    scene = random_scene(np.random.default_rng(5), n_obstacles=4)
    options = RRTOptions(variant="paper", segment_length=10.0, max_iterations=20000, goal_bias=0.2)
    needle = Needle(max_curvature=1 / 20)
    found = 0
    for seed in range(4):
        result = RRTPlanner(scene, needle, options).plan(np.random.default_rng(seed))
        if result.success:
            found += 1
            independent_check(scene, result, options)
        else:
            assert "limit" in result.message
    assert found >= 1


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(segment_length=0.0), "segment_length"),
        (dict(goal_bias=1.5), "goal_bias"),
        (dict(goal_bias=-0.1), "goal_bias"),
        (dict(max_iterations=0), "max_iterations"),
        (dict(max_iterations=2.5), "max_iterations"),
        (dict(clearance_margin=-1.0), "clearance_margin"),
        (dict(time_limit=0.0), "time_limit"),
        (dict(variant="fast"), "variant"),
        (dict(entry_direction=None), "entry_cone needs an entry_direction"),
        (dict(entry_direction="sideways"), "entry_direction"),
        (dict(entry_direction=[0, 0, 0], entry_cone=0.3), "entry_direction"),
        (dict(max_arc_angle=0.0), "max_arc_angle"),
        (dict(entry_direction=[1, 0, 0], entry_cone=4.0), "entry_cone"),
        (dict(path_spacing=math.nan), "path_spacing"),
    ],
)
def test_bad_options_name_the_option(kwargs, name):
    with pytest.raises(OptionsError, match=name):
        RRTOptions(**kwargs)
    assert issubclass(OptionsError, ValueError)


def test_bad_planner_arguments():
    with pytest.raises(ValueError, match="scene"):
        RRTPlanner("dbs")
    with pytest.raises(ValueError, match="rng"):
        RRTPlanner(dbs_scene()).plan(42)
