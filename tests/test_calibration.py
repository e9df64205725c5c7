"""Calibration in the tissue: the replay, the fit against known truths and the Cramér–Rao bound,
fusion of records, the needle file, refusals, the calibrated bank and the command line."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from needle_opt import Calibration, calibrate, load_needle
from needle_opt.errors import InvalidInputError, OptionsError
from needle_opt.estimation import NeedleModelBank
from needle_opt.estimation.calibration import LAG_EVIDENCE, SCALE_EVIDENCE, CalibratedModelBank
from needle_opt.loop.calibrate import InsertionRecord, _Problem, _replay, fisher_information, read_records
from needle_opt.estimation.learning import AdaptiveOptions
from needle_opt.loop.plant import NeedlePlant, PlantOptions
from needle_opt.loop.sensor import SensorOptions
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.model.kinematics import Pose
from needle_opt.model.rotations import quat_multiply
from needle_opt.reference_paths import dbs_plan

LAG = math.radians(30.0)


class _Steer:
    """A fixed command sequence (independent of any controller): bends with changing rolls, both ways."""

    name = "fixed"

    def __init__(self):
        self.k = 0

    def reset(self, plan):
        self.k = 0

    def step(self, estimate, inserted):
        from needle_opt.interfaces import Command

        self.k += 1
        theta = 0.4 * math.sin(0.37 * self.k) + (0.9 if self.k % 17 == 0 else 0.0)
        return Command(theta, 1.0, 0.02 + 0.012 * math.sin(0.21 * self.k))


@pytest.fixture(scope="module")
def plan():
    return dbs_plan("A")


def _record(plan, plant, seed, noise=1.0, source="r"):
    config = SimConfig(plant=plant, sensor=SensorOptions(noise=noise))
    trial = simulate(None, plan, _Steer(), config, rng=np.random.default_rng(seed))
    return InsertionRecord.from_trial(trial, plan, config, source=source), trial


def test_replay_is_the_simulated_true_needle_and_the_entry_a_rigid_motion(plan):
    for plant in (PlantOptions(curvature_scale=0.8), PlantOptions(torsional_lag=LAG), PlantOptions(model="ideal", curvature_scale=1.1, torsional_lag=0.2)):
        record, trial = _record(plan, plant, 3)
        problem = _Problem([record], None)
        x = np.zeros(8)
        x[0], x[1] = plant.curvature_scale, plant.torsional_lag
        true = trial.true_poses[:, :3]
        x[2:5] = true[0] - plan.entry.position
        from needle_opt.model.rotations import quat_conjugate, quat_to_rotvec

        x[5:8] = quat_to_rotvec(quat_multiply(quat_conjugate(plan.entry.quaternion), trial.true_poses[0, 3:]))
        # the rigid motion of one replay from the planned entry equals the plant run from the true entry
        np.testing.assert_allclose(problem.positions(0, x), true, atol=1e-9)
        plant_run = NeedlePlant(Pose(true[0], trial.true_poses[0, 3:]), plan.needle, plant, np.random.default_rng(0))
        direct = [true[0]] + [plant_run.execute(*c).position for c in trial.commands]
        np.testing.assert_allclose(direct, true, atol=1e-12)
        assert _replay(record, plant.curvature_scale, plant.torsional_lag).shape == true.shape


def test_near_noise_free_record_gives_back_the_truth(plan):
    plant = PlantOptions(curvature_scale=0.8, torsional_lag=LAG)
    record, _ = _record(plan, plant, 5, noise=0.01)
    c = calibrate(record)
    # 0.01 mm imaging: the scale's sd is ~100x smaller than at 1 mm; the lag trades against the
    # entry roll, whose 0.05 rad (2.9°) prior then bounds it
    assert c.curvature_scale_sigma < 0.01 and c.torsional_lag_sigma < math.radians(4.0)
    assert c.curvature_scale == pytest.approx(plant.curvature_scale, abs=3 * c.curvature_scale_sigma)
    assert c.torsional_lag == pytest.approx(plant.torsional_lag, abs=3 * c.torsional_lag_sigma)
    assert c.residual_rms == pytest.approx(0.01, rel=0.3)
    assert c.records == 1 and c.frames == record.frames and c.converged


@pytest.mark.slow
def test_spread_over_noise_draws_matches_the_laplace_sd_and_the_cramer_rao_bound(plan):
    """Fixed commands, fresh imaging noise: the fitted scale and lag scatter as the reported sd
    says, which is the CRB at the truth (within 1.5x)."""
    record, trial = _record(plan, PlantOptions(curvature_scale=0.9, torsional_lag=LAG), 11)
    entry = Pose(trial.true_poses[0, :3], trial.true_poses[0, 3:])
    bound = np.sqrt(np.diag(np.linalg.inv(fisher_information(record, 0.9, LAG, entry)))[:2])
    rng = np.random.default_rng(0)
    fits = []
    for _ in range(10):
        z = trial.true_poses[:, :3] + rng.standard_normal(trial.true_poses[:, :3].shape)
        fits.append(calibrate(dataclasses.replace(record, measurements=z)))
    scale = np.array([c.curvature_scale for c in fits])
    lag = np.array([c.torsional_lag for c in fits])
    reported = np.median([c.curvature_scale_sigma for c in fits]), np.median([c.torsional_lag_sigma for c in fits])
    for value, sd, crb, truth in ((scale, reported[0], bound[0], 0.9), (lag, reported[1], bound[1], LAG)):
        assert 1 / 1.5 < sd / crb < 1.5
        assert 0.5 < value.std(ddof=1) / crb < 1.6  # 10 draws: the sample sd is within ±45 % at 2 sigma
        assert abs(value.mean() - truth) < 3 * crb / math.sqrt(len(fits))
        assert np.mean(np.abs(value - truth) <= 1.96 * np.array([c.curvature_scale_sigma if value is scale else c.torsional_lag_sigma for c in fits])) >= 8 / 10


@pytest.mark.slow
def test_records_combine_and_a_prior_fuses_like_a_joint_fit(plan):
    plant = PlantOptions(curvature_scale=0.85, torsional_lag=LAG)
    a, _ = _record(plan, plant, 21, source="a")
    b, _ = _record(plan, plant, 22, source="b")
    ca, cb, joint = calibrate(a), calibrate(b), calibrate([a, b])
    fused = calibrate(b, prior=ca)
    assert joint.records == fused.records == 2
    assert joint.curvature_scale_sigma < min(ca.curvature_scale_sigma, cb.curvature_scale_sigma)
    assert joint.curvature_scale_sigma == pytest.approx(math.sqrt(1 / (ca.curvature_scale_sigma**-2 + cb.curvature_scale_sigma**-2)), rel=0.15)
    assert fused.curvature_scale == pytest.approx(joint.curvature_scale, abs=0.3 * joint.curvature_scale_sigma)
    assert fused.torsional_lag == pytest.approx(joint.torsional_lag, abs=0.3 * joint.torsional_lag_sigma)
    assert fused.curvature_scale_sigma == pytest.approx(joint.curvature_scale_sigma, rel=0.1)


def test_records_of_one_needle_planned_with_another_kappa_max_fuse(plan):
    """A plan made with a calibrated needle (kappa_max 0.85 times the nominal one) records the same
    instrument: its record fuses with one of the nominal plan, the scale referred to the first
    record's needle, and either order gives the same needle in the tissue."""
    from needle_opt.plan import Plan

    a, _ = _record(plan, PlantOptions(curvature_scale=0.85), 31, source="a")
    planned = dataclasses.replace(plan.needle, max_curvature=0.85 * plan.needle.max_curvature)
    b_plan = Plan(plan.entry, plan.triplets, planned, plan.target, plan.scene)
    config = SimConfig(sensor=SensorOptions(noise=1.0))  # the plant bends the planned needle's kappa_max: the same needle
    b = InsertionRecord.from_trial(simulate(None, b_plan, _Steer(), config, rng=np.random.default_rng(32)), b_plan, config, source="b")
    ab, ba, ca = calibrate([a, b]), calibrate([b, a]), calibrate(a)
    assert ab.needle == plan.needle and ba.needle == planned and ab.records == ba.records == 2
    assert abs(ab.curvature_scale - 0.85) < 3 * ab.curvature_scale_sigma and ab.curvature_scale_sigma < 0.9 * ca.curvature_scale_sigma
    again = ba.for_needle(plan.needle)
    assert again.curvature_scale == pytest.approx(ab.curvature_scale, abs=0.05 * ab.curvature_scale_sigma)
    assert again.curvature_scale_sigma == pytest.approx(ab.curvature_scale_sigma, rel=0.02)
    assert ba.torsional_lag == pytest.approx(ab.torsional_lag, abs=0.05 * ab.torsional_lag_sigma + 1e-6)


