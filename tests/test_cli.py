"""The command line: every subcommand on a small case, errors as one line with exit code 2."""

import subprocess
import sys

import pytest

from needle_opt.cli import main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for command in ("demo", "plan", "smooth", "simulate", "study", "scene"):
        assert command in out


@pytest.mark.parametrize(
    "argv",
    [["demo", "--help"], ["plan", "--help"], ["smooth", "--help"], ["simulate", "--help"], ["study", "--help"], ["scene", "show", "--help"], ["scene", "check", "--help"]],
)
def test_subcommand_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_demo_writes_figure_and_plan(tmp_path, capsys):
    from needle_opt import dbs_scene
    from needle_opt.plan_io import read_plan_csv
    from needle_opt.verify import verify_plan

    assert main(["demo", "--out", str(tmp_path), "--trials", "2"]) == 0
    out = capsys.readouterr().out
    assert "11 obstacles" in out and "blocked" in out and "verified" in out and "smoothed" in out
    for figure in ("scene.png", "plan.png", "tracking.png", "error_along_depth.png"):
        assert (tmp_path / figure).stat().st_size > 20000
    summary = (tmp_path / "summary.md").read_text()
    assert "look-ahead L=6" in summary and "MPC N=10" in summary and "2/2" in summary
    entry, triplets, kmax = read_plan_csv(tmp_path / "plan.csv")
    assert verify_plan(dbs_scene(), entry, triplets, max_curvature=kmax, margin=1.0).ok


def test_plan_command(tmp_path, capsys):
    from needle_opt.plan_io import read_plan_csv

    out = tmp_path / "p.csv"
    assert main(["plan", "--seed", "3", "--out", str(out), "--plot", str(tmp_path / "p.png")]) == 0
    text = out.read_text()
    assert "duty_cycle" in text and "theta rad" in text
    _, triplets, kmax = read_plan_csv(out)
    assert kmax == 1 / 25 and len(triplets) >= 1
    for row in text.splitlines():
        if row[:1].isdigit():
            step, theta, length, kappa, dc = (float(v) for v in row.split(","))
            assert abs(dc - (1 - kappa / kmax)) < 1e-12  # eq. (3)
    assert (tmp_path / "p.png").exists()
    # argparse rejects a bad option value with exit code 2
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--max-curvature", "-1"])
    assert exc.value.code == 2


def test_scene_show_and_check(tmp_path, capsys):
    from needle_opt import dbs_scene

    file = tmp_path / "s.toml"
    dbs_scene().to_toml(file)
    assert main(["scene", "check", str(file)]) == 0
    assert "valid" in capsys.readouterr().out
    assert main(["scene", "show", str(file), "--out", str(tmp_path / "s.png")]) == 0
    assert (tmp_path / "s.png").exists()


def test_bad_scene_is_one_line_exit_2(tmp_path, capsys):
    file = tmp_path / "bad.toml"
    file.write_text("bogus = 1\n")
    assert main(["scene", "check", str(file)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown key 'bogus'" in err


def test_console_script_entry_point(tmp_path):
    result = subprocess.run([sys.executable, "-m", "needle_opt", "scene", "check", str(tmp_path / "nope.toml")], capture_output=True, text=True)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and "cannot read scene file" in result.stderr


def test_smooth_command_reads_a_plan_and_writes_a_verified_one(tmp_path, capsys):
    from needle_opt import dbs_scene
    from needle_opt.plan_io import read_plan_csv
    from needle_opt.verify import verify_plan

    plan = tmp_path / "p.csv"
    assert main(["plan", "--seed", "1", "--out", str(plan)]) == 0
    out = tmp_path / "s.csv"
    assert main(["smooth", str(plan), "--out", str(out), "--plot", str(tmp_path / "s.png")]) == 0
    assert "verified" in capsys.readouterr().out
    entry, triplets, kmax = read_plan_csv(out)
    assert verify_plan(dbs_scene(), entry, triplets, max_curvature=kmax, margin=1.0, target_tolerance=0.2).ok
    assert (tmp_path / "s.png").exists()


@pytest.mark.parametrize("controller", ["lookahead", "mpc"])
def test_simulate_command(tmp_path, capsys, controller):
    import numpy as np

    out = tmp_path / controller
    argv = ["simulate", "--controller", controller, "--reference", "B", "--trials", "2", "--dropout", "0.1", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "mean error" in text and "2/2" in text
    series = np.loadtxt(out / "trial.csv", delimiter=",", skiprows=2)
    assert series.shape[1] == 20 and series.shape[0] > 60
    assert "inserted_mm" in (out / "trial.csv").read_text().splitlines()[1]
    assert (out / "metrics.csv").read_text().count("\n") == 3
    assert (out / "trial.png").exists()


def test_simulate_follows_a_plan_file(tmp_path, capsys):
    plan = tmp_path / "p.csv"
    assert main(["plan", "--seed", "2", "--out", str(plan)]) == 0
    assert main(["simulate", "--plan", str(plan), "--out", str(tmp_path / "sim")]) == 0
    assert "reached depth" in (tmp_path / "sim" / "metrics.csv").read_text()


@pytest.mark.parametrize(
    "argv, files",
    [
        (["table2", "--trials", "1", "--workers", "2"], ["table2.md", "fig7_lookahead.png", "table2.jsonl"]),
        (["controllers", "--trials", "1", "--workers", "2", "--", "--targets", "0", "--faults", "nominal,dropout 20%"], ["controllers.md", "controllers_final_error.png"]),
        (["smoothing", "--trials", "1", "--workers", "1", "--", "--no-ablation"], ["smoothing_effect.md", "smoothing_effect.png"]),
        (["table1", "--trials", "1", "--workers", "2", "--", "--sweep-trials", "1"], ["table1.md", "sweep_bias_length.png", "fig3_paths.png"]),
    ],
)
def test_study_command_runs_each_study_on_a_small_case(tmp_path, capsys, argv, files):
    assert main(["study", *argv[:1], "--out", str(tmp_path), *argv[1:]]) == 0
    for name in files:
        assert (tmp_path / name).exists(), name


def test_bad_inputs_to_new_commands_exit_2(tmp_path, capsys):
    assert main(["smooth", str(tmp_path / "missing.csv")]) == 2
    assert "missing.csv" in capsys.readouterr().err
    assert main(["simulate", "--path", str(tmp_path / "missing.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "missing.csv" in err
    assert main(["simulate", "--noise", "-1"]) == 2
    assert "noise" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--trials", "0"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--", "--extra"])
    assert exc.value.code == 2
    capsys.readouterr()
    assert main(["plan", "--goal-bias", "1.5", "--out", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "goal_bias" in err and "1.5" in err
    assert main(["simulate", "--dropout", "2", "--out", str(tmp_path / "x")]) == 2
    assert "dropout_probability" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["scene", "show", "--out", str(blocker / "s.png")]) == 2  # a file in the way of the folder
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
