"""Reading needle-opt's own text files (scenes, plans, paths): UTF-8, bounded size, one-line errors."""

from __future__ import annotations

import os
from pathlib import Path as FilePath

from needle_opt.errors import ScenarioError

#: Largest text file read (bytes): scene, plan and path files are small; a huge one is a mistake.
MAX_TEXT_FILE_BYTES = 20_000_000


def file_name(file: str | FilePath, what: str, error: type[Exception] = ScenarioError) -> FilePath:
    """``file`` as a path, or ``error`` naming ``what`` when it is not a non-empty str or path."""
    if not isinstance(file, (str, os.PathLike)) or not str(file):
        raise error(f"{what} must be a file name (str or path), got {file!r:.80} ({type(file).__name__})")
    return FilePath(file)


def check_regular_file(file: str | FilePath, what: str, error: type[Exception] = ScenarioError) -> os.stat_result:
    """``os.stat`` of an input file, or ``error`` in one line when it is missing, unreadable or not
    a regular file: a named pipe would block the read forever and a device (``/dev/zero``,
    ``/dev/urandom``) never ends, so neither is opened."""
    import stat as stat_module

    try:
        stat = os.stat(file)
    except OSError as exc:
        raise error(f"cannot read {what} {str(file)!r}: {exc.strerror or exc}") from None
    if not stat_module.S_ISREG(stat.st_mode):
        kind = "a directory" if stat_module.S_ISDIR(stat.st_mode) else "a named pipe" if stat_module.S_ISFIFO(stat.st_mode) else "a device or socket"
        raise error(f"cannot read {what} {str(file)!r}: it is {kind}, not a regular file")
    return stat


def read_text_file(file: str | FilePath, what: str, error: type[Exception] = ScenarioError, max_bytes: int = MAX_TEXT_FILE_BYTES) -> str:
    """Read a UTF-8 text file (a byte-order mark is accepted) or raise ``error`` in one line."""
    path = file_name(file, what, error)
    check_regular_file(path, what, error)
    try:
        # read at most max_bytes + 1: a device such as /dev/zero reports size 0 and never ends
        with path.open("rb") as handle:
            raw = handle.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"cannot read {what} {str(file)!r}: {exc.strerror or exc}") from None
    if len(raw) > max_bytes:
        raise error(f"{what} {str(file)!r} is larger than the {max_bytes} bytes a {what} may have")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise error(f"{what} {str(file)!r} is not UTF-8 text (byte {exc.start}: {raw[exc.start:exc.start + 1]!r})") from None


def file_state(file: str | FilePath, what: str, error: type[Exception] = ScenarioError) -> tuple[str, float, int]:
    """``(path, mtime, size)`` of an input file, the key of the per-file memo caches (a changed file
    is read again); raises ``error`` in one line when it cannot be read."""
    stat = check_regular_file(file, what, error)
    return (str(file), stat.st_mtime, stat.st_size)


def optional_import(module: str, need: str, error: type[Exception] = ScenarioError, extra: str = "anatomy"):
    """Import a module of an optional extra (``anatomy`` by default), or raise ``error`` saying how
    to install it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:  # pragma: no cover - the optional extra
        raise error(f"{module} is not installed ({need}): install the {extra} extra with pip install 'needle-opt[{extra}]'") from None


def parse_toml(text: str, where: str, error: type[Exception] = ScenarioError) -> dict:
    """The tables of a TOML text, or ``error`` in one line naming ``where`` (also for deep nesting)."""
    import tomllib

    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"malformed TOML in {where}, not valid TOML: {exc}") from None
    except RecursionError:
        raise error(f"malformed TOML in {where}, not valid TOML: nested too deeply") from None
