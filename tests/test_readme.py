"""The README's Python examples run as written."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_examples():
    assert BLOCKS


@pytest.mark.parametrize("index", range(len(BLOCKS)))
@pytest.mark.slow
def test_readme_example_runs(index, tmp_path, monkeypatch):
    # an exception (a renamed API, a wrong argument) fails the test; files it writes go to tmp_path
    monkeypatch.chdir(tmp_path)
    exec(compile(BLOCKS[index], f"README.md block {index}", "exec"), {"__name__": "readme"})


# --- the README as a front page -------------------------------------------------------------

ROOT = README.parent
TEXT = README.read_text()
SETUP = (
    "python3 -m venv .venv && . .venv/bin/activate && pip install -e . && needle-opt demo",
    'python3 -m venv .venv && . .venv/bin/activate && pip install -q -e ".[test]" && python -m pytest -q',
)


def test_the_readme_is_a_front_page_of_at_most_300_lines():
    assert len(TEXT.splitlines()) <= 300
    for heading in ("## Set-up (two commands)", "## A five-minute tour", "## Results", "## The everyday API", "## Citing", "## Licence"):
        assert f"\n{heading}\n" in TEXT, heading


def test_the_two_set_up_commands_are_the_ones_ci_runs():
    for command in SETUP:
        assert f"```bash\n{command}\n```" in TEXT, command
    assert SETUP[1] in (ROOT / ".ci" / "run").read_text()


def _readme_section(text: str) -> str:
    from studies import _readme

    return _readme.section(text) or ""


def test_the_readme_and_the_docs_carry_no_development_history():
    words = re.compile(r"\b(round \d+|this round|previous round|issue #?\d+|issues \d+|code review|hostile review|load average|"
                       r"helper|before this round|lab notebook)\b", re.IGNORECASE)
    pages = [README, *sorted((ROOT / "docs").rglob("*.md"))]
    for page in pages:
        text = page.read_text()
        if page.parent.name == "results":  # written by the studies: the commit in the provenance is the point
            text = "\n".join(line for line in text.splitlines() if not line.startswith("| git commit |"))
        else:
            if page == README:  # its results section names the commit of each page, as the pages do
                text = text.replace(_readme_section(text), "")
            commit = re.search(r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", text)
            assert not commit, (page.relative_to(ROOT), "a commit hash", commit and commit.group(0))
        match = words.search(text)
        assert not match, (page.relative_to(ROOT), match and match.group(0))


def test_the_readme_links_resolve():
    from studies import _readme

    generated = _readme.section(TEXT) or ""
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", TEXT):
        if target.startswith(("http://", "https://")):
            continue
        if target.startswith("docs/results/") and f"no page yet; `needle-opt study" in generated and target in generated and not (ROOT / target).exists():
            continue  # a study's page before its first run: the line says which command writes it
        assert (ROOT / target).exists(), target


def test_the_results_section_is_the_headlines_of_the_committed_pages():
    from studies import _readme

    assert _readme.section(TEXT) is not None, "the README lost its results markers"
    assert _readme.rebuilt(TEXT) == TEXT, "run: python -m studies._readme (or the study that wrote the page)"


def _page(title, command, rows, headline_marker=False, version="0.2.0"):
    provenance = [("command", f"`{command}`"), ("seeds", "study seed 1"), ("needle-opt version", version),
                  ("git commit", "0123456789abcdef0123456789abcdef01234567"), ("date (UTC)", "2026-01-02 03:04"),
                  ("machine", "x, 2 CPUs"), ("wall time", "1.0 s")]
    lines = [f"# {title}", "", "| provenance | |", "|---|---|", *[f"| {k} | {v} |" for k, v in provenance], "",
             "| other | table |", "|---|---|", "| 9 | 9 |", ""]
    if headline_marker:
        lines += ["## Summary", "", "<!-- headline -->", ""]
    lines += ["| x | y |", "|---|---|", *[f"| {i} | {i * i} |" for i in range(rows)]]
    return "\n".join(lines) + "\n"


def test_a_headline_is_the_marked_table_cut_to_its_rows(tmp_path):
    from studies import _readme

    text = _page("T", "needle-opt study t", 12, headline_marker=True)
    table, left_out = _readme.headline_table(text, max_rows=5)
    assert table[:3] == ["| x | y |", "|---|---|", "| 0 | 0 |"] and len(table) == 7 and left_out == 7
    assert _readme.headline_table(_page("T", "c", 3)) == (["| other | table |", "|---|---|", "| 9 | 9 |"], 0)  # unmarked: the first table


def test_the_results_section_names_page_command_and_commit_and_fits_with_many_studies(tmp_path, monkeypatch):
    from studies import _readme

    studies = {f"s{i}": f"studies.s{i}" for i in range(11)}  # more studies than today: the README still fits
    runs = [(f"s{i}", f"s{i}", ()) for i in range(11)] + [("s0-mni", "s0", ("--scene", "mni"))]
    monkeypatch.setattr(_readme, "_runs", lambda: (studies, runs))
    for name, study, _ in runs:
        (tmp_path / f"{name.replace('-', '_')}.md").write_text(_page(f"Study {name}", f"needle-opt study {study}", 40, headline_marker=True))
    readme = tmp_path / "README.md"
    readme.write_text(TEXT)
    assert _readme.refresh(readme, tmp_path)
    new = readme.read_text()
    assert len(new.splitlines()) <= 300 and "| 0 | 0 |\n| 1 | 1 |\n| 2 | 4 |\n" in new  # at least 3 rows each
    assert "From [docs/results/s3.md](docs/results/s3.md): `needle-opt study s3`, needle-opt 0.2.0, commit `0123456789`" in new
    assert "Also: [Study s0-mni](docs/results/s0_mni.md)." in new
    assert new.split("## The everyday API")[1] == TEXT.split("## The everyday API")[1]  # the rest untouched
    assert not _readme.refresh(readme, tmp_path)  # idempotent


def _blocks(text: str) -> list[tuple[str, str]]:
    return re.findall(r"^```(\w*)\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)


def test_every_code_block_of_the_readme_and_getting_started_is_run_or_checked():
    """Python blocks run (test_readme_example_runs, test_docs' getting-started test); the tour's
    TOML is loaded and its commands run (test_readme_tour); the set-up commands are CI's. Every other
    block must be one of these, word for word."""
    readme = _blocks(TEXT)
    tour = TEXT[TEXT.index("## A five-minute tour"):TEXT.index("## Results")]
    checked = {("bash", f"{c}\n") for c in SETUP} | {b for b in _blocks(tour) if b[0] in ("toml", "bash")}
    assert len(checked) == 4
    for language, body in readme:
        assert language == "python" or (language, body) in checked, (language, body[:60])
    started = _blocks((ROOT / "docs" / "getting-started.md").read_text())
    for language, body in started:
        assert language == "python" or (language, body) in checked, ("getting-started", language, body[:60])
    assert sum(language == "python" for language, _ in started) >= 2


def test_the_sources_whose_docstrings_and_messages_users_read_carry_no_development_history():
    """The API reference is rendered from the docstrings, and error messages come from the same files."""
    words = re.compile(r"\b(round \d+|this round|previous round|issue #?\d+|issues \d+|code review|hostile review|load average)\b", re.IGNORECASE)
    found = []
    for package in ("needle_opt", "rrt", "mpc", "studies"):
        for file in sorted((ROOT / package).rglob("*.py")):
            match = words.search(file.read_text())
            if match:
                found.append((str(file.relative_to(ROOT)), match.group(0)))
    assert not found, found
