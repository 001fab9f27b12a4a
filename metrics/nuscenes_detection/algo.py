"""The devkit's filters, greedy matching and precision / TP-error curves, as vectorised pure functions."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.nuscenes_detection.config import DetectionConfig
from cmmi_bench.metrics.nuscenes_detection.constants import (
    BIKE_RACK_CLASSES,
    CLASS_INDEX,
    CLASSES,
    NUM_CURVE_POINTS,
    DetectionClass,
    TpMetric,
)
from cmmi_bench.metrics.nuscenes_detection.data_classes import BikeRacks, DetectionBoxes


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading of boxes: the angle of their rotated x-axis in the xy-plane.

    Parameters
    ----------
    q
        (N, 4) quaternions (w, x, y, z); need not be normalised.

    Returns
    -------
    (N,) yaw in radians, in [-pi, pi].

    Examples
    --------
    >>> float(yaw_from_quaternion(np.array([[np.cos(0.25), 0.0, 0.0, np.sin(0.25)]]))[0])
    0.5
    """
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    # Both arguments scale with |q|^2, so the angle needs no normalisation.
    yaw: np.ndarray = np.arctan2(2.0 * (x * y + w * z), w * w + x * x - y * y - z * z)
    return yaw


def angle_diff(x: np.ndarray, y: np.ndarray, period: float) -> np.ndarray:
    """Signed smallest difference ``x - y`` of angles that repeat every ``period`` radians.

    Examples
    --------
    >>> angle_diff(np.array([3.0]), np.array([-3.0]), 2 * np.pi).round(6).tolist()
    [-0.283185]
    >>> angle_diff(np.array([3.0]), np.array([0.0]), np.pi).round(6).tolist()
    [-0.141593]
    """
    diff = (x - y + period / 2) % period - period / 2
    wrapped: np.ndarray = np.where(diff > np.pi, diff - 2 * np.pi, diff)
    return wrapped


def scale_iou(size_a: np.ndarray, size_b: np.ndarray) -> np.ndarray:
    """IoU of boxes with equal centres and orientations.

    Parameters
    ----------
    size_a, size_b
        (N, 3) width, length, height, metres; all positive.

    Examples
    --------
    >>> scale_iou(np.array([[2.0, 4.0, 1.0]]), np.array([[2.0, 2.0, 1.0]])).tolist()
    [0.5]
    """
    inner = np.minimum(size_a, size_b)
    intersection = inner[:, 0] * inner[:, 1] * inner[:, 2]
    volume_a = size_a[:, 0] * size_a[:, 1] * size_a[:, 2]
    volume_b = size_b[:, 0] * size_b[:, 1] * size_b[:, 2]
    iou: np.ndarray = intersection / (volume_a + volume_b - intersection)
    return iou


