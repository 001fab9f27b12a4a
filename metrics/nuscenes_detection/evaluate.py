"""The whole evaluation: filter, match and accumulate every class, then the devkit's ``DetectionMetrics``."""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.nuscenes_detection.algo import (
    MetricCurves,
    accumulate_class,
    average_precision,
    filter_mask,
    tp_error,
)
from cmmi_bench.metrics.nuscenes_detection.config import DETECTION_CVPR_2019, DetectionConfig
from cmmi_bench.metrics.nuscenes_detection.constants import (
    CLASS_INDEX,
    CLASSES,
    UNDEFINED_TP_METRICS,
    DetectionClass,
    TpMetric,
)
from cmmi_bench.metrics.nuscenes_detection.data_classes import (
    BikeRacks,
    GroundTruth,
    Predictions,
    check_box_counts,
    check_samples,
)


@dataclass(frozen=True, slots=True, eq=False)
class DetectionResult:
    """The devkit's ``DetectionMetrics`` plus the curves and per-sample counts.

    Attributes
    ----------
    config
        The configuration used.
    label_aps
        AP per class and threshold (fractions).
    label_tp_errors
        TP error per class and metric (NaN where undefined for the class).
    curves
        The 101-point curves per (class, threshold), the devkit's ``metrics_details.json``.
    eval_time
        Seconds spent in matching and metrics (the devkit's ``eval_time``; not loading or filtering).
    meta
        The results file's ``meta``.
    sample_tokens
        The evaluated samples, in results-file order.
    num_gt, num_pred
        (S,) boxes left per sample after filtering.
    num_tp
        Per threshold, (S,) true positives per sample, all classes together.
    """

    config: DetectionConfig
    label_aps: dict[DetectionClass, dict[float, float]]
    label_tp_errors: dict[DetectionClass, dict[TpMetric, float]]
    curves: dict[tuple[DetectionClass, float], MetricCurves]
    eval_time: float
    meta: Mapping[str, Any]
    sample_tokens: tuple[str, ...]
    num_gt: np.ndarray
    num_pred: np.ndarray
    num_tp: dict[float, np.ndarray]

    @property
    def mean_dist_aps(self) -> dict[DetectionClass, float]:
        """AP per class, averaged over the thresholds."""
        return {c: float(np.mean(list(aps.values()))) for c, aps in self.label_aps.items()}

    @property
    def mean_ap(self) -> float:
        """mAP: the class mean of :attr:`mean_dist_aps`."""
        return float(np.mean(list(self.mean_dist_aps.values())))

    @property
    def tp_errors(self) -> dict[TpMetric, float]:
        """mATE, mASE, mAOE, mAVE, mAAE: class means that skip NaN classes."""
        return {m: float(np.nanmean([self.label_tp_errors[c][m] for c in self.config.classes])) for m in TpMetric}

    @property
    def tp_scores(self) -> dict[TpMetric, float]:
        """``max(0, 1 - error)`` per TP metric."""
        return {m: max(0.0, 1.0 - err) for m, err in self.tp_errors.items()}

    @property
    def nd_score(self) -> float:
        """NDS: ``(w * mAP + sum of TP scores) / (w + 5)``."""
        scores = self.tp_scores
        total = float(self.config.mean_ap_weight * self.mean_ap + np.sum(list(scores.values())))
        return total / float(self.config.mean_ap_weight + len(scores))

    def metrics_summary(self) -> dict[str, Any]:
        """The devkit's ``metrics_summary.json`` object (NaN kept as NaN, as the devkit writes it).

        Examples
        --------
        >>> sorted(evaluate(GroundTruth.from_json({"s": []}),
        ...                 Predictions.from_json({"meta": {}, "results": {"s": []}})).metrics_summary())[:4]
        ['cfg', 'eval_time', 'label_aps', 'label_tp_errors']
        """
        return {
            "label_aps": {c.value: {str(t): ap for t, ap in aps.items()} for c, aps in self.label_aps.items()},
            "mean_dist_aps": {c.value: ap for c, ap in self.mean_dist_aps.items()},
            "mean_ap": self.mean_ap,
            "label_tp_errors": {
                c.value: {m.value: e for m, e in errs.items()} for c, errs in self.label_tp_errors.items()
            },
            "tp_errors": {m.value: e for m, e in self.tp_errors.items()},
            "tp_scores": {m.value: s for m, s in self.tp_scores.items()},
            "nd_score": self.nd_score,
            "eval_time": self.eval_time,
            "cfg": self.config.serialize(),
            "meta": dict(self.meta),
        }

    def metrics_details(self) -> dict[str, dict[str, list[float]]]:
        """The devkit's ``metrics_details.json`` object: curves keyed ``'class:threshold'``."""
        return {f"{c.value}:{t}": curves.serialize() for (c, t), curves in self.curves.items()}

    def summary(self) -> dict[str, float]:
        """The ``metrics.json`` summary: ``mean_ap``, ``nd_score`` and the five mTP errors (fractions, m, rad, m/s)."""
        errors = self.tp_errors
        return {
            "mean_ap": self.mean_ap,
            "nd_score": self.nd_score,
            **{f"m{_TP_ABBREVIATION[m]}": errors[m] for m in TpMetric},
        }

    def per_class(self) -> dict[str, dict[str, float]]:
        """Per class: ``ap`` (threshold mean), ``ap_<t>m`` per threshold, and the TP errors (NaN where undefined)."""
        mean_aps = self.mean_dist_aps
        return {
            c.value: {
                "ap": mean_aps[c],
                **{f"ap_{t}m": ap for t, ap in self.label_aps[c].items()},
                **{_TP_ABBREVIATION[m]: self.label_tp_errors[c][m] for m in TpMetric},
            }
            for c in self.config.classes
        }

    def per_sample(self) -> dict[str, np.ndarray | list[str]]:
        """Per-sample columns: ``sample_token``, ``num_gt``, ``num_pred`` (after filtering), ``num_tp_<t>m``."""
        return {
            "sample_token": list(self.sample_tokens),
            "num_gt": self.num_gt,
            "num_pred": self.num_pred,
            **{f"num_tp_{t}m": counts for t, counts in self.num_tp.items()},
        }


