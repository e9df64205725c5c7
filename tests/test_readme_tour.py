"""The README's five-minute tour stays true: its scene file is valid and its commands run as written."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

import pytest

from needle_opt.app.cli import main
from needle_opt.world.scene import scene_from_dict

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
TOUR = README[README.index("## A five-minute tour"):README.index("## Results")]


def test_the_tour_scene_is_a_valid_scene_with_a_blocked_straight_line():
    (text,) = re.findall(r"```toml\n(.*?)```", TOUR, flags=re.S)
    scene = scene_from_dict(tomllib.loads(text))
    summary = scene.summary()
    assert summary["straight_line_clearance_mm"] < 0 and summary["straight_line_blocked_by"] == "hepatic vein"  # as the tour says


@pytest.mark.slow
def test_the_tour_commands_run_as_written(tmp_path, monkeypatch, capsys):
    (toml_text,) = re.findall(r"```toml\n(.*?)```", TOUR, flags=re.S)
    (tmp_path / "liver.toml").write_text(toml_text)
    monkeypatch.chdir(tmp_path)
    (bash,) = [b for b in re.findall(r"```bash\n(.*?)```", TOUR, flags=re.S) if "liver.toml" in b]
    commands = [shlex.split(line.split("#")[0]) for line in bash.splitlines() if line.startswith("needle-opt")]
    assert len(commands) == 5
    for argv in commands:
        assert main(argv[1:]) == 0, argv
    assert "how trials ended" in capsys.readouterr().out
    assert (tmp_path / "liver-view.html").stat().st_size > 3_000_000
