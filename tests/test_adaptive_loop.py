"""The switches of the closed loop: SimConfig(adaptive=..., replan=...), the controllers' use of the
estimated needle, the replanner, and the tissue-boundary plant."""

import math
from dataclasses import replace

import numpy as np
import pytest

from mpc import LookAheadController, RecedingHorizonController
from mpc.base import steer
from needle_opt import Needle, OptionsError, Pose
from needle_opt.estimation import AdaptiveNeedleEKF, NeedleEstimate, NeedleModelBank, backlash
from needle_opt.estimation import NeedleEKF, PoseEstimate
from needle_opt.interfaces import Replanner
from needle_opt.model.kinematics import Triplet, move_arrays
from needle_opt.plan import Plan
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.reference_paths import dbs_plan
from needle_opt.loop.replanning import CLEARANCE_LOST, TARGET_OUT_OF_REACH, ReplanPolicy, replan_reason
from needle_opt.world.scene import Scene
from needle_opt.world.shapes.primitives import Box, Sphere
from needle_opt.loop.simulate import SimConfig, simulate
from rrt import ArcReplanner, ReplanOptions

NEEDLE = Needle()


def _arrays(trial):
    return (trial.true_poses, trial.estimated_poses, trial.covariances, trial.commands, trial.trace)


@pytest.mark.parametrize("make", [LookAheadController, lambda: RecedingHorizonController(scene=dbs_scene_cached())])
@pytest.mark.slow
def test_switches_off_are_todays_loop_bit_for_bit(make):
    """adaptive=False, replan=False (even with a replanner at hand) is the plain-EKF loop exactly:
    every array and every metric but the wall times. (The same 8 trials were also compared with
    main before the switches existed: bit-equal.)"""
    plan = dbs_plan("A")
    config = SimConfig(plant=PlantOptions(curvature_scale=1.2, torsional_lag=math.radians(30.0)), adaptive=False, replan=False)
    controller = make()
    a = simulate(None, plan, controller, config, rng=np.random.default_rng(3), replanner=ArcReplanner())
    b = simulate(None, plan, controller, config, rng=np.random.default_rng(3), estimator=NeedleEKF(plan.entry, config.filter_options()))
    for x, y in zip(_arrays(a), _arrays(b)):
        np.testing.assert_array_equal(x, y)
    ma, mb = a.metrics.as_dict(), b.metrics.as_dict()
    for key in ("controller_seconds", "controller_seconds_max"):
        ma.pop(key), mb.pop(key)
    assert ma == mb
    assert a.metrics.replans == 0 and a.replanned == ()


_SCENE = {}


def dbs_scene_cached():
    from needle_opt import dbs_scene

    return _SCENE.setdefault("dbs", dbs_scene())


def test_adaptive_switch_runs_the_needle_filter_and_learns_the_scale():
    plan = dbs_plan("B")
    config = SimConfig(plant=PlantOptions(curvature_scale=0.8), adaptive=True)
    assert SimConfig().adaptive  # the default (docs/defaults.md: the study that chose it)
    controller = LookAheadController()
    switched = simulate(None, plan, controller, config, rng=np.random.default_rng(5))
    bank = NeedleModelBank(plan.needle, config.needle_filter_options())
    explicit = simulate(None, plan, controller, config, rng=np.random.default_rng(5), estimator=bank)
    np.testing.assert_array_equal(switched.estimated_poses, explicit.estimated_poses)
    explicit_filter = bank.learning
    alone = replace(config, needle_filter=replace(config.needle_filter, model_bank=False))
    lone = AdaptiveNeedleEKF(plan.needle, alone.needle_filter_options())
    np.testing.assert_array_equal(
        simulate(None, plan, controller, alone, rng=np.random.default_rng(5)).estimated_poses,
        simulate(None, plan, controller, alone, rng=np.random.default_rng(5), estimator=lone).estimated_poses,
    )
    plain = simulate(None, plan, controller, replace(config, adaptive=False), rng=np.random.default_rng(5))
    assert bank.engaged  # measured: CUSUM 5.3 nats by the end (threshold 2)
    assert not np.array_equal(switched.commands, plain.commands)
    learnt = explicit_filter.estimate
    assert abs(learnt.curvature_scale - 0.8) < 3 * learnt.curvature_scale_sigma
    assert learnt.curvature_scale < 0.95  # from the prior's 1.0
    assert switched.metrics.reached


