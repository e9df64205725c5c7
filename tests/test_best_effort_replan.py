"""Best-effort replanning (issue 17): the nearest point of the one-arc reachable set in closed form
(needle_opt.model.reach.nearest_reachable) against a brute force over single arcs, the replanners' one-arc
plan to it (rrt.best_effort.best_effort_plan) and the session not re-flagging such a plan."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from needle_opt import InvalidInputError, Needle, OptionsError, Pose, move
from needle_opt.model.kinematics import Triplet, get_triplet, move_arrays
from needle_opt.plan import Plan
from needle_opt.model.reach import AT_TIP, BEHIND, OUT_OF_REACH, REACHABLE, nearest_reachable
from needle_opt.loop.replanning import TARGET_OUT_OF_REACH, ReplanPolicy, ReplanSession, replan_reason
from needle_opt.world.scene import Scene
from needle_opt.world.shapes.primitives import Box, Sphere
from rrt import ArcReplanner, ReplanOptions, TargetTreeOptions, TargetTreeReplanner, best_effort_plan
from studies.compare_controllers import error_bound

NEEDLE = Needle()
KAPPA = 1.0 / 25.0


def _world(pose, body):
    return pose.position + pose.rotation_matrix @ np.asarray(body, dtype=float)


def _brute_force(pose, target, kappa):
    """Smallest distance (mm) from ``target`` of the end of any single forward arc from ``pose`` with
    curvature in (0, kappa] turning at most π (eq. 1's set; the straight line is its limit), by a
    grid over (theta, curvature, turning angle) and a bounded Gauss-Newton (trust-region)
    refinement from the best grid points (no closed form involved).

    Returns (grid minimum, refined minimum)."""
    theta = np.linspace(0.0, 2.0 * math.pi, 72, endpoint=False)[:, None, None]
    curvature = np.linspace(kappa / 12.0, kappa, 12)[None, :, None]
    turn = np.linspace(0.0, math.pi, 91)[None, None, :]
    theta, curvature, turn = np.broadcast_arrays(theta, curvature, turn)
    ends, _ = move_arrays(pose.position, pose.quaternion, theta, turn / curvature, curvature)
    distance = np.linalg.norm(ends - target, axis=-1)
    grid = float(distance.min())

    def residual(v):
        end, _ = move_arrays(pose.position, pose.quaternion, v[0], v[2] / v[1], v[1])
        return end - target

    best = grid
    lower, upper = np.array([-np.inf, 1e-9, 0.0]), np.array([np.inf, kappa, math.pi])
    for flat in np.argsort(distance, axis=None)[:4]:
        i = np.unravel_index(flat, distance.shape)
        start = np.clip([theta[i], curvature[i], turn[i]], lower + [0.0, 1e-12, 1e-12], upper - [0.0, 1e-12, 1e-12])
        result = least_squares(residual, start, bounds=(lower, upper), xtol=1e-15, ftol=1e-15, gtol=1e-15)
        best = min(best, float(np.linalg.norm(result.fun)))
    return grid, best


def _check_arc(pose, reach, target, kappa):
    """The arc ends at the returned point (replayed by kinematics.move), within the curvature,
    turning less than π, and the miss is that point's distance to the target."""
    end = move(pose, *reach.arc).position
    assert np.linalg.norm(end - reach.point) < 1e-9
    assert abs(np.linalg.norm(reach.point - target) - reach.miss) < 1e-9
    assert 0.0 <= reach.arc.curvature <= kappa * (1 + 1e-12)
    assert 0.0 < reach.arc.curvature * reach.arc.length < math.pi


# ------------------------------------------------------------------------------- closed form
def _check_against_brute_force(pose, target, kappa):
    reach = nearest_reachable(pose, target, kappa)
    grid, refined = _brute_force(pose, target, kappa)
    # every sampled arc end is a reachable point: none may be nearer than the closed form's (rounding only)
    assert grid >= reach.miss - 1e-9
    if reach.status == REACHABLE:
        assert reach.miss == 0.0 and np.array_equal(reach.point, target)
        assert np.linalg.norm(move(pose, *reach.arc).position - target) < 1e-9
    else:
        assert reach.status == OUT_OF_REACH and reach.miss > 0.0
        # the refined search finds the same minimum (1e-6 mm: the optimiser's tolerance; reachable
        # targets are checked by their exact arc above, as the straight-line limit of this
        # parametrisation is ill-conditioned)
        assert abs(refined - reach.miss) < 1e-6
        _check_arc(pose, reach, target, kappa)
        assert reach.arc.curvature == kappa  # the nearest point lies on the max-curvature circle
        # the study's closed-form bound on any plan's final error is the same number
        assert abs(error_bound(pose, target, kappa) - reach.miss) < 1e-9
    return reach


def test_nearest_reachable_point_equals_a_brute_force_at_random_poses():
    rng = np.random.default_rng(17)
    statuses = []
    for _ in range(6):
        q = rng.normal(size=4)
        pose = Pose(rng.uniform(-50, 50, 3), q / np.linalg.norm(q))
        roll = rng.uniform(-math.pi, math.pi)
        side = rng.uniform(0.0, 30.0)
        target = _world(pose, [rng.uniform(0.5, 25.0), side * math.cos(roll), side * math.sin(roll)])
        statuses.append(_check_against_brute_force(pose, target, float(rng.uniform(0.02, 0.08))).status)
    assert OUT_OF_REACH in statuses and REACHABLE in statuses  # both branches exercised


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(
    position=st.lists(st.floats(-50, 50), min_size=3, max_size=3),
    quaternion=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    ahead=st.floats(0.5, 30.0),
    side=st.floats(0.0, 40.0),
    roll=st.floats(-math.pi, math.pi),
    kappa=st.floats(0.02, 0.08),
)
def test_nearest_reachable_point_equals_a_brute_force_over_single_arcs(position, quaternion, ahead, side, roll, kappa):
    pose = Pose(position, np.asarray(quaternion) / np.linalg.norm(quaternion))
    _check_against_brute_force(pose, _world(pose, [ahead, side * math.cos(roll), side * math.sin(roll)]), kappa)


def test_nearest_point_in_the_meridian_plane_by_hand():
    # tip at the origin heading +x, bending plane x-y; target 10 mm ahead, 8 mm sideways (+y):
    # circle centre C = (0, 25, 0), |T - C| = hypot(10, 17), P = C + 25 (T - C)/|T - C|
    pose = Pose([0.0, 0.0, 0.0])
    target = np.array([10.0, 8.0, 0.0])
    reach = nearest_reachable(pose, target, KAPPA)
    d = math.hypot(10.0, -17.0)
    assert reach.status == OUT_OF_REACH
    assert np.allclose(reach.point, [25.0 * 10.0 / d, 25.0 - 25.0 * 17.0 / d, 0.0], atol=1e-12)
    assert reach.miss == pytest.approx(25.0 - d, abs=1e-12)
    assert reach.arc.theta == pytest.approx(0.0, abs=1e-15)
    assert reach.arc.length == pytest.approx(25.0 * math.atan2(10.0, 17.0), abs=1e-12)
    # the same target rolled to -z: the bevel angle follows it, the miss does not change
    rolled = nearest_reachable(pose, [10.0, 0.0, -8.0], KAPPA)
    assert rolled.arc.theta == pytest.approx(-math.pi / 2, abs=1e-12) and rolled.miss == pytest.approx(reach.miss, abs=1e-12)


def test_reachable_targets_get_the_exact_arc_and_degenerate_cases_say_so():
    pose = Pose.looking_along([5.0, -3.0, 2.0], [0.3, 1.0, -0.2], up=[0.0, 0.0, 1.0])
    inside = _world(pose, [20.0, 3.0, -4.0])  # needs 2*5/425 = 0.0235 1/mm < 0.04
    reach = nearest_reachable(pose, inside, KAPPA)
    assert reach.status == REACHABLE and reach.reachable and reach.miss == 0.0
    assert reach.arc == get_triplet(pose, inside)
    ahead = _world(pose, [12.0, 0.0, 0.0])  # on the heading axis: straight
    straight = nearest_reachable(pose, ahead, KAPPA)
    assert straight.status == REACHABLE and straight.arc.curvature == 0.0 and straight.arc.length == pytest.approx(12.0, abs=1e-12)
    at_tip = nearest_reachable(pose, pose.position, KAPPA)
    assert at_tip.status == AT_TIP and at_tip.arc is None and at_tip.miss == 0.0 and at_tip.reachable
    for body in ([-7.0, 0.0, 0.0], [-1.0, 30.0, 0.0], [0.0, 10.0, 0.0]):  # straight behind, behind, in the normal plane
        behind = nearest_reachable(pose, _world(pose, body), KAPPA)
        assert behind.status == BEHIND and behind.arc is None and not behind.reachable
        assert behind.miss == pytest.approx(np.linalg.norm(body), abs=1e-9) and np.array_equal(behind.point, pose.position)
    # in the normal plane beyond the diameter 2/kappa: eq. (1) reaches it with a half circle
    half = nearest_reachable(Pose([0.0, 0.0, 0.0]), [0.0, 60.0, 0.0], KAPPA)  # body x exactly 0
    assert half.status == REACHABLE and half.arc.curvature * half.arc.length == pytest.approx(math.pi, abs=1e-9)
    # continuity at the torus: a target 1e-6 mm inside it misses by 1e-6 mm with the max-curvature arc
    radius = 1.0 / KAPPA
    phi = 0.7
    edge = _world(pose, [(radius - 1e-6) * math.sin(phi), radius - (radius - 1e-6) * math.cos(phi), 0.0])
    near = nearest_reachable(pose, edge, KAPPA)
    assert near.status == OUT_OF_REACH and near.miss == pytest.approx(1e-6, rel=1e-6)
    assert near.arc.length == pytest.approx(phi * radius, abs=1e-9)


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: nearest_reachable("pose", [1.0, 0.0, 0.0], KAPPA), "pose"),
        (lambda: nearest_reachable(Pose([0.0, 0.0, 0.0]), [1.0, 0.0], KAPPA), "target"),
        (lambda: nearest_reachable(Pose([0.0, 0.0, 0.0]), [1.0, np.nan, 0.0], KAPPA), "target"),
        (lambda: nearest_reachable(Pose([0.0, 0.0, 0.0]), [1.0, 0.0, 0.0], 0.0), "max_curvature"),
        (lambda: nearest_reachable(Pose([0.0, 0.0, 0.0]), [1.0, 0.0, 0.0], math.inf), "max_curvature"),
        (lambda: TargetTreeOptions(max_target_miss=-1.0), "max_target_miss"),
        (lambda: TargetTreeOptions(best_effort="yes"), "best_effort"),
        (lambda: ReplanOptions(max_target_miss=math.nan), "max_target_miss"),
    ],
)
def test_bad_inputs_raise_naming_the_field(call, field):
    with pytest.raises(InvalidInputError, match=field):
        call()
    if field in ("max_target_miss", "best_effort"):
        with pytest.raises(OptionsError):
            call()


