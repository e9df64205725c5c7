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


@pytest.mark.parametrize("argv", [["demo", "--help"], ["scene", "show", "--help"], ["scene", "check", "--help"]])
def test_subcommand_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_demo_writes_figure(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "11 obstacles" in out and "blocked" in out
    assert (tmp_path / "scene.png").stat().st_size > 20000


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
