"""Render a table (title, columns, rows) as rich, markdown, LaTeX, CSV or JSON on stdout."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from typing import Any

from rich.table import Table

from cmmi_bench.cli.common import OutputFormat, stdout


def _cell(value: Any) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def _latex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"), ("$", r"\$")):
        text = text.replace(a, b)
    return text


def render_table(
    title: str, columns: Sequence[str], rows: Sequence[Sequence[Any]], fmt: OutputFormat, caption: str | None = None
) -> None:
    """Print ``rows`` under ``columns`` in format ``fmt``; JSON keeps raw values, the others format cells."""
    if fmt is OutputFormat.json:
        stdout.print_json(json.dumps({"title": title, "caption": caption, "rows": [dict(zip(columns, r)) for r in rows]}, default=str))
    elif fmt is OutputFormat.csv:
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(columns)
        writer.writerows([["" if v is None else v for v in r] for r in rows])
        print(buf.getvalue(), end="")
    elif fmt is OutputFormat.markdown:
        lines = [f"**{title}**", "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
        lines += ["| " + " | ".join(_cell(v) for v in r) + " |" for r in rows]
        if caption:
            lines += ["", caption]
        print("\n".join(lines))
    elif fmt is OutputFormat.latex:
        lines = [r"\begin{table}[t]", r"\centering", r"\begin{tabular}{" + "l" * len(columns) + "}", r"\toprule"]
        lines.append(" & ".join(_latex_escape(c) for c in columns) + r" \\")
        lines.append(r"\midrule")
        lines += [" & ".join(_latex_escape(_cell(v)) for v in r) + r" \\" for r in rows]
        lines += [r"\bottomrule", r"\end{tabular}", r"\caption{" + _latex_escape(caption or title) + "}", r"\end{table}"]
        print("\n".join(lines))
    else:
        table = Table(title=title, caption=caption)
        for c in columns:
            table.add_column(c)
        for r in rows:
            table.add_row(*(_cell(v) for v in r))
        stdout.print(table)
