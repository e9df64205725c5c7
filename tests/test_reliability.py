"""Reliability: the filter under dropped frames and outliers, safety stops, fault injection, determinism."""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from mpc import LookAheadController, RecedingHorizonController
from needle_opt import dbs_scene
from needle_opt.estimation import EKFOptions
from needle_opt.loop.plant import PlantOptions
from needle_opt.reference_paths import dbs_path
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.smoothing import smooth
from rrt import RRTOptions, RRTPlanner

from .test_estimation import _run_filter


@pytest.mark.slow
def test_ekf_survives_30_percent_dropped_frames_and_10_percent_outliers():
    # matched noise model, then a hostile imager: 30 % of frames missing, 10 % spurious (15 mm)
    options = EKFOptions(roll_noise=0.03, curvature_noise=0.002, position_noise=0.0, rotation_noise=0.0)
    plant = PlantOptions(model="ideal", roll_noise=0.03, curvature_noise=0.002)
    sensor = SensorOptions(dropout_probability=0.3, outlier_probability=0.1, outlier_sigma=15.0)
    runs = 40
    results = [_run_filter(seed, options, plant, sensor, steps=60) for seed in range(runs)]
    nees = np.array([r[0] for r in results])
    average = nees.mean(axis=0)
    low, high = chi2.ppf([0.005, 0.995], 6 * runs) / runs
    # consistent on (almost) every step: no divergence, no overconfidence after the faults
    assert np.mean((average > low) & (average < high)) >= 0.9
    assert nees.mean() < 1.25 * 6.0
    final_errors = [np.linalg.norm(r[1].estimate.position - r[2].pose.position) for r in results]
    assert max(final_errors) < 3.0 and np.median(final_errors) < 1.0


def test_mpc_refuses_to_steer_when_the_tip_is_lost():
    scene, path = dbs_scene(), dbs_path("A")
    config = SimConfig(sensor=SensorOptions(dropout_probability=0.95))
    mpc = RecedingHorizonController(scene=scene, lost_position_sigma=1.5)
    trial = simulate(scene, path, mpc, config, rng=np.random.default_rng(2))
    assert trial.metrics.stop_reason == "estimate lost" and not trial.metrics.reached
    assert trial.metrics.inserted_length < path.length


def test_collided_trials_are_never_reached():
    # a needle bending 80 % more than modelled, steered nearly blind (90 % of frames missing, and a
    # controller told never to give up), sometimes hits a structure
    scene, path = dbs_scene(), dbs_path("A")
    config = SimConfig(plant=PlantOptions(curvature_scale=1.8), sensor=SensorOptions(dropout_probability=0.9))
    outcomes = [simulate(scene, path, LookAheadController(lost_position_sigma=50.0), config, rng=np.random.default_rng(s)).metrics for s in range(6)]
    assert sum(m.collided for m in outcomes) >= 1
    for m in outcomes:
        assert not (m.collided and m.reached)
        if m.collided:
            assert m.stop_reason == "collision" and m.min_clearance < 0.0


FAULTS = {
    "nominal": SimConfig(),
    "kmax-20%": SimConfig(plant=PlantOptions(curvature_scale=0.8)),
    "kmax+20%": SimConfig(plant=PlantOptions(curvature_scale=1.2)),
    "lag 30deg": SimConfig(plant=PlantOptions(torsional_lag=math.radians(30.0))),
    "outliers 5%": SimConfig(sensor=SensorOptions(outlier_probability=0.05)),
    "dropout 20%": SimConfig(sensor=SensorOptions(dropout_probability=0.2)),
    "ideal plant": SimConfig(plant=PlantOptions(model="ideal")),
}


@pytest.fixture(scope="module")
def dbs_mpc():
    return RecedingHorizonController(scene=dbs_scene())


@pytest.mark.parametrize("fault", list(FAULTS))
@pytest.mark.slow
def test_both_controllers_reach_the_target_under_each_fault(fault, dbs_mpc):
    # a regression guard for the fault-injection study (studies/compare_controllers.py)
    scene, path = dbs_scene(), dbs_path("B")
    for controller in (LookAheadController(), dbs_mpc):
        metrics = [simulate(scene, path, controller, FAULTS[fault], rng=np.random.default_rng([8, s])).metrics for s in range(3)]
        assert not any(m.collided for m in metrics), (fault, controller.name)
        assert sum(m.reached for m in metrics) >= 2, (fault, controller.name)
        assert np.mean([m.final_error for m in metrics]) < 2.0, (fault, controller.name)


@pytest.mark.slow
def test_same_seed_gives_bit_identical_plans_smoothing_and_trials(dbs_mpc):
    scene = dbs_scene()
    planner = RRTPlanner(scene, RRTOptions())
    a, b = planner.plan(np.random.default_rng(17)), planner.plan(np.random.default_rng(17))
    assert a.success and a.triplets == b.triplets
    np.testing.assert_array_equal(a.path.positions, b.path.positions)
    s1, s2 = smooth(a.path, scene), smooth(b.path, scene)
    assert s1.triplets == s2.triplets
    np.testing.assert_array_equal(s1.path.quaternions, s2.path.quaternions)
    config = FAULTS["lag 30deg"]
    t1 = simulate(scene, s1.path, dbs_mpc, config, rng=np.random.default_rng(5))
    t2 = simulate(scene, s1.path, dbs_mpc, config, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(t1.true_poses, t2.true_poses)
    np.testing.assert_array_equal(t1.commands, t2.commands)
    assert t1.metrics.final_error == t2.metrics.final_error
