"""The needle-learning EKF: Jacobians against the plant by finite differences, the backlash inverse,
NEES consistency on the matched model (Monte Carlo, chi-square bands), convergence of the
curvature scale and the lag, and the Estimator protocol."""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from needle_opt import InvalidInputError, OptionsError, Pose
from needle_opt.estimation import AdaptiveNeedleEKF, AdaptiveOptions, NeedleEstimate, backlash, base_rotation_for
from needle_opt.estimation import EKFOptions, PoseEstimate, pose_error
from needle_opt.interfaces import Estimator
from mpc.base import steer
from needle_opt.needle import Needle
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.model.rotations import quat_from_rotvec, quat_multiply
from needle_opt.loop.sensor import SensorOptions, TipSensor

from .conftest import random_pose

NEEDLE = Needle()
KMAX = NEEDLE.max_curvature


def _perturb(pose: Pose, dx: np.ndarray) -> Pose:
    return Pose(pose.position + dx[:3], quat_multiply(pose.quaternion, quat_from_rotvec(dx[3:6])))


def _plant(pose: Pose, scale: float, lag: float, offset: float, rng=None, **noise) -> NeedlePlant:
    plant = NeedlePlant(pose, NEEDLE, PlantOptions(model="ideal", curvature_scale=scale, torsional_lag=lag, **noise), rng or np.random.default_rng(0))
    plant._offset = offset  # the backlash state the filter believes in
    return plant


@pytest.mark.parametrize(
    "theta, curvature, offset",
    [
        (0.9, 0.02, 0.0),  # first rotation: takes up the backlash, then spins
        (-0.9, 0.02, -0.3),  # reversal beyond the dead band
        (-0.2, 0.03, -0.3),  # reversal inside the dead band: the tip stands still
        (0.4, 0.02, -0.3),  # steady one-way rotation
        (0.5, KMAX, 0.1),  # full bevel: no spin, no take-up
        (-0.05, KMAX, 0.25),  # inside the band, no spin
    ],
)
def test_jacobian_matches_the_plant_by_finite_differences(rng, theta, curvature, offset):
    """F of one step, column by column, against the true plant perturbed in each error direction."""
    scale, lag, length = 1.1, 0.3, 2.0
    for _ in range(3):
        pose = random_pose(rng)
        ekf = AdaptiveNeedleEKF(NEEDLE, AdaptiveOptions())
        ekf.reset(pose)
        ekf._scale, ekf._lag, ekf._offset = scale, lag, offset
        ekf._offset_slope = 1.0 if offset == lag else (-1.0 if offset == -lag else 0.0)
        slope = ekf._offset_slope
        ekf.predict((theta, length, curvature))
        end = ekf.estimate
        F = ekf._filter.F
        eps = 1e-6
        for j in range(8):
            d = eps * np.eye(8)[j]
            plant = _plant(_perturb(pose, d), scale + d[6], lag + d[7], offset + slope * d[7])
            plant.execute(theta, length, curvature)
            numeric = np.concatenate([pose_error(end, plant.pose), [d[6], d[7]]]) / eps
            np.testing.assert_allclose(F[:, j], numeric, atol=2e-5, err_msg=f"column {j}")
        # the nominal step is the plant's own step
        plant = _plant(pose, scale, lag, offset)
        plant.execute(theta, length, curvature)
        np.testing.assert_allclose(pose_error(end, plant.pose), 0.0, atol=1e-10)
        assert ekf._offset == pytest.approx(plant._offset, abs=1e-12)


