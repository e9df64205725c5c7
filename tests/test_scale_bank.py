"""The curvature-scale bank: each member is the plain EKF fed its scaled curvature, the weights are
Bayes' rule on the members' predictive densities (recomputed independently with scipy), the
posterior is calibrated on the matched model (credible sets against Monte Carlo truths), the
moments are the members' mixture, a tip jump is found once, and the Estimator protocol."""

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from needle_opt import InvalidInputError, OptionsError, Pose
from needle_opt.estimation import AdaptiveOptions, NeedleEstimate, NeedleModelBank
from needle_opt.estimation import EKFOptions, NeedleEKF, pose_error
from needle_opt.interfaces import Estimator
from needle_opt.needle import Needle
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.estimation import CurvatureScaleBank
from needle_opt.loop.sensor import SensorOptions, TipSensor

NEEDLE = Needle()
KMAX = NEEDLE.max_curvature
START = Pose([0.0, 0.0, 0.0])


def _command(k: int):
    """A bending insertion at 0.6 κmax whose bevel turns every 8 mm (the scale shows in the bend)."""
    return (2.0 if k % 8 == 0 else 0.0, 1.0, 0.6 * KMAX)


def _steady(k: int):
    """A steady bend at 0.6 κmax with the bevel held: the scale shows in the tip path most."""
    return (0.0, 1.0, 0.6 * KMAX)


def _run(seed: int, scale: float, options: AdaptiveOptions, steps: int = 60, plant_noise: dict | None = None, check=None, commands=_command, start=START):
    plant_rng, sensor_rng = np.random.default_rng(seed).spawn(2)
    plant = NeedlePlant(start, NEEDLE, PlantOptions(model="ideal", curvature_scale=scale, **(plant_noise or {})), plant_rng)
    sensor = TipSensor(SensorOptions(noise=options.pose.measurement_sigma), sensor_rng)
    bank = CurvatureScaleBank(NEEDLE, options)
    bank.reset(START)
    for k in range(steps):
        command = commands(k)
        plant.execute(*command)
        bank.predict(command)
        z = sensor.measure(plant.pose.position).position
        if check is not None:
            check(bank, z, before=True)
        bank.update(z)
        if check is not None:
            check(bank, z, before=False)
    return bank, plant


QUIET = EKFOptions(measurement_sigma=1.0, gate_probability=1.0, jump_window=0)  # nothing gated, no jump test


def test_each_member_is_the_plain_ekf_fed_its_scaled_curvature():
    options = AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), model_selection="grid")
    plant_rng, sensor_rng = np.random.default_rng(0).spawn(2)
    plant = NeedlePlant(START, NEEDLE, PlantOptions(model="ideal", curvature_scale=0.8), plant_rng)
    sensor = TipSensor(SensorOptions(noise=1.0), sensor_rng)
    bank = CurvatureScaleBank(NEEDLE, options)
    bank.reset(START)
    plain = [NeedleEKF(START, options.pose) for _ in bank.scales]
    for k in range(30):
        command = _command(k)
        plant.execute(*command)
        bank.predict(command)
        z = sensor.measure(plant.pose.position).position
        bank.update(z)
        for scale, ekf in zip(bank.scales, plain):
            ekf.predict(command[0], command[1], scale * command[2])
            ekf.update(z)
    for member, ekf in zip(bank.members, plain):
        np.testing.assert_array_equal(member.estimate.position, ekf.estimate.position)
        np.testing.assert_array_equal(member.estimate.covariance, ekf.estimate.covariance)


def test_a_one_scale_grid_is_the_plain_ekf():
    options = AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), model_selection="grid", scale_grid=(1.0,))
    bank, _ = _run(1, 1.1, options, steps=25)
    plain, _ = _run(1, 1.1, AdaptiveOptions(pose=options.pose, model_selection="grid", scale_grid=(0.5, 1.0), initial_scale_sigma=0.0), steps=25)
    assert bank.weights.tolist() == [1.0] and plain.weights.tolist() == [0.0, 1.0]  # a told scale: the prior on one candidate
    for other in (plain.estimate, plain.members[1].estimate):
        np.testing.assert_allclose(bank.estimate.position, other.position, atol=1e-12)
        np.testing.assert_allclose(bank.estimate.covariance, other.covariance, atol=1e-12)
    assert bank.estimate.curvature_scale == 1.0 and bank.scale_sigma == 0.0


