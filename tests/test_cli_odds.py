"""``needle-opt plan --odds N``: the plan's Monte Carlo odds on one line."""

import re

import pytest

from needle_opt.app.cli import main


def test_plan_odds_prints_rate_interval_and_quantiles(tmp_path, capsys):
    assert main(["plan", "--seed", "3", "--out", str(tmp_path / "p.toml"), "--odds", "3"]) == 0
    out = capsys.readouterr().out
    line = next(l for l in out.splitlines() if l.startswith("odds"))
    match = re.search(r"reached (\d)/3 = (\d+) % \(95 % Wilson CI (\d+)-(\d+) %\)", line)
    assert match, line
    reached, rate, low, high = (int(g) for g in match.groups())
    assert rate == round(100 * reached / 3) and low <= rate <= high
    assert "final error median" in line and "collisions" in line


def test_plan_odds_needs_a_positive_count(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["plan", "--odds", "0"])
    assert stop.value.code == 2
    assert "--odds" in capsys.readouterr().err