def test_records_of_another_needle_or_scene_are_refused_naming_the_field(plan):
    a, _ = _record(plan, PlantOptions(), 1, source="a")
    other = dataclasses.replace(plan.needle, radius=0.6)
    from needle_opt.plan import Plan

    b = dataclasses.replace(a, plan=Plan(plan.entry, plan.triplets, other, plan.target, plan.scene), source="b")
    with pytest.raises(InvalidInputError, match="needle radius 0.6"):
        calibrate([a, b])
    retargeted = plan.scene.with_target(plan.scene.target + np.array([0.0, 0.5, 0.0]))  # same tissue, another target
    assert Calibration(plan.needle, 0.9, 0.05, scene_digest=plan.scene.anatomy_digest).check_scene(retargeted) is None
    moved = dataclasses.replace(plan.scene, obstacles=plan.scene.obstacles[:-1])  # another anatomy
    c = dataclasses.replace(a, plan=Plan(plan.entry, plan.triplets, plan.needle, plan.target, moved), source="c")
    with pytest.raises(InvalidInputError, match="field 'scene'"):
        calibrate([a, c])
    calibration = Calibration(plan.needle, 0.9, 0.05, scene_digest=moved.anatomy_digest, scene_name="moved")
    with pytest.raises(OptionsError, match="field 'scene'"):
        simulate(None, plan, _Steer(), SimConfig(calibration=calibration), rng=np.random.default_rng(0))
    with pytest.raises(OptionsError, match="radius"):
        calibration.for_needle(other)
    with pytest.raises(OptionsError, match="calibration must be"):
        SimConfig(calibration="needle.toml")
    with pytest.raises(InvalidInputError, match="measurements must have shape"):
        dataclasses.replace(a, measurements=a.measurements[:-1])
    with pytest.raises(InvalidInputError, match="records must"):
        calibrate([])


