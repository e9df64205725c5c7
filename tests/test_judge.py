"""The closed-loop judge against an independent dense reference of the true motion.

Every case builds the exact motion of one executed command (ideal arc or literal duty cycle) and
compares the judge's certified clearance and verdicts with the solve_ivp reference resampled every
0.001 mm (:mod:`tests.judge_reference`). The needle radius (or a workspace wall) is set from the
reference so that most cases are grazes within ±0.05 mm of contact: where a sampled check fails.
"""

import math

import numpy as np
import pytest

from needle_opt.world.judge import ClearanceJudge, certified_minimum
from needle_opt.model.kinematics import Pose, move
from needle_opt.model.motion import Motion
from needle_opt.world.scene import Box, Cylinder, Sphere, TruncatedCone

from .judge_reference import SPACING, dense_positions

KMAX = 0.04
TOLERANCE = 1e-3
#: The dense reference's sampled minimum is at most SPACING / 2 above the truth (1-Lipschitz);
#: solve_ivp adds ~1e-10 mm.
SAMPLED = 0.5 * SPACING + 1e-8
FAR = Box([-500.0, -500.0, -500.0], [500.0, 500.0, 500.0])


def _random_pose(rng):
    q = rng.normal(size=4)
    return Pose(rng.normal(size=3) * 5.0, q / np.linalg.norm(q))


def _random_command(rng):
    model = str(rng.choice(["ideal", "duty_cycled"]))
    length = float(rng.uniform(0.5, 20.0))
    curvature = float(rng.choice([0.0, KMAX, rng.uniform(0.0, KMAX), KMAX * rng.uniform(0.9, 1.0)]))
    return model, float(rng.uniform(-math.pi, math.pi)), length, curvature, float(rng.uniform(0.3, 2.0))


def _motion(pose, model, theta, length, curvature, spin):
    if model == "ideal":
        return Motion.arc(pose, theta, length, curvature)
    return Motion.duty_cycled(pose, theta, length, curvature, KMAX, spin)[0]


def _random_obstacle(rng, near):
    """An obstacle of a random kind whose surface passes within a few mm of ``near`` (3,)."""
    kind = ["sphere", "box", "cylinder", "cone"][int(rng.integers(4))]
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    size = float(rng.uniform(0.3, 15.0))
    center = near + direction * (size + rng.uniform(0.2, 3.0))
    if kind == "sphere":
        return Sphere(center, size)
    if kind == "box":
        half = rng.uniform(0.2, 1.0, size=3) * size
        return Box(center - half, center + half)
    axis = rng.normal(size=3)
    axis *= rng.uniform(1.0, 20.0) / np.linalg.norm(axis)
    if kind == "cylinder":
        return Cylinder(center - axis, center + axis, size)
    return TruncatedCone(center - axis, center + axis, size, float(rng.uniform(0.02, 1.0)) * size)


def _case(rng):
    pose = _random_pose(rng)
    model, theta, length, curvature, spin = _random_command(rng)
    dense = dense_positions(pose.position, pose.quaternion, theta, length, curvature, model, KMAX, spin)
    motion = _motion(pose, model, theta, length, curvature, spin)
    return pose, motion, dense


def _graze_radius(rng, distance):
    """A needle radius that puts the reference clearance at a random graze (or anywhere)."""
    wanted = rng.uniform(-0.05, 0.05) if rng.random() < 0.8 else rng.uniform(-1.0, 2.0)
    return distance - wanted if distance - wanted > 0.01 else None


def test_certified_minimum_brackets_a_known_minimum():
    # straight line along x past a point at distance 1: distance sqrt(1 + (s - 3)^2) - 1, min 0 at s = 3
    motion = Motion.arc(Pose([0.0, 0.0, 0.0]), 0.0, 10.0, 0.0)
    bound = certified_minimum(motion, lambda p: np.linalg.norm(p - [3.0, 1.0, 0.0], axis=1) - 1.0, tolerance=1e-4, initial_spacing=4.0)
    assert bound.lower <= 0.0 <= bound.upper
    assert bound.upper - bound.lower <= 1e-4
    assert bound.at == pytest.approx(3.0, abs=0.02)


#: (seed, cases): one quick batch in the fast suite, 400 more in the slow one.
PROPERTY_BATCHES = [(0, 16)] + [pytest.param(seed, 50, marks=pytest.mark.slow) for seed in range(1, 9)]


@pytest.mark.parametrize("seed, cases", PROPERTY_BATCHES)
def test_judge_clearance_and_verdict_match_the_dense_reference(seed, cases):
    rng = np.random.default_rng(100 + seed)
    checked = grazes = hits = 0
    while checked < cases:
        pose, motion, dense = _case(rng)
        obstacles = [_random_obstacle(rng, dense[int(rng.integers(len(dense)))]) for _ in range(int(rng.integers(1, 4)))]
        distance = min(float(np.min(o._sdf(dense))) for o in obstacles)
        radius = _graze_radius(rng, distance)
        if radius is None:
            continue
        truth = distance - radius  # sampled reference clearance: in [true, true + SAMPLED]
        judge = ClearanceJudge(FAR, tuple(obstacles), radius, TOLERANCE)
        verdict = judge.check(motion)
        # never above the truth, never more than the tolerance below it
        assert judge.minimum <= truth + 1e-9, (seed, checked)
        assert judge.minimum >= truth - SAMPLED - TOLERANCE, (seed, checked)
        if truth < 0.0:
            assert verdict.collided, (seed, checked, truth, judge.minimum)
        if truth >= TOLERANCE + SAMPLED:
            assert not verdict.collided, (seed, checked, truth, judge.minimum)
        assert not verdict.left_workspace
        checked += 1
        grazes += abs(truth) < 0.05
        hits += verdict.collided
    # the cases really were grazes, on both sides of contact
    assert grazes >= cases // 2 and cases // 8 <= hits <= cases - cases // 8


