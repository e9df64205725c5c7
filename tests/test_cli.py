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
    for command in ("demo", "scene"):
        assert command in out


@pytest.mark.parametrize("argv", [["demo", "--help"], ["plan", "--help"], ["scene", "show", "--help"], ["scene", "check", "--help"]])
def test_subcommand_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_demo_writes_figure_and_plan(tmp_path, capsys):
    from needle_opt import dbs_scene
    from needle_opt.plan_io import read_plan_csv
    from needle_opt.verify import verify_plan

    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "11 obstacles" in out and "blocked" in out and "verified" in out and "smoothed" in out
    assert (tmp_path / "scene.png").stat().st_size > 20000
    assert (tmp_path / "plan.png").stat().st_size > 20000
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