def test_base_rotation_for_inverts_the_backlash(rng):
    for _ in range(200):
        lag = rng.uniform(0.0, 0.8)
        offset = rng.uniform(-lag, lag)
        tip = rng.uniform(-math.pi, math.pi)
        estimate = NeedleEstimate([0.0, 0.0, 0.0], torsional_lag=lag, roll_offset=offset)
        for one_way in (False, True):
            theta = base_rotation_for(tip, estimate, one_way)
            achieved, _ = backlash(theta, offset, lag)
            assert math.remainder(achieved - tip, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
            if one_way:
                assert theta >= 0.0
    # without a lag estimate it is today's rule
    assert base_rotation_for(-0.5, Pose([0.0, 0.0, 0.0]), False) == -0.5
    assert base_rotation_for(-0.5, Pose([0.0, 0.0, 0.0]), True) == pytest.approx(2 * math.pi - 0.5)


def _commands(n: int, rng: np.random.Generator):
    """A curving insertion with rotations both ways (so the backlash acts) at partial curvature."""
    return [(rng.uniform(-1.2, 1.2), 1.0, rng.uniform(0.25, 0.8) * KMAX) for _ in range(n)]


def _run(seed: int, options: AdaptiveOptions, steps: int, plant_noise: dict, truth=None):
    rng = np.random.default_rng(seed)
    init_rng, plant_rng, sensor_rng, cmd_rng = rng.spawn(4)
    start = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
    if truth is None:  # drawn from the filter's prior: the matched model
        draw = np.linalg.cholesky(options.initial_covariance()) @ init_rng.standard_normal(8)
        truth = (draw[:6], options.initial_scale + draw[6], options.initial_lag + draw[7])
    offset, scale, lag = truth
    plant = NeedlePlant(_perturb(start, offset), NEEDLE, PlantOptions(model="ideal", curvature_scale=scale, torsional_lag=lag, **plant_noise), plant_rng)
    sensor = TipSensor(SensorOptions(), sensor_rng)
    ekf = AdaptiveNeedleEKF(NEEDLE, options)
    ekf.reset(start)
    nees, history = [], []
    for command in _commands(steps, cmd_rng):
        estimate = ekf.update(sensor.measure(plant.pose.position).position)
        nees.append(ekf.nees(plant.pose, scale, plant.options.torsional_lag))
        history.append((estimate.curvature_scale, estimate.torsional_lag, estimate.curvature_scale_sigma, estimate.torsional_lag_sigma))
        theta, length, kappa = command
        plant.execute(theta, length, kappa)
        ekf.predict(command)
    return np.array(nees), np.array(history), ekf, plant


MATCHED = AdaptiveOptions(
    pose=EKFOptions(roll_noise=0.02, curvature_noise=0.001, position_noise=0.0, rotation_noise=0.0),
    initial_scale_sigma=0.1,
    initial_lag=0.35,
    initial_lag_sigma=0.08,  # keeps every drawn lag positive (4.4 sigma)
    scale_noise=0.0,
    lag_noise=0.0,
)


@pytest.mark.slow
def test_nees_is_inside_the_95_percent_chi_square_band():
    # the truth is the filter's model: ideal arcs, a backlash, a curvature scale drawn from the
    # prior, white bevel-angle and curvature noise, sigma = 1 mm imaging
    runs = 40
    noise = {"roll_noise": 0.02, "curvature_noise": 0.001}
    nees = np.array([_run(seed, MATCHED, 60, noise)[0] for seed in range(runs)])
    average = nees.mean(axis=0)
    low, high = chi2.ppf([0.025, 0.975], 8 * runs) / runs
    inside = np.mean((average > low) & (average < high))
    assert inside >= 0.9, f"only {inside:.0%} of time steps inside [{low:.2f}, {high:.2f}]: {np.round(average, 2)}"
    overall = nees.mean()
    band = chi2.ppf([0.025, 0.975], 8 * nees.size / 10) / (nees.size / 10)  # ~10 effective samples per run
    assert band[0] < overall < band[1], overall


@pytest.mark.slow
def test_plain_ekf_is_inconsistent_where_the_adaptive_one_is_not():
    """On a 20 % stiffer needle with 30 degrees of lag (not drawn from the prior: 1 and 1.3 sigma
    away) the 6-state filter is overconfident by an order of magnitude, the 8-state one is not
    (measured: NEES per degree of freedom 22 vs 2.2 over the last 20 mm of 60)."""
    from needle_opt.estimation import NeedleEKF

    runs, steps = 20, 60
    plain_nees, adaptive_nees = [], []
    options = AdaptiveOptions(pose=MATCHED.pose, initial_scale_sigma=0.2, initial_lag=0.0, initial_lag_sigma=0.4, scale_noise=0.0, lag_noise=0.0)
    for seed in range(runs):
        rng = np.random.default_rng(100 + seed)
        truth = (np.zeros(6), 1.2, math.radians(30.0))
        adaptive_nees.append(_run(100 + seed, options, steps, {}, truth)[0][-20:].mean())
        plant_rng, sensor_rng, cmd_rng = rng.spawn(3)
        start = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
        plant = NeedlePlant(start, NEEDLE, PlantOptions(model="ideal", curvature_scale=1.2, torsional_lag=math.radians(30.0)), plant_rng)
        sensor = TipSensor(SensorOptions(), sensor_rng)
        ekf = NeedleEKF(start, MATCHED.pose)
        values = []
        for theta, length, kappa in _commands(steps, cmd_rng):
            ekf.update(sensor.measure(plant.pose.position).position)
            values.append(ekf.nees(plant.pose))
            plant.execute(theta, length, kappa)
            ekf.predict(theta, length, kappa)
        plain_nees.append(np.mean(values[-20:]))
    plain_per_dof, adaptive_per_dof = np.mean(plain_nees) / 6, np.mean(adaptive_nees) / 8
    assert plain_per_dof > 10.0
    assert adaptive_per_dof < 3.0 and adaptive_per_dof < plain_per_dof / 5


def test_curvature_scale_and_lag_converge():
    # 20 % stiffer needle, 30 degrees of lag, priors expecting no lag: both are learnt
    # within 80 mm, within their sigmas; the posterior mean still leans towards the prior a little
    # (measured over 8 seeds: scale 1.144, sigma 0.08; lag 0.36 rad, sigma 0.18)
    options = AdaptiveOptions(
        pose=EKFOptions(roll_noise=0.02, curvature_noise=0.001, position_noise=0.01, rotation_noise=0.002),
        scale_noise=0.003, lag_noise=0.001, initial_lag_sigma=0.35,  # a wide lag prior: 30 degrees is 1.5 sigma
    )
    lag = math.radians(30.0)
    finals = []
    for seed in range(8):
        _, history, ekf, plant = _run(seed, options, 80, {}, (np.zeros(6), 1.2, lag))
        estimate = ekf.estimate
        finals.append((estimate.curvature_scale, estimate.curvature_scale_sigma, estimate.torsional_lag))
        assert abs(estimate.curvature_scale - 1.2) < 3 * estimate.curvature_scale_sigma
        assert abs(estimate.torsional_lag - lag) < 3 * estimate.torsional_lag_sigma
        assert np.linalg.norm(estimate.position - plant.pose.position) < 1.5
    finals = np.array(finals)
    assert 1.1 < finals[:, 0].mean() < 1.25  # from the prior's 1.0
    assert finals[:, 1].mean() < 0.5 * options.initial_scale_sigma
    assert 0.25 < finals[:, 2].mean() < 0.7  # from the prior's 0


def test_is_an_estimator_and_hands_out_needle_estimates():
    ekf = AdaptiveNeedleEKF(NEEDLE)
    assert isinstance(ekf, Estimator)
    estimate = ekf.reset(Pose([1.0, 2.0, 3.0]))
    assert isinstance(estimate, NeedleEstimate) and isinstance(estimate, PoseEstimate)
    assert estimate.covariance.shape == (6, 6) and estimate.state_covariance.shape == (8, 8)
    assert estimate.curvature_scale == 1.0 and estimate.torsional_lag == 0.0
    assert estimate.effective_max_curvature == pytest.approx(KMAX)
    assert estimate.curvature_scale_sigma == pytest.approx(AdaptiveOptions().initial_scale_sigma)
    moved = ekf.predict((0.0, 5.0, 0.02))
    assert moved.position[0] > 1.0
    same = ekf.update(None)
    assert not ekf.last_update.accepted and math.isnan(ekf.last_update.mahalanobis)
    np.testing.assert_array_equal(same.position, moved.position)
    ekf.update(moved.position + 0.1)
    assert ekf.last_update.accepted
    with pytest.raises(ValueError):
        ekf.estimate.state_covariance[0, 0] = 1.0  # read-only


def test_bad_inputs_raise_named_errors():
    with pytest.raises(OptionsError, match="needle"):
        AdaptiveNeedleEKF(0.04)
    with pytest.raises(OptionsError, match="initial_scale_sigma"):
        AdaptiveOptions(initial_scale_sigma=-1.0)
    with pytest.raises(OptionsError, match="pose"):
        AdaptiveOptions(pose={})
    with pytest.raises(OptionsError, match="options"):
        AdaptiveNeedleEKF(NEEDLE, EKFOptions())
    ekf = AdaptiveNeedleEKF(NEEDLE)
    with pytest.raises(InvalidInputError, match="reset"):
        ekf.predict((0.0, 1.0, 0.0))
    ekf.reset(Pose([0.0, 0.0, 0.0]))
    with pytest.raises(InvalidInputError, match="command"):
        ekf.predict((0.0, -1.0, 0.0))
    with pytest.raises(InvalidInputError, match="command"):
        ekf.predict("abc")
    with pytest.raises(InvalidInputError, match="measurement"):
        ekf.update([0.0, np.nan, 0.0])
    with pytest.raises(InvalidInputError, match="covariance"):
        ekf.reset(Pose([0.0, 0.0, 0.0]), -np.eye(8))


def test_certainty_weighting_applies_nothing_at_the_prior_and_everything_when_certain():
    """The applied correction is the estimate's shift from the prior times ``1 - σ²/σ_prior²``:
    zero while the posterior is the prior, the full estimate once certain, half-way at half the variance."""
    options = AdaptiveOptions(initial_scale_sigma=0.2, initial_lag_sigma=0.35)
    ekf = AdaptiveNeedleEKF(NEEDLE, options)
    ekf.reset(Pose([0.0, 0.0, 0.0]))
    ekf._scale, ekf._lag, ekf._offset = 1.3, 0.4, -0.4  # an estimate far from the prior ...
    at_prior = ekf.estimate  # ... with the prior's covariance: nothing learnt yet
    assert at_prior.scale_weight == 0.0 and at_prior.lag_weight == 0.0
    assert at_prior.applied_curvature_scale == 1.0 and at_prior.applied_torsional_lag == 0.0 and at_prior.applied_roll_offset == 0.0
    u = np.array([0.01, -0.02])
    for one_way in (False, True):  # exactly the plain EKF's command
        assert steer(u, at_prior, KMAX, one_way) == steer(u, PoseEstimate([0.0, 0.0, 0.0]), KMAX, one_way)

    def with_variance(fraction):
        cov = np.zeros((8, 8))
        cov[6, 6], cov[7, 7] = fraction * 0.2**2, fraction * 0.35**2
        return NeedleEstimate([0.0, 0.0, 0.0], state_covariance=cov, curvature_scale=1.3, torsional_lag=0.4, roll_offset=-0.4,
                              needle=NEEDLE, prior_scale=1.0, prior_scale_sigma=0.2, prior_lag=0.0, prior_lag_sigma=0.35)

    certain = with_variance(0.0)
    assert certain.applied_curvature_scale == 1.3 and certain.applied_torsional_lag == 0.4 and certain.applied_roll_offset == -0.4
    assert steer(u, certain, KMAX, False)[1] == pytest.approx(math.hypot(0.01, 0.02) / 1.3, rel=1e-12)
    half = with_variance(0.5)
    assert half.scale_weight == pytest.approx(0.5) and half.applied_curvature_scale == pytest.approx(1.15)
    assert half.applied_torsional_lag == pytest.approx(0.2) and half.applied_roll_offset == pytest.approx(-0.2)
    wider = with_variance(1.5)  # a posterior wider than the prior (process noise) applies nothing
    assert wider.scale_weight == 0.0 and wider.applied_curvature_scale == 1.0
    # the round trip through the backlash holds for the applied lag and offset
    theta = base_rotation_for(0.7, half, False)
    assert backlash(theta, -0.2, 0.2)[0] == pytest.approx(0.7, abs=1e-12)
    # switched off: the raw estimate, whatever the covariance
    raw = AdaptiveNeedleEKF(NEEDLE, AdaptiveOptions(certainty_weighting=False))
    raw.reset(Pose([0.0, 0.0, 0.0]))
    raw._scale = 1.3
    assert raw.estimate.applied_curvature_scale == 1.3 and raw.estimate.scale_weight == 1.0


def test_certainty_weight_grows_as_the_filter_learns(rng):
    """On a bending insertion the weight of the scale rises from 0 towards 1 and never leaves [0, 1]
    (with a slow random walk of the scale: a fast one keeps the posterior wider, and the weight lower)."""
    start = Pose([0.0, 0.0, 0.0])
    plant = NeedlePlant(start, NEEDLE, PlantOptions(model="ideal", curvature_scale=1.2), rng)
    sensor = TipSensor(SensorOptions(noise=1.0), rng)
    ekf = AdaptiveNeedleEKF(NEEDLE, AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), scale_noise=0.01))
    ekf.reset(start)
    weights = []
    for k in range(60):
        command = (0.3 if k % 10 == 0 else 0.0, 1.0, 0.6 * KMAX)
        plant.execute(*command)
        ekf.predict(command)
        weights.append(ekf.update(sensor.measure(plant.pose.position).position).scale_weight)
    weights = np.array(weights)
    assert np.all((weights >= 0.0) & (weights <= 1.0))
    assert weights[0] < 0.05 and weights[30] > weights[10] and weights[-1] > 0.75  # measured over 5 seeds: 0.86


