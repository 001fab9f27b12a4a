"""Argoverse 2 detection (AP, ATE, ASE, AOE, CDS), exactly as av2-api's ``evaluate`` computes them.

Scoring two av2 tables needs only the metric: the dataset readers (a converted dataset as the
ground truth, a run's ``predictions.parquet``) are imported when such an input is given, so that
``cmmi-bench eval av2-det`` on feather files starts without shapely and the store.
"""

from __future__ import annotations

import io
from pathlib import Path

import polars as pl

from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.evaluation.run_input import run_predictions_file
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
        Detections (feather or parquet with av2's columns and ``score``), or with a dataset as
        ``gt`` a run folder or its ``predictions.parquet``: its boxes, in each sample's ego frame,
        named by :data:`~cmmi_bench.metrics.detection_inputs.AV2_SCORED_AS`, scored against the
        dataset's boxes of the samples predicted.
    dataset_dir
        An av2 split folder (e.g. ``av2/sensor/val``) with each log's ``map/`` and
        ``city_SE3_egovehicle.feather``: applies av2's drivable-area ROI filter (its default).
        ``None`` scores without it (av2's ``eval_only_roi_instances=False``).

    Returns
    -------
    Evaluation
        Report ``av2-detection`` (version: the av2-api version and whether the ROI filter ran),
        one row per sweep; ``extra["av2_table"]`` is av2's own summary table. With a dataset as
        ``gt`` the sidecars ``gts.feather`` and ``dts.feather`` are the two tables scored, in
        av2's layout, for av2-api's own ``evaluate``.

    Raises
    ------
    ValueError
        A run's predictions with an av2 table as ground truth (the run names its samples by token).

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
    dts, gts = _av2_detection_inputs(gt, pred)
    rois = None if dataset_dir is None else av2.load_rois(dataset_dir, gts["log_id"].unique().sort().to_list())
    result = av2.evaluate(dts, gts, rois=rois)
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
    sidecars = {"gts.feather": _feather(gts), "dts.feather": _feather(dts)} if gt.is_dir() else {}
    return Evaluation(report, result.per_sweep, result, sidecars)


def _av2_detection_inputs(gt: Path, pred: Path) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Detections and ground truth from av2 tables, or from a converted dataset (ground truth)
    with an av2 table or a run's predictions.parquet (detections)."""
    run_predictions = run_predictions_file(pred)
    if not gt.is_dir():
        if run_predictions is not None:
            raise ValueError("a run's predictions.parquet needs a converted dataset as ground truth (--gt DATASET)")
        return av2.read_boxes(pred, detections=True), av2.read_boxes(gt, detections=False)
    # the store (and shapely) only for a dataset: feather files start without them
    from cmmi_bench.core.store import Dataset
    from cmmi_bench.metrics import detection_inputs

    dataset = Dataset(gt)
    if run_predictions is None:
        return av2.read_boxes(pred, detections=True), detection_inputs.av2_ground_truth(dataset)
    from cmmi_bench.core.predictions import read_predictions

    frame = read_predictions(run_predictions)
    dts = detection_inputs.av2_detections(dataset, frame, source=str(run_predictions))
    # a run is scored on the samples it predicted (its val split, say), as nuScenes detection is
    return dts, detection_inputs.av2_ground_truth(dataset, frame["token"].to_list())


def _feather(table: pl.DataFrame) -> bytes:
    """Uncompressed Arrow IPC (feather v2) bytes, which pandas.read_feather reads (av2-api's reader)."""
    buffer = io.BytesIO()
    table.write_ipc(buffer, compression="uncompressed")
    return buffer.getvalue()
