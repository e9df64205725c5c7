"""``--scene`` of the Table 1 and controller studies (issue 15): the DBS default is today's study, a
bad name is one line with exit 2, and ``--scene mni`` runs the same rows in the MNI-template brain."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from needle_opt.app.cli import main


@pytest.mark.parametrize("study", ["table1", "controllers"])
def test_bad_scene_is_one_line_with_exit_2(study, tmp_path, capsys):
    assert main(["study", study, "--scene", "mri", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if "error" in line]  # (the stage line "study NAME ..." comes first)
    assert len(errors) == 1 and "Traceback" not in err, err
    assert errors[0] == "needle-opt: error: --scene must be one of ['dbs', 'mni'], got 'mri'", err
    assert not list(tmp_path.iterdir())  # refused before any work


def test_bad_scene_of_a_study_script_is_an_options_error():
    from needle_opt.errors import OptionsError
    from studies import compare_controllers, table1_planner

    with pytest.raises(OptionsError, match="--scene"):
        table1_planner.parse_args(["--scene", "DBS"])
    with pytest.raises(OptionsError, match="--scene"):
        compare_controllers.main(["--scene", ""])
    with pytest.raises(OptionsError, match="--adaptive"):
        compare_controllers.main(["--scene", "mni", "--adaptive"])


def test_dbs_table1_trial_is_the_plain_rrt_on_the_dbs_scene():
    """The default scene: a Table 1 trial is the RRT on ``dbs_scene()`` to the target drawn first."""
    from needle_opt import Needle, dbs_scene
    from rrt import RRTOptions, RRTPlanner
    from studies.table1_planner import VARIANTS, _with_scene, plan_trial

    condition = {"row": 3, "planner": "needle-opt", "kmax": 1 / 25, "lambda": 0.1, "settings": VARIANTS["needle-opt"]}
    assert _with_scene([condition], "dbs") == [condition]  # no new key: old results files still resume
    got = plan_trial(condition, np.random.default_rng(7))
    rng = np.random.default_rng(7)
    scene = dbs_scene()
    target = scene.sample_target(rng)
    want = RRTPlanner(scene.with_target(target), Needle(max_curvature=1 / 25), RRTOptions(goal_bias=0.1)).plan(rng)
    assert got["success"] == want.success and got["samples"] == want.iterations and got["tree_nodes"] == want.tree_size
    assert got["message"] == want.message


@pytest.mark.slow
def test_table1_on_the_mni_scene(tmp_path, capsys):
    pytest.importorskip("nilearn")
    assert main(["study", "table1", "--scene", "mni", "--trials", "1", "--sweep-trials", "0", "--no-figures", "--out", str(tmp_path)]) == 0
    rows = list(csv.DictReader((tmp_path / "table1_mni.csv").open()))
    ours = [r for r in rows if r["planner"] == "needle-opt"]
    assert len(ours) == 5 and len([r for r in rows if r["planner"] == "paper Alg. 1 (ours)"]) == 5
    assert "MNI-template brain" in (tmp_path / "table1_mni.md").read_text()
    records = [json.loads(line) for line in (tmp_path / "table1_mni.jsonl").open()]
    assert len(records) == 10 and all(r["scene"] == "mni" for r in records)
    assert not (tmp_path / "table1.csv").exists()  # the DBS file names stay the DBS study's


@pytest.mark.slow
def test_controller_study_on_the_mni_scene(tmp_path, capsys):
    """Both sides' STN plans (RRT plans written beforehand, so the study skips the smoother), the
    three controllers, nominal: judge counts and true ventricle clearance in the output."""
    pytest.importorskip("nilearn")
    from needle_opt import Needle
    from needle_opt.world.scenes import mni_dbs_scene
    from rrt import RRTOptions, RRTPlanner

    paths = tmp_path / "paths_mni"
    paths.mkdir()
    for name, side in (("L", "left"), ("R", "right")):
        result = RRTPlanner(mni_dbs_scene(side), Needle(), RRTOptions(time_limit=60.0)).plan(np.random.default_rng(0))
        assert result.success
        result.plan.save(paths / f"{name}.toml")
    argv = ["study", "controllers", "--scene", "mni", "--trials", "1", "--targets", "0", "--faults", "nominal", "--workers", "1", "--out", str(tmp_path)]
    assert main(argv) == 0
    text = (tmp_path / "controllers_mni.md").read_text()
    assert "min ventricle clearance (mm)" in text and "| nominal | L+R | MPC | 2 |" in text
    records = [json.loads(line) for line in (tmp_path / "controllers_mni.jsonl").open()]
    assert len(records) == 6 and {r["path"] for r in records} == {"L", "R"}
    for r in records:
        assert not r["collided"]
        # the ventricles are two of the obstacles: their clearance is never below the judge's
        # certified clearance to all of them (less its 0.005 mm tolerance)
        assert r["ventricle_clearance"] >= r["min_clearance"] - 0.01
    for name in ("controllers_mni.csv", "controllers_final_error_mni.png", "controllers_examples_mni.png"):
        assert (tmp_path / name).exists(), name
    assert not (tmp_path / "controllers.md").exists()
