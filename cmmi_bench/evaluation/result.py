"""What an evaluation returns: the report, its per-sample table and the metric's own result."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Generic, TypeVar

import polars as pl

from cmmi_bench.core.metric_report import MetricReport, write_report

R = TypeVar("R")


@dataclass(frozen=True)
class Evaluation(Generic[R]):
    """One protocol's outcome.

    Attributes
    ----------
    report
        What ``metrics.json`` holds: protocol, version, inputs, summary, per-class and extra values.
    per_sample
        One row per scored unit (sample, scene, sweep, token or route record), as
        ``per_sample.parquet``.
    result
        The metric's own result object (e.g. a ``DetectionResult``), for callers that want more
        than the report; its type is named by each protocol function.
    sidecars
        Further files of the evaluation, name -> text or bytes (nuScenes detection: the devkit's
        ``metrics_summary.json`` and ``metrics_details.json``; AV2 detection from a dataset: the
        scored tables as feather).
    """

    report: MetricReport
    per_sample: pl.DataFrame
    result: R
    sidecars: Mapping[str, str | bytes] = field(default_factory=lambda: MappingProxyType({}))

    def write(self, out: str | Path) -> Path:
        """Write ``metrics.json``, ``per_sample.parquet`` and the sidecars into ``out``; returns the ``metrics.json``
        path.

        ``metrics.json`` is written last, with the sha256 of every other file, so a crash never
        leaves a report vouching for files of another evaluation.
        """
        return write_report(out, self.report, self.per_sample, sidecars=dict(self.sidecars) or None)