def test_the_weights_are_bayes_rule_on_the_members_predictive_densities():
    options = AdaptiveOptions(pose=QUIET, model_selection="grid", switch_probability=0.02)
    state = {}

    def check(bank, z, before):
        if before:  # each member's predictive density of the frame, from its own estimate, by scipy
            state["log_p"] = np.array([
                multivariate_normal(m.estimate.position, m.estimate.covariance[:3, :3] + np.eye(3)).logpdf(z) for m in bank.members
            ])
            state["weights"] = bank.weights.copy()
            return
        eps = options.switch_probability
        expected = ((1 - eps) * state["weights"] + eps * bank.prior) * np.exp(state["log_p"] - state["log_p"].max())
        np.testing.assert_allclose(bank.weights, expected / expected.sum(), rtol=1e-9, atol=1e-15)

    bank, _ = _run(2, 0.8, options, steps=40, check=check)
    prior = np.exp(-0.5 * ((bank.scales - 1.0) / 0.2) ** 2)
    np.testing.assert_allclose(bank.prior, prior / prior.sum(), rtol=1e-12)


def test_the_mixture_moments_are_the_members():
    options = AdaptiveOptions(pose=QUIET, model_selection="grid")
    bank, _ = _run(3, 0.9, options, steps=30)
    members = [m.estimate for m in bank.members]
    for k in (0, 4, 8):
        bank.weights = np.eye(len(bank.scales))[k]
        bank._cached = None
        one = bank.estimate
        np.testing.assert_allclose(one.position, members[k].position, atol=1e-12)
        np.testing.assert_allclose(one.covariance, members[k].covariance, atol=1e-12)
        assert one.curvature_scale == bank.scales[k] and one.curvature_scale_sigma == 0.0
        assert one.applied_curvature_scale == bank.scales[k]  # no shrinkage: the posterior mean already is
        assert one.effective_max_curvature == pytest.approx(bank.scales[k] * KMAX)
    w = np.zeros(len(bank.scales))
    w[3], w[5] = 0.25, 0.75
    bank.weights, bank._cached = w, None
    mixed = bank.estimate
    d = members[3].position - members[5].position
    np.testing.assert_allclose(mixed.position, members[5].position + 0.25 * d, atol=1e-12)
    expected = 0.25 * members[3].covariance[:3, :3] + 0.75 * members[5].covariance[:3, :3] + 0.25 * 0.75 * np.outer(d, d)
    np.testing.assert_allclose(mixed.covariance[:3, :3], expected, atol=1e-9)
    s = 0.25 * bank.scales[3] + 0.75 * bank.scales[5]
    assert mixed.curvature_scale == pytest.approx(s)
    assert mixed.curvature_scale_sigma == pytest.approx(math.sqrt(0.25 * 0.75) * (bank.scales[5] - bank.scales[3]))


def test_the_posterior_finds_the_scale_on_and_off_the_grid():
    """80 mm of a steady bend at 0.6 κmax, 1 mm imaging, ideal arcs: the posterior mean lands near
    the true scale, on the grid (0.8, 1.0, 1.2) and between its points (0.85), narrower than the
    prior (measured over 4 seeds: mean error -0.019 ... +0.050, sigma 0.04-0.18 against the prior's
    0.2). With the bevel turned by 2 rad every 8 mm instead, 100 mm leave the posterior nearly as
    wide as the prior (sigma 0.16-0.17): the pose filters' roll absorbs the bend's size."""
    options = AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), model_selection="grid")
    for scale in (0.8, 0.85, 1.0, 1.2):
        errors, sigmas = [], []
        for seed in range(4):
            bank, _ = _run(10 + seed, scale, options, steps=80, commands=_steady)
            errors.append(bank.scale_mean - scale)
            sigmas.append(bank.scale_sigma)
            assert abs(bank.scale_mean - scale) < 3 * bank.scale_sigma + 0.02, (scale, seed, bank.scale_mean, bank.scale_sigma)
        assert abs(np.mean(errors)) < 0.08, (scale, errors)
        assert np.mean(sigmas) < 0.6 * options.initial_scale_sigma, (scale, sigmas)


