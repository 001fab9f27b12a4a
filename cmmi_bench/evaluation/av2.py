"""Argoverse 2 detection (AP, ATE, ASE, AOE, CDS), exactly as av2-api's ``evaluate`` computes them."""

from __future__ import annotations

from pathlib import Path

from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics import av2_detection as av2
from cmmi_bench.metrics.protocols import AV2_API_VERSION


def av2_detection(gt: Path, pred: Path, *, dataset_dir: Path | None) -> Evaluation[av2.AV2DetectionResult]:
    """Score AV2 detections against ground-truth cuboids.

    Parameters
    ----------
    gt
        Ground-truth cuboids (feather or parquet with av2's columns and ``num_interior_pts``), or
        a converted dataset folder (its boxes, the source labels as categories).
    pred
        Detections (feather or parquet with av2's columns and ``score``).
    dataset_dir
        An av2 split folder (e.g. ``av2/sensor/val``) with each log's ``map/`` and
        ``city_SE3_egovehicle.feather``: applies av2's drivable-area ROI filter (its default).
        ``None`` scores without it (av2's ``eval_only_roi_instances=False``).

    Returns
    -------
    Evaluation
        Report ``av2-detection`` (version: the av2-api version and whether the ROI filter ran),
        one row per sweep; ``extra["av2_table"]`` is av2's own summary table.

    Examples
    --------
    One vehicle, detected 0.3 m off, without the ROI filter:

    >>> import tempfile, pathlib
    >>> import polars as pl
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> box = dict(log_id="log", timestamp_ns=0, category="REGULAR_VEHICLE", tx_m=10.0, ty_m=0.0, tz_m=0.0,
    ...            length_m=4.5, width_m=1.9, height_m=1.6, qw=1.0, qx=0.0, qy=0.0, qz=0.0)
    >>> pl.DataFrame([box | {"num_interior_pts": 50}]).write_ipc(folder / "gts.feather")
    >>> pl.DataFrame([box | {"tx_m": 10.3, "score": 0.9}]).write_ipc(folder / "dts.feather")
    >>> evaluation = av2_detection(folder / "gts.feather", folder / "dts.feather", dataset_dir=None)
    >>> report = evaluation.report
    >>> report.protocol_version.endswith("roi off"), report.extra["av2_table"]["REGULAR_VEHICLE"]["AP"]
    (True, 1.0)
    """
    if gt.is_dir():  # the store (and shapely) only for a dataset: feather files start without them
        from cmmi_bench.core.store import Dataset
        from cmmi_bench.metrics import detection_inputs

        gts = detection_inputs.av2_ground_truth(Dataset(gt))
    else:
        gts = av2.read_boxes(gt, detections=False)
    rois = None if dataset_dir is None else av2.load_rois(dataset_dir, gts["log_id"].unique().sort().to_list())
    result = av2.evaluate(av2.read_boxes(pred, detections=True), gts, rois=rois)
    roi = "roi on" if rois is not None else "roi off"
    report = MetricReport(
        protocol="av2-detection",
        protocol_version=f"av2-api {AV2_API_VERSION}, {roi}",
        inputs={
            "gt": str(gt),
            "pred": str(pred),
            "roi": rois is not None,
            "dataset_dir": None if dataset_dir is None else str(dataset_dir),
            "sweeps": result.per_sweep.height,
            "gt_boxes_evaluated": int(result.num_gts.sum()),
            "pred_boxes_evaluated": int(result.num_dts.sum()),
        },
        summary=result.summary(),
        per_class=result.per_class(),
        extra={
            "av2_table": result.table(),
            "units": "av2_table: fractions rounded to 3 decimals; summary/per_class ap and cds in percent",
        },
    )
    return Evaluation(report, result.per_sweep, result)
