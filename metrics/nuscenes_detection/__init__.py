"""nuScenes detection metrics (mAP, TP errors, NDS), computed exactly as nuscenes-devkit does.

This reimplements ``nuscenes.eval.detection`` (``filter_eval_boxes``, ``accumulate``, ``calc_ap``,
``calc_tp``, ``DetectionMetrics``) with vectorised numpy: the greedy matching runs per rank
within a sample across all samples and all distance thresholds at once, instead of a Python loop
over boxes, ground-truth boxes and thresholds.

Rules reproduced (``detection_cvpr_2019``)
------------------------------------------
* Filters, applied to predictions and ground truth alike: the box centre's xy distance to the
  ego position is strictly below the class range; ground-truth boxes with ``num_pts == 0`` are
  dropped (predictions carry ``num_pts = -1`` unless they say otherwise); bicycles and
  motorcycles whose centre lies inside a ``static_object.bicycle_rack`` box of the sample are
  dropped.
* Predictions of a class are ranked by descending score; equal scores go to the box that comes
  later in the results file first (the devkit reverses an ascending sort of ``(score, index)``).
* Each prediction takes the nearest (xy centre distance) not-yet-taken ground-truth box of its
  class in its sample, the first one in the sample's list on equal distances, and is a true
  positive if that distance is strictly below the threshold.
* 101-point precision and confidence curves without a monotone envelope; AP drops the recall
  bins up to ``min_recall`` and subtracts ``min_precision``; TP errors are NaN-aware running means
  resampled on the confidence curve and averaged from ``min_recall`` to the highest recall
  reached, at ``dist_th_tp`` only. Traffic cones have no AOE, AVE, AAE and barriers no AVE, AAE
  (NaN), barrier AOE is taken modulo pi. NDS = (w * mAP + sum of max(0, 1 - mTP)) / (w + 5).

Modules, as the devkit splits ``nuscenes.eval.detection``: :mod:`~.constants` (classes, TP
metrics, attributes), :mod:`~.config` (``detection_cvpr_2019`` and config files),
:mod:`~.data_classes` (boxes, ground truth, predictions and their loaders), :mod:`~.algo` (filters,
matching, curves) and :mod:`~.evaluate` (the whole evaluation and its result).

Input files
-----------
Predictions: the official results JSON, ``{"meta": {...}, "results": {sample_token: [box, ...]}}``
with ``translation`` (global frame, m), ``size`` (w, l, h in m), ``rotation`` (w, x, y, z
quaternion, global), ``velocity`` (vx, vy in m/s, NaN or null allowed), ``detection_name``,
``detection_score`` and ``attribute_name``. Every ground-truth sample must be present (an empty
list is fine) and none may hold more than ``max_boxes_per_sample`` boxes.

Ground truth: the devkit's ``EvalBoxes.serialize()`` of its ground truth, either bare
(``{sample_token: [box, ...]}``) or wrapped as ``{"results": {...}}`` together with two optional
tables the devkit reads from the nuScenes database::

    {
      "results": {sample_token: [box, ...]},       # boxes with ego_translation and num_pts
      "ego_positions": {sample_token: [x, y, z]},  # ego_pose translation of the LIDAR_TOP
                                                   # sample_data, global frame, m
      "bike_racks": {sample_token: [{"translation": [...], "size": [...], "rotation": [...]}]}
                                                   # the sample's static_object.bicycle_rack
                                                   # annotations (they are no detection class)
    }

A ground-truth box without ``ego_translation`` gets ``translation - ego_position``, as the devkit's
``add_center_dist`` computes it; predictions always get theirs that way. Where ``ego_positions``
lacks a sample, its position is taken from the sample's first ground-truth box (``translation -
ego_translation``), which can differ from the database value in the last bit; a sample with
predictions but neither is an error. Without ``bike_racks`` the bike-rack filter removes nothing.

Other sources of ground truth (a converted dataset) plug in by building a :class:`GroundTruth`.

Examples
--------
>>> gt = GroundTruth.from_json({"s1": [dict(sample_token="s1", translation=[10.0, 0.0, 1.0],
...     size=[2.0, 4.5, 1.6], rotation=[1.0, 0.0, 0.0, 0.0], velocity=[0.0, 0.0],
...     ego_translation=[10.0, 0.0, 1.0], num_pts=12, detection_name="car",
...     attribute_name="vehicle.parked")]})
>>> pred = Predictions.from_json({"meta": {}, "results": {"s1": [dict(sample_token="s1",
...     translation=[10.3, 0.0, 1.0], size=[2.0, 4.5, 1.6], rotation=[1.0, 0.0, 0.0, 0.0],
...     velocity=[0.0, 0.0], detection_name="car", detection_score=0.9,
...     attribute_name="vehicle.parked")]}})
>>> result = evaluate(gt, pred)
>>> round(result.label_aps[DetectionClass.CAR][1.0], 6), round(result.mean_ap, 6)
(1.0, 0.1)
>>> round(result.label_tp_errors[DetectionClass.CAR][TpMetric.TRANS_ERR], 6)
0.3
"""

from __future__ import annotations

from cmmi_bench.metrics.nuscenes_detection.algo import (
    MetricCurves,
    accumulate_class,
    angle_diff,
    average_precision,
    centres_in_boxes,
    cummean,
    filter_mask,
    greedy_match,
    ranking_order,
    scale_iou,
    tp_error,
    yaw_from_quaternion,
)
from cmmi_bench.metrics.nuscenes_detection.config import DETECTION_CVPR_2019, DetectionConfig, load_config
from cmmi_bench.metrics.nuscenes_detection.constants import (
    ATTRIBUTE_NAMES,
    BIKE_RACK_CLASSES,
    NUM_CURVE_POINTS,
    DetectionClass,
    TpMetric,
)
from cmmi_bench.metrics.nuscenes_detection.data_classes import (
    BikeRacks,
    DetectionBoxes,
    GroundTruth,
    Predictions,
    load_ground_truth,
    load_predictions,
)
from cmmi_bench.metrics.nuscenes_detection.evaluate import DetectionResult, evaluate

__all__ = [
    "ATTRIBUTE_NAMES",
    "BIKE_RACK_CLASSES",
    "DETECTION_CVPR_2019",
    "NUM_CURVE_POINTS",
    "BikeRacks",
    "DetectionBoxes",
    "DetectionClass",
    "DetectionConfig",
    "DetectionResult",
    "GroundTruth",
    "MetricCurves",
    "Predictions",
    "TpMetric",
    "accumulate_class",
    "angle_diff",
    "average_precision",
    "centres_in_boxes",
    "cummean",
    "evaluate",
    "filter_mask",
    "greedy_match",
    "load_config",
    "load_ground_truth",
    "load_predictions",
    "ranking_order",
    "scale_iou",
    "tp_error",
    "yaw_from_quaternion",
]