# ------------------------------------------------------------------------------- replanners
def _scene(obstacles=()):
    return Scene(Box([-10.0, -60.0, -60.0], [110.0, 60.0, 60.0]), tuple(obstacles), Sphere([0.0, 0.0, 0.0], 3.0), [60.0, 0.0, 0.0])


def _lost(obstacles=(), side=6.0):
    """A tip 45 mm into a straight 60 mm plan, ``side`` mm beside it. With 6 mm the target, 15 mm
    ahead, needs 2 · 6 / (15² + 6²) = 0.0460 1/mm = 1.15 κmax: out of every reach; the nearest
    point at κmax misses it by 25 - hypot(15, 19) = 0.79 mm. With 4.8 mm it needs 0.97 κmax: in
    the full reach, out of the tree's 0.85 κmax."""
    scene = _scene(obstacles)
    plan = Plan(Pose([0.0, 0.0, 0.0]), (Triplet(0.0, 60.0, 0.0),), NEEDLE, [60.0, 0.0, 0.0], scene)
    tip = Pose.looking_along([45.0, -side, 0.0], [1.0, 0.0, 0.0])
    return plan, tip


KMAX = NEEDLE.max_curvature  # the best-effort arc's curvature (best_effort_reserve = 0)


def test_target_tree_replanner_returns_the_best_effort_arc_without_the_tree():
    plan, tip = _lost()
    reach = nearest_reachable(tip, plan.target, KMAX)
    assert reach.status == OUT_OF_REACH and reach.miss == pytest.approx(25.0 - math.hypot(15.0, 19.0), abs=1e-9)
    replanner = TargetTreeReplanner(TargetTreeOptions(best_effort=True, uncertainty_factor=0.0))
    result = replanner.replan(tip, 20.0, plan, np.random.default_rng(0))
    assert result.success, result.message
    assert "best effort" in result.message and f"{reach.miss:.2f} mm" in result.message and "no tree" in result.message
    assert replanner.last["tree_seconds"] == 0.0 and replanner.last["best_effort"] == 1.0
    new = result.plan
    assert np.array_equal(new.target, plan.target) and new.needle == NEEDLE  # the ORIGINAL target
    assert np.array_equal(new.entry.position, tip.position) and np.array_equal(new.entry.quaternion, tip.quaternion)
    assert len(new.triplets) == 1 and new.triplets[0].curvature == pytest.approx(KMAX, rel=1e-12)
    end = move(tip, *new.triplets[0]).position
    assert np.linalg.norm(end - reach.point) < 1e-9 and new.end_error == pytest.approx(reach.miss, abs=1e-9)
    # with the tree's reserve held back too, the arc runs at 0.85 κmax and misses by more
    reserved = TargetTreeReplanner(TargetTreeOptions(best_effort=True, uncertainty_factor=0.0, best_effort_reserve=0.15)).replan(tip, 20.0, plan, np.random.default_rng(0))
    far = nearest_reachable(tip, plan.target, 0.85 * KMAX)
    assert reserved.success and reserved.plan.end_error == pytest.approx(far.miss, abs=1e-9) and far.miss > reach.miss + 0.5
    # the same tip with best_effort off (the default): an honest failure, decided without the tree
    assert TargetTreeOptions().best_effort is False and ReplanOptions().best_effort is False
    off = TargetTreeReplanner(TargetTreeOptions(best_effort=False))
    failed = off.replan(tip, 20.0, plan, np.random.default_rng(0))
    assert not failed.success and failed.plan is None and "best effort" not in failed.message and "no tree" in failed.message
    assert off.last["tree_seconds"] == 0.0
    # with more than pi/kmax left a loop could reach it: the tree runs (and fails within its limit)
    quick = TargetTreeReplanner(TargetTreeOptions(best_effort=False, tree_time_limit=0.02, time_limit=0.05))
    long = quick.replan(tip, 100.0, plan, np.random.default_rng(0))
    assert quick.last["tree_seconds"] > 0.0 and ("no tree" not in long.message)
    # in the full reach but out of the tree's: no best effort, no tree time either
    plan, near = _lost(side=4.8)
    result = replanner.replan(near, 20.0, plan, np.random.default_rng(0))
    assert not result.success and "reachable" in result.message and replanner.last["tree_seconds"] == 0.0


