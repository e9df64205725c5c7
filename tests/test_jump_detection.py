"""The filters' jump detector (``EKFOptions.jump_window``, :mod:`needle_opt.estimation.jump_detection`):
its false-alarm bound on a consistent filter, detection and recovery after a displacement of the
tip (also one beyond the outlier gate), blindness to a single outlier, and that a needle model
bank does not read a jump as a change of the needle."""

import math
from dataclasses import replace

import numpy as np
import pytest

from needle_opt import OptionsError, Pose
from needle_opt.estimation import AdaptiveNeedleEKF, AdaptiveOptions, NeedleModelBank
from needle_opt.estimation import EKFOptions, NeedleEKF
from needle_opt.interfaces import Command
from needle_opt.model.kinematics import _move_scalar
from needle_opt.needle import Needle
from needle_opt.model.rotations import quat_from_rotvec, quat_multiply, quat_normalize

ENTRY = Pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])
KAPPA = 0.02  # 1/mm: half of the default needle's κmax, a steady bend


def _commands(n, rng, kappa=KAPPA):
    """Steps of 1 mm at ``kappa``, with a small random bevel rotation at each."""
    return [Command(float(rng.normal(0.0, 0.2)), 1.0, kappa) for _ in range(n)]


def _truth(commands, options, rng, jump_at=None, jump=None):
    """True poses after each command, the process noise drawn from the filter's own model (so a
    filter with ``options`` is consistent on them), with an optional jump of the tip
    (``jump``: world displacement (3,) mm) after command ``jump_at``."""
    poses, pose = [], ENTRY
    for i, (theta, length, kappa, _) in enumerate(commands):
        theta = theta + rng.normal(0.0, options.roll_noise * math.sqrt(length))
        kappa = kappa + rng.normal(0.0, options.curvature_noise * math.sqrt(length))
        p, q = _move_scalar(pose.position, pose.quaternion, theta, length, kappa)
        p = p + rng.normal(0.0, options.position_noise * math.sqrt(length), 3)
        q = quat_normalize(quat_multiply(q, quat_from_rotvec(rng.normal(0.0, options.rotation_noise * math.sqrt(length), 3))))
        if jump_at is not None and i == jump_at:
            p = p + np.asarray(jump, dtype=float)
        pose = Pose(p, q)
        poses.append(pose)
    return poses


def _run(estimator, commands, poses, rng, sigma=1.0, outliers=()):
    """Feed ``estimator`` the commands and noisy frames; position errors (mm) after each frame."""
    errors = []
    estimator.update(ENTRY.position + rng.normal(0.0, sigma, 3))
    for i, (command, truth) in enumerate(zip(commands, poses)):
        estimator.predict(command)
        z = truth.position + rng.normal(0.0, sigma, 3)
        if i in outliers:
            z = truth.position + np.array([0.0, 0.0, 25.0])
        estimate = estimator.update(z)
        errors.append(float(np.linalg.norm(estimate.position - truth.position)))
    return np.array(errors)


def _entry_spread(rng, options):
    """A true entry pose drawn from the filter's prior (so the filter starts consistent)."""
    dp = rng.normal(0.0, options.initial_position_sigma, 3)
    dphi = rng.normal(0.0, 1.0, 3) * [options.initial_roll_sigma, options.initial_heading_sigma, options.initial_heading_sigma]
    return Pose(ENTRY.position + dp, quat_normalize(quat_multiply(ENTRY.quaternion, quat_from_rotvec(dphi))))


def test_false_alarms_stay_below_the_stated_probability_on_a_consistent_filter():
    """At p = 0.02 per frame, 61 frames × 60 insertions give ~3 500 tested frames: the count of
    detections must stay below p × frames (the bound is one-sided; the leave-one-out minimum and
    Bonferroni make it loose) and, at the default 1e-3, no detection at all."""
    options = EKFOptions(jump_probability=0.02)
    tests = alarms = default_alarms = 0
    for seed in range(60):
        rng = np.random.default_rng(seed)
        commands = _commands(60, rng)
        start = _entry_spread(rng, options)
        poses = _truth(commands, options, rng)
        shifted = [Pose(p.position + start.position, quat_multiply(start.quaternion, p.quaternion)) for p in poses]
        for opts, counter in ((options, "alarms"), (EKFOptions(), "default")):
            ekf = NeedleEKF(ENTRY, opts)
            _run(ekf, commands, shifted, np.random.default_rng(1000 + seed))
            if counter == "alarms":
                alarms += len(ekf.jumps)
                tests += 61 - 2  # frames tested: from the third on
            else:
                default_alarms += len(ekf.jumps)
    assert tests > 3000
    assert alarms <= 0.02 * tests, (alarms, tests)
    assert default_alarms == 0


