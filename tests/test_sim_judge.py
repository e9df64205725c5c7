"""The simulator's verdicts against the true motion (issue 13): collisions, clearance, target, plant.

Single-command trials with a scripted controller and no noise, so the executed command and the
true start pose are known; their motion is re-integrated independently (solve_ivp, 0.001 mm) and
``collided`` / ``min_clearance`` must agree with it in every case.
"""

import math

import numpy as np
import pytest

from needle_opt import Box, InvalidInputError, Needle, Path, Plan, Pose, Scene, Sphere, dbs_scene
from needle_opt.interfaces import Command
from needle_opt.model.kinematics import move
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.reference_paths import dbs_path
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig, simulate

from .judge_reference import SPACING, dense_positions
from .test_judge import TOLERANCE, _random_obstacle

ENTRY = Pose([0.0, 0.0, 0.0])
KMAX = 1.0 / 25.0
SAMPLED = 0.5 * SPACING + 1e-8
QUIET = dict(sensor=SensorOptions(noise=0.0), initial_position_sigma=0.0, initial_heading_sigma=0.0, initial_roll_sigma=0.0)


class Scripted:
    """Commands the same (theta, length, curvature) at every step."""

    name = "scripted"

    def __init__(self, theta, length, curvature):
        self.command = Command(theta, length, curvature)

    def reset(self, plan_or_path):
        pass

    def step(self, estimate, inserted_length):
        return self.command


def _scene(obstacles, target=(400.0, 400.0, 400.0)):
    return Scene(Box([-500.0] * 3, [500.0] * 3), tuple(obstacles), Sphere([0.0, 0.0, 0.0], 3.0), list(target))


def _one_command_trial(scene, model, theta, length, curvature, needle):
    path = Path.from_triplets(ENTRY, [(theta, length, curvature)])
    config = SimConfig(needle=needle, plant=PlantOptions(model=model), **QUIET)
    return simulate(scene, path, Scripted(theta, length, curvature), config, rng=np.random.default_rng(0))