def test_needle_file_round_trip_and_bad_files(tmp_path, plan):
    c = Calibration(plan.needle, 0.8123456789, 0.0312, 0.51, 0.07, correlation=-0.3, scene_digest=plan.scene.anatomy_digest, scene_name="dbs", records=2, frames=143, residual_rms=0.97)
    c.save(tmp_path / "n.toml")
    again = load_needle(tmp_path / "n.toml")
    assert again == c and Calibration.load(tmp_path / "n.toml") == c
    assert c.calibrated_needle().max_curvature == pytest.approx(0.8123456789 * plan.needle.max_curvature, rel=1e-15)
    rebased = c.for_needle(c.calibrated_needle())
    assert rebased.curvature_scale == pytest.approx(1.0) and rebased.effective_max_curvature == pytest.approx(c.effective_max_curvature)
    text = (tmp_path / "n.toml").read_text()
    (tmp_path / "bad.toml").write_text(text.replace("curvature_scale_sigma", "curvature_scale_sd"))
    with pytest.raises(OptionsError, match="curvature_scale_sd"):
        load_needle(tmp_path / "bad.toml")
    (tmp_path / "bad2.toml").write_text(text.replace("curvature_scale = 0.8123456789", "curvature_scale = -1.0"))
    with pytest.raises(OptionsError, match="curvature_scale"):
        load_needle(tmp_path / "bad2.toml")
    (tmp_path / "plan.toml").write_text(plan.to_toml())
    with pytest.raises(OptionsError, match="not a needle-opt needle file"):
        load_needle(tmp_path / "plan.toml")


