"""Helpers shared by the study scripts: output folders, markdown tables, progress bars."""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import matplotlib

matplotlib.use("Agg")  # studies write files only


def out_dir(path: str | Path) -> Path:
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def write_csv(file: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Rows as CSV, each column named with its unit (``final_error_mm``; see needle_opt.app.units)."""
    from needle_opt.app.units import with_units

    rows = [with_units(r) for r in rows]
    with file.open("w", newline="") as handle:
        fields = list(dict.fromkeys(key for row in rows for key in row))  # every row's columns, first-seen order
        writer = csv.DictWriter(handle, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(rows)


def markdown_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    columns = list(columns or rows[0])
    lines = ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row[c]) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def progress(iterable: Iterable, total: int, desc: str):
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, disable=not sys.stderr.isatty(), leave=False)


def run_script(main) -> None:
    """Run a study's ``main()`` as a script: a stop by SIGINT/SIGTERM (finished trials are saved) or
    bad input ends with one line on stderr and a non-zero exit status, not a traceback."""
    from needle_opt.errors import InvalidInputError
    from needle_opt.experiments.runner import ExperimentInterrupted

    name = Path(sys.argv[0]).name
    try:
        sys.exit(main())
    except ExperimentInterrupted as exc:
        print(f"{name}: {exc}", file=sys.stderr)
        sys.exit(128 + exc.signal_number)
    except InvalidInputError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        sys.exit(2)


#: The scenes a study's ``--scene`` chooses from: the embedded DBS scene and the MNI-template brain.
SCENES = ("dbs", "mni")


def check_scene(name: str) -> str:
    """``name`` if it is one of :data:`SCENES`; otherwise an OptionsError (one line, exit 2 in a script)."""
    from needle_opt.errors import OptionsError

    if name not in SCENES:
        raise OptionsError(f"--scene must be one of {list(SCENES)}, got {name!r}")
    return name