@pytest.mark.parametrize("size, found_at_least", [(3.0, 6), (6.0, 10), (12.0, 10)])  # 12 mm: far beyond the gate
def test_a_jump_of_the_tip_is_found_and_the_estimate_recovers(size, found_at_least):
    """10 insertions with a jump after 30 mm: found (once) within 8 frames in at least ``found``
    (a 3 mm jump is 3 σ of one frame, and the open-loop prediction's uncertainty grows quickly), its
    onset and size right, and the position error over the 10 frames after the detection less
    than 0.6 of the blind filter's (which, beyond the gate, rejects every frame until its own
    covariance has grown to the jump)."""
    options = EKFOptions()
    found_in_time, ratios = 0, []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        commands = _commands(60, rng)
        jump = rng.normal(0.0, 1.0, 3)
        jump *= size / np.linalg.norm(jump)
        poses = _truth(commands, options, np.random.default_rng(100 + seed), jump_at=29, jump=jump)
        detecting = NeedleEKF(ENTRY, options)
        blind = NeedleEKF(ENTRY, replace(options, jump_window=0))
        err = _run(detecting, commands, poses, np.random.default_rng(200 + seed))
        err_blind = _run(blind, commands, poses, np.random.default_rng(200 + seed))
        if len(detecting.jumps) != 1:
            continue
        found = detecting.jumps[0]
        if not 30 <= found.frame <= 38:  # frames from the entry frame (0); the jump is in frame 30
            continue
        found_in_time += 1
        assert 27 <= found.onset <= found.frame - 1
        assert float(np.linalg.norm(found.displacement - jump)) < 2.5  # mean of >= 2 frames, σ = 1 mm
        after = slice(found.frame, found.frame + 10)
        ratios.append(err[after].mean() / err_blind[after].mean())
    assert found_in_time >= found_at_least
    assert np.mean(ratios) < 0.6


def test_one_outlier_frame_is_not_a_jump():
    rng = np.random.default_rng(8)
    commands = _commands(50, rng)
    options = EKFOptions()
    poses = _truth(commands, options, np.random.default_rng(9))
    ekf = NeedleEKF(ENTRY, options)
    _run(ekf, commands, poses, np.random.default_rng(10), outliers=(20,))
    assert ekf.jumps == []


def test_an_outlier_just_after_a_jump_does_not_steer_the_recovery():
    """The frame the test left out as an outlier must be left out of the onset and size too: with
    a 25 mm outlier in the frame after a 6 mm jump, the re-opened covariance once took the
    outlier's size, the replay fused it and the estimate sat ~24 mm off for three frames until a
    second (spurious) "jump" back was found. Now: one jump, of the right size, and the error
    stays below 4 mm (4 σ of one frame) after it is found."""
    options = EKFOptions()
    jump = np.array([0.0, 6.0, 0.0])
    for seed in range(6):
        rng = np.random.default_rng(seed)
        commands = _commands(60, rng)
        poses = _truth(commands, options, rng, jump_at=30, jump=jump)
        ekf = NeedleEKF(ENTRY, options)
        err = _run(ekf, commands, poses, rng, outliers=(31,))  # the jump is in frame 31, the outlier in 32
        assert len(ekf.jumps) == 1, (seed, ekf.jumps)
        found = ekf.jumps[0]
        assert float(np.linalg.norm(found.displacement - jump)) < 2.5, (seed, found)
        assert err[found.frame - 1 : found.frame + 10].max() < 4.0, (seed, err[28:45])


def test_a_filter_copied_mid_insertion_finds_the_same_jumps():
    """A deep copy and a pickled copy (the experiment runner may pickle) taken just before a jump
    continue exactly like the original, and their detections compare equal by value (a dataclass
    with array fields used to raise "truth value of an array is ambiguous" on ``==``)."""
    import copy
    import pickle

    rng = np.random.default_rng(3)
    commands = _commands(60, rng)
    poses = _truth(commands, EKFOptions(), rng, jump_at=30, jump=[0.0, 6.0, 0.0])
    frames = [pose.position + rng.normal(0.0, 1.0, 3) for pose in poses]
    ekf = NeedleEKF(ENTRY, EKFOptions())
    ekf.update(ENTRY.position)
    for command, z in zip(commands[:29], frames[:29]):
        ekf.predict(command)
        ekf.update(z)
    copies = [copy.deepcopy(ekf), pickle.loads(pickle.dumps(ekf))]
    for f in [ekf, *copies]:
        for command, z in zip(commands[29:], frames[29:]):
            f.predict(command)
            f.update(z)
    assert len(ekf.jumps) == 1
    for f in copies:
        np.testing.assert_array_equal(f.estimate.position, ekf.estimate.position)
        np.testing.assert_array_equal(f.covariance, ekf.covariance)
        assert f.jumps == ekf.jumps
    moved = replace(ekf.jumps[0], displacement=ekf.jumps[0].displacement + 1e-9)
    assert moved != ekf.jumps[0]


