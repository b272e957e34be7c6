"""The command line's reference page, generated from the argument parser itself (the documentation site's
*Commands* page), so that no flag is documented by hand."""

from __future__ import annotations

import argparse

from dagpipe.tables import markdown_cell

__all__ = ["commands_markdown"]


def _flags(action: argparse.Action) -> str:
    if not action.option_strings:
        return f"`{action.metavar or action.dest}`"
    value = "" if action.nargs == 0 else f" {action.metavar or action.dest.upper()}"
    return ", ".join(f"`{flag}{value}`" for flag in action.option_strings)


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, argparse.SUPPRESS, False) or action.required:
        return ""
    return f"`{markdown_cell(action.default)}`"


def _command(parser: argparse.ArgumentParser, name: str, summary: str, depth: int) -> list[str]:
    lines = [f"{'#' * depth} `{name}`", ""]
    if parser.description or summary:
        lines += [parser.description or summary, ""]
    lines += ["```text", parser.format_usage().strip(), "```", ""]
    rows = []
    children: list[tuple[str, argparse.ArgumentParser, str]] = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {choice.dest: choice.help or "" for choice in action._choices_actions}
            children += [(f"{name} {sub}", child, helps.get(sub, "")) for sub, child in action.choices.items()]
        elif not isinstance(action, argparse._HelpAction) and action.help != argparse.SUPPRESS:
            choices = f" One of: {', '.join(f'`{c}`' for c in action.choices)}." if action.choices else ""
            rows.append(f"| {_flags(action)} | {_default(action)} | {markdown_cell(action.help or '')}{choices} |")
    if rows:
        lines += ["| argument | default | what |", "|---|---|---|", *rows, ""]
    for child_name, child, child_summary in children:
        lines += _command(child, child_name, child_summary, depth + 1)
    return lines


def commands_markdown(parser: argparse.ArgumentParser) -> str:
    """Every command of ``parser`` with its usage, arguments, defaults and help, as Markdown."""
    intro = [
        "# Commands",
        "",
        "Every command and flag of `dagpipe`, generated from its argument parser when the site is built",
        "(`dagpipe COMMAND --help` prints the same). Exit status: 0 success, 2 an invalid graph, config,",
        "override or input, 1 a failure while running; `--json` puts one JSON object on stdout.",
        "",
    ]
    return "\n".join(intro + _command(parser, parser.prog, parser.description or "", 2))