def _bank_run(seed, scale, lag, steps=60, selection="mixture"):
    """Model probabilities of a NeedleModelBank on an ideal plant, with a plain EKF alongside."""
    from needle_opt.estimation import NeedleModelBank
    from needle_opt.estimation import NeedleEKF

    plant_rng, sensor_rng = np.random.default_rng(seed).spawn(2)
    start = Pose([0.0, 0.0, 0.0])
    plant = NeedlePlant(start, NEEDLE, PlantOptions(model="ideal", curvature_scale=scale, torsional_lag=lag), plant_rng)
    sensor = TipSensor(SensorOptions(noise=1.0), sensor_rng)
    # a wide lag prior (the study's default is narrower): these runs are about the bank, not the prior
    options = AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), model_selection=selection, initial_lag_sigma=0.35)
    bank = NeedleModelBank(NEEDLE, options)
    bank.reset(start)
    plain = NeedleEKF(start, options.pose, bank.learning.estimate.state_covariance[:6, :6])
    mu = []
    for k in range(steps):
        command = (2.0 if k % 8 == 0 else 0.0, 1.0, 0.6 * KMAX)
        plant.execute(*command)
        bank.predict(command)
        plain.predict(*command)
        z = sensor.measure(plant.pose.position).position
        estimate = bank.update(z)
        plain.update(z)
        mu.append(estimate.model_weight)
        if selection == "switch":  # the bank's own answer to "which model is the estimate" at each frame
            expected = bank.learning.estimate if bank.engaged else plain.estimate
            np.testing.assert_array_equal(estimate.position, expected.position)
            np.testing.assert_array_equal(estimate.covariance, expected.covariance)
    return bank, plain, np.array(mu)