def test_best_effort_is_refused_above_the_miss_limit_on_a_collision_and_when_too_long():
    plan, tip = _lost()
    reach = nearest_reachable(tip, plan.target, KMAX)
    strict = TargetTreeReplanner(TargetTreeOptions(best_effort=True, max_target_miss=0.5, uncertainty_factor=0.0)).replan(tip, 20.0, plan, np.random.default_rng(0))
    assert not strict.success and strict.plan is None
    assert "max_target_miss 0.50 mm" in strict.message and f"{reach.miss:.2f} mm" in strict.message
    # a sphere on the arc's middle: the verification refuses it (needle surface inside the sphere)
    middle = move(tip, reach.arc.theta, 0.5 * reach.arc.length, reach.arc.curvature).position
    blocked, _ = _lost((Sphere(middle + [0.0, 0.0, 1.0], 0.8),))
    result = TargetTreeReplanner(TargetTreeOptions(best_effort=True, uncertainty_factor=0.0)).replan(tip, 20.0, blocked, np.random.default_rng(0))
    assert not result.success and result.plan is None and "verification" in result.message and "clearance" in result.message
    # the same sphere 2.6 mm from the arc (needle surface 1.3 mm clear, margin 0.5 mm): accepted
    aside, _ = _lost((Sphere(middle + [0.0, 0.0, 2.6], 0.8),))
    assert TargetTreeReplanner(TargetTreeOptions(best_effort=True, uncertainty_factor=0.0)).replan(tip, 20.0, aside, np.random.default_rng(0)).success
    # a wider margin (as an estimate's sigma makes it) refuses it
    plan_new, message = best_effort_plan(tip, aside, KMAX, 1.5, 20.0, 2.0)
    assert plan_new is None and "clearance" in message
    # less insertion left than the arc
    short, message = best_effort_plan(tip, plan, KMAX, 0.5, 0.5 * reach.arc.length, 2.0)
    assert short is None and "longer than" in message