@pytest.mark.slow
def test_the_posterior_is_calibrated_on_the_matched_model():
    """Truths drawn from the bank's own prior (the scale over its grid, the entry pose from the
    members' prior), the plant's noise the members' model: a calibrated posterior puts the truth in
    a credible set as often as the set's mass says, and its most probable scale is right as often as
    its probability says. Measured over 80 runs: the 80 % set held the truth in 0.86 of them against
    a mean mass of 0.94 (-3.3 standard errors: the members' Gaussian predictive densities make the
    posterior a little overconfident), the most probable scale was right in 0.69 against a mean
    probability of 0.76."""
    from needle_opt.model.rotations import quat_from_rotvec, quat_multiply

    pose = EKFOptions(measurement_sigma=1.0, roll_noise=0.02, curvature_noise=0.001, position_noise=0.0, rotation_noise=0.0,
                      gate_probability=1.0, jump_window=0)
    options = AdaptiveOptions(pose=pose, model_selection="grid", switch_probability=0.0, scale_grid=(0.8, 0.9, 1.0, 1.1, 1.2))
    runs, inside, mass, hits, confidence = 80, [], [], [], []
    rng = np.random.default_rng(123)
    chol = np.linalg.cholesky(pose.initial_covariance())
    for seed in range(runs):
        k = int(rng.choice(5, p=CurvatureScaleBank(NEEDLE, options).prior))
        dx = chol @ rng.standard_normal(6)
        start = Pose(START.position + dx[:3], quat_multiply(START.quaternion, quat_from_rotvec(dx[3:])))
        bank, _ = _run(200 + seed, float(options.scale_grid[k]), options, steps=50, commands=_steady, start=start,
                       plant_noise={"roll_noise": 0.02, "curvature_noise": 0.001})
        order = np.argsort(bank.weights)[::-1]
        credible = order[: int(np.searchsorted(np.cumsum(bank.weights[order]), 0.8)) + 1]
        inside.append(k in credible)
        mass.append(bank.weights[credible].sum())
        hits.append(order[0] == k)
        confidence.append(bank.weights[order[0]])
    # E[1{truth in C}] = E[P(C)] and E[1{MAP right}] = E[P(MAP)] under a calibrated posterior; the
    # Bernoulli variance of each indicator bounds the standard error of the difference of means
    for indicator, probability in ((inside, mass), (hits, confidence)):
        indicator, probability = np.asarray(indicator, float), np.asarray(probability)
        se = math.sqrt(np.mean(probability * (1 - probability)) / runs)
        assert abs(indicator.mean() - probability.mean()) < 3.5 * se + 0.02, (indicator.mean(), probability.mean(), se)
    assert np.mean(confidence) > 0.4  # the data did say something (the prior's largest weight is 0.30)


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_a_tip_jump_is_found_once_and_the_weights_go_back(seed):
    """A 4 mm shift of the tip at frame 30 on a calibrated needle: the bank reports it once, within
    12 frames (measured: frames 31, 32 and 40 for these seeds; in the slow one the members found it
    at frames 37-40, a few at a time, until the one most probable before the window had), every
    member follows the tip, and the weights are those from before the detector's window."""
    options = AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), model_selection="grid")
    plant_rng, sensor_rng = np.random.default_rng(seed).spawn(2)
    plant = NeedlePlant(START, NEEDLE, PlantOptions(model="ideal"), plant_rng)
    sensor = TipSensor(SensorOptions(noise=1.0), sensor_rng)
    bank = CurvatureScaleBank(NEEDLE, options)
    bank.reset(START)
    before, after, flags, members = [], [], [], []
    for k in range(60):
        command = _command(k)
        plant.execute(*command)
        if k == 30:  # the tissue shifts: the true tip moves 4 mm sideways, unknown to the filters
            plant.pose = Pose(plant.pose.position + np.array([0.0, 4.0, 0.0]), plant.pose.quaternion)
        bank.predict(command)
        before.append(bank.weights.copy())
        estimate = bank.update(sensor.measure(plant.pose.position).position)
        after.append(bank.weights.copy())
        flags.append(bank.last_update.jump)
        members.append([m.last_update.jump for m in bank.members])
    assert sum(flags) == 1 and len(bank.jumps) == 1
    found = flags.index(True)
    assert 30 <= found <= 42
    # the window's frames say nothing about the scale: the weights are those before its first frame
    np.testing.assert_array_equal(after[found], before[found - options.pose.jump_window + 1])
    # every member fused the jump, by its own detector or the bank's recovery, by the reported frame
    assert np.all(np.any(members[30:found + 1], axis=0)), members[found]
    assert np.linalg.norm(estimate.position - plant.pose.position) < 2.0