def test_the_model_bank_lists_the_jumps_it_reported():
    """The simulator's default estimator answers ``jumps`` like the single filters: one entry per
    frame at which it reported a jump (the member's detection that found it), none after a reset."""
    rng = np.random.default_rng(4)
    commands = _commands(60, rng)
    poses = _truth(commands, EKFOptions(), rng, jump_at=30, jump=[0.0, 6.0, 0.0])
    bank = NeedleModelBank(Needle(), AdaptiveOptions())
    bank.reset(ENTRY)
    reported = []
    bank.update(ENTRY.position)
    for command, truth in zip(commands, poses):
        bank.predict(command)
        bank.update(truth.position + rng.normal(0.0, 1.0, 3))
        reported += [bank.jumps[-1].frame] if bank.last_update.jump else []
    assert len(reported) == 1 and [jump.frame for jump in bank.jumps] == reported
    assert bank.jumps[0] in bank.nominal.jumps + bank.learning.jumps
    bank.reset(ENTRY)
    assert bank.jumps == []


def test_without_a_detection_the_detector_changes_nothing():
    """The detector's shadows must not touch the filter: same estimates and covariances as with
    the detector off, bit for bit, on an insertion where it finds nothing."""
    rng = np.random.default_rng(11)
    commands = _commands(40, rng)
    options = EKFOptions()
    poses = _truth(commands, options, np.random.default_rng(12))
    on, off = NeedleEKF(ENTRY, options), NeedleEKF(ENTRY, replace(options, jump_window=0))
    learn_on = AdaptiveNeedleEKF(Needle(), AdaptiveOptions(pose=options))
    learn_off = AdaptiveNeedleEKF(Needle(), AdaptiveOptions(pose=replace(options, jump_window=0)))
    learn_on.reset(ENTRY)
    learn_off.reset(ENTRY)
    for a, b in ((on, off), (learn_on, learn_off)):
        _run(a, commands, poses, np.random.default_rng(13))
        _run(b, commands, poses, np.random.default_rng(13))
        assert a.jumps == []
        np.testing.assert_array_equal(a.estimate.position, b.estimate.position)
        np.testing.assert_array_equal(a.estimate.quaternion, b.estimate.quaternion)
        np.testing.assert_array_equal(a.covariance, b.covariance)


def test_the_learning_filter_recovers_its_pose():
    rng = np.random.default_rng(14)
    commands = _commands(60, rng)
    options = AdaptiveOptions()
    poses = _truth(commands, options.pose, np.random.default_rng(15), jump_at=29, jump=[0.0, 0.0, 4.0])
    learning = AdaptiveNeedleEKF(Needle(), options)
    learning.reset(ENTRY)
    blind = AdaptiveNeedleEKF(Needle(), replace(options, pose=replace(options.pose, jump_window=0)))
    blind.reset(ENTRY)
    err = _run(learning, commands, poses, np.random.default_rng(16))
    err_blind = _run(blind, commands, poses, np.random.default_rng(16))
    assert len(learning.jumps) == 1
    after = slice(learning.jumps[0].frame, learning.jumps[0].frame + 10)
    assert err[after].mean() < 0.7 * err_blind[after].mean()


def test_a_jump_does_not_engage_the_model_bank():
    """The nominal needle, a 4 mm jump after 30 mm, 12 insertions: without the detector the bank
    reads the jump as a needle change and engages its learning model in most of them (7 of 12
    when written); with it the weights go back to before the jump's window and it engages in at
    most one."""
    options = AdaptiveOptions()
    engaged = {8: 0, 0: 0}
    for seed in range(12):
        rng = np.random.default_rng(seed)
        commands = _commands(60, rng)
        jump = rng.normal(0.0, 1.0, 3)
        jump *= 4.0 / np.linalg.norm(jump)
        poses = _truth(commands, options.pose, np.random.default_rng(100 + seed), jump_at=29, jump=jump)
        for window in engaged:
            bank = NeedleModelBank(Needle(), replace(options, pose=replace(options.pose, jump_window=window)))
            bank.reset(ENTRY)
            _run(bank, commands, poses, np.random.default_rng(200 + seed))
            engaged[window] += bank.engaged
    assert engaged[8] <= 1 and engaged[0] >= 5, engaged


@pytest.mark.parametrize(
    "field, value",
    [("jump_window", 2), ("jump_window", -1), ("jump_window", 1.5), ("jump_window", True), ("jump_window", 101),
     ("jump_probability", 0.0), ("jump_probability", 0.6), ("jump_probability", math.nan), ("jump_rotation_sigma", -0.1)],
)
def test_bad_jump_options_name_the_field(field, value):
    with pytest.raises(OptionsError, match=field):
        EKFOptions(**{field: value})