def test_arc_replanner_best_effort_and_its_turning_limit():
    plan, tip = _lost()
    reach = nearest_reachable(tip, plan.target, KMAX)
    result = ArcReplanner(ReplanOptions(best_effort=True, uncertainty_factor=0.0)).replan(tip, 20.0, plan, np.random.default_rng(0))
    assert result.success and "best effort" in result.message and f"{reach.miss:.2f} mm" in result.message
    assert np.linalg.norm(move(tip, *result.plan.triplets[0]).position - reach.point) < 1e-9
    turn = reach.arc.curvature * reach.arc.length
    tight = ArcReplanner(ReplanOptions(best_effort=True, uncertainty_factor=0.0, max_arc_angle=0.5 * turn)).replan(tip, 20.0, plan, np.random.default_rng(0))
    assert not tight.success and "max_arc_angle" in tight.message


def test_reachable_or_behind_targets_get_no_best_effort():
    plan, _ = _lost()
    ahead = Pose.looking_along([45.0, -1.0, 0.0], [1.0, 0.0, 0.0])
    new, message = best_effort_plan(ahead, plan, KMAX, 0.5, 20.0, 2.0)
    assert new is None and "reachable" in message
    past = Pose.looking_along([65.0, -1.0, 0.0], [1.0, 0.0, 0.0])
    new, message = best_effort_plan(past, plan, KMAX, 0.5, 20.0, 2.0)
    assert new is None and "behind" in message


