"""The command line: every subcommand on a small case, errors as one line with exit code 2."""

import subprocess
import sys

import pytest

from needle_opt.app.cli import main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for command in ("demo", "plan", "smooth", "simulate", "study", "view", "scene"):
        assert command in out


@pytest.mark.parametrize(
    "argv",
    [["demo", "--help"], ["plan", "--help"], ["smooth", "--help"], ["simulate", "--help"], ["study", "--help"], ["view", "--help"], ["scene", "show", "--help"], ["scene", "check", "--help"]],
)
def test_subcommand_help(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


@pytest.mark.slow
def test_demo_writes_figure_and_plan(tmp_path, capsys):
    from needle_opt import dbs_scene, load_plan
    from needle_opt.world.verify import verify

    assert main(["demo", "--out", str(tmp_path), "--trials", "2"]) == 0
    out = capsys.readouterr().out
    assert "11 obstacles" in out and "blocked" in out and "verified" in out and "smoothed" in out
    for figure in ("scene.png", "plan.png", "tracking.png", "error_along_depth.png"):
        assert (tmp_path / figure).stat().st_size > 20000
    summary = (tmp_path / "summary.md").read_text()
    assert "look-ahead L=6" in summary and "MPC N=10" in summary and "2/2" in summary
    # the plan and scene facts, not only the controller table
    for fact in ("## Scene", "11 obstacles", "digest", "kappa_max 0.04", "| RRT seed |", "| smoothed |", "collisions", "Wall time of the whole demo"):
        assert fact in summary, fact
    plan = load_plan(tmp_path / "plan.toml")
    assert plan.scene.digest == dbs_scene().digest and verify(plan, margin=1.0).ok
    assert "duty_cycle" in (tmp_path / "plan.csv").read_text()
    view = (tmp_path / "view.html").read_text()
    assert "RRT seed" in view and "look-ahead L=6: trial 0" in view and "MPC N=10: trial 0" in view


@pytest.mark.slow
def test_plan_command(tmp_path, capsys):
    from needle_opt import load_plan

    out = tmp_path / "p.toml"
    table = tmp_path / "p.csv"
    assert main(["plan", "--seed", "3", "--out", str(out), "--table", str(table), "--plot", str(tmp_path / "p.png")]) == 0
    plan = load_plan(out)
    kmax = plan.needle.max_curvature
    assert kmax == 1 / 25 and len(plan.triplets) >= 1
    text = table.read_text()
    assert "roll_rad,length_mm,curvature_per_mm,duty_cycle,spin_length_mm" in text
    rows = [row for row in text.splitlines() if row[:1].isdigit()]
    assert len(rows) == len(plan.triplets)
    for row, triplet in zip(rows, plan.triplets):
        step, theta, length, kappa, dc, spin, *tip = (float(v) for v in row.split(","))
        assert (theta, length, kappa) == tuple(triplet)  # bit-equal
        assert abs(dc - (1 - kappa / kmax)) < 1e-12  # eq. (3)
        assert spin == plan.needle.spin_length and len(tip) == 7
    assert (tmp_path / "p.png").exists()
    # argparse rejects a bad option value with exit code 2
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--max-curvature", "-1"])
    assert exc.value.code == 2


@pytest.mark.slow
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


@pytest.mark.slow
def test_console_script_entry_point(tmp_path):
    result = subprocess.run([sys.executable, "-m", "needle_opt", "scene", "check", str(tmp_path / "nope.toml")], capture_output=True, text=True)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and "cannot read scene file" in result.stderr


@pytest.mark.slow
def test_smooth_command_reads_a_plan_and_writes_a_verified_one(tmp_path, capsys):
    from needle_opt import load_plan
    from needle_opt.world.verify import verify

    plan = tmp_path / "p.toml"
    assert main(["plan", "--seed", "1", "--out", str(plan)]) == 0
    out = tmp_path / "s.toml"
    assert main(["smooth", str(plan), "--out", str(out), "--plot", str(tmp_path / "s.png")]) == 0
    assert "verified" in capsys.readouterr().out
    smoothed = load_plan(out)
    assert smoothed.scene.digest == load_plan(plan).scene.digest
    assert verify(smoothed, margin=1.0, target_tolerance=0.2).ok
    assert (tmp_path / "s.png").exists()


@pytest.mark.parametrize("controller", ["lookahead", "mpc"])
@pytest.mark.slow
def test_simulate_command(tmp_path, capsys, controller):
    import numpy as np

    out = tmp_path / controller
    argv = ["simulate", "--controller", controller, "--reference", "B", "--trials", "2", "--dropout", "0.1", "--out", str(out)]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "mean error" in text and "2/2" in text
    series = np.loadtxt(out / "trials.csv", delimiter=",", skiprows=2)
    assert series.shape[1] == 24 and series.shape[0] > 120 and set(series[:, 0]) == {0.0, 1.0}
    assert "inserted_mm" in (out / "trials.csv").read_text().splitlines()[1]
    assert (out / "metrics.csv").read_text().count("\n") == 3
    assert (out / "trial.png").exists()


def test_simulate_follows_a_plan_file(tmp_path, capsys):
    plan = tmp_path / "p.toml"
    assert main(["plan", "--seed", "2", "--out", str(plan)]) == 0
    assert main(["simulate", "--plan", str(plan), "--out", str(tmp_path / "sim")]) == 0
    assert "reached target" in (tmp_path / "sim" / "metrics.csv").read_text()


@pytest.mark.parametrize(
    "argv, files",
    [
        (["table2", "--trials", "1", "--workers", "2"], ["table2.md", "fig7_lookahead.png", "table2.jsonl"]),
        (["controllers", "--trials", "1", "--workers", "2", "--targets", "0", "--faults", "nominal,dropout-20%"], ["controllers.md", "controllers_final_error.png"]),
        (["smoothing", "--trials", "1", "--workers", "1", "--no-ablation"], ["smoothing_effect.md", "smoothing_effect.png"]),
        (["table1", "--trials", "1", "--workers", "2", "--", "--sweep-trials", "1"], ["table1.md", "sweep_bias_length.png", "fig3_paths.png"]),
    ],
)
@pytest.mark.slow
def test_study_command_runs_each_study_on_a_small_case(tmp_path, capsys, argv, files):
    assert main(["study", *argv[:1], "--out", str(tmp_path), *argv[1:]]) == 0
    for name in files:
        assert (tmp_path / name).exists(), name


def test_bad_inputs_to_new_commands_exit_2(tmp_path, capsys):
    assert main(["smooth", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err
    assert main(["simulate", "--path", str(tmp_path / "missing.csv"), "--scene", str(tmp_path / "missing.csv")]) == 2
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
    assert main(["plan", "--goal-bias", "1.5", "--out", str(tmp_path / "p.toml")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "goal_bias" in err and "1.5" in err
    assert main(["simulate", "--dropout", "2", "--out", str(tmp_path / "x")]) == 2
    assert "dropout_probability" in capsys.readouterr().err
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["scene", "show", "--out", str(blocker / "s.png")]) == 2  # a file in the way of the folder
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err


# ------------------------------------------------------------------------------ plan files and their seams


@pytest.fixture(scope="module")
def liver(tmp_path_factory):
    """A user's own scene (not DBS) and a plan made on it for a non-default needle."""
    import numpy as np

    from needle_opt import Box, Scene, Sphere

    folder = tmp_path_factory.mktemp("liver")
    scene = Scene(Box([-10, -40, -40], [110, 40, 40]), (Sphere([45.0, 0.0, 0.0], 6.0, name="vessel"),), Sphere([0, 0, 0], 5.0, name="entry"), [90.0, 3.0, -2.0], name="liver")
    scene_file = folder / "liver.toml"
    scene.to_toml(scene_file)
    plan_file = folder / "p.toml"
    assert main(["plan", "--scene", str(scene_file), "--max-curvature", "1/60", "--seed", "1", "--out", str(plan_file)]) == 0
    return scene_file, plan_file


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for fragment in fragments:
        assert fragment in err, (fragment, err)


def test_plan_file_keeps_scene_and_needle(liver):
    from needle_opt import load_plan, load_scene

    scene_file, plan_file = liver
    plan = load_plan(plan_file)
    assert plan.needle.max_curvature == 1 / 60
    assert plan.scene.digest == load_scene(scene_file).digest and plan.scene.name == "liver"


def test_simulate_a_plan_file_uses_its_needle_and_scene(liver, tmp_path, capsys):
    _, plan_file = liver
    capsys.readouterr()
    assert main(["simulate", "--plan", str(plan_file), "--trials", "1", "--out", str(tmp_path / "sim")]) == 0
    out = capsys.readouterr().out
    assert "1/1" in out  # reached in its own scene with its own needle


def test_simulate_with_a_contradicting_kmax_exits_2_naming_both(liver, tmp_path, capsys):
    _, plan_file = liver
    capsys.readouterr()
    assert main(["simulate", "--plan", str(plan_file), "--max-curvature", "1/25", "--out", str(tmp_path / "s")]) == 2
    _one_line_error(capsys, "--max-curvature 0.04", "0.0166667")


def test_simulate_with_a_contradicting_scene_exits_2_naming_both(liver, tmp_path, capsys):
    from needle_opt import dbs_scene

    _, plan_file = liver
    dbs = tmp_path / "dbs.toml"
    dbs_scene().to_toml(dbs)
    capsys.readouterr()
    assert main(["simulate", "--plan", str(plan_file), "--scene", str(dbs), "--out", str(tmp_path / "s")]) == 2
    _one_line_error(capsys, "'dbs'", "'liver'")


@pytest.mark.slow
def test_smooth_stays_in_the_plan_scene_and_refuses_contradictions(liver, tmp_path, capsys):
    from needle_opt import dbs_scene, load_plan

    _, plan_file = liver
    out = tmp_path / "s.toml"
    assert main(["smooth", str(plan_file), "--out", str(out)]) == 0
    smoothed = load_plan(out)
    assert smoothed.scene.name == "liver" and smoothed.needle.max_curvature == 1 / 60
    assert float(abs(smoothed.end.position - smoothed.scene.target).max()) < 0.2
    dbs = tmp_path / "dbs.toml"
    dbs_scene().to_toml(dbs)
    capsys.readouterr()
    assert main(["smooth", str(plan_file), "--scene", str(dbs), "--out", str(out)]) == 2
    _one_line_error(capsys, "'dbs'", "'liver'")
    assert main(["smooth", str(plan_file), "--max-curvature", "0.04", "--out", str(out)]) == 2
    _one_line_error(capsys, "0.04", "0.0166667")


@pytest.mark.slow
def test_simulate_on_a_scene_without_a_plan_plans_on_that_scene(liver, tmp_path, capsys):
    scene_file, _ = liver
    capsys.readouterr()
    assert main(["simulate", "--scene", str(scene_file), "--trials", "1", "--out", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "planning one on" in out and "reference path" not in out
    assert main(["simulate", "--scene", str(scene_file), "--reference", "A", "--out", str(tmp_path / "s")]) == 2
    _one_line_error(capsys, "--reference A", "DBS")


def test_a_path_file_needs_a_scene(tmp_path, capsys):
    from needle_opt.reference_paths import dbs_path

    file = tmp_path / "path.csv"
    dbs_path("A").to_csv(file)
    assert main(["simulate", "--path", str(file), "--out", str(tmp_path / "s")]) == 2
    _one_line_error(capsys, "--scene")


def test_old_csv_plans_are_refused_with_a_clear_message(tmp_path, capsys):
    old = tmp_path / "old.csv"
    old.write_text("# needle-opt plan v1\n# max_curvature_per_mm: 0.04\nstep,theta_rad,length_mm,curvature_per_mm,duty_cycle\n1,0,5,0,1\n")
    assert main(["smooth", str(old)]) == 2
    _one_line_error(capsys, "old CSV plan", "plan.toml")


def test_simulate_estimator_choice_runs_what_it_names(tmp_path, capsys):
    """--estimator picks the loop's filter: each choice gives the trial the library gives with the
    same SimConfig (same seed), and the summary says which filter ran."""
    import numpy as np

    from mpc import LookAheadController
    from needle_opt.estimation import AdaptiveOptions
    from needle_opt.loop.plant import PlantOptions
    from needle_opt.reference_paths import dbs_plan
    from needle_opt.loop.simulate import SimConfig, simulate

    plant = PlantOptions(curvature_scale=0.8)
    configs = {
        "ekf": SimConfig(plant=plant, adaptive=False),
        "switch": SimConfig(plant=plant),
        "grid": SimConfig(plant=plant, needle_filter=AdaptiveOptions(model_selection="grid")),
    }
    finals = {}
    for choice, config in configs.items():
        out = tmp_path / choice
        assert main(["simulate", "--reference", "A", "--curvature-scale", "0.8", "--estimator", choice, "--out", str(out)]) == 0
        text = capsys.readouterr().out
        assert f"with estimator {choice} (" in text
        series = np.loadtxt(out / "trials.csv", delimiter=",", skiprows=2)
        trial = simulate(None, dbs_plan("A"), LookAheadController(lookahead=6.0), config, rng=np.random.default_rng([0, 0]))
        np.testing.assert_allclose(series[:, 2:5], trial.true_poses[:, :3], atol=1e-8)
        finals[choice] = series[-1, -2]
    assert len(set(finals.values())) == 3  # three different filters, three different insertions
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--estimator", "kalman"])
    assert exc.value.code == 2