def test_the_simulator_counts_the_jumps_its_filter_found():
    """A 6 mm tissue shift of the true tip at 20 mm on a straight insertion (σ = 1 mm imaging):
    the loop's filter finds it (``jumps_detected``) and ends on the displaced tip; the same
    insertion without the shift finds none."""
    from needle_opt.loop.plant import PlantOptions
    from needle_opt.loop.simulate import SimConfig, simulate
    from tests.test_shift import STRAIGHT, Straight, _scene

    found = []
    for shift in ((0.0, 6.0, 0.0, 0.0, 0.0, 0.0), None):
        plant = PlantOptions(model="ideal") if shift is None else PlantOptions(model="ideal", shift_depth=20.0, shift=shift)
        for adaptive in (False, True):
            trial = simulate(_scene(), STRAIGHT, Straight(), SimConfig(plant=plant, adaptive=adaptive), rng=np.random.default_rng(3))
            found.append(trial.metrics.jumps_detected)
            if shift is not None:
                assert float(np.linalg.norm(trial.estimated_poses[-1, :3] - trial.true_poses[-1, :3])) < 1.0
    assert found[0] >= 1 and found[1] >= 1 and found[2:] == [0, 0], found


def test_a_found_jump_lets_the_replanning_session_replan_at_once():
    """After the filter reports a jump, the plan in use was made from a stale estimate: the next
    step may replan within the cooldown, and a best-effort plan gets its reach test back."""
    from needle_opt.interfaces import ReplanResult
    from needle_opt.reference_paths import dbs_plan
    from needle_opt.loop.replanning import ReplanPolicy, ReplanSession

    class Counting:
        calls = 0

        def replan(self, estimate, remaining_length, plan, rng):
            Counting.calls += 1
            return ReplanResult(False, "no plan (test)", None, 0.0)

    plan = dbs_plan("A")
    off = Pose(plan.entry.position + 30.0 * plan.entry.rotation_matrix[:, 1], plan.entry.quaternion)  # far beside the plan
    session = ReplanSession(Counting(), ReplanPolicy(cooldown=4.0), plan, np.random.default_rng(0))
    session.step(off, 0.0, 100.0)
    session.step(off, 1.0, 100.0)  # within the cooldown: no call
    assert Counting.calls == 1
    session.best_effort = True
    session.tip_jumped()
    assert not session.best_effort
    session.step(off, 1.5, 100.0)
    assert Counting.calls == 2


def test_a_run_with_one_frame_left_out_by_the_data_meets_a_stricter_threshold():
    """The frame left out as an outlier is chosen by the data (one of the run's n frames), so that
    run's T must pass χ²₃(1 − p/(k n)), not χ²₃(1 − p/k): a T between the two is no jump."""
    from scipy.stats import chi2

    from needle_opt.estimation.jump_detection import JumpDetector

    class Still:  # a filter that is never replayed here: its state is a placeholder
        def _save_state(self):
            return None

    k = 6  # runs of 3..8 frames tested per frame
    for found in (False, True):
        detector = JumpDetector(Still(), window=8, probability=1e-3, rotation_sigma=0.1, measurement_sigma=1.0)
        assert detector.threshold == pytest.approx(chi2.ppf(1.0 - 1e-3 / k, 3))
        assert detector._one_out[5] == pytest.approx(chi2.ppf(1.0 - 1e-3 / (k * 5), 3))
        target = detector._one_out[5] + 1.0 if found else 0.5 * (detector.threshold + detector._one_out[5])
        size = math.sqrt(target / 4.0)  # four agreeing frames, P = 0: T = |mean|² / (R / 4)
        residuals = [np.array([size, 0.0, 0.0])] * 4 + [np.array([30.0, 0.0, 0.0])]
        statistic, outlier = detector._statistic(np.array(residuals), np.zeros((5, 3, 3)))
        assert outlier == 4 and statistic == pytest.approx(target) and statistic > detector.threshold
        recovered = []
        detector.recover = lambda onset, displacement, spread, skip=None: recovered.append((onset, skip)) or "recovered"
        # the same five frames through the hooks (predicted at the origin, zero covariance): the
        # shorter runs before the last frame stay below the threshold
        for z in residuals[:-1]:
            detector.before_update(z, np.zeros(3), np.zeros((6, 6)))
            assert detector.after_update("as fused", None) == "as fused"
        detector.before_update(residuals[-1], np.zeros(3), np.zeros((6, 6)))
        assert detector.after_update("as fused", None) == ("recovered" if found else "as fused")
        assert bool(recovered) is found
        if found:
            assert recovered == [(0, 4)]  # the outlier frame is left out of the replay too
