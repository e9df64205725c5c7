"""The JSON-lines results file of an experiment: read what is good, set aside what is not, one writer.

One record per line, each a JSON object with a ``_key``. Damage is expected (a kill mid-write leaves
a torn last line; a disk or an editor can garble a line anywhere), and finished trials are expensive,
so reading never throws good records away:

* every line that parses is kept, wherever the damage is;
* unreadable lines (invalid JSON or UTF-8, not an object, no ``_key``, a torn end) and repeated keys
  are moved to ``<file>.bad`` (appended, with a logged warning naming the line numbers), and the
  results file is rewritten atomically with the good lines only, so the run can append again and
  the lost trials are simply run again;
* :func:`lock` makes a second run on the same results file fail at once with a clear message,
  instead of two writers interleaving (duplicated trials, torn lines).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Iterator

from needle_opt._files import file_name
from needle_opt.errors import InvalidInputError

__all__ = ["ResultsBusyError", "ReadResult", "read", "repair", "lock"]

log = logging.getLogger(__name__)


class ResultsBusyError(InvalidInputError):
    """Another run holds the results file (two studies writing one file at once)."""


@dataclass(frozen=True)
class ReadResult:
    """Records of a results file and what could not be read.

    Attributes
    ----------
    records : list of dict
        Good records in file order (first occurrence of each ``_key``).
    bad : list of (int, bytes)
        1-based line number and raw bytes of every line set aside.
    """

    records: list[dict] = field(default_factory=list)
    bad: list[tuple[int, bytes]] = field(default_factory=list)


def _parse(line: bytes) -> dict | None:
    if not line.endswith(b"\n"):
        return None  # torn write
    try:
        record = json.loads(line)
    except ValueError:  # JSONDecodeError and UnicodeDecodeError alike
        return None
    if not isinstance(record, dict) or not isinstance(record.get("_key"), str):
        return None
    return record


def read(file: str | FilePath) -> ReadResult:
    """Parse ``file`` line by line (a missing file has no records); never modifies it."""
    return _scan(file_name(file, "results file", InvalidInputError))[0]


def _scan(file: FilePath) -> tuple[ReadResult, list[bytes]]:
    """The parsed file and its good lines, byte for byte."""
    if not file.exists():
        return ReadResult(), []
    records, good, bad, seen = [], [], [], set()
    for number, line in enumerate(file.read_bytes().splitlines(keepends=True), start=1):
        record = _parse(line)
        if record is None or record["_key"] in seen:
            if line.strip():  # blank lines are not worth a warning
                bad.append((number, line))
            continue
        seen.add(record["_key"])
        records.append(record)
        good.append(line)
    return ReadResult(records, bad), good


def repair(file: str | FilePath) -> ReadResult:
    """:func:`read`, then move any bad lines to ``<file>.bad`` and rewrite ``file`` without them.

    The rewrite goes through a temporary file and :func:`os.replace`, so a crash in between leaves
    either the old or the new file, never a half-written one. Call it holding :func:`lock`.
    """
    file = file_name(file, "results file", InvalidInputError)
    result, good = _scan(file)
    if not result.bad:
        return result
    aside = file.with_name(file.name + ".bad")
    with aside.open("ab") as handle:
        for _, line in result.bad:
            handle.write(line if line.endswith(b"\n") else line + b"\n")
    numbers = ", ".join(str(n) for n, _ in result.bad[:10]) + (" ..." if len(result.bad) > 10 else "")
    log.warning(
        "%s: set aside %d unreadable or repeated line(s) (line %s) to %s; kept %d good record(s); the affected trials will run again",
        file, len(result.bad), numbers, aside, len(result.records),
    )
    temporary = file.with_name(file.name + ".tmp")
    with temporary.open("wb") as handle:
        handle.writelines(good)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, file)
    return result


@contextlib.contextmanager
def lock(file: str | FilePath) -> Iterator[None]:
    """Hold an exclusive lock on ``file`` (through ``<file>.lock``) or raise :class:`ResultsBusyError`.

    The lock is an OS advisory lock (``flock``): the kernel drops it when the holder exits, however
    it exits, so a killed run never leaves a stale lock behind.
    """
    file = file_name(file, "results file", InvalidInputError)
    path = file.with_name(file.name + ".lock")
    handle = path.open("a")
    try:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise ResultsBusyError(
                f"results file {str(file)!r} is being written by another run (lock {path.name} held); "
                "wait for it to finish or write to another folder"
            ) from None
        yield
    finally:
        handle.close()
