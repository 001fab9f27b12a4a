"""nuScenes detection (mAP, TP errors, NDS), exactly as nuscenes-devkit computes them.

Scoring two JSON files needs only the metric: the dataset readers (a converted dataset as the
ground truth, a run's ``predictions.parquet``) are imported when such an input is given, so that
``cmmi-bench eval nuscenes-det`` on JSON files starts without shapely and the store.
"""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl

from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.evaluation.run_input import run_predictions_file
from cmmi_bench.metrics import nuscenes_detection as nd


def nuscenes_detection(gt: Path, pred: Path, config: str = "detection_cvpr_2019") -> Evaluation[nd.DetectionResult]:
    """nuScenes detection mAP / TP errors / NDS, exactly as nuscenes-devkit computes them.

    Parameters
    ----------
    gt
        A converted dataset folder, or an EvalBoxes-style JSON (``results`` + ``ego_positions``
        + ``bike_racks``; :mod:`cmmi_bench.metrics.nuscenes_detection` describes it).
    pred
        An official results JSON (``{"meta", "results"}``), or with a dataset as ``gt`` a run
        folder or its ``predictions.parquet`` (boxes brought into the dataset's global frame).
        A converted dataset is scored on the samples predicted.
    config
        ``detection_cvpr_2019`` or the path of a devkit detection config JSON.

    Returns
    -------
    Evaluation
        Report ``nuscenes-detection``, one row per sample; ``result`` is the
        :class:`~cmmi_bench.metrics.nuscenes_detection.DetectionResult`; the sidecars are the
        devkit's ``metrics_summary.json`` and ``metrics_details.json``.

    Raises
    ------
    ValueError
        A run's predictions with a JSON ground truth (its ego poses are needed to place the boxes).

    Examples
    --------
    One car, predicted 0.3 m off, in files of the devkit's formats:

    >>> import json, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> car = dict(sample_token="s1", translation=[10.0, 0.0, 1.0], size=[2.0, 4.5, 1.6], rotation=[1.0, 0.0, 0.0, 0.0],
    ...            velocity=[0.0, 0.0], detection_name="car", attribute_name="vehicle.parked")
    >>> gt = car | dict(ego_translation=[10.0, 0.0, 1.0], num_pts=12)
    >>> _ = (folder / "gt.json").write_text(json.dumps({"s1": [gt]}))
    >>> pred = car | dict(translation=[10.3, 0.0, 1.0], detection_score=0.9)
    >>> _ = (folder / "pred.json").write_text(json.dumps({"meta": {}, "results": {"s1": [pred]}}))
    >>> evaluation = nuscenes_detection(folder / "gt.json", folder / "pred.json")
    >>> round(evaluation.report.summary["mean_ap"], 6), sorted(evaluation.sidecars)
    (0.1, ['metrics_details.json', 'metrics_summary.json'])
    """
    cfg = nd.load_config(config)
    truth, predictions = _nuscenes_detection_inputs(gt, pred, cfg)
    result = nd.evaluate(truth, predictions, cfg)
    metrics_summary = result.metrics_summary()
    report = MetricReport(
        protocol="nuscenes-detection",
        protocol_version=config if config == "detection_cvpr_2019" else f"custom:{Path(config).name}",
        inputs={
            "gt": str(gt),
            "pred": str(pred),
            "config": config,
            "samples": len(result.sample_tokens),
            "gt_boxes_evaluated": int(result.num_gt.sum()),
            "pred_boxes_evaluated": int(result.num_pred.sum()),
        },
        summary=result.summary(),
        per_class=result.per_class(),
        # eval_time is a timing, not a result: kept out so that the same inputs give the same metrics.json
        extra={"metrics_summary": {k: v for k, v in metrics_summary.items() if k != "eval_time"}},
    )
    # The devkit's own files (NaN written as NaN as the devkit does, for tools that read them).
    sidecars = {
        "metrics_summary.json": json.dumps(metrics_summary, indent=2),
        "metrics_details.json": json.dumps(result.metrics_details()),
    }
    return Evaluation(report, pl.DataFrame(result.per_sample()), result, sidecars)


def _nuscenes_detection_inputs(
    gt: Path, pred: Path, config: nd.DetectionConfig
) -> tuple[nd.GroundTruth, nd.Predictions]:
    """Ground truth from an EvalBoxes JSON or a converted dataset; predictions from a results
    JSON or a run's predictions.parquet (boxes brought into the dataset's global frame)."""
    run_predictions = run_predictions_file(pred)
    if not gt.is_dir():
        if run_predictions is not None:
            raise ValueError(
                "a run's predictions.parquet needs a converted dataset as ground truth (its ego poses place the boxes)"
            )
        return nd.load_ground_truth(gt), nd.load_predictions(pred, config)
    from cmmi_bench.core.predictions import read_predictions
    from cmmi_bench.core.store import Dataset
    from cmmi_bench.metrics import detection_inputs

    dataset = Dataset(gt)
    if run_predictions is not None:
        frame = read_predictions(run_predictions)
        results = detection_inputs.nuscenes_results(dataset, frame, source=str(run_predictions))
        predictions = nd.Predictions.from_json(results, source=run_predictions)
    else:
        predictions = nd.load_predictions(pred, config)
    # A converted dataset is scored on the samples predicted (a run of its val split, say); an
    # unknown token is an error, as the devkit's every-sample rule is for a split file's samples.
    tokens = list(predictions.boxes.sample_tokens)
    truth = nd.GroundTruth.from_json(detection_inputs.nuscenes_ground_truth(dataset, tokens), source=gt)
    return truth, predictions
