"""The runner under damage and interruption: damaged results files, SIGTERM/SIGINT, two writers."""

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from needle_opt.experiments.runner import ExperimentInterrupted, load_records, run_experiment
from needle_opt.experiments.results_file import ResultsBusyError

from . import _stoppable_trials, _trials

ROOT = Path(__file__).resolve().parents[1]
GRID = [{"offset": float(o), "arm": arm} for o in (0.0, 1.0, 2.0) for arm in ("a", "b")]


class _Counting:
    """Counts the trials a run actually executes (workers=1 runs in this process)."""

    def __init__(self):
        self.keys = []

    def __call__(self, condition, rng):
        self.keys.append((condition["offset"], condition["arm"]))
        return _trials.noisy(condition, rng)


@pytest.mark.parametrize("damage", [b'{"offset": 1.0, "arm": "b", "tri\n', b"\xff\xfe\x00 not json \x80\n"], ids=["torn json", "invalid bytes"])
def test_a_damaged_line_in_the_middle_loses_one_trial_not_the_rest(tmp_path, caplog, damage):
    clean = run_experiment(_trials.noisy, GRID, trials=4, seed=5, results=tmp_path / "clean.jsonl", workers=1)
    file = tmp_path / "r.jsonl"
    run_experiment(_trials.noisy, GRID, trials=4, seed=5, results=file, workers=1)
    lines = file.read_bytes().splitlines(keepends=True)
    lines[10] = damage  # line 11 of 24
    file.write_bytes(b"".join(lines))
    counting = _Counting()
    with caplog.at_level(logging.WARNING):
        resumed = run_experiment(counting, GRID, trials=4, seed=5, results=file, workers=1)
    assert resumed == clean
    assert len(counting.keys) == 1  # only the lost trial ran again
    assert len(file.read_bytes().splitlines()) == 24
    assert (tmp_path / "r.jsonl.bad").read_bytes() == damage
    assert "line 11" in caplog.text and "r.jsonl.bad" in caplog.text


def _start(script_args, results, signal_ready_lines):
    script = (
        "import json, sys\n"
        "from needle_opt.experiments.runner import ExperimentInterrupted, run_experiment\n"
        "from tests import _stoppable_trials\n"
        "grid = [{'_sleep': 0.3, 'i': i} for i in range(40)]\n"
        "try:\n"
        f"    run_experiment(_stoppable_trials.sleepy, grid, trials=1, seed=1, results={str(results)!r}, workers=int(sys.argv[1]))\n"
        "except ExperimentInterrupted as exc:\n"
        "    print(exc, file=sys.stderr)\n"
        "    sys.exit(128 + exc.signal_number)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, *script_args], cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
        stderr=subprocess.PIPE, text=True,
    )
    deadline = time.time() + 60
    while time.time() < deadline and not (results.exists() and results.read_text().count("\n") >= signal_ready_lines):
        time.sleep(0.02)
    return proc


def _children(pid):
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as handle:
            return handle.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
@pytest.mark.slow
def test_a_signal_stops_the_pool_cleanly(tmp_path, sig):
    results = tmp_path / "r.jsonl"
    proc = _start(["2"], results, 3)
    workers = _children(proc.pid)
    assert len(workers) >= 2
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + sig
    assert err.strip().count("\n") == 0 and f"stopped by {signal.Signals(sig).name}" in err, err
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.05)
    assert not any(_alive(p) for p in workers), "orphaned pool workers"
    saved = load_records(results)
    assert 3 <= len(saved) < 40
    assert results.read_bytes().endswith(b"\n")  # no torn line
    # the next run does only the rest (quickly: the sleep is context, not identity)
    again = run_experiment(_stoppable_trials.sleepy, [{"_sleep": 0.0, "i": i} for i in range(40)], trials=1, seed=1, results=results, workers=1)
    assert len(again) == 40 and len(results.read_text().splitlines()) == 40
    kept = {r["_key"]: r for r in again}
    assert all(kept[r["_key"]] == r for r in saved)  # the finished trials were kept, not redone


@pytest.mark.slow
def test_a_second_run_on_the_same_results_file_is_refused(tmp_path):
    results = tmp_path / "r.jsonl"
    proc = _start(["1"], results, 1)
    try:
        with pytest.raises(ResultsBusyError, match="being written by another run"):
            run_experiment(_trials.noisy, GRID, trials=1, seed=1, results=results, workers=1)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    assert proc.returncode == 128 + signal.SIGTERM
    assert all(json.loads(line)["_key"] for line in results.read_text().splitlines())


def test_interrupted_message_is_one_line_with_the_counts():
    exc = ExperimentInterrupted(signal.SIGTERM, 12, 48, "out/r.jsonl")
    assert str(exc) == "stopped by SIGTERM: 12 of 48 trials saved in out/r.jsonl; run again to resume"
    assert isinstance(exc, KeyboardInterrupt)


def test_the_cli_turns_an_interrupted_study_into_one_line_and_128_plus_the_signal(monkeypatch, capsys):
    from needle_opt.app import cli

    def interrupted(*args, **kwargs):
        raise ExperimentInterrupted(signal.SIGTERM, 3, 9, "out/controllers.jsonl")

    monkeypatch.setattr(cli, "run_study", interrupted)  # no study runs: only the exit path is tested
    assert cli.main(["study", "controllers"]) == 128 + signal.SIGTERM
    err = capsys.readouterr().err
    assert err == "needle-opt: stopped by SIGTERM: 3 of 9 trials saved in out/controllers.jsonl; run again to resume\n"
