"""The command line explains itself: each friction a new user hit has a test here."""

from __future__ import annotations

import csv
import re
from types import SimpleNamespace

import pytest

from needle_opt.app.cli import _summary_table, main, outcome
from needle_opt.app.units import missing_units
from needle_opt.loop.simulate import REACHED_DEPTH, TrialMetrics

INTERNAL = re.compile(r"\b_[a-z]\w*|Traceback|Namespace\(")


def _one_line(err: str) -> str:
    assert err.count("\n") == 1, err
    assert not INTERNAL.search(err), err
    return err


def test_max_curvature_accepts_the_fraction_its_help_shows(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["plan", "--help"])
    assert "1/25" in capsys.readouterr().out
    out = tmp_path / "p.toml"
    assert main(["plan", "--max-curvature", "1/30", "--seed", "1", "--out", str(out)]) == 0
    from needle_opt import load_plan

    assert load_plan(out).needle.max_curvature == 1 / 30


@pytest.mark.parametrize("value", ["1/0", "abc", "-1/25", "nan"])
def test_a_bad_curvature_is_one_line_naming_the_option_not_a_function(value, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["plan", f"--max-curvature={value}"])
    assert exc.value.code == 2
    err = _one_line(capsys.readouterr().err)
    assert "--max-curvature" in err and value in err


