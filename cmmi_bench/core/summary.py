"""``cmmi-bench info``: a summary of a converted dataset, computed lazily from its tables."""

from __future__ import annotations

from typing import Any

import polars as pl

from cmmi_bench.core.store import Dataset


def dataset_summary(ds: Dataset) -> dict[str, Any]:
    """Counts and ranges of a dataset: ``samples``, ``boxes``, ``sensors``, ``map_elements``,
    ``scenes``, ``skipped``, splits, categories, channels, map layers and the time span.

    Examples
    --------
    >>> import tempfile
    >>> from cmmi_bench.core.store import DatasetWriter, SourceInfo
    >>> from cmmi_bench.core.schema import Sample, EgoState, Pose
    >>> root = tempfile.mkdtemp()
    >>> with DatasetWriter(root, SourceInfo("synthetic", "1")) as w:
    ...     w.write_scene("s0", [Sample("t0", "synthetic", "train", "s0", "l0", "town", 5, 0,
    ...                                 EgoState(Pose.identity(), (1.0, 0.0), (0.0, 0.0), 0.0))])
    >>> summary = dataset_summary(Dataset(root))
    >>> summary["samples"], summary["boxes"], summary["splits"]
    (1, 0, {'train': 1})
    """
    m = ds.manifest
    counts = m.counts

    def value_counts(table: str, column: str) -> dict[str, int]:
        frame = ds.scan(table).group_by(column).len().sort(column).collect()
        return {str(k): int(v) for k, v in frame.iter_rows()}

    span = (
        ds.scan("samples")
        .select(pl.col("timestamp_us").min().alias("lo"), pl.col("timestamp_us").max().alias("hi"))
        .collect()
    )
    return {
        "root": str(ds.root),
        "source": m.source.get("dataset"),
        "source_version": m.source.get("version"),
        "schema_version": m.schema_version,
        "converter_version": m.converter.get("version"),
        "created_utc": m.created_utc,
        "samples": counts["samples"],
        "boxes": counts["boxes"],
        "sensors": counts["sensors"],
        "map_elements": counts["map"],
        "scenes": counts["scenes"],
        "skipped": counts["skipped"],
        "splits": value_counts("samples", "split"),
        "categories": value_counts("boxes", "category"),
        "channels": value_counts("sensors", "channel"),
        "map_layers": value_counts("map", "layer"),
        "first_timestamp_us": span["lo"][0],
        "last_timestamp_us": span["hi"][0],
    }
