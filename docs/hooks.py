"""MkDocs hooks of the needle-opt docs site (``hooks:`` in ``mkdocs.yml``).

* ``on_config``: every ``docs/guide/*.md`` and ``docs/results/*.md`` page is in the navigation,
  also pages added after ``mkdocs.yml`` was written (a guide page a feature brings, a results
  page a study writes), so ``mkdocs build --strict`` never fails on a page it does not list;
* ``on_pre_build``: ``docs/reference/cli.md`` is regenerated from the argument parsers when stale;
* ``on_files``: the API reference pages (one per package room, every public module of it) are
  generated from the source tree, so a new module is documented without editing the docs;
* ``on_page_markdown``: the results index lists the results pages present, with the command of each.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent

#: Guide pages in reading order; other guide pages follow alphabetically.
GUIDE_ORDER = (
    "scenes-and-anatomy", "planning", "fixed-start-planning", "smoothing", "closed-loop", "calibration",
    "studies", "openigtlink", "slicer",
)

#: API reference pages: (page, title, package, modules listed first, excluded modules).
API_PAGES = (
    ("needle_opt", "needle_opt (the everyday API)", "needle_opt", ("needle_opt.errors", "needle_opt.needle", "needle_opt.plan", "needle_opt.interfaces", "needle_opt.smoothing", "needle_opt.reference_paths"), ()),
    ("model", "needle_opt.model", "needle_opt.model", (), ()),
    ("world", "needle_opt.world", "needle_opt.world", (), ()),
    ("estimation", "needle_opt.estimation", "needle_opt.estimation", (), ()),
    ("loop", "needle_opt.loop", "needle_opt.loop", (), ()),
    ("experiments", "needle_opt.experiments", "needle_opt.experiments", (), ()),
    ("app", "needle_opt.app", "needle_opt.app", (), ("needle_opt.app.cli",)),
    ("rrt", "rrt (planners)", "rrt", (), ()),
    ("mpc", "mpc (controllers)", "mpc", (), ()),
)


def _title(page: Path) -> str:
    for line in page.read_text(encoding="utf-8").splitlines():
        if line.startswith("# "):
            return line[2:].strip()
    return page.stem.replace("-", " ")


def _section(nav: list, title: str) -> list | None:
    for item in nav:
        if isinstance(item, dict) and title in item and isinstance(item[title], list):
            return item[title]
    return None


def _listed(entries: list) -> set[str]:
    found = set()
    for item in entries:
        values = item.values() if isinstance(item, dict) else [item]
        for value in values:
            if isinstance(value, str):
                found.add(value)
            elif isinstance(value, list):
                found |= _listed(value)
    return found


def guide_pages(docs: Path = DOCS) -> list[str]:
    """``guide/*.md`` in reading order (:data:`GUIDE_ORDER`, then alphabetical)."""
    names = sorted(p.stem for p in (docs / "guide").glob("*.md"))
    ordered = [n for n in GUIDE_ORDER if n in names] + [n for n in names if n not in GUIDE_ORDER]
    return [f"guide/{n}.md" for n in ordered]


def results_pages(docs: Path = DOCS) -> list[str]:
    """``results/*.md`` besides the index, alphabetical."""
    return [f"results/{p.name}" for p in sorted((docs / "results").glob("*.md")) if p.name != "index.md"]


def on_config(config, **kwargs):
    nav = config.nav or []
    for title, pages in (("User guide", guide_pages()), ("Results", results_pages())):
        section = _section(nav, title)
        if section is None:
            continue
        listed = _listed(section)
        section.extend({_title(DOCS / p): p} for p in pages if p not in listed)
    return config


def on_pre_build(config, **kwargs):
    sys.path.insert(0, str(DOCS))
    try:
        import gen_cli
    finally:
        sys.path.remove(str(DOCS))
    gen_cli.write()


def _source_dir(package: str) -> Path:
    spec = importlib.util.find_spec(package)
    if spec is None or spec.origin is None:
        raise RuntimeError(f"cannot find the package {package!r} to document")
    return Path(spec.origin).parent


def public_modules(package: str) -> list[str]:
    """Every public module under ``package`` (no ``_private`` part), in path order; the package's
    own ``__init__`` first."""
    base = _source_dir(package)
    names = []
    for file in sorted(base.rglob("*.py")):
        parts = file.relative_to(base).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts) or "__pycache__" in file.parts:
            continue
        names.append(".".join((package, *parts)))
    return names


def api_page(title: str, package: str, first: tuple = (), exclude: tuple = ()) -> str:
    lines = [f"# {title}", ""]
    if package == "needle_opt":
        lines += ["::: needle_opt", "    options:", "      members: false", "      show_root_heading: false", ""]
        modules = list(first)
    else:
        modules = [m for m in public_modules(package) if m not in exclude]
        modules = [m for m in first if m in modules] + [m for m in modules if m not in first]
    for module in modules:
        is_package = (_source_dir(package) / Path(*module.split(".")[1:]) / "__init__.py").exists() if module != package else True
        lines += [f"::: {module}"]
        if is_package:
            lines += ["    options:", "      members: false"]
        lines.append("")
    return "\n".join(lines)


def on_files(files, config, **kwargs):
    from mkdocs.structure.files import File

    for page, title, package, first, exclude in API_PAGES:
        files.append(File.generated(config, f"reference/api/{page}.md", content=api_page(title, package, first, exclude)))
    return files


RESULTS_MARKER = "<!-- results-pages"


def results_table(docs: Path = DOCS) -> str:
    """Markdown table of the results pages present: title (linked) and the command that wrote it."""
    rows = []
    for page in results_pages(docs):
        text = (docs / page).read_text(encoding="utf-8")
        command = next((line.split("|")[2].strip() for line in text.splitlines() if line.startswith("| command |")), "")
        rows.append(f"| [{_title(docs / page)}]({Path(page).name}) | {command} |")
    if not rows:
        return "No results pages yet: run `needle-opt study all`."
    return "| page | written by |\n|---|---|\n" + "\n".join(rows)


def on_page_markdown(markdown, page, config, files, **kwargs):
    if page.file.src_uri == "results/index.md" and RESULTS_MARKER in markdown:
        head, _, tail = markdown.partition(RESULTS_MARKER)
        return head + results_table() + tail.partition("-->")[2]
    return markdown