@pytest.mark.parametrize("seed, sequences", [(7, 3), pytest.param(8, 20, marks=pytest.mark.slow)])
def test_a_running_minimum_over_many_commands_stays_within_the_tolerance(seed, sequences):
    rng = np.random.default_rng(seed)
    for _ in range(sequences):
        pose = _random_pose(rng)
        motions, dense_all = [], []
        for _ in range(8):
            model, theta, length, curvature, spin = _random_command(rng)
            motion = _motion(pose, model, theta, length, curvature, spin)
            dense_all.append(dense_positions(pose.position, pose.quaternion, theta, length, curvature, model, KMAX, spin))
            motions.append(motion)
            if model == "ideal":
                pose = move(pose, theta, length, curvature)
            else:
                pose = Motion.duty_cycled(pose, theta, length, curvature, KMAX, spin)[1]
        dense = np.vstack(dense_all)
        obstacles = tuple(_random_obstacle(rng, dense[int(rng.integers(len(dense)))]) for _ in range(5))
        distance = min(float(np.min(o._sdf(dense))) for o in obstacles)
        radius = max(0.05, distance - 0.2)
        judge = ClearanceJudge(FAR, obstacles, radius, TOLERANCE)
        for motion in motions:
            judge.check(motion)
        truth = distance - radius
        assert truth - SAMPLED - TOLERANCE <= judge.minimum <= truth + 1e-9


@pytest.mark.parametrize("seed, cases", [(0, 12), pytest.param(1, 100, marks=pytest.mark.slow)])
def test_workspace_containment_of_the_exact_motion(seed, cases):
    rng = np.random.default_rng(300 + seed)
    inside = outside = 0
    for _ in range(cases):
        pose, motion, dense = _case(rng)
        axis, sign = int(rng.integers(3)), float(rng.choice([-1.0, 1.0]))
        extreme = float(np.max(sign * dense[:, axis]))
        slack = float(rng.uniform(-0.05, 0.05))
        lower, upper = np.full(3, -500.0), np.full(3, 500.0)
        if sign > 0:
            upper[axis] = extreme + slack
        else:
            lower[axis] = -(extreme + slack)
        verdict = ClearanceJudge(Box(lower, upper), (), 0.5, TOLERANCE).check(motion)
        if slack < 0.0:
            assert verdict.left_workspace
        if slack > SAMPLED:
            assert not verdict.left_workspace
        inside += not verdict.left_workspace
        outside += verdict.left_workspace
    assert inside >= cases // 5 and outside >= cases // 5


def test_a_motion_starting_on_the_workspace_wall_stays_inside():
    pose = Pose([0.0, 0.0, 0.0])
    wall = Box([0.0, -50.0, -50.0], [50.0, 50.0, 50.0])
    for theta in (0.0, 1.0, math.pi):
        for curvature in (0.0, KMAX):
            assert not ClearanceJudge(wall, (), 0.5, TOLERANCE).check(Motion.arc(pose, theta, 10.0, curvature)).left_workspace


def test_approximate_distances_are_made_conservative_by_their_error_bound():
    class Blurred(Sphere):
        distance_error = 0.3

    pose = Pose([0.0, 0.0, 0.0])
    motion = Motion.arc(pose, 0.0, 10.0, 0.0)
    exact = ClearanceJudge(FAR, (Sphere([5.0, 2.0, 0.0], 1.0),), 0.5, TOLERANCE)
    blurred = ClearanceJudge(FAR, (Blurred([5.0, 2.0, 0.0], 1.0),), 0.5, TOLERANCE)
    exact.check(motion)
    blurred.check(motion)
    assert exact.minimum == pytest.approx(0.5, abs=TOLERANCE)
    assert blurred.minimum == pytest.approx(0.2, abs=TOLERANCE)


@pytest.mark.parametrize("step", [2.0, 3.0, 5.0, 20.0])
def test_issue_13_graze_on_the_outside_of_a_kmax_arc_is_seen_at_every_step(step):
    # A sphere beside the outside of a kmax arc (radius 25 mm about (0, 25, 0)), at the middle of
    # the step, 0.01 mm inside the 0.5 mm shaft: the chord between the step's ends passes ~kmax
    # step^2 / 8 farther away and a chord-sampled check calls it free.
    pose = Pose([0.0, 0.0, 0.0])
    motion = Motion.duty_cycled(pose, 0.0, step, KMAX, KMAX, 1.0)[0]
    middle = motion.positions(np.array([0.5 * step]))[0]
    outward = (middle - [0.0, 25.0, 0.0]) / np.linalg.norm(middle - [0.0, 25.0, 0.0])
    sphere = Sphere(middle + outward * (2.0 + 0.5 - 0.01), 2.0)
    judge = ClearanceJudge(FAR, (sphere,), 0.5, TOLERANCE)
    verdict = judge.check(motion)
    assert verdict.collided
    assert -0.01 - TOLERANCE <= judge.minimum <= -0.01 + 1e-9
