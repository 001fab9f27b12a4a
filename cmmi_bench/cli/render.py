"""Render a table (title, columns, rows) as rich, markdown, LaTeX, CSV or JSON on stdout.

A cell is a plain value or a :class:`Cell`, which adds an emphasis (bold / underline, as
papers mark the best and second-best results), display text and raw LaTeX. ``groups`` open
a section before a row (a rule and an optional heading, as the paper's tables group methods).
CSV and JSON stay tidy: raw values only, one row per row, one column per column.

Examples
--------
>>> render_table("t", ["method", "PDMS"], [["a", Cell(92.2, Emphasis.bold, "92.2")]], OutputFormat.markdown)
**t**
<BLANKLINE>
| method | PDMS |
|---|---|
| a | **92.2** |
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

from rich.markup import escape
from rich.table import Table
from rich.text import Text

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.core.console import stdout


class Emphasis(str, Enum):
    """How a cell is marked: ``bold`` (the paper's best) or ``underline`` (second-best)."""

    bold = "bold"
    underline = "underline"


@dataclass(frozen=True, slots=True)
class Cell:
    """One table cell: the raw ``value`` (what CSV/JSON write), an optional emphasis, the
    ``text`` shown by rich/markdown/LaTeX (default: the formatted value) and ``latex``, raw
    LaTeX that replaces the escaped text in LaTeX output (e.g. ``\\cite{...}``)."""

    value: Any
    emphasis: Emphasis | None = None
    text: str | None = None
    latex: str | None = None


def _cell(value: Any) -> str:
    if isinstance(value, Cell):
        return value.text if value.text is not None else _cell(value.value)
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def _raw(value: Any) -> Any:
    return value.value if isinstance(value, Cell) else value


def _emphasis(value: Any) -> Emphasis | None:
    return value.emphasis if isinstance(value, Cell) else None


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "_": r"\_",
    "#": r"\#",
    "$": r"\$",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


def latex_escape(text: str) -> str:
    """``text`` with LaTeX's special characters escaped."""
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in text)


def _latex(value: Any) -> str:
    body = value.latex if isinstance(value, Cell) and value.latex is not None else latex_escape(_cell(value))
    emphasised: dict[Emphasis | None, str] = {
        Emphasis.bold: rf"\textbf{{{body}}}",
        Emphasis.underline: rf"\underline{{{body}}}",
    }
    return emphasised.get(_emphasis(value), body)


def _markdown(value: Any) -> str:
    text = _cell(value).replace("|", r"\|")
    return {Emphasis.bold: f"**{text}**", Emphasis.underline: f"<ins>{text}</ins>"}.get(_emphasis(value), text)  # type: ignore[arg-type]


def _rich(value: Any) -> str:
    text = escape(_cell(value))
    style = _emphasis(value)
    return text if style is None else f"[{style.value}]{text}[/{style.value}]"


def render_table(
    title: str,
    columns: Sequence[Any],
    rows: Sequence[Sequence[Any]],
    fmt: OutputFormat,
    caption: str | None = None,
    *,
    groups: Mapping[int, str | None] | None = None,
    align: str | None = None,
) -> None:
    """Print ``rows`` under ``columns`` in format ``fmt``; JSON keeps raw values, the others format cells.

    Parameters
    ----------
    columns, rows : plain values or :class:`Cell` (a column's ``text`` is its display header,
        its ``value`` the CSV/JSON key).
    groups : row index -> heading (``None``: a rule only) of a section that starts at that row;
        rich, markdown and LaTeX only.
    align : LaTeX column alignment (``"lcc..."``); default ``"l"`` for every column.
    """
    groups = groups or {}
    keys = [str(_raw(c)) for c in columns]
    if fmt is OutputFormat.json:
        stdout.print_json(
            json.dumps(
                {"title": title, "caption": caption, "rows": [dict(zip(keys, map(_raw, r))) for r in rows]}, default=str
            )
        )
    elif fmt is OutputFormat.csv:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(keys)
        writer.writerows([["" if v is None else v for v in map(_raw, r)] for r in rows])
        print(buf.getvalue(), end="")
    elif fmt is OutputFormat.markdown:
        lines = [f"**{title}**", "", "| " + " | ".join(_cell(c) for c in columns) + " |", "|" + "---|" * len(columns)]
        for i, r in enumerate(rows):
            if groups.get(i):
                lines.append(f"| *{groups[i]}* |" + " |" * (len(columns) - 1))
            lines.append("| " + " | ".join(_markdown(v) for v in r) + " |")
        if caption:
            lines += ["", caption]
        print("\n".join(lines))
    elif fmt is OutputFormat.latex:
        lines = [
            r"\begin{table}[t]",
            r"\centering",
            r"\begin{tabular}{" + (align or "l" * len(columns)) + "}",
            r"\toprule",
        ]
        lines.append(" & ".join(_latex(c) for c in columns) + r" \\")
        lines.append(r"\midrule")
        for i, r in enumerate(rows):
            if i in groups and i > 0:
                lines.append(r"\midrule")
            if groups.get(i):
                lines += [
                    rf"\multicolumn{{{len(columns)}}}{{c}}{{\textbf{{\emph{{{latex_escape(groups[i] or '')}}}}}}} \\",
                    r"\midrule",
                ]
            lines.append(" & ".join(_latex(v) for v in r) + r" \\")
        lines += [r"\bottomrule", r"\end{tabular}", r"\caption{" + latex_escape(caption or title) + "}", r"\end{table}"]
        print("\n".join(lines))
    else:
        table = Table(title=escape(title), caption=None if caption is None else escape(caption))
        for j, c in enumerate(columns):  # keep short cells (numbers) whole on narrow terminals; long ones wrap
            widest = max((len(_cell(r[j])) for r in rows if j < len(r)), default=0)
            table.add_column(escape(_cell(c)), min_width=min(widest, 24 if j == 0 else 8))
        for i, r in enumerate(rows):
            if groups.get(i):
                heading = Text(groups[i] or "", style="italic", no_wrap=True, overflow="ellipsis")
                table.add_row(heading, *([""] * (len(columns) - 1)), end_section=True)
            table.add_row(*(_rich(v) for v in r), end_section=(i + 1) in groups)
        stdout.print(table)