def test_calibrated_bank_applies_the_scale_and_the_lag_as_the_plant_does(plan):
    """Noise-free ideal plant with a scale and a lag: the bank's predicted pose (no frames fused) is
    the plant's, and controllers are handed that scale, lag and roll bias."""
    calibration = Calibration(plan.needle, 0.85, 0.0, LAG, 0.0)
    bank = CalibratedModelBank(plan.needle, calibration)
    plant = NeedlePlant(plan.entry, plan.needle, PlantOptions(model="ideal", curvature_scale=0.85, torsional_lag=LAG), np.random.default_rng(0))
    estimate = bank.reset(plan.entry)
    steer = _Steer()
    for _ in range(40):
        command = steer.step(estimate, 0.0)
        true = plant.execute(command.theta, command.length, command.curvature)
        estimate = bank.predict(command)
        assert estimate.torsional_lag == LAG and estimate.applied_torsional_lag == LAG and estimate.applied_curvature_scale == 0.85
        assert estimate.applied_roll_offset == plant._offset  # the plant's own tip-minus-base angle
        np.testing.assert_allclose(estimate.position, true.position, atol=1e-9)
        assert abs(abs(float(np.dot(estimate.quaternion, true.quaternion))) - 1.0) < 1e-12


def test_a_calibration_of_the_nominal_needle_is_the_default_bank_frame_for_frame(plan):
    """Scale 1, no lag and the default priors: the calibrated bank is NeedleModelBank bit for bit."""
    options = AdaptiveOptions()
    calibrated = CalibratedModelBank(plan.needle, Calibration(plan.needle, 1.0, options.initial_scale_sigma, 0.0, options.initial_lag_sigma), options)
    default = NeedleModelBank(plan.needle, options)
    rng = np.random.default_rng(4)
    a, b = calibrated.reset(plan.entry), default.reset(plan.entry)
    for k in range(60):
        z = a.position + rng.standard_normal(3) + (0.3 * k / 60) * np.array([0.0, 1.0, 0.0])  # a drift engages the learning model
        a, b = calibrated.update(z), default.update(z)
        np.testing.assert_array_equal(a.as_vector(), b.as_vector())
        assert (a.applied_curvature_scale, a.applied_torsional_lag, calibrated.engaged) == (b.applied_curvature_scale, b.applied_torsional_lag, default.engaged)
        a, b = calibrated.predict((0.1 * k, 1.0, 0.02)), default.predict((0.1 * k, 1.0, 0.02))


