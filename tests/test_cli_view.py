"""`needle-opt view` and `needle-opt --version`."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from needle_opt import __version__
from needle_opt.app.cli import main
from needle_opt.needle import Needle
from needle_opt.plan import Plan
from needle_opt.reference_paths import dbs_path
from needle_opt.world.scene import dbs_scene


@pytest.fixture(scope="module")
def plan_file(tmp_path_factory) -> Path:
    file = tmp_path_factory.mktemp("view") / "plan.toml"
    Plan.from_path(dbs_path("A"), Needle(), dbs_scene()).save(file)
    return file


def test_view_writes_one_html_file_from_a_plan_file(plan_file, tmp_path, capsys):
    out = tmp_path / "v.html"
    assert main(["view", str(plan_file), "--seed-plan", str(plan_file), "--out", str(out)]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    html = out.read_text()
    assert "caudate head" in html and "RRT seed" in html and "plan (" in html


def test_view_shows_trials_from_a_simulate_directory(plan_file, tmp_path, capsys):
    sim = tmp_path / "sim"
    sim.mkdir()
    rows = np.column_stack([np.repeat([0, 1], 3), np.tile(np.linspace(0, 20, 3), 2)[:, None] * [1, 0, 0]])
    (sim / "trials.csv").write_text("trial,true_x_mm,true_y_mm,true_z_mm\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    out = tmp_path / "v.html"
    assert main(["view", str(plan_file), "--trials", str(sim), "--out", str(out)]) == 0
    html = out.read_text()
    assert '"trial 0"' in html and '"trial 1"' in html


def test_view_of_a_scene_file(tmp_path, capsys):
    scene_file = tmp_path / "s.toml"
    dbs_scene().to_toml(scene_file)
    assert main(["view", str(scene_file), "--out", str(tmp_path / "s.html")]) == 0
    assert "plan (" not in (tmp_path / "s.html").read_text()


@pytest.mark.parametrize("argv, message", [(["view", "missing.toml"], "cannot read"), (["view", "{plan}", "--trials", "nowhere"], "cannot read trials file")])
def test_view_errors_are_one_line_exit_2(argv, message, plan_file, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([a.format(plan=plan_file) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "Traceback" not in err


def test_version_matches_the_distribution(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert capsys.readouterr().out.strip() == f"needle-opt {pyproject['project']['version']}" == f"needle-opt {__version__}"


def test_license_file_is_the_mit_licence_pyproject_names():
    root = Path(__file__).parents[1]
    pyproject = tomllib.loads((root / "pyproject.toml").read_text())
    assert pyproject["project"]["license"]["text"] == "MIT"
    assert (root / "LICENSE").read_text().startswith("MIT License")