def test_protocol_options_and_the_simulator_switch():
    from needle_opt.loop.simulate import SimConfig, simulate
    from needle_opt.reference_paths import dbs_plan
    from mpc import LookAheadController

    bank = CurvatureScaleBank(NEEDLE)
    assert isinstance(bank, Estimator) and bank.options.model_selection == "grid"
    with pytest.raises(InvalidInputError, match="reset"):
        bank.predict((0.0, 1.0, 0.0))
    estimate = bank.reset(START)
    assert isinstance(estimate, NeedleEstimate) and estimate.curvature_scale == pytest.approx(1.0)
    learnt, _ = _run(2, 0.8, AdaptiveOptions(pose=QUIET, model_selection="grid"), steps=30)
    before = learnt.weights.copy()
    assert not np.allclose(before, learnt.prior)
    learnt.predict(_command(30))
    learnt.update(None)
    np.testing.assert_array_equal(learnt.weights, before)  # a missing frame says nothing
    with pytest.raises(InvalidInputError, match="command"):
        bank.predict((0.0, -1.0, 0.0))
    with pytest.raises(InvalidInputError, match="measurement"):
        bank.update([1.0, 2.0])
    with pytest.raises(InvalidInputError, match="entry_pose"):
        bank.reset("entry")
    for value in ((), "0.8,1.0", 1.0, np.ones((2, 2)), (1.0, 0.9), (0.0, 1.0), (1.0, math.nan), (1.0, True), tuple(np.linspace(0.5, 1.5, 42)), (1.0, 1.0)):
        with pytest.raises(OptionsError, match="scale_grid"):
            AdaptiveOptions(scale_grid=value)
    assert AdaptiveOptions(scale_grid=[0.9, 1.0]).scale_grid == (0.9, 1.0) == AdaptiveOptions(scale_grid=np.array([0.9, 1.0])).scale_grid
    far = CurvatureScaleBank(NEEDLE, AdaptiveOptions(scale_grid=(5.0, 6.0), initial_scale_sigma=1e-3))
    assert far.prior.tolist() == [1.0, 0.0]  # a prior far off the grid: all on the nearest candidate (no underflow to nothing)
    with pytest.raises(OptionsError, match="model_bank"):
        AdaptiveOptions(model_selection="grid", model_bank=False)
    with pytest.raises(OptionsError, match="CurvatureScaleBank"):
        NeedleModelBank(NEEDLE, AdaptiveOptions(model_selection="grid"))
    with pytest.raises(OptionsError, match="min_scale"):
        AdaptiveOptions(scale_grid=(0.1, 1.0))
    # a command whose largest scaled curvature no needle bends is refused before any member moves
    big = CurvatureScaleBank(NEEDLE, AdaptiveOptions(scale_grid=(0.5, 10.0)))
    big.reset(START)
    with pytest.raises(InvalidInputError, match="curvature 0.2 times the largest candidate scale 10"):
        big.predict((0.0, 5.0, 0.2))
    assert all(np.array_equal(m.estimate.position, START.position) for m in big.members)
    for command in ((True, 1.0, 0.0), "101", (0.0, 1.0, 0.0, 0.0, 0.0), (0.0, 1.0, math.inf)):
        with pytest.raises(InvalidInputError, match="command"):
            bank.predict(command)
    with pytest.raises(OptionsError, match="AdaptiveOptions"):
        CurvatureScaleBank(NEEDLE, EKFOptions())
    # SimConfig(adaptive=True) with model_selection="grid" runs this bank
    plan = dbs_plan("A")
    config = SimConfig(needle_filter=AdaptiveOptions(model_selection="grid"))
    seen = []

    class Spy(CurvatureScaleBank):
        def update(self, measurement):
            seen.append(self.scale_mean)
            return super().update(measurement)

    rng = np.random.default_rng(5)
    default = simulate(None, plan, LookAheadController(lookahead=6.0), config, rng=np.random.default_rng(5))
    spied = simulate(None, plan, LookAheadController(lookahead=6.0), config, rng=rng, estimator=Spy(plan.needle, config.needle_filter_options()))
    assert len(seen) > 10
    np.testing.assert_array_equal(default.true_poses, spied.true_poses)


def test_the_mixture_orientation_and_its_full_covariance():
    options = AdaptiveOptions(pose=QUIET, model_selection="grid")
    bank, _ = _run(3, 0.9, options, steps=30)
    w = np.zeros(len(bank.scales))
    w[1], w[7] = 0.25, 0.75
    bank.weights, bank._cached = w, None
    mixed = bank.estimate
    m1, m7 = bank.members[1].estimate, bank.members[7].estimate
    d = pose_error(m1, m7)
    assert np.linalg.norm(d[3:]) > 1e-2  # the members disagree in orientation
    # the mean is the members' centre (to second order in their spread)
    centre = 0.25 * pose_error(mixed, m1) + 0.75 * pose_error(mixed, m7)
    np.testing.assert_allclose(centre, 0.0, atol=5 * np.linalg.norm(d) ** 2)
    expected = 0.25 * m1.covariance + 0.75 * m7.covariance + 0.25 * 0.75 * np.outer(d, d)
    np.testing.assert_allclose(mixed.covariance, expected, atol=0.01 * np.linalg.norm(d) ** 2 + 1e-12)
    bank.members[7]._q = -bank.members[7]._q  # q and -q are one rotation
    bank._cached = None
    np.testing.assert_allclose(pose_error(mixed, bank.estimate), 0.0, atol=1e-12)


