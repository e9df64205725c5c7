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
