"""Shared CLI plumbing: output formats (the consoles are :mod:`cmmi_bench.core.console`)."""

from __future__ import annotations

from enum import Enum


class OutputFormat(str, Enum):
    """How a command prints its table."""

    rich = "rich"
    markdown = "markdown"
    latex = "latex"
    csv = "csv"
    json = "json"
