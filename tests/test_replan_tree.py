"""Replanning by the tree grown from the target (rrt.TargetTreeReplanner), the fixed-start smoothing
it uses (Smoother.solve(fixed_start=True)), and the out-of-reach trigger against a brute force."""

import math

import numpy as np
import pytest

from mpc import LookAheadController
from needle_opt import Needle, OptionsError, Pose
from needle_opt.estimation import NeedleEstimate
from needle_opt.interfaces import Replanner
from needle_opt.model.kinematics import Triplet, move_arrays
from needle_opt.plan import Plan
from needle_opt.loop.plant import PlantOptions
from needle_opt.loop.replanning import TARGET_OUT_OF_REACH, ReplanPolicy, ReplanSession, replan_reason
from needle_opt.world.scene import Scene
from needle_opt.world.shapes.primitives import Box, Sphere
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.smoothing import Smoother, SmoothingOptions
from rrt import TargetTreeOptions, TargetTreeReplanner

from .test_adaptive_loop import _corridor

NEEDLE = Needle()
#: generous limits: every outcome below is decided by the seed, never by the machine's load
PATIENT = TargetTreeOptions(time_limit=60.0, tree_time_limit=30.0, smoothing_reserve=0.0, smoothing_seconds=30.0)


def _replay(plan, spacing=0.05):
    """Dense points of the exact arcs (an independent replay of the triplets) and the end position."""
    p, q = plan.entry.position, plan.entry.quaternion
    points = []
    for theta, length, curvature in plan.triplets:
        s = np.linspace(0.0, length, max(2, math.ceil(length / spacing) + 1))
        points.append(move_arrays(p, q, theta, s, curvature)[0])
        p, q = move_arrays(p, q, theta, length, curvature)
    return np.vstack(points), p


def _surface_clearance(plan):
    points, _ = _replay(plan)
    return float(np.min(plan.scene.clearance(points))) - plan.needle.radius


def test_fixed_start_smoothing_keeps_the_start_pose_exactly_and_is_verified():
    scene, _ = _corridor()
    # a tip inside the tissue, far outside the entry zone, rolled and heading through the sphere
    start = Pose.looking_along([10.0, 4.5, 0.3], [1.0, 0.0, 0.02], up=[0.3, 0.2, 1.0])
    seed = TargetTreeReplanner(TargetTreeOptions(smooth=False, tree_time_limit=30.0, time_limit=60.0)).replan(
        start, 90.0, Plan(start, (Triplet(0.0, 50.0, 0.0),), NEEDLE, scene.target, scene), np.random.default_rng(1)
    )
    assert seed.success and len(seed.plan.triplets) > 1, seed.message
    smoother = Smoother(scene, 8, SmoothingOptions(clearance_margin=0.5, entry_cone=None), needle=NEEDLE)
    result = smoother.solve(seed.plan, fixed_start=True)
    assert result.success, result.message
    entry = result.plan.entry
    assert np.array_equal(entry.position, start.position) and np.array_equal(entry.quaternion, start.quaternion)
    points, end = _replay(result.plan)
    assert np.linalg.norm(end - scene.target) <= smoother.options.target_tolerance
    assert max(t.curvature for t in result.plan.triplets) <= NEEDLE.max_curvature * (1 + 1e-9)
    assert _surface_clearance(result.plan) >= 0.5 - 0.01  # dense replay, 0.05 mm spacing
    assert result.plan.length < seed.plan.length + 1e-6 or result.objective["smoothed"] <= result.objective["seed"]
    # the same seed smoothed with a free start is pulled into the entry zone: the switch matters
    free = smoother.solve(seed.plan)
    assert not np.allclose(free.plan.entry.position, start.position, atol=1.0)
    # deterministic: the same seed gives the same plan
    again = Smoother(scene, 8, SmoothingOptions(clearance_margin=0.5, entry_cone=None), needle=NEEDLE).solve(seed.plan, fixed_start=True)
    assert np.array_equal(np.asarray(again.plan.triplets), np.asarray(result.plan.triplets))
    with pytest.raises(OptionsError, match="fixed_start"):
        smoother.solve(seed.plan, fixed_start="yes")