def test_model_bank_mixture_reduces_to_its_members_and_its_nominal_model_is_the_plain_ekf():
    bank, plain, mu = _bank_run(0, 1.1, 0.2, steps=25)
    # the nominal member is today's filter, bit for bit, on the same commands and frames
    np.testing.assert_array_equal(bank.nominal.estimate.position, plain.estimate.position)
    np.testing.assert_array_equal(bank.nominal.estimate.covariance, plain.estimate.covariance)
    assert np.all((mu > 0.0) & (mu < 1.0)) and bank.model_probability == mu[-1]
    learnt, nominal = bank.learning.estimate, bank.nominal.estimate
    bank.model_probability = 1.0
    one = bank.estimate
    np.testing.assert_allclose(one.position, learnt.position, atol=1e-12)
    np.testing.assert_allclose(one.covariance, learnt.covariance, atol=1e-12)
    assert one.applied_curvature_scale == learnt.applied_curvature_scale
    bank.model_probability = 0.0
    zero = bank.estimate
    np.testing.assert_allclose(zero.position, nominal.position, atol=1e-12)
    np.testing.assert_allclose(zero.covariance, nominal.covariance, atol=1e-12)
    assert zero.applied_curvature_scale == 1.0 and zero.applied_torsional_lag == 0.0  # no correction at all
    bank.model_probability = 0.25
    quarter = bank.estimate
    d = learnt.position - nominal.position
    np.testing.assert_allclose(quarter.position, nominal.position + 0.25 * d, atol=1e-12)
    # moment matching: the spread of the members adds 0.25 * 0.75 * d d^T to the mean covariance
    expected = 0.25 * learnt.covariance[:3, :3] + 0.75 * nominal.covariance[:3, :3] + 0.25 * 0.75 * np.outer(d, d)
    np.testing.assert_allclose(quarter.covariance[:3, :3], expected, atol=1e-12)
    certain = learnt.scale_weight
    assert quarter.applied_curvature_scale == pytest.approx(1.0 + 0.25 * certain * (learnt.curvature_scale - 1.0), abs=1e-12)