@pytest.mark.parametrize("seed, cases", [(0, 10), pytest.param(1, 60, marks=pytest.mark.slow)])
def test_simulator_collided_and_min_clearance_agree_with_the_dense_true_motion(seed, cases):
    rng = np.random.default_rng(500 + seed)
    done = hits = 0
    while done < cases:
        model = str(rng.choice(["ideal", "duty_cycled"]))
        theta, length = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.5, 20.0))
        curvature = float(rng.choice([0.0, KMAX, rng.uniform(0.0, KMAX)]))
        spin = float(rng.uniform(0.3, 2.0))
        dense = dense_positions(ENTRY.position, ENTRY.quaternion, theta, length, curvature, model, KMAX, spin)
        obstacles = [_random_obstacle(rng, dense[int(rng.integers(len(dense) // 4, len(dense)))]) for _ in range(int(rng.integers(1, 4)))]
        distance = min(float(np.min(o._sdf(dense))) for o in obstacles)
        radius = distance - float(rng.uniform(-0.05, 0.05))
        if not (0.05 < radius <= 5.0) or any(o._sdf(ENTRY.position[None])[0] < radius for o in obstacles):
            continue  # the needle must start clear of the obstacles
        try:
            scene = _scene(obstacles)
        except InvalidInputError:
            continue  # an obstacle covering the far target
        trial = _one_command_trial(scene, model, theta, length, curvature, Needle(radius=radius, spin_length=spin))
        truth = distance - radius
        m = trial.metrics
        np.testing.assert_allclose(trial.commands, [[theta, length, curvature]], rtol=1e-12)  # one command, as scripted
        assert truth - SAMPLED - TOLERANCE <= m.min_clearance <= truth + 1e-9, (seed, done)
        if truth < 0.0:
            assert m.collided and m.stop_reason == "collision" and not m.reached
        if truth >= TOLERANCE + SAMPLED:
            assert not m.collided and m.stop_reason == "reached depth"
        done += 1
        hits += m.collided
    assert 0 < hits < cases


@pytest.mark.parametrize("model", ["duty_cycled", "ideal"])
@pytest.mark.parametrize("step", [2.0, 3.0, 5.0, 20.0])
def test_issue_13_repro_a_graze_beside_a_kmax_arc_is_a_collision_at_every_step(model, step):
    # One sphere beside the outside of a kmax arc, 0.01 mm into the 0.5 mm shaft at the middle of
    # the second step. The chord-sampled judge reported +0.010 / +0.035 / +0.115 / +1.96 mm clearance
    # and "reached" for 2 / 3 / 5 / 20 mm steps.
    middle = move(ENTRY, 0.0, 1.5 * step if step < 20.0 else 0.5 * step, KMAX).position
    outward = (middle - [0.0, 25.0, 0.0]) / np.linalg.norm(middle - [0.0, 25.0, 0.0])
    sphere = Sphere(middle + outward * (2.0 + 0.5 - 0.01), 2.0)
    path = Path.from_triplets(ENTRY, [(0.0, 1.0, KMAX)] * 40)
    scene = _scene([sphere], target=path.end.position)
    config = SimConfig(plant=PlantOptions(model=model), **QUIET)
    m = simulate(scene, path, Scripted(0.0, step, KMAX), config, rng=np.random.default_rng(0)).metrics
    assert m.collided and not m.reached and m.stop_reason == "collision"
    assert -0.01 - TOLERANCE <= m.min_clearance <= -0.01 + 1e-9


@pytest.mark.parametrize("kind", ["plan", "path"])
def test_reached_and_final_error_are_measured_against_the_target_not_the_path_end(kind):
    from mpc import LookAheadController

    scene = dbs_scene()
    full = Plan.from_path(dbs_path("A"), Needle(), scene)
    plan = Plan(full.entry, full.triplets[:25], full.needle, full.target, scene)  # cut ~45 mm short
    reference = plan if kind == "plan" else plan.path()
    short_by = float(np.linalg.norm(plan.path().end.position - scene.target))
    assert short_by > 40.0
    m = simulate(scene, reference, LookAheadController(), SimConfig(**QUIET), rng=np.random.default_rng(0)).metrics
    assert m.stop_reason == "reached depth" and not m.reached
    assert m.final_error == pytest.approx(short_by, abs=1.0)


def test_a_path_starting_outside_the_entry_zone_is_refused():
    scene = _scene([])
    path = Path.from_triplets(Pose([10.0, 0.0, 0.0]), [(0.0, 10.0, 0.0)])
    with pytest.raises(InvalidInputError, match="outside the entry zone"):
        simulate(scene, path, Scripted(0.0, 1.0, 0.0), SimConfig(**QUIET), rng=np.random.default_rng(0))


def test_an_entry_inside_an_obstacle_is_a_collision_before_any_command():
    scene = _scene([Sphere([1.0, 0.0, 0.0], 2.0)])
    path = Path.from_triplets(ENTRY, [(0.0, 10.0, 0.0)])
    m = simulate(scene, path, Scripted(0.0, 1.0, 0.0), SimConfig(**QUIET), rng=np.random.default_rng(0)).metrics
    assert m.collided and m.steps == 0 and m.stop_reason == "collision" and m.min_clearance < -1.0


@pytest.mark.parametrize("noise", [0.02, 0.05, 0.5])
def test_curvature_noise_beyond_kmax_saturates_in_both_directions(noise):
    for model in ("duty_cycled", "ideal"):
        plant = NeedlePlant(ENTRY, Needle(), PlantOptions(model=model, curvature_noise=noise), np.random.default_rng(3))
        for k in range(200):
            curvature = (0.0, KMAX)[k % 2]
            _, executed = plant.execute(0.0, 1.0, curvature, motion=True)
            # the executed bending never exceeds the needle's natural curvature
            assert np.all(np.abs(executed.twists[:, 2]) <= KMAX * (1 + 1e-12))


def test_curvature_noise_no_longer_aborts_trials():
    config = SimConfig(plant=PlantOptions(curvature_noise=0.05))
    from mpc import LookAheadController

    for seed in range(4):
        m = simulate(dbs_scene(), dbs_path("A"), LookAheadController(), config, rng=np.random.default_rng(seed)).metrics
        assert m.steps > 10


# ---------------------------------------------------------------------------- Scene.arc_is_free
ARC_SCENE = Scene(Box([-50.0] * 3, [50.0] * 3), (Sphere([-10.0, 0.0, 0.0], 2.0),), Sphere([0.0, 0.0, 0.0], 3.0), [20.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "triplet, field",
    [
        ((0.0, -12.0, 0.0), "length"),  # would sample the arc backwards through the sphere
        ((0.0, math.nan, 0.0), "length"),
        ((0.0, math.inf, 0.0), "length"),
        ((0.0, 1e12, 0.0), "length"),
        ((0.0, 5.0, -0.04), "curvature"),  # a negative sagitta would shrink the capsules
        ((0.0, 5.0, 1e6), "curvature"),
        ((math.nan, 5.0, 0.01), "theta"),
        ((0.0, 5.0), "triplet"),
    ],
)
def test_arc_is_free_rejects_what_it_cannot_check_soundly(triplet, field):
    with pytest.raises(InvalidInputError, match=field):
        ARC_SCENE.arc_is_free(ENTRY, triplet)


@pytest.mark.parametrize("kwargs, field", [({"margin": -1.0}, "margin"), ({"margin": math.nan}, "margin"), ({"method": "exact"}, "method")])
def test_arc_is_free_rejects_bad_margins_and_methods(kwargs, field):
    with pytest.raises(InvalidInputError, match=field):
        ARC_SCENE.arc_is_free(ENTRY, (0.0, 5.0, 0.0), **kwargs)


def test_arc_is_free_agrees_with_the_dense_reference_on_accepted_arcs():
    rng = np.random.default_rng(11)
    colliding = 0
    for _ in range(40):
        theta, length, curvature = float(rng.uniform(-math.pi, math.pi)), float(rng.uniform(0.0, 30.0)), float(rng.uniform(0.0, 0.1))
        pose = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0])  # facing -x, toward the sphere
        dense = dense_positions(pose.position, pose.quaternion, theta, length, curvature)
        clearance = float(np.min(ARC_SCENE.obstacles[0]._sdf(dense))) - 0.5
        free = ARC_SCENE.arc_is_free(pose, (theta, length, curvature))
        if clearance < 0.0 or np.any(np.abs(dense) > 50.0):
            assert not free  # never calls a colliding arc free
            colliding += 1
        elif clearance > 0.05:
            assert free
    assert 5 <= colliding <= 35
