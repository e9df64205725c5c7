"""The README's "Results" section, rebuilt from the results pages the studies write.

The README holds one headline table per study between two markers::

    <!-- results: written from docs/results/ by the studies; edit the pages' studies, not this -->
    ...
    <!-- /results -->

Each table is the headline of the study's main results page (the table after the page's
``<!-- headline -->`` marker, else its first table after the provenance), with a line naming the
page, the command, the commit and the date it was written. A study that writes its page into
``docs/results/`` of the source checkout refreshes this section (:func:`refresh`), so the README
never shows a table its page does not hold; ``needle-opt study all`` therefore regenerates both.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = ROOT / "docs" / "results"

BEGIN = "<!-- results: written from docs/results/ by the studies; edit the pages' studies, not this -->"
END = "<!-- /results -->"
HEADLINE = "<!-- headline -->"
#: Rows of a headline table shown in the README at most; the rest are on the page.
MAX_ROWS = 10
#: The README's length limit: :func:`refresh` shows fewer rows per table rather than exceed it.
MAX_README_LINES = 300


def _runs() -> tuple[dict[str, str], list[tuple[str, str, tuple]]]:
    from needle_opt.app.cli import ALL_RUNS, STUDIES

    return STUDIES, list(ALL_RUNS)


def _title(text: str, default: str) -> str:
    return next((line[2:].strip() for line in text.splitlines() if line.startswith("# ")), default)


def provenance_rows(text: str) -> dict[str, str]:
    """The provenance table of a results page as ``{key: value}``."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0] in ("command", "seeds", "needle-opt version", "git commit", "date (UTC)", "machine", "wall time"):
            rows[cells[0]] = cells[1]
    return rows


def _tables(lines: list[str]) -> list[tuple[int, list[str]]]:
    """Markdown tables in ``lines``: (index of the first line, the table's lines)."""
    found, current, start = [], [], 0
    for i, line in enumerate(lines + [""]):
        if line.startswith("|"):
            if not current:
                start = i
            current.append(line)
        elif current:
            found.append((start, current))
            current = []
    return found


def headline_table(text: str, max_rows: int = MAX_ROWS) -> tuple[list[str], int]:
    """The headline table of a results page: its lines (at most ``max_rows`` body rows) and the
    number of rows left out.

    The table after the page's ``<!-- headline -->`` marker, else the first table that is not the
    provenance table.
    """
    lines = text.splitlines()
    tables = [(i, t) for i, t in _tables(lines) if not t[0].startswith("| provenance |")]
    if not tables:
        return [], 0
    marker = next((i for i, line in enumerate(lines) if line.strip() == HEADLINE), None)
    start, table = next(((i, t) for i, t in tables if marker is not None and i > marker), tables[0])
    head, body = table[:2], table[2:]
    return head + body[:max_rows], max(0, len(body) - max_rows)


def page_of(pages: Path, run: str) -> Path:
    """The results page of a run of :data:`needle_opt.app.cli.ALL_RUNS` (``table1-mni`` writes
    ``table1_mni.md``)."""
    for stem in (run, run.replace("-", "_")):
        if (pages / f"{stem}.md").exists():
            return pages / f"{stem}.md"
    return pages / f"{run.replace('-', '_')}.md"


def _short_commit(value: str) -> str:
    match = re.match(r"([0-9a-f]{40})(.*)", value)
    return f"`{match.group(1)[:10]}`{match.group(2)}" if match else value


def render(pages: Path = PAGES, link_prefix: str = "docs/results/", max_rows: int = MAX_ROWS) -> str:
    """The README's results section (between the markers) from the pages in ``pages``."""
    studies, runs = _runs()
    blocks = []
    for study in studies:
        own = [name for name, s, _ in runs if s == study]
        if not own:
            continue
        main, others = own[0], own[1:]
        page = page_of(pages, main)
        link = f"[{link_prefix}{page.name}]({link_prefix}{page.name})"
        if not page.exists():
            blocks.append(f"**`{study}`**: no page yet; `needle-opt study {study}` writes {link}.")
            continue
        text = page.read_text(encoding="utf-8")
        rows = provenance_rows(text)
        lines = [f"### {_title(text, study)}"]
        lines.append(
            f"From {link}: {rows.get('command', '')}, "
            f"needle-opt {rows.get('needle-opt version', '?')}, commit {_short_commit(rows.get('git commit', '?'))}, "
            f"{rows.get('date (UTC)', '?')} UTC."
        )
        more = [f"[{_title(p.read_text(encoding='utf-8'), p.stem)}]({link_prefix}{p.name})"
                for p in (page_of(pages, o) for o in others) if p.exists()]
        if more:
            lines[-1] += " Also: " + "; ".join(more) + "."
        table, left_out = headline_table(text, max_rows)
        if left_out:
            lines[-1] += f" The page has {left_out} more rows."
        if table:
            lines += [""] + table
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def section(readme_text: str) -> str | None:
    """The README's current results section (between the markers), or None without markers."""
    if BEGIN not in readme_text or END not in readme_text:
        return None
    return readme_text.split(BEGIN, 1)[1].split(END, 1)[0].strip("\n")


def rebuilt(text: str, pages: Path = PAGES) -> str | None:
    """``text`` (a README) with its results section rebuilt from ``pages``: the most rows per table
    (up to :data:`MAX_ROWS`) that keep it within :data:`MAX_README_LINES`; None without markers."""
    if section(text) is None:
        return None
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    for max_rows in range(MAX_ROWS, 0, -1):
        new = f"{head}{BEGIN}\n{render(pages, max_rows=max_rows)}\n{END}{tail}"
        if len(new.splitlines()) <= MAX_README_LINES:
            break
    return new


def refresh(readme: Path = README, pages: Path = PAGES) -> bool:
    """Rewrite the README's results section from ``pages`` (:func:`rebuilt`); True when it changed."""
    if not readme.exists():
        return False
    text = readme.read_text(encoding="utf-8")
    new = rebuilt(text, pages)
    if new is None or new == text:
        return False
    readme.write_text(new, encoding="utf-8")
    return True


if __name__ == "__main__":
    print("README results section " + ("rewritten" if refresh() else "already current"))
