"""Write ``docs/reference/cli.md`` from the ``needle-opt`` argument parser and the studies' parsers.

    python docs/gen_cli.py            # rewrite the page if it is out of date
    python docs/gen_cli.py --check    # exit 1 if it is out of date (nothing written)

The docs build runs :func:`write` (``docs/hooks.py``), so the rendered page always matches the
installed parser; the committed copy is checked by ``tests/test_docs.py``.
"""

from __future__ import annotations

import argparse
import importlib
import re
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent / "reference" / "cli.md"


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _subcommand_help(parser: argparse.ArgumentParser) -> dict[str, str]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return {choice.dest: choice.help or "" for choice in action._choices_actions}
    return {}


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _help(action: argparse.Action, parser: argparse.ArgumentParser) -> str:
    text = action.help or ""
    if "%(" in text:
        params = {**vars(action), "prog": parser.prog}
        if params.get("choices") is not None:
            params["choices"] = ", ".join(map(str, params["choices"]))
        text = text % params
    return text


def options_table(parser: argparse.ArgumentParser) -> str:
    """Markdown table of ``parser``'s arguments (positionals first), without ``--help``."""
    rows = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if action.option_strings:
            name = ", ".join(f"`{s}`" for s in action.option_strings)
            if action.nargs != 0:
                metavar = action.metavar or (("{" + ",".join(map(str, action.choices)) + "}") if action.choices else action.dest.upper())
                name += f" `{metavar}`"
        else:
            name = f"`{action.metavar or action.dest}`"
        rows.append(f"| {name} | {_cell(_help(action, parser))} |")
    if not rows:
        return ""
    return "| argument | meaning |\n|---|---|\n" + "\n".join(rows) + "\n"


def _usage(parser: argparse.ArgumentParser) -> str:
    usage = parser.format_usage().strip()
    return re.sub(r"^usage: ", "", usage)


def study_parsers() -> dict[str, argparse.ArgumentParser]:
    """Each study's own parser, by its ``needle-opt study`` name."""
    from needle_opt.app.cli import STUDIES

    return {name: importlib.import_module(module).build_parser(prog=f"needle-opt study {name}") for name, module in STUDIES.items()}


def _first_paragraph(text: str | None) -> str:
    return " ".join((text or "").strip().split("\n\n")[0].split())


def render() -> str:
    """The CLI reference page (markdown)."""
    from needle_opt.app.cli import STUDY_HELP, _all_parser, build_parser

    parser = build_parser()
    out = [
        "# Command-line reference",
        "",
        "Generated from the argument parsers by `docs/gen_cli.py`; `needle-opt COMMAND --help` prints the same.",
        "",
        f"{parser.description}",
        "",
        "```text",
        _usage(parser),
        "```",
        "",
        options_table(parser),
    ]
    helps = _subcommand_help(parser)

    def section(name: str, sub: argparse.ArgumentParser, level: int) -> None:
        out.extend([f"{'#' * level} `{sub.prog}`", "", _cell(sub.description or helps.get(name, "")), "", "```text", _usage(sub), "```", ""])
        table = options_table(sub)
        if table:
            out.extend([table])
        nested = _subcommands(sub)
        nested_help = _subcommand_help(sub)
        for child, child_parser in nested.items():
            helps.update(nested_help)
            section(child, child_parser, level + 1)

    for name, sub in _subcommands(parser).items():
        section(name, sub, 2)
        if name == "study":
            out.extend(["Studies (`needle-opt study all` runs every one at its default size):", ""])
            out.extend(f"- `{k}`: {v}" for k, v in STUDY_HELP.items())
            out.append("")
            every = _all_parser()
            out.extend([f"### `{every.prog}`", "", _cell(every.description), "", "```text", _usage(every), "```", "", options_table(every),
                        "Runs, in order:", ""])
            out.extend(f"- {_cell(run)}" for run in (every.epilog or "").removeprefix("runs: ").split("; "))
            out.append("")
            for study, study_parser in study_parsers().items():
                out.extend([f"### `{study_parser.prog}`", "", _cell(_first_paragraph(study_parser.description)), "", "```text", _usage(study_parser), "```", "", options_table(study_parser)])
    return "\n".join(out).rstrip() + "\n"


def write(page: Path = PAGE) -> bool:
    """Rewrite ``page`` if its content differs from :func:`render`; True when it was rewritten."""
    text = render()
    if page.exists() and page.read_text() == text:
        return False
    page.parent.mkdir(parents=True, exist_ok=True)
    page.write_text(text)
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Write docs/reference/cli.md from the needle-opt parser.")
    parser.add_argument("--check", action="store_true", help="exit 1 if the page is out of date; write nothing")
    args = parser.parse_args(argv)
    if args.check:
        current = PAGE.read_text() if PAGE.exists() else ""
        if current != render():
            print(f"{PAGE} is out of date: run python docs/gen_cli.py", file=sys.stderr)
            return 1
        return 0
    print(f"{'wrote' if write() else 'up to date:'} {PAGE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
