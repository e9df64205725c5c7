"""CasADi smoothing against known answers, independent replay, and its failure modes."""

import math

import casadi as ca
import numpy as np
import pytest

from needle_opt import Box, OptionsError, Path, Pose, ScenarioError, Scene, Sphere, dbs_scene, get_triplet, move
from needle_opt.casadi_geometry import _self_check
from needle_opt.scene import random_scene
from needle_opt.smoothing import Smoother, SmoothingOptions, _segment, arc_seed, smooth, straight_seed
from rrt import RRTOptions, RRTPlanner


def _replay_check(scene, result, options):
    """Independent: replay with move(), exact clearance every 0.05 mm, curvature, end at target."""
    pose = result.entry
    need = 0.5 + options.clearance_margin  # Needle().radius
    for theta, length, curvature in result.triplets:
        assert curvature <= result.plan.needle.max_curvature * (1 + 1e-9)
        arc = Path.from_triplets(pose, [(theta, length, curvature)]).interpolate(0.05)
        assert scene.clearance(arc.positions).min() >= need - 1e-9
        pose = move(pose, theta, length, curvature)
    assert np.linalg.norm(pose.position - scene.target) < 1e-6
    assert bool(scene.in_entry_zone(result.entry.position, tolerance=1e-9))


def test_segment_dynamics_are_exact_arcs():
    rng = np.random.default_rng(0)
    u, s = ca.SX.sym("u", 2), ca.SX.sym("s")
    rot, disp = _segment(u, s)
    f = ca.Function("f", [u, s], [rot, disp])
    for _ in range(20):
        kappa, theta, length = rng.uniform(0, 0.1), rng.uniform(-math.pi, math.pi), rng.uniform(0.1, 5.0)
        r, d = f([kappa * math.cos(theta), kappa * math.sin(theta)], length)
        end = move(Pose([0, 0, 0]), theta, length, kappa)
        np.testing.assert_allclose(np.array(d).ravel(), end.position, atol=1e-12)
        # same tangent; the NLP frame carries no roll (it equals the rolled frame rotated back)
        np.testing.assert_allclose(np.array(r)[:, 0], end.tangent, atol=1e-12)
        np.testing.assert_allclose(np.array(r) @ np.array(r).T, np.eye(3), atol=1e-12)
    r, d = f([0.0, 0.0], 3.0)  # smooth and exact at zero curvature
    np.testing.assert_allclose(np.array(d).ravel(), [3, 0, 0], atol=1e-15)


@pytest.mark.parametrize("seed", [0, 1])
def test_casadi_distances_equal_numpy(seed):
    scene = dbs_scene() if seed == 0 else random_scene(np.random.default_rng(seed))
    points = np.random.default_rng(seed).uniform(scene.workspace.lower, scene.workspace.upper, (400, 3))
    assert _self_check(scene, points) < 1e-9


@pytest.mark.slow
def test_single_arc_is_the_optimum_without_obstacles():
    """Point-like entry with a fixed heading and no obstacles: the zero-variation plan is the one arc."""
    heading = np.array([1.0, 0.0, 0.35]) / np.linalg.norm([1.0, 0.0, 0.35])
    entry = Pose.looking_along([0, 0, 0], heading)
    target = move(entry, 0.7, 60.0, 0.012).position  # reachable by one arc of kappa = 0.012 < 1/25
    scene = Scene(Box([-10, -60, -60], [90, 60, 60]), (), Sphere([0, 0, 0], 0.01), target)
    options = SmoothingOptions(entry_direction=heading, entry_cone=1e-4, weight_length=1e-3, weight_clearance=0.0)
    result = smooth(straight_seed(scene), scene, options)
    assert result.success, result.message
    expected = get_triplet(entry, target)
    np.testing.assert_allclose(np.linalg.norm(result.controls, axis=1), expected.curvature, rtol=5e-3)
    assert result.length == pytest.approx(expected.length, rel=1e-3)
    # (the straight seed violates the entry heading, so its objective is no benchmark here)
    _replay_check(scene, result, options)


