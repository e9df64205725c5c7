"""Helpers shared by the study scripts: output folders, markdown tables, progress bars."""

from __future__ import annotations

import csv
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import matplotlib

matplotlib.use("Agg")  # studies write files only

from needle_opt.app.cli import OneLineParser, at_least  # noqa: E402  (the studies' parsers and counts)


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


#: The source checkout's docs folder (absent in an installed wheel).
_REPO = Path(__file__).resolve().parent.parent


def default_pages_dir() -> Path:
    """Where results pages go by default: ``$NEEDLE_OPT_PAGES`` if set, else ``docs/results`` of the
    source checkout, else ``./results-pages``."""
    import os

    if os.environ.get("NEEDLE_OPT_PAGES"):
        return Path(os.environ["NEEDLE_OPT_PAGES"])
    docs = _REPO / "docs"
    return docs / "results" if (docs / "architecture.md").exists() else Path("results-pages")


def study_command(name: str, argv: Sequence[str] | None) -> str:
    """The exact ``needle-opt study NAME ...`` command of a run (``argv`` None: this process's arguments)."""
    import shlex

    args = list(sys.argv[1:] if argv is None else argv)
    return shlex.join(["needle-opt", "study", name, *args])


def git_commit(folder: Path = _REPO) -> str:
    """The commit of the checkout holding ``folder`` (with "+ uncommitted changes" when dirty), or
    "not a git checkout"."""
    import subprocess

    try:
        head = subprocess.run(["git", "-C", str(folder), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if head.returncode != 0:
            return "not a git checkout"
        # the studies' own outputs (the results pages, the README's tables) do not make the code dirty
        dirty = subprocess.run(["git", "-C", str(folder), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)docs/results", ":(exclude)README.md"], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return "not a git checkout"
    return head.stdout.strip() + (" + uncommitted changes" if dirty.stdout.strip() else "")


def provenance(command: str, seeds: str, wall_seconds: float) -> list[tuple[str, str]]:
    """The provenance rows of a results page: command, seeds, version, commit, date, machine, wall time."""
    import datetime
    import os
    import platform

    from needle_opt import __version__

    return [
        ("command", f"`{command}`"),
        ("seeds", seeds),
        ("needle-opt version", __version__),
        ("git commit", git_commit()),
        ("date (UTC)", datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")),
        ("machine", f"{platform.platform()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"),
        ("wall time", f"{wall_seconds:.1f} s"),
    ]


def write_results_page(
    name: str,
    title: str,
    sections: Sequence[tuple[str, str]],
    *,
    command: str,
    seeds: str,
    wall_seconds: float,
    figures: Sequence[str | Path] = (),
    pages_dir: str | Path | None = None,
    intro: str = "",
    headline: int = 0,
) -> Path:
    """Write the results page ``PAGES/<name>.md`` of a study run and copy its figures beside it.

    Parameters
    ----------
    name : str
        Page file stem (``table1`` writes ``table1.md``).
    title : str
        The page's heading.
    sections : sequence of (heading, markdown)
        The page's body, in order; a heading of ``""`` puts the text under the title.
    command : str
        The exact command that produced the results (:func:`study_command`).
    seeds : str
        The seeds of the run, in words (``"study seed 1; trial seeds SeedSequence(1) children"``).
    wall_seconds : float
        Wall time of the run, s.
    figures : sequence of paths
        PNG files the run wrote; copied to ``PAGES/figures/`` and shown at the end of the page.
    pages_dir : path, optional
        Folder of the pages (default :func:`default_pages_dir`).
    intro : str
        What the study measures (markdown), above the provenance table.
    headline : int
        Index of the section whose (first) table is the study's headline, the table the README
        shows (``studies._readme``).

    Returns
    -------
    Path
        The page written.
    """
    import shutil

    pages = Path(pages_dir) if pages_dir is not None else default_pages_dir()
    (pages / "figures").mkdir(parents=True, exist_ok=True)
    lines = [f"# {title}", ""]
    if intro:
        lines += [intro.strip(), ""]
    lines += ["| provenance | |", "|---|---|"]
    lines += [f"| {key} | {value} |" for key, value in provenance(command, seeds, wall_seconds)]
    lines.append("")
    from studies._readme import HEADLINE, PAGES, refresh

    for index, (heading, text) in enumerate(sections):
        if heading:
            lines += [f"## {heading}", ""]
        if index == headline:
            lines += [HEADLINE, ""]
        lines += [text.strip(), ""]
    shown = []
    for figure in figures:
        figure = Path(figure)
        if not figure.exists():
            continue
        target = pages / "figures" / figure.name
        if figure.resolve() != target.resolve():
            shutil.copyfile(figure, target)
        shown.append(f"![{figure.stem.replace('_', ' ')}](figures/{figure.name})")
    if shown:
        lines += ["## Figures", "", *[s + "\n" for s in shown]]
    page = pages / f"{name}.md"
    page.write_text("\n".join(lines).rstrip() + "\n")
    if pages.resolve() == PAGES.resolve():
        refresh(pages=pages)  # the README's headline tables follow the pages of the checkout
    return page


def study_parser(prog: str | None, description: str | None):
    """A study's argument parser: its errors are one line (exit code 2), as every needle-opt
    command's; give its counts the type :func:`at_least` so a bad one fails before any work."""
    import argparse

    return OneLineParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)


def add_page_option(parser) -> None:
    """The ``--pages DIR`` option every study has (where its results page goes)."""
    parser.add_argument("--pages", default=None, help="folder of the results page and its figures (default: $NEEDLE_OPT_PAGES if set, else docs/results of the source checkout, else ./results-pages)")
