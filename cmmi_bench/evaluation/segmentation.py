"""BEV map segmentation IoU per class and mIoU, exactly as BEVFusion's ``evaluate_map`` computes them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.core.taxonomy import CLASS_NAMES, ClassSet
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics import bev_segmentation as bev


def bev_segmentation(
    pred: Path, gt: Path, classes: ClassSet = ClassSet.nuscenes
) -> Evaluation[bev.BevSegmentationResult]:
    """Score BEV segmentation probabilities against ground truth.

    Parameters
    ----------
    pred
        ``PRED.npz`` holding ``pred`` (N, C, H, W) float probabilities, or with a dataset as
        ``gt`` a run folder (its BEV arrays are resampled onto BEVFusion's grid).
    gt
        ``GT.npz`` holding ``gt`` (N, C, H, W) bool in the same class order, or a converted
        dataset, rasterised as BEVFusion does (:mod:`cmmi_bench.core.rasterize`).
    classes
        ``nuscenes`` (BEVFusion's six map classes) or ``av2`` (the paper's six AV2 classes).

    Returns
    -------
    Evaluation
        Report ``bev-segmentation``; one row per sample with its IoU per class at the class's
        dataset-wide best threshold (exact counts).

    Examples
    --------
    Probabilities that put every ground-truth pixel at 0.7 and every other at 0.2:

    >>> import tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> gt = np.random.default_rng(0).random((2, 6, 20, 20)) < 0.3
    >>> np.savez(folder / "gt.npz", gt=gt)
    >>> np.savez(folder / "pred.npz", pred=np.where(gt, 0.7, 0.2).astype(np.float32))
    >>> evaluation = bev_segmentation(folder / "pred.npz", folder / "gt.npz")
    >>> evaluation.report.summary["miou"], evaluation.per_sample.height
    (1.0, 2)
    """
    names = CLASS_NAMES[classes]
    if gt.is_dir():
        from cmmi_bench.core.store import Dataset  # the store and the rasteriser (OpenCV, shapely): for a dataset only
        from cmmi_bench.metrics import bev_seg_inputs

        batches = bev_seg_inputs.iter_run_batches(Dataset(gt), pred, classes=classes)
        result, per_sample_counts = bev.evaluate_batches(batches, names, pred)
    else:
        result, per_sample_counts = bev.evaluate_npz(pred, gt, names)
    per_sample_iou = per_sample_counts[..., 0] / (per_sample_counts.sum(axis=-1) + bev.IOU_EPSILON)
    best = result.ious.argmax(axis=1)
    per_sample = pl.DataFrame(
        {"sample_index": np.arange(len(per_sample_counts))}
        | {f"iou_{name}": per_sample_iou[:, c, best[c]] for c, name in enumerate(names)}
    )
    report = MetricReport(
        protocol="bev-segmentation",
        protocol_version="bevfusion-evaluate_map",
        inputs={"pred": str(pred), "gt": str(gt), "classes": classes.value, "samples": result.counts.num_samples},
        summary=result.summary(),
        per_class=result.per_class(),
        extra={
            "thresholds": [float(t) for t in result.counts.thresholds],
            "per_sample": "iou of each sample at its class's dataset-wide best threshold (exact counts)",
        },
    )
    return Evaluation(report, per_sample, result)
