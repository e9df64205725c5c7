"""The experiment runner: paired deterministic seeds, resume after a kill, workers, Dask."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from needle_opt import OptionsError
from needle_opt.experiments.runner import load_records, run_experiment, summarise, trial_specs

from . import _trials

GRID = [{"offset": float(o), "arm": arm} for o in (0.0, 1.0, 2.0) for arm in ("a", "b")]


def _strip(records):
    return [{k: v for k, v in r.items()} for r in records]


def test_seeds_are_paired_by_the_chosen_keys_and_differ_otherwise():
    specs = trial_specs(GRID, trials=3, seed=7, pair_by=["offset"])
    by = {(s.condition["offset"], s.condition["arm"], s.trial): s.generator().integers(1 << 40) for s in specs}
    assert by[(1.0, "a", 2)] == by[(1.0, "b", 2)]  # same offset and trial: same noise for both arms
    assert by[(1.0, "a", 2)] != by[(1.0, "a", 1)]
    assert by[(1.0, "a", 2)] != by[(2.0, "a", 2)]
    unpaired = trial_specs(GRID, trials=3, seed=7)
    draws = {s.generator().integers(1 << 40) for s in unpaired}
    assert len(draws) == len(unpaired)


@pytest.mark.slow
def test_one_and_two_workers_give_identical_results(tmp_path):
    grid = [{"path": p, "lookahead": L} for p in ("A", "B") for L in (0.0, 6.0)]
    one = run_experiment(_trials.closed_loop, grid, trials=2, seed=3, results=tmp_path / "one.jsonl", pair_by=["path"], workers=1)
    two = run_experiment(_trials.closed_loop, grid, trials=2, seed=3, results=tmp_path / "two.jsonl", pair_by=["path"], workers=2)
    drop = ("controller_seconds", "controller_seconds_max")  # wall times differ by nature
    assert [{k: v for k, v in r.items() if k not in drop} for r in one] == [{k: v for k, v in r.items() if k not in drop} for r in two]
    assert len(one) == 8 and all(r["stop_reason"] == "reached depth" for r in one)


@pytest.mark.slow
def test_dask_local_cluster_gives_the_same_results_as_the_process_pool(tmp_path):
    pytest.importorskip("dask.distributed")
    pool = run_experiment(_trials.noisy, GRID, trials=3, seed=11, results=tmp_path / "pool.jsonl", pair_by=["offset"], workers=2)
    dask = run_experiment(_trials.noisy, GRID, trials=3, seed=11, results=tmp_path / "dask.jsonl", pair_by=["offset"], workers=2, scheduler="local")
    assert pool == dask


@pytest.mark.slow
def test_a_killed_study_resumes_with_exactly_the_trials_of_an_uninterrupted_run(tmp_path):
    grid = [dict(c, sleep=0.05) for c in GRID]
    clean = run_experiment(_trials.noisy, grid, trials=4, seed=5, results=tmp_path / "clean.jsonl", workers=1)
    results = tmp_path / "killed.jsonl"
    script = (
        "import json, sys\n"
        "from needle_opt.experiments.runner import run_experiment\n"
        "from tests import _trials\n"
        f"run_experiment(_trials.noisy, json.loads(sys.argv[1]), trials=4, seed=5, results={str(results)!r}, workers=1)\n"
    )
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-c", script, json.dumps(grid)], cwd=root, env={**os.environ, "PYTHONPATH": str(root)})
    deadline = time.time() + 60
    while time.time() < deadline:
        if results.exists() and results.read_text().count("\n") >= 6:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = len(load_records(results))
    assert 6 <= finished < 24, finished  # killed mid-run
    with results.open("a") as handle:
        handle.write('{"offset": 0.0, "arm": "a", "tri')  # and a torn last line, as a kill mid-write leaves
    resumed = run_experiment(_trials.noisy, grid, trials=4, seed=5, results=results, workers=2)
    assert resumed == clean
    lines = results.read_text().splitlines()
    assert len(lines) == 24  # every trial once: nothing redone, the torn line cut away
    # a further run finds nothing to do and changes nothing
    again = run_experiment(_trials.noisy, grid, trials=4, seed=5, results=results, workers=2)
    assert again == clean and results.read_text().splitlines() == lines


def test_summarise_groups_and_averages():
    records = [{"arm": "a", "x": 1.0}, {"arm": "a", "x": 3.0}, {"arm": "b", "x": float("nan")}, {"arm": "b", "x": 2.0}]
    rows = summarise(records, ["arm"], ["x"])
    assert rows[0] == {"arm": "a", "n": 2, "x_mean": 2.0, "x_sd": pytest.approx(1.41421356)}
    assert rows[1]["x_mean"] == 2.0 and rows[1]["n"] == 2


def test_bad_arguments_are_named(tmp_path):
    with pytest.raises(OptionsError, match="trials"):
        run_experiment(_trials.noisy, GRID, trials=0, seed=1, results=tmp_path / "x.jsonl")
    with pytest.raises(OptionsError, match="workers"):
        run_experiment(_trials.noisy, GRID, trials=1, seed=1, results=tmp_path / "x.jsonl", workers=0)
    with pytest.raises(OptionsError, match="pair_by"):
        trial_specs(GRID, 1, 1, pair_by=["nope"])
    with pytest.raises(OptionsError, match="distinct"):
        trial_specs(GRID + GRID[:1], 1, 1)
    with pytest.raises(OptionsError, match="empty"):
        trial_specs([], 1, 1)
    with pytest.raises(ValueError, match="mapping"):
        run_experiment(_trials.not_a_mapping, GRID, trials=1, seed=1, results=tmp_path / "y.jsonl", workers=1)