class _Counting:
    """A replanner that counts its calls (the real one inside)."""

    def __init__(self):
        self.inner = TargetTreeReplanner(TargetTreeOptions(best_effort=True, uncertainty_factor=0.0, smooth=False))
        self.calls = []

    def replan(self, estimate, remaining_length, plan, rng):
        result = self.inner.replan(estimate, remaining_length, plan, rng)
        self.calls.append(result)
        return result


def test_session_does_not_replan_a_best_effort_plan_for_reach_but_for_clearance():
    plan, tip = _lost()
    reach = nearest_reachable(tip, plan.target, KMAX)
    middle = move(tip, reach.arc.theta, 0.5 * reach.arc.length, reach.arc.curvature).position
    # a sphere 1.5 mm from the arc's middle (centre line): the best-effort arc keeps 1.0 mm >= 0.5 mm
    plan, _ = _lost((Sphere(middle + [0.0, 0.0, 2.3], 0.8),))
    replanner = _Counting()
    policy = ReplanPolicy(uncertainty_factor=0.0, min_target_distance=0.0, cooldown=1.0, max_replans=6)
    session = ReplanSession(replanner, policy, plan, np.random.default_rng(0))
    adopted = session.step(tip, 45.0, 20.0)
    assert adopted is not None and "best effort" in replanner.calls[0].message
    assert session.best_effort and adopted.end_error > 0.5
    # follow the best-effort arc exactly: no further replan, although its end needs the full
    # curvature, so the reach test would fire at these poses (checked: the test can fail)
    arc, end = adopted.triplets[0], adopted.path().positions[-1]
    would_fire = 0
    for s in np.arange(1.5, arc.length - 1.0, 1.5):
        p, q = move_arrays(tip.position, tip.quaternion, arc.theta, s, arc.curvature)
        pose = Pose(p, q)
        assert session.step(pose, 45.0 + s, 20.0 - s) is None
        planned = session.path.point_at(session.path.nearest(p).arc_length)
        for goal in (plan.target, end):
            would_fire += replan_reason(pose, planned, goal, 20.0 - s, NEEDLE.max_curvature, 0.0, math.inf, NEEDLE.radius, policy) == TARGET_OUT_OF_REACH
    assert len(replanner.calls) == 1 and would_fire >= 1
    # a tip 1 mm off the arc towards the sphere: the plan ahead keeps 1.5 - 1.0 = 0.5 mm of
    # centre-line clearance, below radius + margin = 0.75 mm: replanned
    p, q = move_arrays(tip.position, tip.quaternion, arc.theta, 3.0, arc.curvature)
    session.step(Pose(p + [0.0, 0.0, 1.0], q), 45.0 + 10.0, 10.0)
    assert len(replanner.calls) == 2