def test_target_tree_replanner_starts_at_the_tip_and_keeps_clearance_and_reserve():
    scene, plan = _corridor()
    replanner = TargetTreeReplanner(TargetTreeOptions(**{**PATIENT.__dict__, "uncertainty_factor": 0.0}))
    assert isinstance(replanner, Replanner)
    replanner.prepare(plan)
    tip = Pose.looking_along([10.0, 4.5, 0.0], [1.0, 0.0, 0.0])  # its straight line runs through the sphere
    result = replanner.replan(tip, 90.0, plan, np.random.default_rng(3))
    assert result.success, result.message
    new = result.plan
    assert np.array_equal(new.entry.position, tip.position) and np.array_equal(new.entry.quaternion, tip.quaternion)
    assert new.needle == NEEDLE and np.array_equal(new.target, plan.target)
    _, end = _replay(new)
    assert np.linalg.norm(end - plan.target) < 0.11  # the smoother's target tolerance (0.1 mm), else exact
    assert max(t.curvature for t in new.triplets) <= 0.85 * NEEDLE.max_curvature * (1 + 1e-9)
    assert _surface_clearance(new) >= 0.5 - 0.05
    assert replanner.last["tree_seconds"] > 0.0
    # same seed, same plan (the limits are generous)
    again = TargetTreeReplanner(replanner.options).replan(tip, 90.0, plan, np.random.default_rng(3))
    assert np.array_equal(np.asarray(again.plan.triplets), np.asarray(new.triplets))
    # an estimated needle 30 % weaker: the tree plans within 0.7 x 0.85 kmax
    ahead = Pose.looking_along([10.0, 2.0, 0.0], [1.0, -0.02, 0.0])
    weak = NeedleEstimate(ahead.position, ahead.quaternion, curvature_scale=0.7, needle=NEEDLE)
    result = replanner.replan(weak, 90.0, plan, np.random.default_rng(4))
    assert result.success and max(t.curvature for t in result.plan.triplets) <= 0.7 * 0.85 * NEEDLE.max_curvature * (1 + 1e-9)
    # too little insertion left: an honest failure
    short = replanner.replan(tip, 10.0, plan, np.random.default_rng(3))
    assert not short.success and short.plan is None and "longer than" in short.message
    with pytest.raises(OptionsError, match="tree_time_limit"):
        TargetTreeOptions(time_limit=0.1, tree_time_limit=0.2)


def _brute_force_reachable(pose, target, kmax, tolerance=1e-3):
    """Is some single forward arc with curvature <= kmax ending within ``tolerance`` mm of ``target``?
    The reference for eq. (1): a grid over (theta, curvature, length), refined by a bounded
    quasi-Newton search of the exact arc end (no closed form involved)."""
    from scipy.optimize import minimize

    def miss(v):
        end, _ = move_arrays(pose.position, pose.quaternion, v[0], v[2], v[1])
        return float(np.sum((end - target) ** 2))

    lengths = np.linspace(0.0, 150.0, 601)
    starts = []
    for theta in np.linspace(-math.pi, math.pi, 73):
        for curvature in np.linspace(0.0, kmax, 21):
            points, _ = move_arrays(pose.position, pose.quaternion, theta, lengths, curvature)
            d = np.linalg.norm(points - target, axis=1)
            starts.append((float(d.min()), theta, curvature, float(lengths[int(np.argmin(d))])))
    for _, theta, curvature, length in sorted(starts)[:8]:
        best = minimize(miss, [theta, curvature, length], method="L-BFGS-B", bounds=[(-4.0, 4.0), (0.0, kmax), (0.0, 200.0)], options={"ftol": 1e-15, "gtol": 1e-12})
        if math.sqrt(best.fun) <= tolerance:
            return True
    return False


