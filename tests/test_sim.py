"""The closed-loop simulator, the plant's mismatch models and the look-ahead controller."""

import math

import numpy as np

from needle_opt.needle import Needle
import pytest

from mpc import Controller, LookAheadController
from needle_opt import Box, InvalidInputError, OptionsError, Path, Pose, Scene, Sphere, dbs_scene, move
from needle_opt.interfaces import Command
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.reference_paths import dbs_path
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.world.verify import verify_plan

ENTRY = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
NOISELESS = SimConfig(
    plant=PlantOptions(model="ideal"),
    sensor=SensorOptions(noise=0.0),
    initial_position_sigma=0.0,
    initial_heading_sigma=0.0,
    initial_roll_sigma=0.0,
)


def _open_scene(obstacles=(), target=(50.0, 0.0, 0.0)):
    return Scene(
        workspace=Box([-20.0, -60.0, -60.0], [120.0, 60.0, 60.0]),
        obstacles=tuple(obstacles),
        entry_zone=Sphere([0.0, 0.0, 0.0], 3.0),
        target=target,
    )


def _open(path, obstacles=()):
    """(scene, path) for :func:`simulate`: an open scene whose target is the path's end."""
    return _open_scene(obstacles, path.end.position), path


def _arc_path(curvature=0.02, length=60.0, theta=0.4):
    return Path.from_triplets(ENTRY, [(theta, 1.0, curvature)] + [(0.0, 1.0, curvature)] * int(length - 1))


# ---------------------------------------------------------------------------- look-ahead tracking
@pytest.mark.parametrize("lookahead", [0.0, 3.0, 6.0, 9.0])
def test_lookahead_tracks_a_constant_curvature_arc_exactly_without_noise(lookahead):
    path = _arc_path()
    trial = simulate(*_open(path), LookAheadController(lookahead=lookahead), NOISELESS, rng=np.random.default_rng(0))
    m = trial.metrics
    assert m.reached and not m.collided
    assert m.max_error < 0.05
    assert m.final_error < 0.05
    assert m.inserted_length == pytest.approx(path.length, abs=0.05)


def test_literal_alg2_has_the_p_controller_steady_state_error_on_a_curve():
    # Without feed-forward a pure P-law needs an error to command curvature: it lags on the arc.
    path = _arc_path(curvature=0.03)
    literal = simulate(*_open(path), LookAheadController(lookahead=0.0, feedforward=False), NOISELESS, rng=np.random.default_rng(0))
    assert literal.metrics.mean_error > 0.3


def test_duty_cycled_plant_tracks_nearly_as_well_as_the_ideal_one():
    config = SimConfig(
        sensor=SensorOptions(noise=0.0), initial_position_sigma=0.0, initial_heading_sigma=0.0, initial_roll_sigma=0.0
    )
    trial = simulate(*_open(_arc_path()), LookAheadController(), config, rng=np.random.default_rng(0))
    assert trial.metrics.max_error < 0.1  # the realism gap, about 0.01 mm per mm, corrected by feedback
    assert trial.metrics.final_error < 0.1


@pytest.mark.slow
def test_lookahead_beats_lookdown_on_the_reference_path_with_noise():
    # the paper's finding on path A, same seeds for both (the full study is studies/table2_lookahead.py)
    scene, path = dbs_scene(), dbs_path("A")
    errors = {}
    for lookahead in (0.0, 6.0):
        controller = LookAheadController(lookahead=lookahead)
        errors[lookahead] = [simulate(scene, path, controller, rng=np.random.default_rng(s)).metrics for s in range(8)]
    mean = {k: np.mean([m.mean_error for m in v]) for k, v in errors.items()}
    final = {k: np.mean([m.final_error for m in v]) for k, v in errors.items()}
    assert mean[6.0] < 0.85 * mean[0.0]
    assert final[6.0] < final[0.0]
    assert mean[6.0] < 1.7 and final[6.0] < 1.8  # the paper's L = 6 level
    assert not any(m.collided for v in errors.values() for m in v)


def test_controller_step_matches_alg2_geometry():
    # tip 1 mm to the side of a straight path: the look-down law bends straight back towards it
    path = Path.from_triplets(ENTRY, [(0.0, 1.0, 0.0)] * 30)
    controller = LookAheadController(lookahead=0.0, k1=0.01, k2=0.0)
    controller.reset(path)
    tip = Pose([5.0, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0])  # body z points at +z world; error is -z
    command = controller.step(tip, 5.0)
    assert command.curvature == pytest.approx(0.01 * 1.0 / 1.0)
    assert command.theta == pytest.approx(-math.pi / 2)  # rotate the bevel from +y to -z
    assert command.length == 1.0
    saturated = LookAheadController(lookahead=0.0, k1=1.0, k2=0.0)
    saturated.reset(path)
    assert saturated.step(tip, 5.0).curvature == pytest.approx(1.0 / 25.0)