def test_model_bank_leans_to_the_learning_model_when_the_needle_is_off_nominal():
    """40 degrees (0.7 rad) of backlash makes the nominal model's predictions worse: its probability falls
    below that on a nominal needle in every seed (measured, steps 20-40 of 4 seeds: learning-model
    probability 0.43-0.49 on the nominal needle, 0.54-0.76 with the backlash)."""
    nominal = np.array([_bank_run(seed, 1.0, 0.0)[2][20:40].mean() for seed in range(4)])
    lagged = np.array([_bank_run(seed, 1.0, 0.7)[2][20:40].mean() for seed in range(4)])
    assert lagged.min() > nominal.max()
    assert lagged.mean() > nominal.mean() + 0.1


def test_model_bank_switch_is_the_nominal_filter_until_the_evidence_engages_the_learning_one():
    """model_selection="switch" (the default): the estimate is the plain EKF's exactly (no needle
    correction) until the CUSUM of the log likelihood ratio passes the threshold, then the learning
    filter's, checked at every frame (in _bank_run). Over 100 mm bending at 0.6 κmax it never engages
    on the nominal needle and engages on one with 1 rad of backlash in most seeds (measured over 6
    seeds: CUSUM at most 0.41 nats on the nominal needle; with the backlash engaged in 4 of 6, after
    21-79 mm). Positions alone say little per frame: the plain EKF's process noise absorbs much of
    a mismatch."""
    engaged = 0
    for seed in range(6):
        bank, plain, weight = _bank_run(seed, 1.0, 0.0, steps=100, selection="switch")
        assert not bank.engaged and np.all(weight == 0.0) and 0.0 <= bank.evidence < bank.options.engage_threshold
        assert bank.estimate.applied_curvature_scale == 1.0 and bank.estimate.applied_torsional_lag == 0.0
        bank, plain, weight = _bank_run(seed, 1.0, 1.0, steps=100, selection="switch")
        assert weight[0] == 0.0 and np.all(np.diff(weight) >= 0.0)  # latched once engaged
        assert set(np.unique(weight)) <= {0.0, 1.0}
        engaged += bank.engaged
    assert engaged >= 3


def test_model_bank_protocol_and_options():
    from needle_opt.estimation import NeedleModelBank

    bank = NeedleModelBank(NEEDLE, AdaptiveOptions(model_selection="mixture"))
    assert isinstance(bank, Estimator)
    with pytest.raises(InvalidInputError, match="reset"):
        bank.predict((0.0, 1.0, 0.0))
    bank.reset(Pose([0.0, 0.0, 0.0]))
    assert bank.estimate.model_weight == 0.5
    assert bank.update(None).model_weight == 0.5  # a missing frame says nothing
    with pytest.raises(InvalidInputError, match="command"):
        bank.predict((0.0, -1.0, 0.0))
    switch = NeedleModelBank(NEEDLE)
    assert switch.options.model_selection == "switch"
    switch.reset(Pose([0.0, 0.0, 0.0]))
    assert switch.estimate.model_weight == 0.0 and not switch.engaged and switch.evidence == 0.0
    for field_name, value in (("switch_probability", 0.7), ("initial_model_probability", 1.5), ("model_bank", 1),
                              ("model_selection", "vote"), ("engage_threshold", 0.0), ("engage_threshold", -1.0)):
        with pytest.raises(OptionsError, match=field_name):
            AdaptiveOptions(**{field_name: value})