@pytest.mark.slow  # ~3.5 s: a brute-force arc search
def test_out_of_reach_trigger_agrees_with_a_brute_force_arc_search_and_the_session_replans():
    kmax = 0.04
    target = np.array([40.0, 0.0, 0.0])
    planned = Pose([0.0, 0.0, 0.0])
    policy = ReplanPolicy(clearance_margin=0.0, uncertainty_factor=0.0, curvature_reserve=0.0, min_target_distance=1.0, cooldown=0.0)
    rng = np.random.default_rng(7)
    verdicts = []
    for _ in range(6):
        # tips pushed sideways and turned away from the target: some lose it, some keep it
        tip = Pose.looking_along([float(rng.uniform(0, 25)), float(rng.uniform(2, 12)), 0.0], [1.0, float(rng.uniform(0.0, 0.8)), float(rng.uniform(-0.2, 0.2))])
        out = replan_reason(tip, planned, target, 200.0, kmax, 0.0, math.inf, 0.5, policy) == TARGET_OUT_OF_REACH
        assert out == (not _brute_force_reachable(tip, target, kmax * 0.999)) or out == (not _brute_force_reachable(tip, target, kmax * 1.001))
        verdicts.append(out)
    assert any(verdicts) and not all(verdicts)
    # in a session: the out-of-reach tip is replanned from, the new plan starts at it
    scene = Scene(Box([-10, -60, -60], [120, 60, 60]), (), Sphere([0.0, 0.0, 0.0], 3.0), target)
    plan = Plan(planned, (Triplet(0.0, 40.0, 0.0),), NEEDLE, target, scene)
    tip = Pose.looking_along([15.0, 8.0, 0.0], [1.0, 0.8, 0.0])  # needs 2*rho/d^2 > kmax: the brute force agrees
    assert not _brute_force_reachable(tip, target, NEEDLE.max_curvature)
    session = ReplanSession(TargetTreeReplanner(PATIENT), policy, plan, np.random.default_rng(0))
    new = session.step(tip, 15.0, 400.0)  # the way back into reach is a loop (~200 mm here)
    assert new is not None and len(session.history) == 1 and len(session.seconds) == 1
    assert np.array_equal(new.entry.position, tip.position)
    _, end = _replay(new)
    assert np.linalg.norm(end - target) < 0.11


def test_tree_replanning_in_the_loop_is_counted_and_deterministic():
    _, plan = _corridor()
    config = SimConfig(plant=PlantOptions(model="ideal"), entry_offset=(0.0, 3.0, 0.0, 0.0, 0.0, math.radians(4.0)), replan=True, adaptive=True)
    runs = [simulate(None, plan, LookAheadController(), config, rng=np.random.default_rng(2), replanner=TargetTreeReplanner(PATIENT)) for _ in range(2)]
    m = runs[0].metrics
    assert m.replans >= 1 and len(runs[0].replanned) == m.replans
    assert not m.collided and m.reached
    assert np.array_equal(runs[0].true_poses, runs[1].true_poses) and runs[0].metrics.replans == runs[1].metrics.replans


def test_study_entry_deviation_is_aimed_against_the_bend_and_the_reach_check_is_independent():
    from needle_opt.model.kinematics import get_triplet
    from needle_opt.reference_paths import dbs_plan
    from needle_opt.model.rotations import quat_from_rotvec, quat_multiply, quat_rotate
    from studies.compare_controllers import deviation_offset, reach_check

    plan = dbs_plan("A")
    offset = np.array(deviation_offset(plan, "bend"))
    tangent = quat_rotate(plan.entry.quaternion, np.array([1.0, 0.0, 0.0]))
    assert np.linalg.norm(offset[:3]) == pytest.approx(3.0) and abs(float(offset[:3] @ tangent)) < 1e-9
    assert np.linalg.norm(offset[3:]) == pytest.approx(math.radians(5.0)) and offset[3] == 0.0

    def needed(o):
        pose = Pose(plan.entry.position + o[:3], quat_multiply(plan.entry.quaternion, quat_from_rotvec(o[3:])))
        return get_triplet(pose, plan.target).curvature, pose

    worst, start = needed(offset)
    # a finer sweep of directions never needs more than 0.2 % above the chosen one
    finer = max(needed(np.array(deviation_offset(plan, "bend", directions=360)))[0], worst)
    assert worst >= finer * 0.998
    check = reach_check(plan, start)
    assert check["reach_target_kappa"] == pytest.approx(worst / plan.needle.max_curvature)
    # a target farther than 2/kmax stays inside the cone for any heading within 90 degrees of it
    assert check["reach_target_kappa"] < 1.0 and check["reach_target_free"] and not check["plan_infeasible"]
    # a start turned away from the target (heading back to the entry zone) has neither target nor plan in reach
    back = Pose.looking_along(start.position, start.position - plan.target)
    check = reach_check(plan, back)
    assert check["reach_target_kappa"] == math.inf and check["reach_plan_fraction"] == 0.0 and check["plan_infeasible"]


