"""The command line never degrades a plan silently: smoothing by default, TOML plan files only, a
warning when a plan leaves the controller less than the reserve, odds in the plan file."""

import pytest

from needle_opt import Needle
from needle_opt.app.cli import main
from needle_opt.plan import Plan, load_plan
from needle_opt.reference_paths import dbs_plan


@pytest.mark.parametrize("command", [["plan"], ["smooth", "in.toml"]])
def test_a_csv_plan_file_is_refused_in_one_line(tmp_path, capsys, command):
    dbs_plan("A").save(tmp_path / "in.toml")
    argv = [a if a != "in.toml" else str(tmp_path / "in.toml") for a in command] + ["--out", str(tmp_path / "x.csv")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "must end in .toml" in err and "--table" in err
    assert not (tmp_path / "x.csv").exists()


@pytest.mark.slow
def test_plan_smooths_by_default_and_no_smooth_keeps_the_rrt_plan(tmp_path, capsys):
    assert main(["plan", "--seed", "2", "--no-smooth", "--out", str(tmp_path / "rrt.toml")]) == 0
    out = capsys.readouterr().out
    assert "smoothed" not in out and "RRT plan file" in out
    assert main(["plan", "--seed", "2", "--out", str(tmp_path / "plan.toml")]) == 0
    out = capsys.readouterr().out
    assert "smoothed in" in out and "smoothed plan file" in out
    rrt, smoothed = load_plan(tmp_path / "rrt.toml"), load_plan(tmp_path / "plan.toml")
    assert smoothed.length < rrt.length  # the smoother shortens the RRT's detours on this scene
    assert len(smoothed.triplets) != len(rrt.triplets)


@pytest.mark.slow
def test_simulate_says_when_a_plan_leaves_less_than_the_reserve(tmp_path, capsys):
    plan = dbs_plan("A")
    peak = plan.peak_curvature_share  # ~0.34 of kappa_max: a 70 % reserve leaves less than that
    tight = Plan(plan.entry, plan.triplets, Needle(max_curvature=plan.needle.max_curvature, control_reserve=0.7), plan.target, plan.scene)
    tight.save(tmp_path / "tight.toml")
    assert main(["simulate", "--plan", str(tmp_path / "tight.toml"), "--out", str(tmp_path / "sim")]) == 0
    warnings = [l for l in capsys.readouterr().out.splitlines() if l.startswith("warning:")]
    assert len(warnings) == 1 and "70 % control reserve" in warnings[0] and f"{100 * peak:.0f} % of kappa_max" in warnings[0]
    plan.save(tmp_path / "fine.toml")  # the default 25 % reserve: the plan stays within it
    assert main(["simulate", "--plan", str(tmp_path / "fine.toml"), "--out", str(tmp_path / "sim2")]) == 0
    assert "warning:" not in capsys.readouterr().out


@pytest.mark.slow
def test_smooth_odds_are_recorded_in_the_plan_file(tmp_path, capsys):
    dbs_plan("B").save(tmp_path / "in.toml")
    assert main(["smooth", str(tmp_path / "in.toml"), "--out", str(tmp_path / "s.toml"), "--odds", "2"]) == 0
    line = next(l for l in capsys.readouterr().out.splitlines() if l.startswith("odds"))
    odds = load_plan(tmp_path / "s.toml").odds
    assert odds["trials"] == 2 and f"reached {odds['reached']}/2" in line and odds["controller"] == "look-ahead L=6"


def test_follow_warning_against_a_hand_count():
    from needle_opt.app.cli import _follow_warning

    plan = dbs_plan("A")
    kmax = plan.needle.max_curvature
    peak = plan.peak_curvature_share
    # a needle whose kmax is the plan's peak curvature and keeps no reserve: the plan uses the whole needle
    whole = Plan(plan.entry, plan.triplets, Needle(max_curvature=peak * kmax, control_reserve=0.0), plan.target, plan.scene)
    bent = sum(t.length for t in plan.triplets if t.curvature >= 0.95 * peak * kmax)
    line = _follow_warning(whole, "p.toml")
    assert line.startswith("warning: p.toml bends at 100 % of kappa_max") and f"over {bent:.1f} of {plan.length:.1f} mm" in line
    assert "\n" not in line
    # the same needle with a reserve: the reserve message, with the length beyond it
    reserved = Plan(plan.entry, plan.triplets, Needle(max_curvature=peak * kmax, control_reserve=0.15), plan.target, plan.scene)
    assert "less than the 15 % control reserve" in _follow_warning(reserved, "p.toml")
    assert _follow_warning(plan, "p.toml") == ""  # within the default reserve of a 1/25 needle


@pytest.mark.slow
def test_smooth_loop_clearance_reports_the_deviation_and_keeps_the_plan_verified(tmp_path, capsys):
    dbs_plan("A").save(tmp_path / "in.toml")
    assert main(["smooth", str(tmp_path / "in.toml"), "--out", str(tmp_path / "s.toml"), "--loop-clearance", "3", "--deviation-trials", "4"]) == 0
    out = capsys.readouterr().out
    assert "predicted deviation (look-ahead L=6, 4 trials): sigma" in out and "re-smoothed for 3 sigma" in out and "verified" in out
    plan = load_plan(tmp_path / "s.toml")
    from needle_opt.world.verify import verify_plan

    assert verify_plan(plan.scene, plan.entry, plan.triplets, needle=plan.needle, margin=1.0).ok


def test_smooth_loop_clearance_needs_two_trials(tmp_path, capsys):
    dbs_plan("A").save(tmp_path / "in.toml")
    assert main(["smooth", str(tmp_path / "in.toml"), "--out", str(tmp_path / "s.toml"), "--loop-clearance", "3", "--deviation-trials", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--deviation-trials must be >= 2" in err