def test_sphere_blocking_the_straight_line():
    scene = Scene(Box([-10, -40, -40], [90, 40, 40]), (Sphere([35, 0, 0], 6.0, name="ball"),), Sphere([0, 0, 0], 3.0), [70.0, 0.0, 0.0])
    plan = RRTPlanner(scene, RRTOptions()).plan(np.random.default_rng(0))
    options = SmoothingOptions()
    result = smooth(plan.path, scene, options)
    assert result.success, result.message
    assert result.status == "Solve_Succeeded"  # IPOPT's KKT error is below its tolerance
    assert result.constraint_violation < 1e-8
    assert result.objective["smoothed"] < result.objective["seed"]
    assert result.min_clearance >= options.clearance_margin - 1e-9
    assert result.max_curvature <= result.plan.needle.max_curvature
    _replay_check(scene, result, options)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.slow
def test_rrt_seeds_on_the_dbs_scene(seed):
    scene = dbs_scene()
    plan = RRTPlanner(scene).plan(np.random.default_rng(seed))
    options = SmoothingOptions()
    result = smooth(plan.path, scene, options)
    assert result.success, result.message
    _replay_check(scene, result, options)
    # smoothing shortens the insertion and pushes it away from structures
    assert result.length <= plan.verification.length + 1e-6
    assert result.min_clearance >= plan.verification.min_clearance - 1e-6


@pytest.mark.slow
def test_the_nlp_is_built_once_and_reused():
    scene = dbs_scene()
    planner = RRTPlanner(scene)
    seeds = [planner.plan(np.random.default_rng(s)).path for s in (10, 11, 12)]
    smooth(seeds[0], scene)
    builds = Smoother.builds
    for path in seeds[1:]:
        smooth(path, scene)
    assert Smoother.builds == builds


@pytest.mark.slow
def test_same_seed_same_result():
    scene = dbs_scene()
    path = RRTPlanner(scene).plan(np.random.default_rng(5)).path
    a, b = smooth(path, scene), smooth(path, scene)
    np.testing.assert_array_equal(a.controls, b.controls)
    assert a.triplets == b.triplets


def test_unreachable_target_returns_failure_with_the_seed():
    # entry heading pinned along +x, target 8 mm to the side: needs curvature far above 1/25
    scene = Scene(Box([-10, -40, -40], [60, 40, 40]), (), Sphere([0, 0, 0], 0.01), [4.0, 8.0, 0.0])
    options = SmoothingOptions(entry_direction=[1.0, 0.0, 0.0], entry_cone=1e-3, max_iterations=100)
    seed = straight_seed(scene)
    result = smooth(seed, scene, options)
    assert not result.success
    assert "solver did not converge" in result.message or "verification" in result.message
    assert result.path is seed and "fallback" in result.message


def test_target_inside_an_obstacle_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="inside obstacle"):
        dbs_scene().with_target([62.0, -9.0, -13.0])


def test_arc_seed_reaches_the_target():
    scene = dbs_scene()
    seed = arc_seed(scene)
    assert np.linalg.norm(seed.positions[-1] - scene.target) < 1e-9
    assert np.ptp(seed.curvatures) < 1e-9  # one constant-curvature arc


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(segment_length=-1.0), "segment_length"),
        (dict(target_tolerance=0.0), "target_tolerance"),
        (dict(weight_length=-1.0), "weight_length"),
        (dict(intermediate_points=-1), "intermediate_points"),
        (dict(solver="snopt"), "solver"),
        (dict(max_iterations=0), "max_iterations"),
        (dict(entry_direction=None), "entry_cone needs"),
        (dict(clearance_margin=math.inf), "clearance_margin"),
    ],
)
def test_bad_options_name_the_option(kwargs, name):
    with pytest.raises(OptionsError, match=name):
        SmoothingOptions(**kwargs)


def test_bad_arguments():
    with pytest.raises(ValueError, match="path"):
        smooth("seed", dbs_scene())
    with pytest.raises(ValueError, match="scene"):
        smooth(straight_seed(dbs_scene()), "dbs")