def test_predict_returns_the_predicted_mixture_and_reset_starts_afresh():
    options = AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), model_selection="grid")
    bank, _ = _run(3, 0.9, options, steps=10)
    predicted = bank.predict((0.0, 2.0, 0.6 * KMAX))
    np.testing.assert_allclose(predicted.position, sum(w * m.estimate.position for w, m in zip(bank.weights, bank.members)), atol=1e-12)
    # a bank used for an insertion (with a jump) and reset gives what a fresh one gives
    used, plant = _run(7, 1.0, options, steps=36)
    fresh = CurvatureScaleBank(NEEDLE, options)
    for reused in (used, fresh):
        estimates = []
        plant_rng, sensor_rng = np.random.default_rng(8).spawn(2)
        truth = NeedlePlant(START, NEEDLE, PlantOptions(model="ideal", curvature_scale=0.8), plant_rng)
        sensor = TipSensor(SensorOptions(noise=1.0), sensor_rng)
        reused.reset(START)
        for k in range(30):
            truth.execute(*_command(k))
            reused.predict(_command(k))
            estimates.append((reused.update(sensor.measure(truth.pose.position).position).position, reused.weights.copy()))
        if reused is used:
            first = estimates
    for (p, w), (q, v) in zip(first, estimates):
        np.testing.assert_array_equal(p, q)
        np.testing.assert_array_equal(w, v)


def test_a_frame_some_members_gate_out_counts_against_them():
    """A frame the far members reject as an outlier but the near ones accept is evidence against the
    far ones: reweighed, it puts the posterior mean of a 0.6 needle within 0.011 of it (3 seeds,
    0.5 mm imaging of a 0.9 κmax bend, 156 such frames in 240; when such frames were dropped, the
    review measured 0.67-0.71). A frame every member rejects says nothing."""
    pose = EKFOptions(measurement_sigma=0.5, jump_window=0)  # the default gate, no jump test
    options = AdaptiveOptions(pose=pose, model_selection="grid")
    skipped, errors = 0, []
    for seed in range(3):
        def check(bank, z, before, seed=seed):
            nonlocal skipped
            if before:
                check.weights = bank.weights.copy()
            elif any(m.last_update.accepted for m in bank.members) and not all(m.last_update.accepted for m in bank.members):
                skipped += 1
                assert not np.array_equal(bank.weights, check.weights)  # reweighed
        bank, _ = _run(30 + seed, 0.6, options, steps=80, commands=lambda k: (0.0, 1.0, 0.9 * KMAX), check=check)
        errors.append(bank.scale_mean - 0.6)
    assert skipped > 10  # the far members gated frames out
    assert max(abs(e) for e in errors) < 0.06, errors
    # an outlier every member rejects leaves the weights alone
    bank, plant = _run(40, 1.0, options, steps=20)
    weights = bank.weights.copy()
    bank.predict(_command(20))
    bank.update(plant.pose.position + np.array([0.0, 40.0, 0.0]))
    assert not any(m.last_update.accepted for m in bank.members)
    np.testing.assert_array_equal(bank.weights, weights)


def test_a_jump_only_low_weight_members_find_is_not_the_tips():
    """On a 0.7 needle (steady bend) the members at 1.0-1.4 drift off the data and their own
    detectors fire (measured over 4 seeds: 1-2 times each); the bank reports no jump for them, and
    its posterior mean ends at 0.69-0.73."""
    options = AdaptiveOptions(pose=EKFOptions(measurement_sigma=1.0), model_selection="grid")
    fired, reported = 0, 0
    for seed in range(4):
        bank, _ = _run(50 + seed, 0.7, options, steps=70, commands=_steady)
        fired += sum(len(m.jumps) for m in bank.members[-4:])
        reported += len(bank.jumps)
        assert abs(bank.scale_mean - 0.7) < 0.06
    assert fired >= 8 and reported == 0, (fired, reported)
