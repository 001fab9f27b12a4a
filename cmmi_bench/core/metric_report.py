"""The metric output format: ``DIR/metrics.json`` plus ``DIR/per_sample.parquet``.

``metrics.json`` is::

    {
      "format_version": "1",
      "protocol": "navsim",                # which evaluator
      "protocol_version": "v1.1",          # which version of its rules
      "inputs": {...},                     # what was scored: paths, dataset, split, sizes
      "summary": {"pdms": 88.1, ...},      # lowercase snake_case, in the units the paper prints
      "per_class": {"car": {"ap": ...}},   # optional breakdowns
      "extra": {...},                      # evaluator-specific additions (devkit layouts, notes)
      "environment": {...}                 # versions, git commit, interpreter (cmmi_bench.core.provenance)
    }

Per-sample results go to ``per_sample.parquet`` (one row per token) next to it. Every file
is written atomically and ``metrics.json`` is the commit point: an older ``metrics.json`` is
removed before anything else is written and the new one comes last, naming every file of
the evaluation with its sha256 under ``"files"``. So a ``metrics.json`` on disk always
describes a complete evaluation, and the files beside it are provably the ones it describes,
even after a kill at any point of a rewrite.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

from cmmi_bench.core import atomic
from cmmi_bench.core.atomic import sha256_file
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.provenance import environment

METRICS_FORMAT_VERSION = "1"
METRICS_FILE = "metrics.json"
PER_SAMPLE_FILE = "per_sample.parquet"

_SNAKE = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True, slots=True)
class MetricReport:
    """One evaluation's results.

    Examples
    --------
    >>> r = MetricReport("navsim", "v1.1", {"pred": "run/predictions.parquet"}, {"pdms": 88.1})
    >>> r.summary["pdms"]
    88.1
    """

    protocol: str
    protocol_version: str
    inputs: dict[str, Any]
    summary: Mapping[str, float | int | None]
    per_class: Mapping[str, Mapping[str, float | int | None]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in self.summary:
            if not _SNAKE.match(name):
                raise ValueError(f"metric name {name!r} is not lowercase snake_case")

    def to_json(self) -> dict[str, Any]:
        """The ``metrics.json`` object, with NaN and infinities written as ``null``."""
        report: dict[str, Any] = _finite_or_null(
            {
                "format_version": METRICS_FORMAT_VERSION,
                "protocol": self.protocol,
                "protocol_version": self.protocol_version,
                "inputs": self.inputs,
                "summary": self.summary,
                "per_class": self.per_class,
                "extra": self.extra,
                "environment": environment(),
            }
        )
        return report


def _finite_or_null(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalars
        return _finite_or_null(obj.item())
    return obj


def write_report(
    out_dir: str | Path,
    report: MetricReport,
    per_sample: pl.DataFrame | None = None,
    sidecars: Mapping[str, str | bytes] | None = None,
) -> Path:
    """Write ``metrics.json`` (and ``per_sample.parquet`` when given) into ``out_dir``.

    ``sidecars`` are further files of the evaluation (name -> text or bytes, e.g. the devkit's
    ``metrics_summary.json``), written before ``metrics.json`` like the table.
    Returns the path of ``metrics.json``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / METRICS_FILE
    target.unlink(missing_ok=True)  # from here until the end no metrics.json vouches for the files being replaced
    files: dict[str, str] = {}
    if per_sample is not None:
        with atomic.atomic_path(out_dir / PER_SAMPLE_FILE) as tmp:
            per_sample.write_parquet(tmp)
        files[PER_SAMPLE_FILE] = sha256_file(out_dir / PER_SAMPLE_FILE)
    else:
        (out_dir / PER_SAMPLE_FILE).unlink(missing_ok=True)  # a table of an earlier evaluation is not this one's
    for name, content in (sidecars or {}).items():
        if isinstance(content, bytes):
            atomic.write_bytes(out_dir / name, content)
        else:
            atomic.write_text(out_dir / name, content)
        files[name] = sha256_file(out_dir / name)
    atomic.write_json(target, report.to_json() | {"files": files})
    return target


def read_report(path: str | Path) -> MetricReport:
    """Read a ``metrics.json`` (or the folder that holds one)."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    try:
        obj = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, None, "an existing metrics.json") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)) from None
    for key in ("protocol", "protocol_version", "inputs", "summary"):
        if key not in obj:
            raise InputError(path, key, "a metrics.json with protocol, protocol_version, inputs and summary")
    return MetricReport(
        protocol=obj["protocol"],
        protocol_version=obj["protocol_version"],
        inputs=obj["inputs"],
        summary=obj["summary"],
        per_class=obj.get("per_class", {}),
        extra=obj.get("extra", {}),
    )
