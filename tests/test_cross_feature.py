"""Where features meet: a fixed start survives smoothing, the control reserve is a planning setting
(controllers, the simulator and calibration records take a plan of the same instrument planned with
another reserve), and only a verified plan is signed."""

from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

import mpc
from needle_opt import calibrate
from needle_opt.app.cli import main
from needle_opt.errors import OptionsError, PathError
from needle_opt.loop.calibrate import InsertionRecord
from needle_opt.loop.simulate import SimConfig, simulate
from needle_opt.plan import Plan, load_plan, sign_plan_file
from needle_opt.reference_paths import dbs_plan


def _reserve(plan: Plan, reserve: float) -> Plan:
    return dataclasses.replace(plan, needle=dataclasses.replace(plan.needle, control_reserve=reserve))


def test_plan_from_a_fixed_start_keeps_its_start_through_smoothing(tmp_path, capsys):
    out = tmp_path / "p.toml"
    assert main(["plan", "--start", "0,0,0", "--heading", "1,0,0", "--time-limit", "5", "--out", str(out)]) == 0
    assert "smoothed in" in capsys.readouterr().out
    plan = load_plan(out)
    np.testing.assert_allclose(plan.entry.position, [0.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(plan.entry.tangent, [1.0, 0.0, 0.0], atol=1e-9)
    assert plan.end_error < 1e-3
    # the same plan re-smoothed by the smooth command keeps it with --fixed-start
    again = tmp_path / "s.toml"
    assert main(["smooth", str(out), "--fixed-start", "--out", str(again)]) == 0
    np.testing.assert_allclose(load_plan(again).entry.position, [0.0, 0.0, 0.0], atol=1e-9)


def test_a_start_outside_the_entry_zone_is_said_and_odds_refused(tmp_path, capsys):
    # the caudate head of the DBS scene is a ball of 4.5 mm at (30, 1.8, -1.2): start 8 mm before it, aimed past it
    start = ["--start", "15,8,0", "--heading", "1,0,0", "--no-smooth", "--time-limit", "5"]
    assert main(["plan", *start, "--odds", "3", "--out", str(tmp_path / "q.toml")]) == 2
    assert "outside the entry zone" in capsys.readouterr().err and not (tmp_path / "q.toml").exists()
    code = main(["plan", *start, "--out", str(tmp_path / "p.toml")])
    out = capsys.readouterr().out
    assert code in (0, 3)
    if code == 0:
        assert "continues an insertion from the tip" in out


def test_controllers_and_the_simulator_take_a_plan_planned_with_another_reserve():
    plan = _reserve(dbs_plan("A"), 0.0)
    for controller in (mpc.LookAheadController(needle=dbs_plan("A").needle), mpc.RecedingHorizonController(needle=dbs_plan("A").needle)):
        trial = simulate(None, plan, controller, SimConfig(estimator="ekf"), rng=np.random.default_rng(1))
        assert trial.metrics.reached
    other = dataclasses.replace(dbs_plan("A").needle, radius=0.6)
    with pytest.raises(OptionsError, match="radius"):
        simulate(None, plan, mpc.LookAheadController(needle=other), SimConfig(), rng=np.random.default_rng(1))


def test_calibration_records_of_one_instrument_combine_whatever_the_reserve():
    from tests.test_calibration import _Steer

    records = []
    for k, reserve in enumerate((0.25, 0.0)):
        plan = _reserve(dbs_plan("A"), reserve)
        config = SimConfig()
        trial = simulate(None, plan, _Steer(), config, rng=np.random.default_rng(k))
        records.append(InsertionRecord.from_trial(trial, plan, config, source=f"r{k}"))
    calibration = calibrate(records)
    assert calibration.records == 2 and abs(calibration.curvature_scale - 1.0) < 4 * calibration.curvature_scale_sigma + 0.02


def test_sign_verifies_the_plan_first(tmp_path, capsys):
    file = tmp_path / "a.toml"
    dbs_plan("A").save(file)
    assert main(["sign", str(file)]) == 0
    assert "verified" in capsys.readouterr().out
    text = file.read_text()

    def scale(name, f, t):
        return re.sub(rf"(?m)^({name} = \[)(.*)\]$", lambda m: m.group(1) + ", ".join(repr(f(float(v))) for v in m.group(2).split(",")) + "]", t)

    bent = scale("duty_cycle", lambda v: 1.0 - (1.0 - v) * 2.2, scale("curvature_per_mm", lambda v: v * 2.2, text))  # consistent, but no longer the plan
    file.write_text(bent)
    with pytest.raises(PathError, match="fails verification.*from the target"):
        sign_plan_file(file)
    assert file.read_text() == bent  # left as it was
    assert main(["sign", str(file)]) == 2
    assert "was not signed" in capsys.readouterr().err


def test_plan_with_a_needle_file_keeps_the_reserve_asked_for_and_checks_the_tissue(tmp_path, capsys):
    from needle_opt import Calibration

    plan = dbs_plan("A")
    needle_file = tmp_path / "needle.toml"
    Calibration(plan.needle, 0.9, 0.03, 0.0, 0.05, scene_digest=plan.scene.anatomy_digest, scene_name="dbs").save(needle_file)
    out = tmp_path / "p.toml"
    assert main(["plan", "--needle", str(needle_file), "--control-reserve", "0.1", "--no-smooth", "--out", str(out)]) == 0
    made = load_plan(out)
    assert made.needle.control_reserve == 0.1 and made.needle.max_curvature == pytest.approx(0.9 * plan.needle.max_curvature, rel=1e-12)
    other = tmp_path / "other.toml"
    other.write_text(_liver_scene())
    capsys.readouterr()
    assert main(["plan", "--needle", str(needle_file), "--scene", str(other), "--out", str(tmp_path / "q.toml")]) == 2
    assert "field 'scene' differs" in capsys.readouterr().err and not (tmp_path / "q.toml").exists()


def _liver_scene() -> str:
    return """name = "liver"
target = [90.0, 3.0, -2.0]

[workspace]
lower = [-10.0, -40.0, -40.0]
upper = [110.0, 40.0, 40.0]

[entry_zone]
type = "sphere"
center = [0.0, 0.0, 0.0]
radius = 5.0

[[obstacles]]
name = "hepatic vein"
type = "cylinder"
start = [45.0, -30.0, 0.0]
end = [45.0, 30.0, 0.0]
radius = 5.0
"""