def test_controller_satisfies_the_protocol_and_refuses_a_lost_estimate():
    from needle_opt.estimation import PoseEstimate

    controller = LookAheadController(lost_position_sigma=3.0)
    assert isinstance(controller, Controller)
    controller.reset(_arc_path())
    lost = PoseEstimate(ENTRY.position, ENTRY.quaternion, covariance=np.eye(6) * 16.0)
    assert controller.step(lost, 0.0).status == "lost"
    fine = PoseEstimate(ENTRY.position, ENTRY.quaternion, covariance=np.eye(6) * 1.0)
    assert controller.step(fine, 0.0).status == "ok"


def test_controller_rejects_bad_settings_and_use():
    for kwargs, field in [({"lookahead": -1.0}, "lookahead"), ({"max_curvature": 0.0}, "max_curvature"), ({"k1": np.nan}, "k1"), ({"step_length": 0}, "step_length")]:
        with pytest.raises(OptionsError, match=field):
            LookAheadController(**kwargs)
    controller = LookAheadController()
    with pytest.raises(InvalidInputError, match="reset"):
        controller.step(ENTRY, 0.0)
    with pytest.raises(InvalidInputError, match="path"):
        controller.reset([[0, 0, 0]])


# ---------------------------------------------------------------------------- simulator behaviour
def test_same_seed_gives_bit_identical_trials():
    scene, path = dbs_scene(), dbs_path("B")
    a = simulate(scene, path, LookAheadController(), rng=np.random.default_rng(5))
    b = simulate(scene, path, LookAheadController(), rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.true_poses, b.true_poses)
    np.testing.assert_array_equal(a.estimated_poses, b.estimated_poses)
    np.testing.assert_array_equal(a.commands, b.commands)
    assert a.metrics.mean_error == b.metrics.mean_error


def test_every_controller_sees_the_same_entry_error_and_noise():
    scene, path = dbs_scene(), dbs_path("A")
    a = simulate(scene, path, LookAheadController(lookahead=0.0), rng=np.random.default_rng(9))
    b = simulate(scene, path, LookAheadController(lookahead=9.0), rng=np.random.default_rng(9))
    np.testing.assert_array_equal(a.true_poses[0], b.true_poses[0])
    np.testing.assert_array_equal(a.measurements[0], b.measurements[0])
    noise_a = a.measurements[:10] - a.true_poses[:10, :3]
    noise_b = b.measurements[:10] - b.true_poses[:10, :3]
    np.testing.assert_allclose(noise_a, noise_b, atol=1e-12)


def test_trial_time_series_are_consistent():
    scene, path = dbs_scene(), dbs_path("A")
    trial = simulate(scene, path, LookAheadController(), rng=np.random.default_rng(1))
    m = trial.metrics
    k = m.steps
    assert trial.true_poses.shape == (k + 1, 7) and trial.estimated_poses.shape == (k + 1, 7)
    assert trial.commands.shape == (k, 3) and trial.controller_times.shape == (k,)
    assert trial.covariances.shape == (k + 1, 6, 6)
    np.testing.assert_allclose(np.diff(trial.inserted), trial.commands[:, 1])
    assert m.stop_reason == "reached depth" and m.reached
    # metrics recomputed independently from the series
    d_true = np.array([path.nearest(p).distance for p in trial.true_poses[:, :3]])
    assert m.mean_error == pytest.approx(d_true.mean(), rel=1e-9)
    assert m.max_error == pytest.approx(d_true.max(), rel=1e-9)
    assert m.final_error == pytest.approx(np.linalg.norm(trial.true_poses[-1, :3] - path.end.position))
    # the judge's certified bound: never above the (sampled) truth, within tolerance + half the
    # trace spacing below the sampled minimum (which is itself at most spacing / 2 above the truth)
    sampled = float(np.min(scene.clearance(trial.trace))) - 0.5
    assert sampled - 0.125 - 1e-3 <= m.min_clearance <= sampled + 1e-9
    assert m.min_clearance > 0.0
    assert m.controller_seconds > 0.0


def test_collision_stops_the_trial_and_is_never_reached():
    wall = Sphere([30.0, 0.0, 0.0], 6.0)
    scene = _open_scene([wall])
    path = Path.from_triplets(ENTRY, [(0.0, 1.0, 0.0)] * 50)  # straight through the sphere
    trial = simulate(scene, path, LookAheadController(), NOISELESS, rng=np.random.default_rng(0))
    m = trial.metrics
    assert m.collided and not m.reached and m.stop_reason == "collision"
    # stopped within one step of first contact: x = 30 - 6 - needle radius
    assert 23.5 - 1e-9 <= trial.true_poses[-1, 0] <= 24.5 + 1e-9
    assert m.min_clearance < 0.0


def test_a_controller_reporting_a_lost_estimate_stops_the_insertion():
    scene, path = dbs_scene(), dbs_path("A")
    config = SimConfig(sensor=SensorOptions(dropout_probability=0.95))
    trial = simulate(scene, path, LookAheadController(lost_position_sigma=1.5), config, rng=np.random.default_rng(2))
    assert trial.metrics.stop_reason == "estimate lost"
    assert not trial.metrics.reached
    assert trial.metrics.dropped_frames > 0


