"""``cmmi-bench table NAME``: a paper table, published rows next to rows measured here.

rich, markdown and LaTeX print the paper's layout (its row groups, bold best and underlined
second-best, methods as columns for the segmentation tables); CSV and JSON are tidy: one row
per method, one column per metric, plus where each measured row comes from.
"""

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.render import Cell, Emphasis, latex_escape, render_table
from cmmi_bench.core.console import stderr
from cmmi_bench.paper.catalog import TABLES, Attribute, AttributeKind, Metric
from cmmi_bench.paper.marking import Rank

if TYPE_CHECKING:
    from cmmi_bench.paper.assemble import PaperTable
    from cmmi_bench.paper.published import PublishedRow

_EMPHASIS = {Rank.best: Emphasis.bold, Rank.second: Emphasis.underline}
_LATEX_CHECK = {True: r"\ding{51}", False: r"\ding{55}"}
MEASURED_HEADING = "Measured with cmmi-bench (not from the paper)"


def format_value(value: float | int | None, metric: Metric) -> str:
    """A value as the paper prints it: integers as they are, floats at the column's decimals, '-' for none.

    Examples
    --------
    >>> from cmmi_bench.paper.catalog import table_spec
    >>> m = table_spec("bench2drive").metric("ds")
    >>> format_value(45.8131641, m), format_value(None, m), format_value(100, table_spec("navsim-v1").metric("comfort"))
    ('45.81', '-', '100')
    """
    if value is None:
        return "-"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{metric.decimals}f}"


def _attribute_cell(attribute: Attribute, value: str | bool | None) -> Cell:
    if attribute.kind is AttributeKind.check:
        if value:
            return Cell(True, text="✓", latex=_LATEX_CHECK[True])
        text = attribute.false_mark
        return Cell(False, text=text, latex=_LATEX_CHECK[False] if text == "✗" else text)
    return Cell(value, text="-" if value is None else str(value))


def _method_cell(row: "PublishedRow") -> Cell:
    venue = f" [{row.venue}]" if row.venue else ""
    latex = latex_escape(row.method)
    if row.citation:
        latex += rf"~\cite{{{row.citation}}}"
    if row.venue:
        latex += f"~[{latex_escape(row.venue)}]"
    return Cell(row.method, text=row.method + venue, latex=latex)


def _metric_cell(value: float | int | None, metric: Metric, rank: Rank | None) -> Cell:
    return Cell(value, _EMPHASIS.get(rank) if rank else None, format_value(value, metric))


def _header(metric: Metric) -> Cell:
    return Cell(metric.key, text=metric.header, latex=metric.latex)


def _display_rows(table: "PaperTable") -> tuple[list[Cell], list[list[Cell]], dict[int, str | None]]:
    """Method-per-row layout: columns, rows and the group sections."""
    from cmmi_bench.paper.assemble import MEASURED_MARK

    spec = table.spec
    columns = [
        Cell("method", text="Method"),
        *(Cell(a.key, text=a.header) for a in spec.attributes),
        *map(_header, spec.metrics),
    ]
    rows: list[list[Cell]] = []
    groups: dict[int, str | None] = {}
    headings = {g.key: g.heading for g in spec.groups}
    for i, row in enumerate(table.published):
        if i == 0 or row.group != table.published[i - 1].group:
            groups[i] = headings[row.group]
        rows.append(
            [
                _method_cell(row),
                *(_attribute_cell(a, row.attributes[a.key]) for a in spec.attributes),
                *(_metric_cell(row.values[m.key], m, table.rank(i, m.key)) for m in spec.metrics),
            ]
        )
    if table.measured:
        groups[len(rows)] = MEASURED_HEADING
    for measured in table.measured:
        twin = table.published_by_variant(measured.matches) if measured.matches else None
        attributes = [
            _attribute_cell(a, twin.attributes[a.key]) if twin else Cell(None, text="") for a in spec.attributes
        ]
        label = measured.label + (f" = {twin.method}" if twin else "")
        method = Cell(
            measured.label, text=f"{label} {MEASURED_MARK}", latex=latex_escape(label) + r"\textsuperscript{\dag}"
        )
        rows.append([method, *attributes, *(_metric_cell(measured.values[m.key], m, None) for m in spec.metrics)])
    return columns, rows, groups