def test_the_loop_moves_off_the_nominal_needle_only_where_the_data_show_it(plan):
    """loop_prior: a lag whose likelihood-ratio evidence is at most the 1 % point is dropped (the
    no-lag fit's scale taken), a scale within the 5 % point of 1 is 1 (the lag conditioned on it);
    a hand-written calibration (no evidence) is taken as it is."""
    base = dict(needle=plan.needle, curvature_scale=0.85, curvature_scale_sigma=0.04, torsional_lag=0.3, torsional_lag_sigma=0.09, correlation=0.2)
    assert Calibration(**dict(base, curvature_scale=0.99)).loop_prior() == (0.99, 0.04, 0.3, 0.09)  # hand-written
    weak = Calibration(**base, lag_evidence=LAG_EVIDENCE - 0.01, curvature_scale_no_lag=0.8, curvature_scale_no_lag_sigma=0.03)
    assert weak.loop_prior() == (0.8, 0.03, 0.0, 0.09)
    strong = dataclasses.replace(weak, lag_evidence=LAG_EVIDENCE + 0.01)  # ((0.85 - 1) / 0.04)^2 = 14 > 3.84: both shown
    assert strong.loop_prior() == (0.85, 0.04, 0.3, 0.09)
    near = dataclasses.replace(strong, curvature_scale=1.0 - 0.04 * math.sqrt(SCALE_EVIDENCE) + 1e-9)  # just inside the 5 % point
    scale, _, lag, _ = near.loop_prior()
    assert scale == 1.0 and lag == pytest.approx(0.3 + 0.2 * 0.09 / 0.04 * (1.0 - near.curvature_scale))  # the lag given scale 1
    assert dataclasses.replace(near, curvature_scale=near.curvature_scale - 2e-9).loop_prior()[0] < 1.0  # just outside
    # the rebased calibration (a plan made with the calibrated needle) keeps its decisions
    # referred to a plan made with the calibrated needle, the decisions stay the calibration's own
    planned = weak.calibrated_needle()
    assert weak.loop_prior(planned)[0] == pytest.approx(0.8 / 0.85, rel=1e-12) and weak.loop_prior(planned)[2] == 0.0
    assert CalibratedModelBank(planned, weak).scale == pytest.approx(0.8 / 0.85, rel=1e-12)


def test_simulate_with_a_calibration_runs_the_calibrated_bank(plan):
    calibration = Calibration(plan.needle, 0.8, 0.04, 0.0, 0.05, scene_digest=plan.scene.anatomy_digest)
    seen = {}

    class Spy:
        name = "spy"

        def reset(self, p):
            pass

        def step(self, estimate, inserted):
            seen.setdefault("estimate", estimate)
            return _Steer().step(estimate, inserted)

    simulate(None, plan, Spy(), SimConfig(calibration=calibration), rng=np.random.default_rng(0))
    assert seen["estimate"].curvature_scale == pytest.approx(0.8, abs=0.01)
    assert seen["estimate"].applied_curvature_scale == seen["estimate"].curvature_scale


@pytest.mark.slow
def test_command_line_records_calibrates_and_runs_from_the_needle_file(tmp_path, capsys):
    from needle_opt.app.cli import main

    assert main(["simulate", "--curvature-scale", "0.8", "--out", str(tmp_path / "rec")]) == 0
    records = read_records(tmp_path / "rec")
    assert len(records) == 1 and records[0].frames >= 60
    assert main(["calibrate", str(tmp_path / "rec"), "--out", str(tmp_path / "needle.toml")]) == 0
    out = capsys.readouterr().out
    c = load_needle(tmp_path / "needle.toml")
    assert f"curvature scale {c.curvature_scale:.3f} ± {c.curvature_scale_sigma:.3f}" in out
    assert abs(c.curvature_scale - 0.8) < 3 * c.curvature_scale_sigma + 0.02
    assert main(["simulate", "--curvature-scale", "0.8", "--needle", str(tmp_path / "needle.toml"), "--plant", "ideal", "--out", str(tmp_path / "run")]) == 0
    assert "with estimator calibrated" in capsys.readouterr().out
    assert main(["simulate", "--needle", str(tmp_path / "needle.toml"), "--estimator", "grid"]) == 2
    assert main(["simulate", "--estimator", "calibrated"]) == 2
    assert main(["plan", "--needle", str(tmp_path / "needle.toml"), "--max-curvature", "1/30"]) == 2
    (tmp_path / "rec" / "trials.csv").write_text("trial,meas_x_mm,meas_y_mm,meas_z_mm\n0,1,2,3\n")
    assert main(["calibrate", str(tmp_path / "rec")]) == 2
    assert "cmd_theta_rad" in capsys.readouterr().err