def _rotation_matrices(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotation matrices of (N, 4) quaternions (w, x, y, z), normalised first."""
    sum_sq = ((q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1]) + q[:, 2] * q[:, 2]) + q[:, 3] * q[:, 3]
    # pyquaternion leaves quaternions within 1e-14 of unit length untouched.
    needs_norm = np.abs(1.0 - sum_sq) >= 1e-14
    norm = np.where(needs_norm & (sum_sq > 0), np.sqrt(sum_sq), 1.0)
    w, x, y, z = (q / norm[:, None]).T
    return np.stack(
        [
            np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], axis=-1),
        ],
        axis=1,
    )


def centres_in_boxes(
    points: np.ndarray, centre: np.ndarray, size: np.ndarray, rotation: np.ndarray
) -> NDArray[np.bool_]:
    """Whether each point lies inside (or on) its paired oriented box, as ``points_in_box`` tests it.

    Parameters
    ----------
    points
        (N, 3) query points, global frame, metres.
    centre, size, rotation
        (N, 3) box centres (m), (N, 3) width, length, height (m), (N, 4) quaternions (w, x, y, z).

    Returns
    -------
    (N,) bool.

    Examples
    --------
    >>> centres_in_boxes(np.array([[0.9, 0.0, 0.0], [1.1, 0.0, 0.0]]), np.zeros((2, 3)),
    ...                  np.array([[1.0, 2.0, 1.0]] * 2), np.array([[1.0, 0, 0, 0]] * 2)).tolist()
    [True, False]
    """
    rot = _rotation_matrices(rotation)
    half = size / 2  # w/2, l/2, h/2
    # The devkit's corners 0, 4, 1 and 3 in the box frame (x forward = length, y left = width).
    ref_local = np.stack([half[:, 1], half[:, 0], half[:, 2]], axis=-1)
    edges_local = np.zeros((len(points), 3, 3))
    edges_local[:, 0, 0] = -2 * half[:, 1]
    edges_local[:, 1, 1] = -2 * half[:, 0]
    edges_local[:, 2, 2] = -2 * half[:, 2]
    ref = np.einsum("nij,nj->ni", rot, ref_local) + centre
    edges = np.einsum("nij,nkj->nki", rot, edges_local)  # (N, axis, xyz): rotated box edges
    offset = points - ref
    proj = np.einsum("nkj,nj->nk", edges, offset)
    length_sq = np.einsum("nkj,nkj->nk", edges, edges)
    inside: NDArray[np.bool_] = np.all((proj >= 0) & (proj <= length_sq), axis=1)
    return inside


def filter_mask(
    label: np.ndarray,
    ego_translation: np.ndarray,
    num_pts: np.ndarray,
    centre: np.ndarray,
    sample_index: np.ndarray,
    racks: BikeRacks,
    config: DetectionConfig,
) -> NDArray[np.bool_]:
    """The devkit's ``filter_eval_boxes``: which boxes are evaluated.

    Parameters
    ----------
    label
        (N,) class indices.
    ego_translation
        (N, 3) box centre minus ego position, metres (only xy is used).
    num_pts
        (N,) points inside the box; 0 removes the box (-1 means unknown).
    centre
        (N, 3) box centres, global frame, metres.
    sample_index
        (N,) index of each box's sample in ``racks.sample_tokens``.
    racks
        The bicycle racks: bicycles and motorcycles centred inside one are removed.

    Returns
    -------
    (N,) bool keep mask.

    Examples
    --------
    >>> from cmmi_bench.metrics.nuscenes_detection.config import DETECTION_CVPR_2019
    >>> filter_mask(np.array([0, 8]), np.array([[45.0, 0, 0], [31.0, 0, 0]]), np.array([3, 3]),
    ...             np.zeros((2, 3)), np.zeros(2, np.int64), BikeRacks.empty(["s"]), DETECTION_CVPR_2019).tolist()
    [True, False]
    """
    ranges = np.array([config.class_range[c] for c in CLASSES])
    ego_dist = np.sqrt(ego_translation[:, 0] * ego_translation[:, 0] + ego_translation[:, 1] * ego_translation[:, 1])
    keep: NDArray[np.bool_] = (ego_dist < ranges[label]) & (num_pts != 0)

    cycle_ids = np.array([CLASS_INDEX[c.value] for c in BIKE_RACK_CLASSES])
    candidates = np.flatnonzero(keep & np.isin(label, cycle_ids))
    if candidates.size and racks.sample_index.size:
        # All (box, rack) pairs of the same sample.
        rack_order = np.argsort(racks.sample_index, kind="stable")
        rack_samples = racks.sample_index[rack_order]
        first = np.searchsorted(rack_samples, sample_index[candidates], side="left")
        last = np.searchsorted(rack_samples, sample_index[candidates], side="right")
        per_box = last - first
        box_of_pair = np.repeat(candidates, per_box)
        rack_of_pair = rack_order[np.repeat(first, per_box) + _ragged_arange(per_box)]
        inside = centres_in_boxes(
            centre[box_of_pair], racks.translation[rack_of_pair], racks.size[rack_of_pair], racks.rotation[rack_of_pair]
        )
        keep[box_of_pair[inside]] = False
    return keep


def _ragged_arange(counts: np.ndarray) -> np.ndarray:
    """``concatenate([arange(c) for c in counts])`` without the loop."""
    ends = np.cumsum(counts)
    within: np.ndarray = np.arange(ends[-1] if ends.size else 0) - np.repeat(ends - counts, counts)
    return within


def ranking_order(score: np.ndarray) -> np.ndarray:
    """Processing order of predictions: descending score, later boxes first among equal scores.

    This is the devkit's reversed ascending sort of ``(score, index)`` pairs.

    Examples
    --------
    >>> ranking_order(np.array([0.5, 0.9, 0.5, 0.1])).tolist()
    [1, 2, 0, 3]
    """
    return np.argsort(score, kind="stable")[::-1]


def greedy_match(
    pred_sample: np.ndarray,
    pred_xy: np.ndarray,
    gt_sample: np.ndarray,
    gt_xy: np.ndarray,
    dist_ths: Sequence[float],
) -> np.ndarray:
    """Greedy nearest-centre matching of ranked predictions to ground truth, for many thresholds.

    Samples are independent, so round ``k`` lets the k-th prediction of every sample pick its
    nearest free ground-truth box at once, for every threshold.

    Parameters
    ----------
    pred_sample
        (P,) sample of each prediction, predictions in processing order (see :func:`ranking_order`).
    pred_xy
        (P, 2) prediction centres (x, y), metres.
    gt_sample
        (G,) sample of each ground-truth box; within a sample, list order breaks distance ties.
    gt_xy
        (G, 2) ground-truth centres, metres.
    dist_ths
        (T,) thresholds, metres: a prediction matches if its nearest free box is strictly closer.

    Returns
    -------
    (T, P) int64 index of the matched ground-truth box, -1 for a false positive.

    Examples
    --------
    >>> greedy_match(np.array([0, 0]), np.array([[0.0, 0.0], [0.2, 0.0]]),
    ...              np.array([0]), np.array([[0.3, 0.0]]), [0.25, 1.0]).tolist()
    [[-1, 0], [0, -1]]
    """
    thresholds = np.asarray(dist_ths, dtype=float)
    num_preds = pred_sample.shape[0]
    match = np.full((thresholds.size, num_preds), -1, np.int64)
    if num_preds == 0 or gt_sample.size == 0:
        return match
    num_samples = int(max(pred_sample.max(), gt_sample.max())) + 1

    # Ground truth as a (rows, slots) table: one row per sample that has any, in list order.
    gt_order = np.argsort(gt_sample, kind="stable")
    gt_counts = np.bincount(gt_sample, minlength=num_samples)
    row_of_sample = np.full(num_samples, -1, np.int64)
    samples_with_gt = np.flatnonzero(gt_counts)
    row_of_sample[samples_with_gt] = np.arange(samples_with_gt.size)
    slot = _ragged_arange(gt_counts[samples_with_gt])
    gt_rows = row_of_sample[gt_sample[gt_order]]
    table_xy = np.full((samples_with_gt.size, int(gt_counts.max()), 2), np.inf)
    table_xy[gt_rows, slot] = gt_xy[gt_order]
    table_index = np.full(table_xy.shape[:2], -1, np.int64)
    table_index[gt_rows, slot] = gt_order

    # Rank of each prediction within its sample; samples without ground truth only hold FPs.
    pred_rows = row_of_sample[pred_sample]
    candidates = np.flatnonzero(pred_rows >= 0)
    if candidates.size == 0:
        return match
    by_sample = candidates[np.argsort(pred_sample[candidates], kind="stable")]
    rank = _ragged_arange(np.bincount(pred_sample[by_sample], minlength=num_samples))
    by_rank = by_sample[np.argsort(rank, kind="stable")]
    bounds = np.searchsorted(np.sort(rank), np.arange(int(rank.max()) + 2))

    taken = np.zeros((thresholds.size,) + table_index.shape, bool)
    for k in range(bounds.size - 1):
        preds = by_rank[bounds[k] : bounds[k + 1]]
        rows = pred_rows[preds]
        delta = pred_xy[preds, None, :] - table_xy[rows]
        dist = np.sqrt(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1])
        free_dist = np.where(taken[:, rows], np.inf, dist)  # (T, A, slots)
        nearest = free_dist.argmin(axis=-1)  # first of equal distances, as the devkit's strict <
        nearest_dist = np.take_along_axis(free_dist, nearest[..., None], axis=-1)[..., 0]
        t_hit, a_hit = np.nonzero(nearest_dist < thresholds[:, None])
        slot_hit = nearest[t_hit, a_hit]
        taken[t_hit, rows[a_hit], slot_hit] = True
        match[t_hit, preds[a_hit]] = table_index[rows[a_hit], slot_hit]
    return match


def cummean(x: np.ndarray) -> np.ndarray:
    """Running mean that skips NaN (0 before the first number); all NaN gives ones.

    Examples
    --------
    >>> cummean(np.array([np.nan, 1.0, np.nan, 3.0])).tolist()
    [0.0, 1.0, 1.0, 2.0]
    >>> cummean(np.array([np.nan, np.nan])).tolist()
    [1.0, 1.0]
    """
    valid = ~np.isnan(x)
    if not valid.any():
        return np.ones(x.shape[0])
    sums = np.cumsum(np.where(valid, x, 0.0))
    counts = np.cumsum(valid)
    means: np.ndarray = np.divide(sums, counts, out=np.zeros_like(sums), where=counts != 0)
    return means


@dataclass(frozen=True, slots=True, eq=False)
class MetricCurves:
    """The devkit's ``DetectionMetricData``: 101-point curves of one class at one threshold.

    All arrays are (101,) over the recall axis 0, 0.01, ..., 1: ``precision`` and ``confidence``
    (score), and the running-mean TP errors resampled on ``confidence`` (``trans_err`` in m,
    ``vel_err`` in m/s, ``scale_err`` 1 - IoU, ``orient_err`` rad, ``attr_err`` 1 - accuracy).
    """

    recall: np.ndarray
    precision: np.ndarray
    confidence: np.ndarray
    trans_err: np.ndarray
    vel_err: np.ndarray
    scale_err: np.ndarray
    orient_err: np.ndarray
    attr_err: np.ndarray

    @classmethod
    def no_predictions(cls) -> MetricCurves:
        """Curves of a class without ground truth or without any match: precision 0, errors 1."""
        zeros, ones = np.zeros(NUM_CURVE_POINTS), np.ones(NUM_CURVE_POINTS)
        return cls(np.linspace(0, 1, NUM_CURVE_POINTS), zeros, zeros, ones, ones, ones, ones, ones)

    @property
    def max_recall_ind(self) -> int:
        """Index of the highest recall reached: the last point with a non-zero confidence (0 if none)."""
        nonzero = np.flatnonzero(self.confidence)
        return int(nonzero[-1]) if nonzero.size else 0

    def error(self, metric: TpMetric) -> np.ndarray:
        """The (101,) curve of one TP error."""
        curve: np.ndarray = getattr(self, metric.value)
        return curve

    def serialize(self) -> dict[str, list[float]]:
        """The devkit's ``DetectionMetricData.serialize()`` layout."""
        names = ("recall", "precision", "confidence", "trans_err", "vel_err", "scale_err", "orient_err", "attr_err")
        return {name: getattr(self, name).tolist() for name in names}


def _curves(is_tp: np.ndarray, score: np.ndarray, num_gt: int, errors: Mapping[TpMetric, np.ndarray]) -> MetricCurves:
    """101-point curves from ranked predictions (``is_tp``, ``score``: (P,)) and per-match errors (M,)."""
    tp = np.cumsum(is_tp, dtype=np.int64).astype(float)
    fp = np.cumsum(~is_tp, dtype=np.int64).astype(float)
    recall = tp / float(num_gt)
    recall_axis = np.linspace(0, 1, NUM_CURVE_POINTS)
    precision = np.interp(recall_axis, recall, tp / (fp + tp), right=0)
    confidence = np.interp(recall_axis, recall, score, right=0)
    match_score = score[is_tp][::-1]
    resampled = {
        metric: np.interp(confidence[::-1], match_score, cummean(err)[::-1])[::-1] for metric, err in errors.items()
    }
    return MetricCurves(
        recall=recall_axis,
        precision=precision,
        confidence=confidence,
        trans_err=resampled[TpMetric.TRANS_ERR],
        vel_err=resampled[TpMetric.VEL_ERR],
        scale_err=resampled[TpMetric.SCALE_ERR],
        orient_err=resampled[TpMetric.ORIENT_ERR],
        attr_err=resampled[TpMetric.ATTR_ERR],
    )


def average_precision(precision: np.ndarray, min_recall: float, min_precision: float) -> float:
    """The devkit's ``calc_ap``: mean precision above ``min_recall``, less the floor, rescaled.

    Parameters
    ----------
    precision
        (101,) interpolated precision.

    Examples
    --------
    >>> round(average_precision(np.ones(101), 0.1, 0.1), 12)
    1.0
    """
    prec = precision[round(100 * min_recall) + 1 :] - min_precision
    prec = np.where(prec < 0, 0.0, prec)
    return float(np.mean(prec)) / (1.0 - min_precision)


def tp_error(curves: MetricCurves, metric: TpMetric, min_recall: float) -> float:
    """The devkit's ``calc_tp``: the error curve's mean from ``min_recall`` to the highest recall.

    Returns 1.0 when the highest recall reached does not pass ``min_recall``.

    Examples
    --------
    >>> tp_error(MetricCurves.no_predictions(), TpMetric.TRANS_ERR, 0.1)
    1.0
    """
    first = round(100 * min_recall) + 1
    last = curves.max_recall_ind
    if last < first:
        return 1.0
    return float(np.mean(curves.error(metric)[first : last + 1]))


def accumulate_class(
    class_name: DetectionClass,
    gt_sample: np.ndarray,
    gt: DetectionBoxes,
    pred_sample: np.ndarray,
    pred: DetectionBoxes,
    dist_ths: Sequence[float],
) -> tuple[dict[float, MetricCurves], np.ndarray]:
    """The devkit's ``accumulate`` for one class at every threshold.

    Parameters
    ----------
    class_name
        The class; ``gt`` and ``pred`` hold only boxes of it, after filtering.
    gt_sample, pred_sample
        (G,), (P,) sample of each box in a sample numbering shared by both.
    gt, pred
        The boxes; predictions in file order (ties in score are broken by it).
    dist_ths
        (T,) matching thresholds, metres.

    Returns
    -------
    The curves per threshold, and a (T, P) bool array of which predictions are true positives.
    """
    thresholds = tuple(float(t) for t in dist_ths)
    is_tp_by_th = np.zeros((len(thresholds), len(pred)), bool)
    if len(gt) == 0:
        return {t: MetricCurves.no_predictions() for t in thresholds}, is_tp_by_th

    order = ranking_order(pred.score)
    match = greedy_match(pred_sample[order], pred.translation[order, :2], gt_sample, gt.translation[:, :2], thresholds)
    ranked_score = pred.score[order]
    period = np.pi if class_name is DetectionClass.BARRIER else 2 * np.pi
    gt_yaw = yaw_from_quaternion(gt.rotation)
    pred_yaw = yaw_from_quaternion(pred.rotation)

    curves: dict[float, MetricCurves] = {}
    for t_index, threshold in enumerate(thresholds):
        is_tp = match[t_index] >= 0
        is_tp_by_th[t_index, order] = is_tp
        if not is_tp.any():
            curves[threshold] = MetricCurves.no_predictions()
            continue
        p = order[is_tp]
        g = match[t_index, is_tp]
        bad_size = ((gt.size[g] <= 0) | (pred.size[p] <= 0)).any(axis=1)
        if bad_size.any():
            # The devkit's scale_iou asserts this on every matched pair.
            raise InputError(
                None, "size", "positive sizes on matched boxes", record=pred.sample_tokens[pred_sample[p[bad_size][0]]]
            )
        delta_xy = pred.translation[p, :2] - gt.translation[g, :2]
        delta_v = pred.velocity[p] - gt.velocity[g]
        gt_attr = gt.attribute[g]
        errors = {
            TpMetric.TRANS_ERR: np.sqrt(delta_xy[:, 0] * delta_xy[:, 0] + delta_xy[:, 1] * delta_xy[:, 1]),
            TpMetric.VEL_ERR: np.sqrt(delta_v[:, 0] * delta_v[:, 0] + delta_v[:, 1] * delta_v[:, 1]),
            TpMetric.SCALE_ERR: 1 - scale_iou(gt.size[g], pred.size[p]),
            TpMetric.ORIENT_ERR: np.abs(angle_diff(gt_yaw[g], pred_yaw[p], period)),
            TpMetric.ATTR_ERR: np.where(gt_attr < 0, np.nan, 1 - (gt_attr == pred.attribute[p]).astype(float)),
        }
        curves[threshold] = _curves(is_tp, ranked_score, len(gt), errors)
    return curves, is_tp_by_th
