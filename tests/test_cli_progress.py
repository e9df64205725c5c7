"""CLI progress: long work shows that it runs, and reported times are wall times."""

from __future__ import annotations

import io
import time

from needle_opt.app.progress import Progress


def test_a_log_gets_a_line_when_a_stage_starts_and_its_wall_time_when_it_ends():
    stream = io.StringIO()
    progress = Progress(stream)  # a StringIO is not a terminal: plain lines
    assert not progress.live
    with progress.stage("smoothing"):
        assert stream.getvalue() == "smoothing ...\n"  # visible before the work ends
        time.sleep(0.2)
    lines = stream.getvalue().splitlines()
    assert lines[1].startswith("smoothing: done in ")
    # the reported time is the wall time of the block, not a solver's own clock
    assert progress.stages["smoothing"] >= 0.2
    assert float(lines[1].split()[-2]) >= 0.2
    assert progress.elapsed >= progress.stages["smoothing"]


def test_loops_report_each_tenth_in_a_log():
    stream = io.StringIO()
    items = list(Progress(stream).iterate(range(20), 20, "trials"))
    assert items == list(range(20))
    lines = stream.getvalue().splitlines()
    assert lines[0] == "trials: 0/20"
    assert [line.split()[1] for line in lines[1:]] == [f"{k}/20" for k in range(2, 21, 2)]


def test_a_terminal_gets_a_live_bar_that_ticks_during_a_blocking_call():
    stream = io.StringIO()
    progress = Progress(stream, live=True)
    with progress.stage("planning"):
        # a blocking call never updates the bar: the ticker redraws it on its own (every 0.5 s)
        deadline = time.monotonic() + 20.0
        while stream.getvalue().count("planning:") < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert stream.getvalue().count("planning:") >= 3  # the first draw and two refreshes
    text = stream.getvalue()
    assert "planning: done in" in text
    assert list(progress.iterate(range(3), 3, "trials")) == [0, 1, 2]


def test_quiet_writes_nothing():
    stream = io.StringIO()
    progress = Progress(stream, quiet=True)
    with progress.stage("x"):
        pass
    assert list(progress.iterate([1, 2], 2, "y")) == [1, 2]
    assert stream.getvalue() == ""
    assert progress.done().startswith("done in ")


def test_the_command_clock_starts_with_the_process():
    import subprocess
    import sys

    # load progress.py on its own (stdlib only) so the child does not spend seconds importing numpy
    from needle_opt.app import progress as module

    code = (
        "import importlib.util, time; time.sleep(1.0); "
        f"spec = importlib.util.spec_from_file_location('p', {module.__file__!r}); m = importlib.util.module_from_spec(spec); "
        "spec.loader.exec_module(m); print(m.process_age())"
    )
    age = float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
    assert age >= 1.0  # the sleep before the call is counted, not only what follows it
    assert Progress(io.StringIO(), age=5.0).elapsed >= 5.0
