"""Shared CLI plumbing: output formats, the stderr console, the not-yet-available guard."""

from __future__ import annotations

from enum import Enum
from typing import NoReturn

import typer
from rich.console import Console

from cmmi_bench.errors import NotAvailableYet

#: Tables and results go to stdout; progress, warnings and errors to stderr. Messages are
#: not hard-wrapped (soft_wrap), so a long path stays on one line for scripts that grep it.
stdout = Console(soft_wrap=True)
stderr = Console(stderr=True, soft_wrap=True)


class OutputFormat(str, Enum):
    """How a command prints its table."""

    rich = "rich"
    markdown = "markdown"
    latex = "latex"
    csv = "csv"
    json = "json"


def not_available(what: str, issue: int) -> NoReturn:
    """Stop a command whose implementation has not landed (exit code 3, message on stderr)."""
    raise NotAvailableYet(what, issue)


def register_pending(app: typer.Typer, name: str, summary: str, issue: int) -> None:
    """Register a command that exists in ``--help`` but stops with "not available yet"."""

    def command() -> None:
        not_available(f"`cmmi-bench {app.info.name + ' ' if app.info.name else ''}{name}`", issue)

    command.__doc__ = f"{summary}. (Not available yet: issue #{issue}.)"
    app.command(name)(command)
