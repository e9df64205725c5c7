"""Results pages: each study writes docs/results/<study>.md with its provenance, and
``needle-opt study all`` regenerates them."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from needle_opt import __version__
from needle_opt.app.cli import ALL_RUNS, QUICK_OPTIONS, STUDIES, main

PROVENANCE = ("command", "seeds", "needle-opt version", "git commit", "date (UTC)", "machine", "wall time")


def _provenance(text: str) -> dict[str, str]:
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0] in PROVENANCE:
            rows[cells[0]] = cells[1]
    return rows


def test_a_results_page_carries_its_provenance_and_its_figures(tmp_path):
    import matplotlib.pyplot as plt

    from studies._common import study_command, write_results_page

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    figure = tmp_path / "out" / "curve.png"
    figure.parent.mkdir()
    fig.savefig(figure)
    plt.close(fig)
    command = study_command("table2", ["--trials", "3", "--out", "my results"])
    assert command == "needle-opt study table2 --trials 3 --out 'my results'"  # the exact, re-runnable command
    page = write_results_page("table2", "Table 2", [("Table", "| a |\n|---|\n| 1 |"), ("", "text")], command=command, seeds="study seed 2",
                              wall_seconds=12.34, figures=[figure, tmp_path / "absent.png"], pages_dir=tmp_path / "pages", intro="What it measures.")
    text = page.read_text()
    rows = _provenance(text)
    assert list(rows) == list(PROVENANCE)
    assert rows["command"] == f"`{command}`" and rows["seeds"] == "study seed 2" and rows["needle-opt version"] == __version__
    assert re.fullmatch(r"[0-9a-f]{40}( \+ uncommitted changes)?|not a git checkout", rows["git commit"])
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d", rows["date (UTC)"]) and "CPUs" in rows["machine"] and rows["wall time"] == "12.3 s"
    assert text.startswith("# Table 2\n\nWhat it measures.") and "## Table\n\n<!-- headline -->\n\n| a |" in text
    assert (tmp_path / "pages" / "figures" / "curve.png").read_bytes() == figure.read_bytes()
    assert "![curve](figures/curve.png)" in text and "absent" not in text


def test_outside_a_checkout_the_commit_says_so(tmp_path):
    from studies._common import git_commit

    assert git_commit(tmp_path) == "not a git checkout"


def test_study_all_covers_every_study_and_takes_a_quick_size():
    studies = {study for _, study, _ in ALL_RUNS}
    assert studies == set(STUDIES)  # every study writes at least one page in 'study all'
    assert set(QUICK_OPTIONS) == {name for name, _, _ in ALL_RUNS}


def test_quick_sizes_replace_the_runs_own_sizes():
    from needle_opt.app.cli import _override

    assert _override(("--adaptive", "--trials", "10", "--targets", "6"), ("--trials", "1", "--targets", "0", "--faults", "nominal")) == [
        "--adaptive", "--trials", "1", "--targets", "0", "--faults", "nominal"]
    assert _override(("--scene", "mni"), ("--trials", "1", "--no-figures")) == ["--scene", "mni", "--trials", "1", "--no-figures"]


def test_study_all_refuses_an_unknown_run_in_one_line(capsys):
    assert main(["study", "all", "--only", "table9"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "table9" in err[0] and "table2" in err[0]


@pytest.mark.slow
def test_study_all_writes_each_page_with_the_command_that_made_it(tmp_path, capsys):
    from studies import _readme

    pages = tmp_path / "out" / "pages"  # --quick never writes over docs/results: its pages go to OUT/pages
    assert main(["study", "all", "--quick", "--only", "odds,table2,smoothing", "--out", str(tmp_path / "out")]) == 0
    text = (pages / "odds.md").read_text()
    rows = _provenance(text)
    assert rows["command"] == f"`needle-opt study odds --n 2 --plans A --out {tmp_path / 'out'} --pages {pages}`"
    assert "| A | nominal |" in text  # the table of the run itself
    out = capsys.readouterr().out
    assert "== needle-opt study odds" in out and "== needle-opt study table2" in out
    for run in ("odds", "table2", "smoothing"):  # each run's page, found as the README finds it
        assert _readme.page_of(pages, run).exists(), run
    readme = tmp_path / "README.md"
    readme.write_text((Path(__file__).resolve().parents[1] / "README.md").read_text())
    assert _readme.refresh(readme, pages)
    section = _readme.section(readme.read_text())
    assert "### Table 2: look-ahead path following\nFrom [docs/results/table2.md](docs/results/table2.md): `needle-opt study table2 --trials 1" in section
    assert "| A | 0 |" in section and "no page yet; `needle-opt study controllers`" in section


def test_the_commit_of_a_page_ignores_the_studies_own_outputs(tmp_path):
    import subprocess

    from studies._common import git_commit

    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    (tmp_path / "docs" / "results").mkdir(parents=True)
    for name in ("code.py", "README.md", "docs/results/table2.md"):
        (tmp_path / name).write_text("one\n")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    (tmp_path / "README.md").write_text("two\n")
    (tmp_path / "docs" / "results" / "table2.md").write_text("two\n")
    assert git_commit(tmp_path).endswith(tuple("0123456789abcdef"))  # a study rewriting pages and README: still clean
    (tmp_path / "code.py").write_text("two\n")
    assert git_commit(tmp_path).endswith(" + uncommitted changes")


def test_every_committed_results_page_was_written_by_a_study_of_this_version():
    from pathlib import Path

    pages = sorted(p for p in (Path(__file__).resolve().parents[1] / "docs" / "results").glob("*.md") if p.name != "index.md")
    for page in pages:
        rows = _provenance(page.read_text())
        assert list(rows) == list(PROVENANCE), page.name
        assert rows["command"].startswith("`needle-opt study "), page.name
        assert rows["needle-opt version"] == __version__, (page.name, "re-run: needle-opt study all")
        assert "--quick" not in rows["command"] and "/pages" not in rows["command"], page.name


def test_studies_run_by_the_tests_never_write_over_the_results_pages(monkeypatch, tmp_path):
    from pathlib import Path

    from studies._common import default_pages_dir

    assert default_pages_dir() != Path(__file__).resolve().parents[1] / "docs" / "results"  # conftest moved it
    monkeypatch.setenv("NEEDLE_OPT_PAGES", str(tmp_path))
    assert default_pages_dir() == tmp_path
