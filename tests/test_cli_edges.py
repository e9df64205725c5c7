"""Where users meet the command line: studies' options, the viewer's inputs and outputs, options a
command would otherwise ignore, and what a plan file says it was simulated with."""

from __future__ import annotations

import pytest

from needle_opt.app.cli import main


def _run(argv: list[str]) -> int:
    """``main(argv)``'s exit code, whether it returned it or argparse exited with it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code)


def _one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, lines
    assert "Traceback" not in err and "usage:" not in err
    return lines[0]


# ------------------------------------------------------------------------------------------ studies


@pytest.mark.parametrize(
    "argv, names",
    [
        (["study", "controllers", "--bogus"], "--bogus"),
        (["study", "table1", "--trials", "x"], "--trials"),
        (["study", "table2", "--workers", "0"], "--workers"),
        (["study", "smoothing", "--trials", "0"], "--trials"),
        (["study", "odds", "--n", "-3"], "--n"),
        (["study", "mni", "--trials", "0"], "--trials"),
        (["study", "controllers", "--faults", "nominal", "--loops", "nonsense"], "--loops"),
        (["study", "calibration", "--records", "-1"], "--records"),
        (["study", "controllers", "--tight", "--reserves", "0.95"], "--reserves"),
        (["study", "controllers", "--tight", "--kappas", "30,x"], "--kappas"),
        (["study", "controllers", "--tight", "--plans", "RRT,wiggly"], "--plans"),
    ],
)
def test_a_studys_argument_error_is_one_line_naming_the_option(argv, names, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert _run(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert names in line and f"needle-opt study {argv[1]}" in line
    assert not list(tmp_path.iterdir())  # refused before any work: nothing written


def test_calibration_study_names_the_option_that_is_wrong(capsys):
    assert _run(["study", "calibration", "--records", "-1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--records" in line and "--trials" not in line
    assert _run(["study", "calibration", "--records", "3", "--trials", "5"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--trials 5" in line and "--records 3" in line


def test_tight_study_refuses_bad_options_before_planning(monkeypatch, capsys):
    from studies import tight_needle

    def planned(*args, **kwargs):
        raise AssertionError("planned before the options were checked")

    monkeypatch.setattr(tight_needle, "make_plans", planned)
    assert _run(["study", "controllers", "--tight", "--trials", "0"]) == 2
    assert "--trials" in _one_line(capsys.readouterr().err)
    for bad in (["--odds-plans", "0"], ["--controllers", "MPC,PID"], ["--deviation-trials", "-1"]):
        assert _run(["study", "controllers", "--tight", *bad]) == 2
        assert bad[0] in _one_line(capsys.readouterr().err)


def test_the_tight_studys_own_options_are_reachable_with_tight(monkeypatch, tmp_path, capsys):
    from studies import tight_needle

    seen = {}

    def run(argv, prog=None, command=None):
        seen["args"] = tight_needle.build_parser().parse_args(argv)
        seen["command"] = command
        return 0

    monkeypatch.setattr(tight_needle, "main", run)
    argv = ["study", "controllers", "--tight", "--targets", "3", "--trials", "2", "--kappas", "35", "--reserves", "0.2,0",
            "--plans", "smoothed", "--odds-check", "0", "--seed", "7", "--out", str(tmp_path)]
    assert _run(argv) == 0
    args = seen["args"]
    assert (args.fields, args.trials, args.kappas, args.reserves, args.plans, args.odds_check, args.seed) == (3, 2, "35", "0.2,0", "smoothed", 0, 7)
    assert seen["command"].startswith("needle-opt study controllers --tight --targets 3")
    with pytest.raises(SystemExit):
        main(["study", "controllers", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for option in tight_needle.OWN_OPTIONS:
        assert option in text
    assert "(default: 30,40)" in text and "(default: 0.15,0,0.25)" in text


@pytest.mark.parametrize("argv, named", [(["--kappas", "30"], "--kappas"), (["--tight", "--faults", "nominal"], "--faults"), (["--tight", "--scene", "mni"], "--scene")])
def test_options_of_the_other_study_are_refused_not_ignored(argv, named, capsys):
    assert _run(["study", "controllers", *argv]) == 2
    assert named in _one_line(capsys.readouterr().err)


# ------------------------------------------------------------------------------------- plan --start


@pytest.mark.parametrize("heading", ["0,0,0", "0,0,1e-300"])
def test_a_heading_that_is_no_direction_names_heading(heading, tmp_path, capsys):
    from needle_opt.world.scene import dbs_scene

    start = ",".join(f"{v:g}" for v in dbs_scene().entry_center)
    assert _run(["plan", "--start", start, "--heading", heading, "--out", str(tmp_path / "p.toml")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"--heading {heading}" in line and "non-zero" in line
    assert not (tmp_path / "p.toml").exists()


def test_a_start_at_the_target_asks_for_a_heading(tmp_path, capsys):
    from needle_opt.world.scene import dbs_scene

    target = ",".join(f"{v:g}" for v in dbs_scene().target)
    assert _run(["plan", "--start", target, "--out", str(tmp_path / "p.toml")]) == 2
    assert "--heading" in _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("options", [["--goal-bias", "0.3"], ["--segment-length", "3"], ["--variant", "paper"], ["--goal-bias", "0.2", "--variant", "paper"]])
def test_rrt_options_with_the_fixed_start_planner_are_refused_not_ignored(options, tmp_path, capsys, monkeypatch):
    from rrt import fixed_start

    monkeypatch.setattr(fixed_start.FixedStartPlanner, "plan", lambda *a, **k: pytest.fail("planned although the options are ignored"))
    from needle_opt.world.scene import dbs_scene

    start = ",".join(f"{v:g}" for v in dbs_scene().entry_center)
    assert _run(["plan", "--start", start, *options, "--out", str(tmp_path / "p.toml")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert all(option in line for option in options if option.startswith("--")) and "fixed-start" in line


def test_the_options_both_planners_take_still_reach_the_fixed_start_planner(tmp_path, monkeypatch):
    from rrt import fixed_start

    seen = {}

    def plan(self, rng, start=None):
        seen["options"] = self.options
        raise SystemExit(0)

    monkeypatch.setattr(fixed_start.FixedStartPlanner, "plan", plan)
    from needle_opt.world.scene import dbs_scene

    start = ",".join(f"{v:g}" for v in dbs_scene().entry_center)
    assert _run(["plan", "--start", start, "--margin", "0.7", "--time-limit", "2", "--out", str(tmp_path / "p.toml")]) == 0
    assert (seen["options"].clearance_margin, seen["options"].time_limit) == (0.7, 2.0)


# --------------------------------------------------------------------------------- odds with a needle


def test_odds_of_a_calibrated_needle_say_which_needle_they_ran_with(tmp_path, capsys):
    from needle_opt.estimation.calibration import Calibration
    from needle_opt.needle import Needle
    from needle_opt.plan import load_plan

    needle = tmp_path / "needle.toml"
    Calibration(Needle(), curvature_scale=0.9, curvature_scale_sigma=0.02, records=1, frames=50).save(needle)
    out = tmp_path / "p.toml"
    assert _run(["plan", "--needle", str(needle), "--odds", "2", "--no-smooth", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    model = load_plan(out).odds["fault_model"]
    assert model.startswith("needle file needle.toml") and "0.036 1/mm" in model and "scale 0.900" in model  # 0.9 / 25
    assert "calibrated estimator" in model and not model.startswith("SimConfig defaults")
    assert f"the calibrated needle of {needle}" in printed
    from needle_opt.app.cli import FAULT_MODEL

    long_name = tmp_path / ("n" * 150 + ".toml")
    needle.rename(long_name)
    assert _run(["plan", "--needle", str(long_name), "--odds", "2", "--no-smooth", "--out", str(out)]) == 0
    model = load_plan(out).odds["fault_model"]  # the file takes at most 200 characters
    assert len(model) <= 200 and model.endswith(FAULT_MODEL.replace("SimConfig defaults", "else SimConfig defaults")) and "..." in model


# ------------------------------------------------------------------------------ smooth --control-reserve


@pytest.fixture(scope="module")
def dbs_plan_file(tmp_path_factory):
    from needle_opt.needle import Needle
    from needle_opt.plan import Plan
    from needle_opt.reference_paths import dbs_path
    from needle_opt.world.scene import dbs_scene

    file = tmp_path_factory.mktemp("edges") / "A.toml"
    Plan.from_path(dbs_path("A"), Needle(), dbs_scene()).save(file)
    return file


def test_smooth_control_reserve_smooths_under_that_reserve(dbs_plan_file, tmp_path, monkeypatch, capsys):
    import needle_opt.smoothing as smoothing
    from needle_opt.plan import load_plan

    seen = []
    real = smoothing.smooth
    monkeypatch.setattr(smoothing, "smooth", lambda plan, **kw: seen.append(plan.needle) or real(plan, **kw))
    out = tmp_path / "s.toml"
    assert load_plan(dbs_plan_file).needle.control_reserve == 0.25
    assert _run(["smooth", str(dbs_plan_file), "--control-reserve", "0.4", "--out", str(out)]) == 0
    assert [n.control_reserve for n in seen] == [0.4]
    assert load_plan(out).needle.control_reserve == 0.4 and load_plan(out).needle.max_curvature == load_plan(dbs_plan_file).needle.max_curvature
    text = capsys.readouterr().out
    assert "control reserve of 40 % of kappa_max" in text and "within the 40 % control reserve" in text


def test_smooth_refuses_a_reserve_out_of_range_naming_the_option(dbs_plan_file, tmp_path, capsys):
    assert _run(["smooth", str(dbs_plan_file), "--control-reserve", "0.95", "--out", str(tmp_path / "s.toml")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--control-reserve 0.95" in line and "<= 0.9" in line  # the range, not a contradiction with the plan's reserve
    assert not (tmp_path / "s.toml").exists()


def test_smooth_and_simulate_help_state_no_needle_number_the_plan_may_not_have(capsys):
    from needle_opt.app.cli import build_parser

    parser = build_parser()
    for command in ("smooth", "simulate"):
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "(default: the plan's, 1/25)" not in text and "(default: the plan's, 0.5)" not in text
    with pytest.raises(SystemExit):
        parser.parse_args(["smooth", "--help"])
    assert "another value smooths under that reserve" in " ".join(capsys.readouterr().out.split())


@pytest.mark.slow
def test_smooth_control_reserve_keeps_the_reserve_where_the_seed_has_none(tmp_path, capsys):
    """On a tight field where smoothing without a reserve bends the whole needle (the field of
    tests/test_control_reserve.py), ``--control-reserve 0.15`` keeps the plan within 85 % of kappa_max."""
    import numpy as np

    from needle_opt import Needle
    from needle_opt.plan import load_plan
    from rrt import RRTOptions, RRTPlanner
    from studies._fields import dbs_field

    kappa = 1.0 / 40.0
    scene = dbs_field(np.random.default_rng([99, 8]))
    seed = RRTPlanner(scene, Needle(max_curvature=kappa, control_reserve=0.0), RRTOptions()).plan(np.random.default_rng([99, 8, 1]))
    assert seed.success, seed.message
    seed.plan.save(tmp_path / "seed.toml")
    assert _run(["smooth", str(tmp_path / "seed.toml"), "--out", str(tmp_path / "free.toml")]) == 0
    assert _run(["smooth", str(tmp_path / "seed.toml"), "--control-reserve", "0.15", "--out", str(tmp_path / "kept.toml")]) == 0
    free, kept = load_plan(tmp_path / "free.toml"), load_plan(tmp_path / "kept.toml")
    assert free.peak_curvature_share > 0.97  # without a reserve the smoothing bends the whole needle here
    assert kept.needle.control_reserve == 0.15 and kept.peak_curvature_share <= 0.85 * 1.01  # the penalty is soft: within 1 %


# ------------------------------------------------------------------------------------------- view


@pytest.fixture(scope="module")
def two_plans_and_a_record(tmp_path_factory):
    """Plans of reference paths A and B (same scene and target, different motions), and the
    trials of a 'simulate --out' run that followed A."""
    from needle_opt.needle import Needle
    from needle_opt.plan import Plan
    from needle_opt.reference_paths import dbs_path
    from needle_opt.world.scene import dbs_scene

    folder = tmp_path_factory.mktemp("view-edges")
    files = {}
    for name in ("A", "B"):
        files[name] = folder / f"{name}.toml"
        Plan.from_path(dbs_path(name), Needle(), dbs_scene()).save(files[name])
    files["sim"] = folder / "sim"
    assert main(["simulate", "--plan", str(files["A"]), "--trials", "1", "--out", str(files["sim"])]) == 0
    return files


def test_view_refuses_trials_of_another_plan_naming_it(two_plans_and_a_record, tmp_path, capsys):
    files = two_plans_and_a_record
    from needle_opt.plan import load_plan

    a, b = load_plan(files["A"]), load_plan(files["B"])
    assert a.digest != b.digest and a.scene.digest == b.scene.digest  # only the motion tells them apart
    for trials in (files["sim"], files["sim"] / "trials.csv"):
        capsys.readouterr()
        out = tmp_path / "v.html"
        assert _run(["view", str(files["B"]), "--trials", str(trials), "--out", str(out)]) == 2
        line = _one_line(capsys.readouterr().err)
        assert f"--trials {trials}" in line and f"{a.length:.1f} mm plan" in line and f"{b.length:.1f} mm plan" in line and "--other-plans" in line
        assert not out.exists()
    assert _run(["view", str(files["B"]), "--trials", str(files["sim"]), "--other-plans", "--out", str(tmp_path / "v.html")]) == 0
    assert '"trial 0"' in (tmp_path / "v.html").read_text()
    assert _run(["view", str(files["A"]), "--trials", str(files["sim"]), "--out", str(tmp_path / "a.html")]) == 0  # its own plan


def test_view_over_a_scene_takes_trials_of_its_anatomy_and_refuses_another(two_plans_and_a_record, tmp_path, capsys):
    import numpy as np

    from needle_opt.world.scene import dbs_scene

    files = two_plans_and_a_record
    scene = dbs_scene()
    scene.to_toml(tmp_path / "dbs.toml")
    assert _run(["view", str(tmp_path / "dbs.toml"), "--trials", str(files["sim"]), "--out", str(tmp_path / "s.html")]) == 0
    moved = type(scene)(scene.workspace, scene.obstacles[1:], scene.entry_zone, scene.target, name="dbs without its first obstacle")
    moved.to_toml(tmp_path / "other.toml")
    assert moved.anatomy_digest != scene.anatomy_digest
    assert _run(["view", str(tmp_path / "other.toml"), "--trials", str(files["sim"]), "--out", str(tmp_path / "o.html")]) == 2
    assert "dbs without its first obstacle" in _one_line(capsys.readouterr().err)


def test_view_refuses_a_seed_plan_of_another_scene_or_needle(two_plans_and_a_record, tmp_path, capsys):
    from needle_opt.needle import Needle
    from needle_opt.plan import Plan, load_plan

    files = two_plans_and_a_record
    a = load_plan(files["A"])
    other_needle = Plan(a.entry, a.triplets, Needle(max_curvature=a.needle.max_curvature, radius=0.7), a.target, a.scene)
    other_needle.save(tmp_path / "thick.toml")
    assert _run(["view", str(files["B"]), "--seed-plan", str(tmp_path / "thick.toml"), "--out", str(tmp_path / "v.html")]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "--seed-plan" in line and "radius 0.7 mm" in line and "--other-plans" in line
    # a seed of the same scene, target and needle is taken (smoothing keeps all three)
    assert _run(["view", str(files["B"]), "--seed-plan", str(files["A"]), "--out", str(tmp_path / "v.html")]) == 0


def test_view_library_refuses_the_same_and_takes_other_plans(two_plans_and_a_record, tmp_path):
    from needle_opt.app.view import provenance_conflicts, trials_origin, view
    from needle_opt.errors import InvalidInputError
    from needle_opt.plan import load_plan

    files = two_plans_and_a_record
    origin = trials_origin(files["sim"])
    assert origin.plan.digest == load_plan(files["A"]).digest and origin.source.endswith("record.toml")
    assert set(provenance_conflicts(files["B"], files["sim"])) == {"trials"} and provenance_conflicts(files["A"], files["sim"]) == {}
    with pytest.raises(InvalidInputError, match="other_plans=True"):
        view(files["B"], trials=files["sim"], out=tmp_path / "v.html")
    assert view(files["B"], trials=files["sim"], out=tmp_path / "v.html", other_plans=True).exists()


def test_view_trials_of_a_serve_log_are_checked_by_scene_target_and_length(two_plans_and_a_record, tmp_path):
    import json
    import shutil

    from needle_opt.app.view import provenance_conflicts, trials_origin
    from needle_opt.plan import load_plan

    files = two_plans_and_a_record
    a = load_plan(files["A"])
    live = tmp_path / "live"
    live.mkdir()
    shutil.copy(files["sim"] / "trials.csv", live / "trials.csv")
    session = {"_key": "session", "scene_digest": a.scene.digest, "controller": "look-ahead L=6", "estimator": "ekf", "path_length_mm": a.length, "target_mm": a.target.tolist()}
    (live / "serve.jsonl").write_text(json.dumps(session) + "\n")
    assert trials_origin(live).plan is None and provenance_conflicts(files["A"], live) == {}
    assert "trials" in provenance_conflicts(files["B"], live)  # same scene and target, another length
    # a log that names its plan is checked by the plan's digest: a moved entry of the same length is another plan
    (live / "serve.jsonl").write_text(json.dumps({**session, "plan_digest": a.digest}) + "\n")
    assert trials_origin(live).plan_digest == a.digest and provenance_conflicts(files["A"], live) == {}
    (live / "serve.jsonl").write_text(json.dumps({**session, "plan_digest": "0" * 64}) + "\n")
    assert "trials" in provenance_conflicts(files["A"], live)


def test_view_writes_a_png_when_asked_for_one(two_plans_and_a_record, tmp_path, capsys):
    files = two_plans_and_a_record
    out = tmp_path / "v.png"
    assert _run(["view", str(files["A"]), "--seed-plan", str(files["A"]), "--trials", str(files["sim"]), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # a PNG, not HTML under a .png name
    assert "static figure" in capsys.readouterr().out
    assert _run(["view", str(files["A"]), "--out", str(tmp_path / "v.svg")]) == 0
    assert (tmp_path / "v.svg").read_text().lstrip().startswith("<?xml")


@pytest.mark.parametrize("name", ["v.txt", "v.csv", "v.toml"])
def test_view_refuses_a_suffix_it_cannot_write_naming_those_it_can(name, two_plans_and_a_record, tmp_path, capsys):
    out = tmp_path / name
    assert _run(["view", str(two_plans_and_a_record["A"]), "--out", str(out)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"--out {out}" in line and ".html" in line and ".png" in line and ".svg" in line
    assert not out.exists()
