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


def test_the_command_clock_counts_this_process_only():
    """The clock starts at the import of needle_opt (imports counted), not at the process id's start:
    a shell that sleeps and then ``exec``-s the command passes its own time on in /proc."""
    import shlex
    import subprocess
    import sys
    import time

    code = (
        "import time; t0 = time.perf_counter(); from needle_opt.app.progress import process_age; imported = time.perf_counter() - t0; "
        "time.sleep(0.5); print(process_age(), imported + 0.5)"
    )
    began = time.perf_counter()
    out = subprocess.run(["sh", "-c", f"sleep 1.5; exec {shlex.quote(sys.executable)} -c {shlex.quote(code)}"], capture_output=True, text=True, check=True).stdout
    wall = time.perf_counter() - began
    age, lower = map(float, out.split())
    assert age >= lower - 0.05  # the imports and the sleep after them are counted (less finding the package)
    assert age <= wall - 1.5  # the shell's sleep before exec is not (it was with the /proc start time)
    assert Progress(io.StringIO(), age=5.0).elapsed >= 5.0