def test_switch_that_never_engages_steers_exactly_as_todays_loop():
    """On a nominal needle the model bank's switch stays on the nominal model (measured: CUSUM
    0.03-0.22 nats of 2 on path B, seeds 5-7) and the adaptive loop is the plain-EKF loop bit for bit."""
    plan = dbs_plan("B")
    controller = LookAheadController()
    for seed in (5, 6, 7):
        config = SimConfig(adaptive=True)
        bank = NeedleModelBank(plan.needle, config.needle_filter_options())
        adaptive = simulate(None, plan, controller, config, rng=np.random.default_rng(seed), estimator=bank)
        plain = simulate(None, plan, controller, replace(config, adaptive=False), rng=np.random.default_rng(seed))
        assert not bank.engaged
        for x, y in zip(_arrays(adaptive), _arrays(plain)):
            np.testing.assert_array_equal(x, y)


def test_steer_undoes_the_estimated_needle_and_keeps_plain_poses_as_today():
    u = np.array([0.01, -0.02])
    pose = Pose([0.0, 0.0, 0.0])
    assert steer(u, pose, 0.04, False) == (math.atan2(-0.02, 0.01), math.hypot(0.01, 0.02))
    assert steer(u * 10, PoseEstimate([0.0, 0.0, 0.0]), 0.04, True) == (math.atan2(-0.2, 0.1) % (2 * math.pi), 0.04)
    estimate = NeedleEstimate([0.0, 0.0, 0.0], curvature_scale=1.25, torsional_lag=0.3, roll_offset=-0.3, needle=NEEDLE)
    for one_way in (False, True):
        theta, kappa = steer(u, estimate, 0.04, one_way)
        assert kappa == pytest.approx(math.hypot(0.01, 0.02) / 1.25)  # the needle bends 1.25 times the command
        tip, _ = backlash(theta, -0.3, 0.3)
        assert math.remainder(tip - math.atan2(-0.02, 0.01), 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    # a softer needle saturates at its own reach
    soft = NeedleEstimate([0.0, 0.0, 0.0], curvature_scale=0.8, needle=NEEDLE)
    assert steer(np.array([0.05, 0.0]), soft, 0.04, False)[1] == 0.04


def _corridor():
    """A straight 60 mm plan passing 2 mm (needle surface: 1.5 mm) beside a sphere."""
    scene = Scene(Box([-10, -40, -40], [110, 40, 40]), (Sphere([30.0, 4.5, 0.0], 2.5),), Sphere([0.0, 0.0, 0.0], 3.0), [60.0, 0.0, 0.0])
    plan = Plan(Pose([0.0, 0.0, 0.0]), tuple(Triplet(0.0, 1.0, 0.0) for _ in range(60)), NEEDLE, [60.0, 0.0, 0.0], scene)
    return scene, plan


def _clearance(plan, spacing=0.05):
    p, q = plan.entry.position, plan.entry.quaternion
    points = []
    for theta, length, curvature in plan.triplets:
        s = np.linspace(0.0, length, max(2, math.ceil(length / spacing) + 1))
        pts, _ = move_arrays(p, q, theta, s, curvature)
        points.append(pts)
        p, q = move_arrays(p, q, theta, length, curvature)
    return float(np.min(plan.scene.clearance(np.vstack(points)))) - plan.needle.radius


def test_replanner_direct_arc_and_rrt_keep_their_clearance():
    scene, plan = _corridor()
    # a generous time limit: the outcome depends on the seed only, never on the machine's load
    replanner = ArcReplanner(ReplanOptions(clearance_margin=0.5, uncertainty_factor=0.0, time_limit=60.0))
    assert isinstance(replanner, Replanner)
    # from a tip 2 mm off the plan, heading at the target: one arc
    tip = Pose.looking_along([10.0, -2.0, 0.0], [1.0, 0.04, 0.0])
    result = replanner.replan(tip, 80.0, plan, np.random.default_rng(0))
    assert result.success and len(result.plan.triplets) == 1
    assert np.linalg.norm(result.plan.end.position - plan.target) < 1e-9
    # heading straight through the sphere: the direct arc collides, the tree goes around it
    tip = Pose.looking_along([10.0, 4.5, 0.0], [1.0, 0.0, 0.0])
    assert _clearance(Plan(tip, (Triplet(*[float(v) for v in (0.0, 40.0, 0.0)]),), NEEDLE, [50.0, 4.5, 0.0], scene)) < 0.0
    result = replanner.replan(tip, 90.0, plan, np.random.default_rng(1))
    assert result.success, result.message
    assert len(result.plan.triplets) > 1
    assert np.linalg.norm(result.plan.end.position - plan.target) < 1e-6
    assert np.allclose(result.plan.entry.position, tip.position) and np.allclose(result.plan.entry.quaternion, tip.quaternion)
    assert _clearance(result.plan) >= 0.5 - 0.13  # sampled every 0.25 mm with the Lipschitz bound; checked here every 0.05 mm
    assert max(t.curvature for t in result.plan.triplets) <= NEEDLE.max_curvature
    # no budget: an honest failure, not an exception
    failed = ArcReplanner(ReplanOptions(max_nodes=1, time_limit=60.0)).replan(tip, 90.0, plan, np.random.default_rng(1))
    assert not failed.success and failed.plan is None and "node limit" in failed.message


def test_replan_reason_closed_forms():
    policy = ReplanPolicy(clearance_margin=0.5, uncertainty_factor=0.0, curvature_reserve=0.0, min_target_distance=1.0)
    target = np.array([50.0, 0.0, 0.0])
    ahead = Pose([0.0, 0.0, 0.0])
    assert replan_reason(ahead, ahead, target, 100.0, 0.04, 0.0, 10.0, 0.5, policy) is None
    # the circle through the target tangent to the tip needs 2 rho / d^2 of curvature
    side = Pose([0.0, -30.0, 0.0])  # needs 2*30/(50^2+30^2) = 0.0176 1/mm
    assert replan_reason(side, ahead, target, 100.0, 0.0177, 0.0, 10.0, 0.5, policy) is None
    assert replan_reason(side, ahead, target, 100.0, 0.0175, 0.0, 10.0, 0.5, policy) == TARGET_OUT_OF_REACH
    # a longer arc than the insertion left
    assert replan_reason(ahead, ahead, target, 49.0, 0.04, 0.0, 10.0, 0.5, policy) == TARGET_OUT_OF_REACH
    # an S-bend plan whose own pose cannot reach the target in one arc: no verdict on reach
    assert replan_reason(side, side, target, 100.0, 0.0175, 0.0, 10.0, 0.5, policy) is None
    # clearance ahead 1.9 mm, tip 0.9 mm off the plan: 1.0 < radius + margin
    assert replan_reason(ahead, ahead, target, 100.0, 0.04, 0.9, 1.9, 0.5, policy) == CLEARANCE_LOST
    assert replan_reason(ahead, ahead, target, 100.0, 0.04, 0.8, 1.9, 0.5, policy) is None


def test_replanning_in_the_loop_steers_around_an_obstacle_the_deviated_tip_would_graze():
    scene, plan = _corridor()
    config = SimConfig(plant=PlantOptions(model="ideal"), entry_offset=(0.0, 3.0, 0.0, 0.0, 0.0, math.radians(4.0)), replan=True, adaptive=True)
    replanner = ArcReplanner(ReplanOptions(time_limit=60.0))  # seed-determined, whatever the load
    trial = simulate(None, plan, LookAheadController(), config, rng=np.random.default_rng(2), replanner=replanner)
    m = trial.metrics
    assert m.replans >= 1 and len(trial.replanned) == m.replans
    assert not m.collided and m.reached
    assert 0.0 < m.replan_seconds <= m.replan_seconds_max
    first_depth, first_plan = trial.replanned[0]
    assert first_depth < 30.0 and np.allclose(first_plan.target, plan.target)


def test_replan_needs_a_replanner_and_bad_switches_are_named():
    plan = dbs_plan("A")
    with pytest.raises(OptionsError, match="replanner"):
        simulate(None, plan, LookAheadController(), SimConfig(replan=True), rng=np.random.default_rng(0))
    with pytest.raises(OptionsError, match="adaptive"):
        SimConfig(adaptive=1)
    with pytest.raises(OptionsError, match="replan_policy"):
        SimConfig(replan_policy={})
    with pytest.raises(OptionsError, match="curvature_reserve"):
        ReplanPolicy(curvature_reserve=1.5)
    with pytest.raises(OptionsError, match="boundary_depth"):
        PlantOptions(boundary_depth=-1.0)


def test_tissue_boundary_changes_the_curvature_scale_at_its_depth():
    options = PlantOptions(model="ideal", curvature_scale=1.0, boundary_depth=10.0, boundary_scale=0.5)
    plant = NeedlePlant(Pose([0.0, 0.0, 0.0]), NEEDLE, options, np.random.default_rng(0))
    reference = NeedlePlant(Pose([0.0, 0.0, 0.0]), NEEDLE, PlantOptions(model="ideal"), np.random.default_rng(0))
    for _ in range(10):  # 10 mm before the boundary: the nominal needle
        plant.execute(0.0, 1.0, 0.02)
        reference.execute(0.0, 1.0, 0.02)
    np.testing.assert_allclose(plant.pose.position, reference.pose.position, atol=1e-12)
    before = plant.pose
    plant.execute(0.0, 5.0, 0.02)  # beyond it the arc has half the curvature
    p, q = move_arrays(before.position, before.quaternion, 0.0, 5.0, 0.01)
    np.testing.assert_allclose(plant.pose.position, p, atol=1e-12)
