"""One paper table, assembled: its published rows, the ranks the paper marks, measured rows, caption.

Examples
--------
>>> table = assemble_table("navsim-v2")
>>> [r.method for r in table.published][-1], table.rank(4, "epdms")
('Ours', <Rank.best: 'best'>)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from cmmi_bench.paper.catalog import TableSpec, table_spec
from cmmi_bench.paper.marking import Rank, rank_column
from cmmi_bench.paper.published import PublishedRow, load_published

if TYPE_CHECKING:
    from cmmi_bench.paper.measured import MeasuredRow

MEASURED_MARK = "†"


@dataclass(frozen=True, slots=True)
class PaperTable:
    """A table ready to print: ``ranks`` holds (published row index, metric key) -> :class:`Rank`
    for the rows the paper ranks; measured rows are never ranked; ``notes`` say what was left out."""

    spec: TableSpec
    published: tuple[PublishedRow, ...]
    measured: tuple[MeasuredRow, ...]
    ranks: dict[tuple[int, str], Rank]
    notes: tuple[str, ...]

    def rank(self, row: int, metric: str) -> Rank | None:
        """The rank of published row ``row`` in column ``metric`` (``None``: not marked)."""
        return self.ranks.get((row, metric))

    def published_by_variant(self, variant: str) -> PublishedRow:
        """The published ablation row of ``variant``."""
        return next(r for r in self.published if r.variant == variant)

    def caption(self) -> str:
        """What the marks mean, where each measured row comes from, and whether it is comparable."""
        spec = self.spec
        lines = [f'{spec.title}; the paper\'s Table "{spec.label}".']
        if spec.marked_groups:
            scope = (
                ""
                if spec.marked_groups == {g.key for g in spec.groups}
                else " among the "
                + " and ".join(g.heading or "Ours" for g in spec.groups if g.key in spec.marked_groups)
                + " rows"
            )
            per = "class (row)" if spec.transposed else "column"
            lines.append(
                f"Bold / underline: best / second-best published result per {per}{scope}, recomputed from the numbers "
                "in each metric's better direction."
            )
        if spec.note:
            lines.append(spec.note)
        if self.measured:
            lines.append(
                f"Rows marked {MEASURED_MARK} were measured with cmmi-bench, not taken from the paper, and are not "
                "ranked:"
            )
            for row in self.measured:
                measured_on = "; ".join(p.describe() for p in row.sources)
                lines.append(f"{MEASURED_MARK} {row.label}: {measured_on}; {row.run.describe()}.")
            if any(r.synthetic for r in self.measured):
                lines.append("Measured on a SYNTHETIC split: not comparable with the published numbers.")
            if any(r.small for r in self.measured):
                lines.append(
                    "Measured on a SMALL split (fewer items than the paper's): not comparable with the published "
                    "numbers."
                )
            if any(r.other_rules for r in self.measured):
                lines.append(
                    "Rows labelled [other rules: ...] were scored under other rules than this table's "
                    "(--allow-other-rules): not comparable with the published numbers or with the other rows."
                )
            untouched = [m.header for m in spec.metrics if m.source is None]
            if untouched:
                lines.append(f"Not measurable here: {', '.join(untouched)} (labels withheld by the benchmark).")
        return "\n".join(lines)


def _ranks(spec: TableSpec, published: Sequence[PublishedRow]) -> dict[tuple[int, str], Rank]:
    eligible = [r.group in spec.marked_groups for r in published]
    out: dict[tuple[int, str], Rank] = {}
    for metric in spec.metrics:
        for i, rank in enumerate(rank_column([r.values[metric.key] for r in published], metric.direction, eligible)):
            if rank is not None:
                out[(i, metric.key)] = rank
    return out


def assemble_table(
    name: str, results: Sequence[str | Path] = (), labels: Sequence[str] = (), *, allow_other_rules: bool = False
) -> PaperTable:
    """Table ``name`` with its published rows and the measured rows of ``results``.

    Parameters
    ----------
    results : ``--results`` paths (:func:`cmmi_bench.paper.measured.measured_rows`).
    labels : ``--label`` values.
    allow_other_rules : also take reports of the table's evaluators under other protocol
        versions, their rows labelled with those rules (``--allow-other-rules``).
    """
    spec = table_spec(name)
    published = load_published(name)
    variants = {r.variant for r in published if r.variant is not None}
    measured: tuple[MeasuredRow, ...] = ()
    notes: tuple[str, ...] = ()
    if results:  # the reports are read with polars and the store: a table of published rows alone starts without them
        from cmmi_bench.paper.measured import measured_rows

        measured, notes = measured_rows(
            spec, [Path(p) for p in results], list(labels), variants, allow_other_rules=allow_other_rules
        )
    return PaperTable(spec, published, measured, _ranks(spec, published), notes)