@pytest.mark.parametrize(
    "name, options",
    [("table1", ["--trials", "--sweep-trials", "--workers", "--scheduler", "--out"]), ("controllers", ["--trials", "--targets", "--faults"]), ("smoothing", ["--no-ablation", "--seed"]), ("table2", ["--trials", "--workers"])],
)
def test_study_help_lists_the_studys_own_options(name, options, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["study", name, "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert f"needle-opt study {name}" in text
    for option in options:
        assert option in text


def test_study_list_says_where_the_options_are(capsys):
    with pytest.raises(SystemExit):
        main(["study", "--help"])
    text = capsys.readouterr().out
    assert "needle-opt study NAME --help" in " ".join(text.split()) and "table1" in text


def test_trials_scales_every_part_of_a_study():
    from studies.table1_planner import parse_args

    assert parse_args(["--trials", "2"]).sweep_trials == 2  # the sweep took 20 per cell before
    assert parse_args(["--trials", "2", "--sweep-trials", "5"]).sweep_trials == 5


def test_condition_names_need_no_shell_quoting(capsys):
    from studies.compare_controllers import FAULTS

    assert all(re.fullmatch(r"[A-Za-z0-9.+%=-]+", name) for name in FAULTS), FAULTS
    assert "lag-30deg" in FAULTS
    assert main(["study", "controllers", "--faults", "lag 45deg", "--out", "unused"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(errors) == 1 and "'lag 45deg'" in errors[0] and "lag-30deg" in errors[0]  # one line listing the names


def test_a_fault_has_one_name_and_the_former_spelling_still_runs(capsys):
    from studies.compare_controllers import ADAPTIVE_FAULTS, FAULTS, resolve_faults
    from studies.adaptive_convergence import CONDITIONS

    assert "lag-30deg" in FAULTS and "lag-30deg" in ADAPTIVE_FAULTS
    assert not [name for name in (*FAULTS, *ADAPTIVE_FAULTS, *CONDITIONS) if "lag 30deg" in name]
    assert resolve_faults("nominal,lag 30deg", ADAPTIVE_FAULTS) == ["nominal", "lag-30deg"]
    assert "'lag 30deg' is written 'lag-30deg'" in capsys.readouterr().err
    assert resolve_faults(None, FAULTS) == list(FAULTS)


def _times(text: str) -> list[float]:
    return [float(t) for t in re.findall(r"done in ([0-9.]+) s", text)]


@pytest.mark.slow
def test_planning_and_smoothing_show_progress_and_honest_wall_times(tmp_path, capsys):
    plan = tmp_path / "p.toml"
    assert main(["plan", "--seed", "4", "--out", str(plan)]) == 0
    captured = capsys.readouterr()
    assert captured.err.startswith("planning (rrt, up to 30 s) ...\n")  # shown before the work ends
    stage, total = _times(captured.err)[0], _times(captured.out)[-1]
    assert total >= stage >= 0
    assert main(["smooth", str(plan), "--out", str(tmp_path / "s.toml")]) == 0
    captured = capsys.readouterr()
    assert "smoothing (CasADi/IPOPT) ..." in captured.err
    wall, solve = map(float, re.search(r"smoothed in ([0-9.]+) s wall \(IPOPT solve ([0-9.]+) s;", captured.out).groups())
    # the reported time is the wall time of the smoothing (NLP build + solve), never just the solve
    assert wall >= solve and wall == pytest.approx(_times(captured.err)[0], abs=0.051)
    assert _times(captured.out)[-1] >= wall


def _metrics(**changes) -> TrialMetrics:
    base = dict(mean_error=0.5, mean_error_estimated=0.4, final_error=0.3, max_error=1.0, min_clearance=2.0, collided=False, reached=True,
                stop_reason=REACHED_DEPTH, steps=70, inserted_length=70.0, controller_seconds=1e-3, controller_seconds_max=2e-3,
                dropped_frames=0, outliers=0, rejected_measurements=0, fallbacks=0)
    known = {f for f in TrialMetrics.__dataclass_fields__}
    return TrialMetrics(**{k: v for k, v in (base | changes).items() if k in known})


def test_a_trial_that_missed_the_target_never_reads_reached():
    assert outcome(_metrics()) == "reached target"
    missed = _metrics(reached=False, final_error=6.9)
    assert missed.stop_reason == REACHED_DEPTH and outcome(missed) == "missed target (end of plan)"
    assert outcome(_metrics(reached=False, collided=True, stop_reason="collision")) == "collision"
    table = _summary_table({"MPC": [SimpleNamespace(metrics=m) for m in (_metrics(), missed, _metrics(reached=False, collided=True, stop_reason="collision"))]})
    header, _, row = table.splitlines()[:3]
    assert "collisions" in header and "how trials ended" in header
    cells = [c.strip() for c in row.split("|")]
    assert cells[header.split("|").index(" reached ")] == "1/3"
    assert cells[header.split("|").index(" collisions ")] == "1"
    assert "1 reached target, 1 missed target (end of plan), 1 collision" in row


@pytest.mark.slow
def test_simulate_csv_headers_carry_units(tmp_path, capsys):
    out = tmp_path / "sim"
    assert main(["simulate", "--reference", "A", "--trials", "1", "--out", str(out)]) == 0
    with (out / "metrics.csv").open() as handle:
        row = next(csv.DictReader(handle))
    numeric = {k: float(v) for k, v in row.items() if re.fullmatch(r"-?[0-9.eE+-]+|inf|nan", v)}
    assert missing_units(numeric) == [] and "final_error_mm" in row and row["outcome"] in ("reached target", "missed target (end of plan)")
    header = (out / "trials.csv").read_text().splitlines()[1].split(",")
    assert all(c == "trial" or c.endswith(("_mm", "_rad")) or c[-2:] in ("qx", "qy", "qz", "qw") for c in header), header
    assert {"cmd_theta_rad", "cmd_length_mm", "cmd_curvature_per_mm"} <= set(header)  # the executed commands, for calibrate


def test_study_csvs_name_units(tmp_path):
    from dataclasses import asdict

    from studies._common import write_csv

    write_csv(tmp_path / "t.csv", [{"controller": "MPC", "fault": "nominal", "trial": 0, **asdict(_metrics())}])
    header = (tmp_path / "t.csv").read_text().splitlines()[0].split(",")
    assert "final_error_mm" in header and "controller_time_s" in header and "final_error" not in header


@pytest.mark.parametrize(
    "argv",
    [["plan", "--segment-length", "0"], ["simulate", "--horizon", "x"], ["view"], ["plan", "--", "--extra"], ["nonsense"], ["study", "nope"]],
)
def test_argument_errors_are_one_line_with_exit_2(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    _one_line(capsys.readouterr().err)


def test_a_missing_extra_is_one_line_with_the_install_command(tmp_path, monkeypatch, capsys):
    import sys

    import needle_opt.world.scenes.mni as mni

    monkeypatch.setitem(sys.modules, "nibabel", None)  # import nibabel raises ImportError, as when not installed
    monkeypatch.setattr(mni, "_SEGMENTATION", {})
    assert main(["scene", "build", "mni", "--out", str(tmp_path / "mni")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nibabel is not installed" in err[0] and err[0].endswith("pip install 'needle-opt[anatomy]'")
    assert main(["study", "all", "--only", "mni"]) == 2
    assert capsys.readouterr().err.strip().endswith("pip install 'needle-opt[anatomy]'")