def test_outliers_are_counted_and_mostly_rejected():
    config = SimConfig(sensor=SensorOptions(outlier_probability=0.1))
    trial = simulate(dbs_scene(), dbs_path("A"), LookAheadController(), config, rng=np.random.default_rng(4))
    m = trial.metrics
    assert m.outliers >= 3
    assert m.rejected_measurements >= 0.8 * m.outliers
    assert m.reached


def test_simulate_rejects_bad_arguments():
    scene, path = dbs_scene(), dbs_path("A")
    with pytest.raises(InvalidInputError, match="rng"):
        simulate(scene, path, LookAheadController(), rng=0)
    with pytest.raises(InvalidInputError, match="controller"):
        simulate(scene, path, object(), rng=np.random.default_rng(0))
    with pytest.raises(OptionsError, match="config"):
        simulate(scene, path, LookAheadController(), {"noise": 1}, rng=np.random.default_rng(0))
    with pytest.raises(InvalidInputError, match="path"):
        simulate(scene, path.positions, LookAheadController(), rng=np.random.default_rng(0))

    class Wild:
        name = "wild"

        def reset(self, path):
            pass

        def step(self, estimate, inserted):
            return Command(0.0, 1.0, 1.0)  # curvature beyond the needle's

    with pytest.raises(InvalidInputError, match="curvature"):
        simulate(scene, path, Wild(), rng=np.random.default_rng(0))
    for kwargs, field in [({"target_tolerance": 0.0}, "target_tolerance"), ({"max_insertion_factor": 0.5}, "max_insertion_factor"), ({"plant": "ideal"}, "plant")]:
        with pytest.raises(OptionsError, match=field):
            SimConfig(**kwargs)
    with pytest.raises(OptionsError, match="noise"):
        SensorOptions(noise=-1.0)
    with pytest.raises(OptionsError, match="model"):
        PlantOptions(model="magic")


# ---------------------------------------------------------------------------- plant mismatch models
def test_ideal_plant_with_curvature_scale_bends_more():
    plant = NeedlePlant(ENTRY, Needle(max_curvature=0.04), PlantOptions(model="ideal", curvature_scale=1.2), np.random.default_rng(0))
    end = plant.execute(0.3, 5.0, 0.02)
    expected = move(ENTRY, 0.3, 5.0, 0.024)
    np.testing.assert_allclose(end.position, expected.position, atol=1e-12)


def test_negative_curvature_noise_bends_the_other_way_without_changing_the_roll():
    plant = NeedlePlant(ENTRY, Needle(max_curvature=0.04), PlantOptions(model="ideal", curvature_noise=1.0), np.random.default_rng(1))
    rng = np.random.default_rng(1)
    noise = rng.standard_normal(2)[0] * math.sqrt(2.0)
    end = plant.execute(0.0, 2.0, 0.0)
    expected = move(ENTRY, 0.0 if noise > 0 else math.pi, 2.0, min(abs(noise), 0.04))
    np.testing.assert_allclose(end.position, expected.position, atol=1e-12)
    # the frame's roll is restored: body y stays in the x-y plane
    assert abs(end.bending_direction[2]) < 1e-12


def test_torsional_lag_is_a_backlash_between_base_and_tip():
    lag = math.radians(30.0)
    plant = NeedlePlant(ENTRY, Needle(max_curvature=0.04), PlantOptions(model="ideal", torsional_lag=lag), np.random.default_rng(0))
    # at full curvature there is no spin; a rotation inside the dead band does not reach the tip
    plant.execute(0.4, 1.0, 0.04)
    np.testing.assert_allclose(plant.pose.position, move(ENTRY, 0.0, 1.0, 0.04).position, atol=1e-12)
    # the next 0.4 rad first take up the remaining backlash (lag - 0.4), then turn the tip
    before = plant.pose
    plant.execute(0.4, 1.0, 0.04)
    np.testing.assert_allclose(plant.pose.position, move(before, 0.8 - lag, 1.0, 0.04).position, atol=1e-12)
    # spinning (duty cycle > 0) leaves the tip trailing the base by the lag
    plant.execute(0.0, 1.0, 0.02)
    assert plant._offset == pytest.approx(-lag)
    # a reverse rotation smaller than twice the lag does not move the tip at all
    before = plant.pose
    plant.execute(-0.5, 1.0, 0.04)
    np.testing.assert_allclose(plant.pose.position, move(before, 0.0, 1.0, 0.04).position, atol=1e-12)


def test_reference_paths_are_feasible_in_the_dbs_scene():
    scene = dbs_scene()
    for name in ("A", "B"):
        path = dbs_path(name)
        check = verify_plan(scene, path.entry, path.triplets(), needle=Needle(), margin=1.0, target_tolerance=0.2)
        assert check.ok, check.reasons
        assert np.linalg.norm(path.end.position - scene.target) < 0.2
    a, b = dbs_path("A"), dbs_path("B")
    assert np.max(a.distances(b.positions)[1]) > 10.0  # two distinct routes around the caudate