def test_an_unengaged_learning_estimate_replans_like_todays_loop():
    """A model bank that has not engaged its learning filter (model weight 0) hands over the raw
    scale of that filter too; trigger and replanners must plan with the applied scale (the prior
    1.0 then), or a calibrated needle would replan with a κmax cut by the filter's noise."""
    pose = Pose.looking_along([0.0, 0.0, 0.0], [1.0, 0.0, 0.0])
    target = np.array([60.0, 27.0, 0.0])  # one arc needs 2 sin(atan(27/60)) / |d| ~ 0.0124 ~ 0.31 kmax
    policy = ReplanPolicy(curvature_reserve=0.0)
    kmax = NEEDLE.max_curvature
    unengaged = NeedleEstimate(pose.position, pose.quaternion, curvature_scale=0.25, model_weight=0.0, needle=NEEDLE)
    engaged = NeedleEstimate(pose.position, pose.quaternion, curvature_scale=0.25, model_weight=1.0, needle=NEEDLE)
    args = (pose, target, 200.0, kmax, 0.0, 10.0, NEEDLE.radius, policy)
    assert replan_reason(pose, *args) is None
    assert replan_reason(unengaged, *args) is None  # applied scale 1.0: reachable, as today
    assert replan_reason(engaged, *args) == TARGET_OUT_OF_REACH  # 0.25 kmax < 0.31 kmax needed


def test_an_iteration_budget_makes_a_replan_reproducible_under_any_load(monkeypatch):
    """``TargetTreeOptions(tree_iterations=N)``: the same seed gives the same plan on a quiet machine
    and on one where every clock reading advances 50 ms (a heavily loaded one), where the
    wall-clock budgets of the default options run out before the tree is grown."""
    import itertools
    import time

    scene, _ = _corridor()
    start = Pose.looking_along([10.0, 4.5, 0.3], [1.0, 0.0, 0.02], up=[0.3, 0.2, 1.0])
    plan = Plan(start, (Triplet(0.0, 50.0, 0.0),), NEEDLE, scene.target, scene)
    reproducible = TargetTreeOptions(tree_iterations=20000)
    quiet = TargetTreeReplanner(reproducible).replan(start, 90.0, plan, np.random.default_rng(1))
    assert quiet.success, quiet.message
    ticks = itertools.count()
    monkeypatch.setattr(time, "perf_counter", lambda: 0.05 * next(ticks))
    loaded = TargetTreeReplanner(reproducible).replan(start, 90.0, plan, np.random.default_rng(1))
    timed = TargetTreeReplanner(TargetTreeOptions()).replan(start, 90.0, plan, np.random.default_rng(1))
    monkeypatch.undo()
    assert loaded.success and loaded.plan.triplets == quiet.plan.triplets
    assert np.array_equal(loaded.plan.entry.position, quiet.plan.entry.position)
    assert not timed.success and "time limit" in timed.message


def test_bad_tree_iterations_name_the_field():
    for value in (0, -3, 1.5, True, "100"):
        with pytest.raises(OptionsError, match="tree_iterations"):
            TargetTreeOptions(tree_iterations=value)
