"""The docs site: it builds strictly, its generated pages are current, its examples run, and the
command line documents every option."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_docs_{name}", DOCS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _all_parsers():
    """Every parser a user meets: needle-opt, each subcommand, ``study all`` and each study's own."""
    from needle_opt.app.cli import STUDIES, _all_parser, build_parser

    def walk(parser):
        yield parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub in action.choices.values():
                    yield from walk(sub)

    yield from walk(build_parser())
    yield _all_parser()
    for name, module in STUDIES.items():
        yield importlib.import_module(module).build_parser(prog=f"needle-opt study {name}")


def test_every_option_of_every_command_has_help():
    missing = []
    for parser in _all_parsers():
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):  # each subcommand has its line of help
                missing += [f"{parser.prog} {choice.dest}" for choice in action._choices_actions if not (choice.help or "").strip()]
            elif not isinstance(action, argparse._HelpAction) and not (action.help or "").strip():
                missing.append(f"{parser.prog} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing
    assert len(list(_all_parsers())) >= 15  # the walk reached the subcommands and the studies


def test_help_texts_carry_no_development_history():
    words = re.compile(r"\b(issue \d+|issues? #?\d+|round \d+|this round|previous round|code review)\b", re.IGNORECASE)
    for parser in _all_parsers():
        text = parser.format_help()
        assert not words.search(text), (parser.prog, words.search(text).group(0))


def test_the_torsional_lag_option_states_its_unit():
    from needle_opt.app.cli import build_parser

    simulate = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices["simulate"]
    lag = next(a for a in simulate._actions if "--torsional-lag" in a.option_strings)
    assert "deg" in lag.help and "rad" in lag.help  # degrees here, radians in the API it names
    conventions = (DOCS / "conventions.md").read_text()
    assert "`--torsional-lag` takes **degrees**" in conventions


def test_the_cli_reference_is_generated_from_the_current_parser():
    gen_cli = _load("gen_cli")
    assert (DOCS / "reference" / "cli.md").read_text() == gen_cli.render(), "run: python docs/gen_cli.py"
    text = gen_cli.render()
    for command in ("needle-opt demo", "needle-opt simulate", "needle-opt study all", "needle-opt study controllers", "needle-opt scene build"):
        assert f"`{command}`" in text
    assert "| `--torsional-lag` `TORSIONAL_LAG` | base-to-tip torsional backlash, deg" in text  # help defaults expanded


def test_guide_and_results_pages_join_the_navigation_when_they_arrive(tmp_path):
    hooks = _load("hooks")
    (tmp_path / "guide").mkdir()
    (tmp_path / "results").mkdir()
    for name in ("planning", "slicer", "zebra", "openigtlink"):
        (tmp_path / "guide" / f"{name}.md").write_text(f"# {name.title()} page\n")
    (tmp_path / "results" / "index.md").write_text("# Results\n")
    (tmp_path / "results" / "table2.md").write_text("# Table 2\n\n| provenance | |\n|---|---|\n| command | `needle-opt study table2` |\n")
    assert hooks.guide_pages(tmp_path) == ["guide/planning.md", "guide/openigtlink.md", "guide/slicer.md", "guide/zebra.md"]
    assert hooks.results_pages(tmp_path) == ["results/table2.md"]
    assert "| [Table 2](table2.md) | `needle-opt study table2` |" in hooks.results_table(tmp_path)


def test_the_api_pages_cover_every_public_module():
    hooks = _load("hooks")
    modules = hooks.public_modules("needle_opt.world")
    assert "needle_opt.world.shapes.labelmap" in modules and "needle_opt.world.scene" in modules
    assert not [m for m in modules if "._" in m]
    page = hooks.api_page("rrt", "rrt")
    assert "::: rrt.planner" in page and "::: rrt\n" in page


def _python_blocks(page: Path) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", page.read_text(), flags=re.MULTILINE | re.DOTALL)


@pytest.mark.slow
def test_every_python_block_of_getting_started_runs(tmp_path, monkeypatch, capsys):
    blocks = _python_blocks(DOCS / "getting-started.md")
    assert len(blocks) >= 2
    monkeypatch.chdir(tmp_path)  # the examples write plan.toml
    for block in blocks:  # in order: the second reads the plan file the first wrote
        exec(compile(block, "getting-started.md", "exec"), {"__name__": "__docs__"})
    out = capsys.readouterr().out
    assert "look-ahead" in out.lower() and "reached" in out and (tmp_path / "plan.toml").exists()


@pytest.mark.slow
def test_the_site_builds_with_warnings_as_errors(tmp_path):
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings_handlers.python")
    from mkdocs.commands.build import build
    from mkdocs.config import load_config

    config = load_config(str(ROOT / "mkdocs.yml"), site_dir=str(tmp_path / "site"), strict=True)
    build(config)  # strict: any warning aborts the build with an exception
    api = (tmp_path / "site" / "reference" / "api" / "model" / "index.html").read_text()
    assert "needle_opt.model.kinematics.move" in api and "get_triplet" in api  # rendered from the docstrings
    assert (tmp_path / "site" / "reference" / "cli" / "index.html").exists()