def _transposed(
    columns: list[Cell], rows: list[list[Cell]], table: "PaperTable"
) -> tuple[list[Cell], list[list[Cell]], dict[int, str | None]]:
    """Methods as columns (the paper's segmentation tables): one row per attribute and metric."""
    methods = [r[0] for r in rows]
    new_columns = [Cell("class", text="Method"), *(Cell(m.value, text=m.text, latex=m.latex) for m in methods)]
    new_rows = [
        [Cell(columns[j].value, text=columns[j].text, latex=columns[j].latex), *(r[j] for r in rows)]
        for j in range(1, len(columns))
    ]
    n_attr = len(table.spec.attributes)
    groups: dict[int, str | None] = {0: None}
    if n_attr:
        groups[n_attr] = None
    groups[len(new_rows) - 1] = None  # the average row, below a rule as in the paper
    return new_columns, new_rows, groups


def _tidy(table: "PaperTable") -> tuple[list[str], list[list[Any]]]:
    """One row per method (published, then measured), one column per attribute and metric."""
    spec = table.spec
    keys = [
        "method",
        "source",
        "citation",
        "venue",
        "group",
        *(["variant"] if spec.variant_key else []),
        *(a.key for a in spec.attributes),
        *(m.key for m in spec.metrics),
        "measured_on",
        "run",
    ]
    rows: list[list[Any]] = []
    for row in table.published:
        rows.append(
            [
                row.method,
                "paper",
                row.citation,
                row.venue,
                row.group,
                *([row.variant] if spec.variant_key else []),
                *(row.attributes[a.key] for a in spec.attributes),
                *(row.values[m.key] for m in spec.metrics),
                None,
                None,
            ]
        )
    for measured in table.measured:
        twin = table.published_by_variant(measured.matches) if measured.matches else None
        rows.append(
            [
                measured.label,
                "measured",
                None,
                None,
                "measured",
                *([measured.matches] if spec.variant_key else []),
                *((twin.attributes[a.key] if twin else None) for a in spec.attributes),
                *(measured.values[m.key] for m in spec.metrics),
                " | ".join(p.describe() for p in measured.sources),
                measured.run.describe(),
            ]
        )
    return keys, rows


def print_table(table: "PaperTable", fmt: OutputFormat) -> None:
    """Print ``table`` on stdout in ``fmt`` (the layout the module docstring describes)."""
    title = f"{table.spec.title} ({table.spec.name})"
    if fmt in (OutputFormat.csv, OutputFormat.json):
        keys, rows = _tidy(table)
        render_table(title, keys, rows, fmt, caption=table.caption())
        return
    columns, rows, groups = _display_rows(table)
    if table.spec.transposed:
        columns, rows, groups = _transposed(columns, rows, table)
    render_table(
        title, columns, rows, fmt, caption=table.caption(), groups=groups, align="l" + "c" * (len(columns) - 1)
    )


def table(
    name: Annotated[
        str, typer.Argument(metavar="NAME", help="Which table: " + ", ".join(TABLES) + ".", show_default=False)
    ],
    results: Annotated[
        list[Path] | None,
        typer.Option(
            "--results",
            metavar="RUN_OR_METRICS",
            help="A metrics.json, a folder holding one, a run folder, or a folder of runs (ablation tables: "
            "rows matched to variants by run.json). Repeatable.",
        ),
    ] = None,
    label: Annotated[
        list[str] | None,
        typer.Option("--label", metavar="TEXT", help="Name of the measured rows: once for all, or once per --results."),
    ] = None,
    fmt: Annotated[
        OutputFormat, typer.Option("--format", help="rich, markdown, latex (booktabs), csv or json (tidy).")
    ] = OutputFormat.rich,
    allow_other_rules: Annotated[
        bool,
        typer.Option(
            "--allow-other-rules",
            help="Also show reports scored under other protocol versions than the table's (NAVSIM v2 "
            "in navsim-v1, another open-loop convention ...), each such row labelled with its rules.",
        ),
    ] = False,
) -> None:
    """Render a paper table: the published rows (bold / underline recomputed) and rows measured here."""
    # here, not at module level: measured rows are read with polars and the store, which `--help` must not load
    from cmmi_bench.paper.assemble import assemble_table

    assembled = assemble_table(name, results or [], label or [], allow_other_rules=allow_other_rules)
    for note in assembled.notes:
        stderr.print(f"[yellow]note:[/] {note}", highlight=False)
    print_table(assembled, fmt)
