"""Progress for the command line: a live tqdm bar on a terminal, one plain line per stage otherwise.

Long work (a failing plan, a minute of smoothing, a study) must show that it is running, and the
times it reports must be wall times of what the user waited for — not a solver's internal clock.
:class:`Progress` owns both: :meth:`Progress.stage` wraps one blocking call (a bar with elapsed time
that refreshes on its own on a terminal; a ``... started`` / ``... done in 7.1 s`` line pair in a log),
:meth:`Progress.iterate` wraps a loop, and :attr:`Progress.elapsed` is the wall time since the
command began.
"""

from __future__ import annotations

import sys
import threading
import time
from contextlib import contextmanager
from typing import Any, Iterable, Iterator, TextIO

__all__ = ["Progress", "process_age"]


def process_age() -> float:
    """Seconds since this process imported needle_opt (imports of numpy, CasADi and matplotlib included).

    A command's "done in" must count what the user waited for, and a CLI spends seconds importing
    before ``main`` runs. The clock starts at the first import of needle_opt, not at the process's
    start in ``/proc``: a process id can carry the time of a shell that ran other commands and then
    ``exec``-ed this one. The interpreter's own start-up before that import (~0.02 s) is not counted."""
    import needle_opt

    return max(0.0, time.perf_counter() - needle_opt._IMPORTED_AT)


class Progress:
    """Stage and loop progress of one command, written to ``stream`` (standard error by default).

    Parameters
    ----------
    stream : text stream, optional
        Where progress goes (default ``sys.stderr``, so standard output keeps only results).
    live : bool, optional
        Draw live tqdm bars (default: when ``stream`` is a terminal).
    quiet : bool
        Write nothing.
    age : float
        Seconds the command had already run when this object was made (see :func:`process_age`).
    """

    def __init__(self, stream: TextIO | None = None, live: bool | None = None, quiet: bool = False, age: float = 0.0) -> None:
        self.stream = sys.stderr if stream is None else stream
        isatty = getattr(self.stream, "isatty", None)
        self.live = bool(isatty and isatty()) if live is None else bool(live)
        self.quiet = quiet
        self.start = time.perf_counter() - age
        #: Wall time (s) of each finished stage, by name, in order.
        self.stages: dict[str, float] = {}

    @property
    def elapsed(self) -> float:
        """Wall time since this command began, s."""
        return time.perf_counter() - self.start

    def line(self, text: str) -> None:
        """One progress line (not a result: results go to standard output)."""
        if not self.quiet:
            print(text, file=self.stream, flush=True)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Report a blocking piece of work: its start, that it is still running, and its wall time."""
        began = time.perf_counter()
        if self.quiet:
            yield
        elif self.live:
            from tqdm import tqdm

            bar = tqdm(total=None, desc=name, file=self.stream, bar_format="{desc}: {elapsed}", leave=False)
            stop = threading.Event()

            def tick() -> None:  # a blocking call never updates the bar: refresh its clock from here
                while not stop.wait(0.5):
                    bar.refresh()

            ticker = threading.Thread(target=tick, daemon=True)
            ticker.start()
            try:
                yield
            finally:
                stop.set()
                ticker.join()
                bar.close()
        else:
            self.line(f"{name} ...")
            yield
        seconds = time.perf_counter() - began
        self.stages[name] = seconds
        if not self.quiet:
            self.line(f"{name}: done in {_duration(seconds)}")

    def iterate(self, iterable: Iterable[Any], total: int | None, desc: str) -> Iterator[Any]:
        """Yield from ``iterable`` with a bar on a terminal, or a line at each tenth of ``total``."""
        began = time.perf_counter()
        if self.quiet:
            yield from iterable
        elif self.live:
            from tqdm import tqdm

            yield from tqdm(iterable, total=total, desc=desc, file=self.stream, leave=False)
        else:
            self.line(f"{desc}: 0/{total if total is not None else '?'}")
            marks = set() if not total else {max(1, round(total * k / 10)) for k in range(1, 11)}
            done = 0
            for item in iterable:
                yield item
                done += 1
                if done in marks:
                    self.line(f"{desc}: {done}/{total} ({_duration(time.perf_counter() - began)})")
        self.stages[desc] = time.perf_counter() - began

    def done(self) -> str:
        """The closing line: the wall time of the whole command."""
        return f"done in {_duration(self.elapsed)}"


def _duration(seconds: float) -> str:
    # the same precision as the smoothing's solve time below 10 s, so rounding never inverts an order
    if seconds < 10:
        return f"{seconds:.2f} s"
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, rest = divmod(seconds, 60)
    return f"{int(minutes)} min {rest:.0f} s"