_TP_ABBREVIATION = {
    TpMetric.TRANS_ERR: "ate",
    TpMetric.SCALE_ERR: "ase",
    TpMetric.ORIENT_ERR: "aoe",
    TpMetric.VEL_ERR: "ave",
    TpMetric.ATTR_ERR: "aae",
}


def evaluate(gt: GroundTruth, pred: Predictions, config: DetectionConfig = DETECTION_CVPR_2019) -> DetectionResult:
    """Score predictions against ground truth with the devkit's rules.

    Raises :class:`~cmmi_bench.core.errors.InputError` when a ground-truth sample has no entry in the
    predictions (or the predictions name other samples), a sample holds more than
    ``max_boxes_per_sample`` predictions, or the ego position of a sample with predictions is unknown.

    Examples
    --------
    >>> r = evaluate(GroundTruth.from_json({"s": []}), Predictions.from_json({"meta": {}, "results": {"s": []}}))
    >>> r.mean_ap, r.nd_score
    (0.0, 0.0)
    """
    check_box_counts(pred, config)
    check_samples(gt, pred)
    tokens = pred.boxes.sample_tokens
    # Everything is numbered by the sample's position in the results file.
    position = {t: i for i, t in enumerate(tokens)}
    position_of_gt_sample = np.array([position[t] for t in gt.boxes.sample_tokens], np.int64)
    gt_sample = position_of_gt_sample[gt.boxes.sample_index]
    ego_position = np.empty((len(tokens), 3))
    ego_position[position_of_gt_sample] = gt.ego_position
    unknown = np.isnan(ego_position[pred.boxes.sample_index]).any(axis=1)
    if unknown.any():
        raise InputError(
            gt.source,
            "ego_positions",
            "the ego position of every sample with predictions (under 'ego_positions', or implied by a "
            "ground-truth box's ego_translation)",
            record=tokens[pred.boxes.sample_index[unknown][0]],
        )
    pred_ego = pred.boxes.translation - ego_position[pred.boxes.sample_index]
    racks = BikeRacks(
        tokens,
        position_of_gt_sample[gt.bike_racks.sample_index],
        gt.bike_racks.translation,
        gt.bike_racks.size,
        gt.bike_racks.rotation,
    )
    gt_keep = filter_mask(
        gt.boxes.label, gt.ego_translation, gt.boxes.num_pts, gt.boxes.translation, gt_sample, racks, config
    )
    pred_keep = filter_mask(
        pred.boxes.label, pred_ego, pred.boxes.num_pts, pred.boxes.translation, pred.boxes.sample_index, racks, config
    )

    start = time.perf_counter()
    # Group the kept boxes by class, file order kept within a class, so each class is a slice.
    gt_kept = np.flatnonzero(gt_keep)[np.argsort(gt.boxes.label[gt_keep], kind="stable")]
    pred_kept = np.flatnonzero(pred_keep)[np.argsort(pred.boxes.label[pred_keep], kind="stable")]
    gt_boxes, gt_sample, pred_boxes = gt.boxes.subset(gt_kept), gt_sample[gt_kept], pred.boxes.subset(pred_kept)
    gt_bounds = np.searchsorted(gt_boxes.label, np.arange(len(CLASSES) + 1))
    pred_bounds = np.searchsorted(pred_boxes.label, np.arange(len(CLASSES) + 1))
    label_aps: dict[DetectionClass, dict[float, float]] = {}
    label_tp_errors: dict[DetectionClass, dict[TpMetric, float]] = {}
    all_curves: dict[tuple[DetectionClass, float], MetricCurves] = {}
    num_tp = {float(t): np.zeros(len(tokens), np.int64) for t in config.dist_ths}
    for class_name in config.classes:
        class_id = CLASS_INDEX[class_name.value]
        gt_slice = slice(gt_bounds[class_id], gt_bounds[class_id + 1])
        class_pred = pred_boxes.subset(slice(pred_bounds[class_id], pred_bounds[class_id + 1]))
        curves, is_tp = accumulate_class(
            class_name,
            gt_sample[gt_slice],
            gt_boxes.subset(gt_slice),
            class_pred.sample_index,
            class_pred,
            config.dist_ths,
        )
        for t_index, threshold in enumerate(num_tp):
            num_tp[threshold] += np.bincount(class_pred.sample_index[is_tp[t_index]], minlength=len(tokens))
        label_aps[class_name] = {
            t: average_precision(c.precision, config.min_recall, config.min_precision) for t, c in curves.items()
        }
        tp_curves = curves[float(config.dist_th_tp)]
        label_tp_errors[class_name] = {
            m: math.nan if m in UNDEFINED_TP_METRICS.get(class_name, ()) else tp_error(tp_curves, m, config.min_recall)
            for m in TpMetric
        }
        all_curves.update({(class_name, t): c for t, c in curves.items()})
    eval_time = time.perf_counter() - start

    return DetectionResult(
        config=config,
        label_aps=label_aps,
        label_tp_errors=label_tp_errors,
        curves=all_curves,
        eval_time=eval_time,
        meta=pred.meta,
        sample_tokens=tokens,
        num_gt=np.bincount(gt_sample, minlength=len(tokens)),
        num_pred=np.bincount(pred_boxes.sample_index, minlength=len(tokens)),
        num_tp=num_tp,
    )
