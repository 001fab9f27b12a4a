"""Argoverse 2 3-D detection metrics (AP, ATE, ASE, AOE, CDS), exactly as av2-api computes them.

This reimplements ``av2.evaluation.detection.eval.evaluate`` (``accumulate``, ``assign``,
``summarize_metrics``) with vectorised numpy over all sweeps at once, instead of one process-pool
task per (log, sweep, category).

Rules reproduced (av2-api 0.3.x, ``DetectionCfg`` defaults)
------------------------------------------------------------
* Only the 26 :class:`AV2Category` competition categories are scored; boxes of other categories
  never interact with them (every rule below works per (log, sweep, category) group).
* Detections of a group are ranked by descending score. Ties inside a group follow the order
  av2's ``np.argsort(-scores)`` gives them under numpy 1.26 (av2-api 0.3.x's numpy); everywhere
  else ties keep the input order after a stable sort by (log_id, timestamp_ns, category). That
  default sort is not stable and its order of equal keys depends on the CPU. numpy 2.x orders
  ties otherwise (without AVX-512 its AVX2 sort: AP off in the 3rd decimal; with AVX-512 in
  groups of more than 64: ATE/ASE/AOE off in the 6th; measured on an AMD EPYC), so both of
  numpy 1.26's paths are reproduced exactly, for groups of any size: without AVX-512 its scalar
  introsort (:func:`numpy_introsort_argsort`), with it (numpy's ``AVX512_SKX`` feature group,
  outside Windows) the x86-simd-sort argsort it vendors
  (:func:`~cmmi_bench.metrics.x86_simd_argsort.numpy126_avx512_argsort`).
* A box is evaluated when its centre's 3-D norm in the ego frame is strictly below
  ``max_range_m``; detections also only while at most ``max_dts_per_category`` in-range
  detections of the group rank at or above them; ground truth also needs
  ``num_interior_pts > 0`` (truncated to an integer first).
* ROI filter (av2's default, when :func:`evaluate` gets ``rois``; ``eval_only_roi_instances=False``
  without): a box is only evaluated if one of its 8 corners, moved to the city frame with the
  sweep's ego pose, falls in the log's :class:`RegionOfInterest`, the drivable area rasterised at
  0.1 m exactly as av2 does it with Pillow (:func:`fill_polygon_like_pillow`) and dilated by
  5 m. The detection cap above counts in-range detections whether or not they are in the ROI.
* Each evaluated detection picks its nearest evaluated ground-truth box of the group by 3-D
  centre distance (the first on equal distances). Each ground-truth box keeps only the
  highest-ranked detection that picked it; the others are false positives, with no fallback to
  another box. A kept pair is a true positive at threshold ``t`` when the distance is below ``t``.
* AP per threshold: detections of the category over all sweeps, stably sorted by descending
  score; precision ``tp / (tp + fp + eps)``, recall ``tp / num_gts``, the VOC envelope (running
  maximum from the right), ``np.interp`` on 101 recall points with 0 beyond the last recall,
  mean. No min-recall or min-precision clipping.
* ATE (3-D centre error, m), ASE (1 - IoU of the aligned sizes) and AOE (absolute yaw error
  wrapped to [0, pi], rad) are means over the true positives at ``tp_threshold_m`` (2 m);
  without any they are 2 m, 1 and pi. CDS = mAP x mean(1 - ATE / 2, 1 - ASE, 1 - AOE / pi).
  A category without evaluated ground truth gets AP 0, CDS 0 and those defaults.
* The average row is the plain mean over the 26 categories (unrounded), then every number is
  rounded to 3 decimals, as av2 prints them.

Input tables
------------
Polars DataFrames (read from feather or parquet by :func:`read_boxes`) in av2's layout, boxes in
the ego frame of their sweep: ``log_id`` (str), ``timestamp_ns`` (int), ``category`` (str),
``tx_m, ty_m, tz_m`` (centre, m), ``length_m, width_m, height_m`` (m), ``qw, qx, qy, qz`` (ego
from box rotation), and ``score`` for detections or ``num_interior_pts`` for ground truth.

Examples
--------
>>> import polars as pl
>>> box = dict(log_id="log", timestamp_ns=0, category="REGULAR_VEHICLE", tx_m=10.0, ty_m=0.0,
...            tz_m=0.5, length_m=4.5, width_m=2.0, height_m=1.6, qw=1.0, qx=0.0, qy=0.0, qz=0.0)
>>> gts = pl.DataFrame([box | {"num_interior_pts": 50}])
>>> dts = pl.DataFrame([box | {"tx_m": 10.3, "score": 0.9}])
>>> result = evaluate(dts, gts)
>>> result.table()["REGULAR_VEHICLE"]
{'AP': 1.0, 'ATE': 0.3, 'ASE': 0.0, 'AOE': 0.0, 'CDS': 0.95}
>>> result.table()["AVERAGE_METRICS"]["AP"]
0.038
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from os import PathLike
from pathlib import Path

import numpy as np
import polars as pl
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_to_matrix
from cmmi_bench.metrics.x86_simd_argsort import numpy126_avx512_argsort

#: The decimals av2 rounds its summary table to.
NUM_DECIMALS = 3
#: The name of av2's average row.
AVERAGE_ROW = "AVERAGE_METRICS"

SWEEP_COLUMNS = ("log_id", "timestamp_ns")
BOX_COLUMNS = ("tx_m", "ty_m", "tz_m", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz")
DTS_COLUMNS = (*SWEEP_COLUMNS, "category", *BOX_COLUMNS, "score")
GTS_COLUMNS = (*SWEEP_COLUMNS, "category", *BOX_COLUMNS, "num_interior_pts")


class AV2Category(str, Enum):
    """The 26 categories of the Argoverse 2 sensor-dataset detection competition."""

    ARTICULATED_BUS = "ARTICULATED_BUS"
    BICYCLE = "BICYCLE"
    BICYCLIST = "BICYCLIST"
    BOLLARD = "BOLLARD"
    BOX_TRUCK = "BOX_TRUCK"
    BUS = "BUS"
    CONSTRUCTION_BARREL = "CONSTRUCTION_BARREL"
    CONSTRUCTION_CONE = "CONSTRUCTION_CONE"
    DOG = "DOG"
    LARGE_VEHICLE = "LARGE_VEHICLE"
    MESSAGE_BOARD_TRAILER = "MESSAGE_BOARD_TRAILER"
    MOBILE_PEDESTRIAN_CROSSING_SIGN = "MOBILE_PEDESTRIAN_CROSSING_SIGN"
    MOTORCYCLE = "MOTORCYCLE"
    MOTORCYCLIST = "MOTORCYCLIST"
    PEDESTRIAN = "PEDESTRIAN"
    REGULAR_VEHICLE = "REGULAR_VEHICLE"
    SCHOOL_BUS = "SCHOOL_BUS"
    SIGN = "SIGN"
    STOP_SIGN = "STOP_SIGN"
    STROLLER = "STROLLER"
    TRUCK = "TRUCK"
    TRUCK_CAB = "TRUCK_CAB"
    VEHICULAR_TRAILER = "VEHICULAR_TRAILER"
    WHEELCHAIR = "WHEELCHAIR"
    WHEELED_DEVICE = "WHEELED_DEVICE"
    WHEELED_RIDER = "WHEELED_RIDER"


class AV2Metric(str, Enum):
    """The columns of av2's summary table, in its order."""

    AP = "AP"
    ATE = "ATE"
    ASE = "ASE"
    AOE = "AOE"
    CDS = "CDS"


@dataclass(frozen=True, slots=True)
class AV2DetectionConfig:
    """av2's ``DetectionCfg`` defaults (the ROI filter is :func:`evaluate`'s ``rois``).

    Attributes
    ----------
    affinity_thresholds_m
        Centre-distance thresholds (m) of a true positive; mAP averages over them.
    tp_threshold_m
        The threshold whose true positives give ATE/ASE/AOE; must be the middle entry of
        ``affinity_thresholds_m`` (av2 computes the errors at this one and averages them at the
        middle one).
    max_range_m
        Boxes with a centre 3-D norm (ego frame) at or beyond this are not evaluated.
    max_dts_per_category
        In-range detections kept per (sweep, category), best scores first.
    num_recall_samples
        Recall points of the interpolated precision curve.
    categories
        The categories scored, in the table's order.

    Examples
    --------
    >>> AV2DetectionConfig().affinity_thresholds_m
    (0.5, 1.0, 2.0, 4.0)
    """

    affinity_thresholds_m: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
    tp_threshold_m: float = 2.0
    max_range_m: float = 150.0
    max_dts_per_category: int = 100
    num_recall_samples: int = 101
    categories: tuple[AV2Category, ...] = tuple(AV2Category)

    def __post_init__(self) -> None:
        if self.affinity_thresholds_m[len(self.affinity_thresholds_m) // 2] != self.tp_threshold_m:
            raise ValueError("tp_threshold_m must be the middle entry of affinity_thresholds_m")

    @property
    def tp_error_defaults(self) -> np.ndarray:
        """ATE (m), ASE, AOE (rad) of a category without true positives; also the normalisers."""
        return np.array([self.tp_threshold_m, 1.0, np.pi])


@dataclass(frozen=True, slots=True)
class AV2DetectionResult:
    """Unrounded per-category metrics plus per-sweep counts.

    Attributes
    ----------
    config
        The configuration evaluated with.
    ap
        (C, T) AP per category and affinity threshold, fractions.
    tp_errors
        (C, 3) ATE (m), ASE, AOE (rad) per category.
    cds
        (C,) CDS per category.
    num_gts, num_dts
        (C,) evaluated ground-truth boxes and detections per category.
    per_sweep
        One row per (log_id, timestamp_ns): evaluated boxes and true positives per threshold.
    """

    config: AV2DetectionConfig
    ap: np.ndarray
    tp_errors: np.ndarray
    cds: np.ndarray
    num_gts: np.ndarray
    num_dts: np.ndarray
    per_sweep: pl.DataFrame

    def unrounded_table(self) -> np.ndarray:
        """(C + 1, 5) AP, ATE, ASE, AOE, CDS per category, then their mean (av2's last row)."""
        rows = np.column_stack([self.ap.mean(axis=1), self.tp_errors, self.cds])
        return np.vstack([rows, rows.mean(axis=0)])

    def table(self) -> dict[str, dict[str, float]]:
        """av2's summary table, rounded as av2 rounds it: ``{category | AVERAGE_METRICS: {AP: ...}}``."""
        names = [c.value for c in self.config.categories] + [AVERAGE_ROW]
        rounded = np.round(self.unrounded_table(), NUM_DECIMALS)
        return {
            name: {m.value: float(v) for m, v in zip(AV2Metric, row, strict=True)}
            for name, row in zip(names, rounded, strict=True)
        }

    def summary(self) -> dict[str, float]:
        """``map``, ``cds`` in percent (as papers print them) and ``mate`` (m), ``mase``, ``maoe`` (rad)."""
        mean = self.table()[AVERAGE_ROW]
        return {
            "map": round(100 * mean["AP"], 1),
            "cds": round(100 * mean["CDS"], 1),
            "mate": mean["ATE"],
            "mase": mean["ASE"],
            "maoe": mean["AOE"],
        }

    def per_class(self) -> dict[str, dict[str, float | int]]:
        """Per category: ``ap`` and ``cds`` in percent, ``ate``, ``ase``, ``aoe``, and box counts."""
        table = self.table()
        out: dict[str, dict[str, float | int]] = {}
        for i, category in enumerate(self.config.categories):
            row = table[category.value]
            out[category.value.lower()] = {
                "ap": round(100 * row["AP"], 1),
                "ate": row["ATE"],
                "ase": row["ASE"],
                "aoe": row["AOE"],
                "cds": round(100 * row["CDS"], 1),
                "num_gts": int(self.num_gts[i]),
                "num_dts": int(self.num_dts[i]),
            }
        return out


def read_boxes(path: str | PathLike[str], *, detections: bool) -> pl.DataFrame:
    """Read an av2 box table (feather/Arrow IPC or parquet) and check its columns.

    Parameters
    ----------
    path
        ``*.feather``, ``*.arrow``, ``*.ipc`` or ``*.parquet``.
    detections
        ``True`` for detections (needs ``score``), ``False`` for ground truth (needs
        ``num_interior_pts``).

    Examples
    --------
    >>> read_boxes("missing.feather", detections=True)  # doctest: +IGNORE_EXCEPTION_DETAIL
    Traceback (most recent call last):
    cmmi_bench.core.errors.InputError: missing.feather: expected an existing feather or parquet file
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, None, "an existing feather or parquet file")
    try:
        table = pl.read_parquet(path) if path.suffix == ".parquet" else pl.read_ipc(path)
    except (pl.exceptions.PolarsError, OSError) as exc:  # truncated or corrupted file
        raise InputError(path, None, "a readable feather or parquet file", got=str(exc)[:200]) from None
    required = DTS_COLUMNS if detections else GTS_COLUMNS
    missing = [c for c in required if c not in table.columns]
    if missing:
        raise InputError(path, missing[0], f"av2 box columns {', '.join(required)}", got=f"columns {table.columns}")
    numeric = (*BOX_COLUMNS, "score" if detections else "num_interior_pts")
    for column in required:
        dtype = table.schema[column]
        kind_ok = (
            dtype == pl.String
            if column in ("log_id", "category")
            else dtype.is_integer()
            if column == "timestamp_ns"
            else dtype.is_numeric()
        )
        if not kind_ok:
            raise InputError(
                path, column, "a string" if column in ("log_id", "category") else "numbers", got=str(dtype)
            )
        nulls = table[column].is_null()
        if nulls.any():
            first = nulls.arg_max()
            assert first is not None  # None only for an empty (or all-null) mask, and this one has a True
            raise InputError(path, column, "a value in every row", record=first, got="null")
    for column in numeric:  # NaN/inf would silently drop a box from matching: refuse it
        finite = table[column].cast(pl.Float64).is_finite()
        if not finite.all():
            first = (~finite).arg_max()
            assert first is not None  # None only for an empty (or all-null) mask, and this one has a True
            row = int(first)
            raise InputError(path, column, "finite numbers", record=row, got=str(table[column][row]))
    return table


def yaw_from_quaternion(wxyz: np.ndarray) -> np.ndarray:
    """Heading (rad, about +z) of (..., 4) scalar-first quaternions, as av2's ``mat_to_xyz(...)[..., 2]``.

    The quaternion is normalised first; the yaw is the z angle of the extrinsic x-y-z Euler
    decomposition of its rotation matrix, ``atan2(R[1, 0], R[0, 0])``.

    Examples
    --------
    >>> float(yaw_from_quaternion(np.array([np.cos(0.3), 0.0, 0.0, np.sin(0.3)])).round(12))
    0.6
    """
    q = wxyz / np.linalg.norm(wxyz, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    yaw: np.ndarray = np.arctan2(2.0 * (x * y + w * z), 1.0 - 2.0 * (y * y + z * z))
    return yaw


def wrap_angles(angles: np.ndarray, period: float = np.pi) -> np.ndarray:
    """av2's ``wrap_angles``: ``|a|`` when below ``period``, else ``period - (|a| mod period)``.

    Examples
    --------
    >>> wrap_angles(np.array([-0.5, 4.0])).round(6).tolist()
    [0.5, 2.283185]
    """
    magnitude = np.abs(angles)
    quotient, remainder = np.divmod(magnitude, period)
    wrapped: np.ndarray = np.where(quotient != 0, period - remainder, magnitude)
    return wrapped


def average_precision(is_tp: np.ndarray, num_gts: int, num_recall_samples: int = 101) -> float:
    """av2's AP of score-ranked detections: VOC envelope, ``np.interp`` at evenly spaced recalls.

    Parameters
    ----------
    is_tp
        (N,) bool, the detections of one category in descending score order.
    num_gts
        Evaluated ground-truth boxes of the category (> 0).

    Examples
    --------
    >>> round(average_precision(np.array([True, False, True]), 4), 6)
    0.419142
    """
    cum_tp = np.cumsum(is_tp)
    cum_fp = np.cumsum(~is_tp)
    precision = cum_tp / (cum_tp + cum_fp + np.finfo(float).eps)
    recall = cum_tp / (cum_tp + (num_gts - cum_tp))
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    sampled = np.interp(np.linspace(0, 1, num_recall_samples, endpoint=True), recall, envelope, right=0)
    return float(np.mean(sampled))


def _sorted_by_sweep_and_category(table: pl.DataFrame, categories: list[str], columns: tuple[str, ...]) -> pl.DataFrame:
    """The scored boxes in av2's processing order: a stable sort by (log_id, timestamp_ns, category)."""
    return (
        table.select(columns)
        .filter(pl.col("category").is_in(categories))
        .with_columns(
            pl.col("log_id").cast(pl.String), pl.col("timestamp_ns").cast(pl.Int64), pl.col("category").cast(pl.String)
        )
        .sort(["log_id", "timestamp_ns", "category"], maintain_order=True)
    )


def _group_bounds(group: np.ndarray, num_groups: int) -> tuple[np.ndarray, np.ndarray]:
    """(start, count) of each group id in a non-decreasing array of group ids."""
    count = np.bincount(group, minlength=num_groups)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    return start, count


#: numpy's ``SMALL_QUICKSORT``: partitions this short or shorter are insertion-sorted.
_SMALL_QUICKSORT = 15
#: Whether numpy 1.26's float64 argsort takes its x86-simd-sort path here: its dispatch needs the
#: ``AVX512_SKX`` feature group, 64-bit indices, and a build by neither MSVC nor Cygwin (Windows
#: wheels sort without it).
_NUMPY126_ARGSORT_IS_SIMD = (
    bool((getattr(np, "_core", None) or np.core)._multiarray_umath.__cpu_features__.get("AVX512_SKX"))
    and np.dtype(np.intp).itemsize == 8
    and sys.platform not in ("win32", "cygwin")
)


def numpy_introsort_argsort(keys: np.ndarray) -> np.ndarray:
    """The order numpy's scalar ``np.argsort(keys)`` (kind ``quicksort``) gives, as indices (N,).

    numpy's introsort (``aquicksort_`` in ``npysort/quicksort.cpp``): median-of-3 quicksort
    that stops on equal keys, insertion sort for partitions of at most 15, heapsort below a depth
    of ``2 floor(log2 N)``. numpy 1.26 runs it on CPUs without AVX-512; its order of equal keys
    is what av2 ranks tied detections by there. Pure Python: used only on groups with ties.

    Examples
    --------
    >>> numpy_introsort_argsort(np.array([0.5, -1.0, 0.5, 0.25])).tolist()
    [1, 3, 0, 2]
    """
    v = np.asarray(keys, dtype=np.float64).tolist()
    n = len(v)
    order = list(range(n))
    stack: list[tuple[int, int, int]] = []
    lo, hi, depth = 0, n - 1, 2 * (max(n, 1).bit_length() - 1)
    while True:
        if depth < 0:
            _numpy_heapsort(v, order, lo, hi - lo + 1)
        else:
            while hi - lo > _SMALL_QUICKSORT:
                mid = lo + ((hi - lo) >> 1)
                if v[order[mid]] < v[order[lo]]:
                    order[mid], order[lo] = order[lo], order[mid]
                if v[order[hi]] < v[order[mid]]:
                    order[hi], order[mid] = order[mid], order[hi]
                if v[order[mid]] < v[order[lo]]:
                    order[mid], order[lo] = order[lo], order[mid]
                pivot = v[order[mid]]
                i, j = lo, hi - 1
                order[mid], order[j] = order[j], order[mid]
                while True:
                    i += 1
                    while v[order[i]] < pivot:
                        i += 1
                    j -= 1
                    while pivot < v[order[j]]:
                        j -= 1
                    if i >= j:
                        break
                    order[i], order[j] = order[j], order[i]
                order[i], order[hi - 1] = order[hi - 1], order[i]
                depth -= 1
                if i - lo < hi - i:  # the larger part waits on the stack
                    stack.append((i + 1, hi, depth))
                    hi = i - 1
                else:
                    stack.append((lo, i - 1, depth))
                    lo = i + 1
            for i in range(lo + 1, hi + 1):
                moving, key, j = order[i], v[order[i]], i
                while j > lo and key < v[order[j - 1]]:
                    order[j] = order[j - 1]
                    j -= 1
                order[j] = moving
        if not stack:
            return np.array(order, dtype=np.int64)
        lo, hi, depth = stack.pop()


def _numpy_heapsort(v: list[float], order: list[int], start: int, n: int) -> None:
    """numpy's ``aheapsort_`` of ``order[start : start + n]`` by ``v``, in place (1-based heap as numpy's)."""
    a = start - 1

    def sift(i: int, size: int, moving: int) -> None:
        j = 2 * i
        while j <= size:
            if j < size and v[order[a + j]] < v[order[a + j + 1]]:
                j += 1
            if not v[moving] < v[order[a + j]]:
                break
            order[a + i] = order[a + j]
            i, j = j, 2 * j
        order[a + i] = moving

    for first in range(n >> 1, 0, -1):
        sift(first, n, order[a + first])
    while n > 1:
        moving = order[a + n]
        order[a + n] = order[a + 1]
        n -= 1
        sift(1, n, moving)


def _reference_tie_order(keys: np.ndarray) -> np.ndarray:
    """``np.argsort(keys)`` as av2's numpy 1.26 computes it on this CPU (see the module notes)."""
    if _NUMPY126_ARGSORT_IS_SIMD:
        return numpy126_avx512_argsort(keys)
    return numpy_introsort_argsort(keys)


def _score_rank_order(group: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Indices ordering boxes by group, then as ``np.argsort(-score)`` orders each group.

    A stable sort is exact for groups without tied scores; groups with ties are re-sorted one
    by one in the (unstable) order av2's numpy gives them (:func:`_reference_tie_order`).
    """
    order = np.lexsort((-score, group))
    sorted_group, sorted_score = group[order], score[order]
    tied = (sorted_group[1:] == sorted_group[:-1]) & (sorted_score[1:] == sorted_score[:-1])
    if tied.any():
        start, count = _group_bounds(group, int(group.max()) + 1)
        for g in np.unique(sorted_group[1:][tied]):
            members = order[start[g] : start[g] + count[g]]
            members.sort()
            order[start[g] : start[g] + count[g]] = members[_reference_tie_order(-score[members])]
    return order


def evaluate(
    dts: pl.DataFrame,
    gts: pl.DataFrame,
    config: AV2DetectionConfig | None = None,
    rois: Mapping[str, LogRegionOfInterest] | None = None,
) -> AV2DetectionResult:
    """Score detections against ground truth with the av2 detection protocol.

    Parameters
    ----------
    dts, gts
        av2 box tables (see the module docstring); boxes in the ego frame of their sweep.
    config
        Defaults to :class:`AV2DetectionConfig` ().
    rois
        Per ``log_id``, its ROI raster and ego poses (:func:`load_rois`): only boxes with a vertex
        in the ROI are evaluated (av2's default). ``None`` switches the ROI filter off.

    Returns
    -------
    AV2DetectionResult
        Unrounded metrics; :meth:`AV2DetectionResult.table` rounds them as av2 does.
    """
    config = config or AV2DetectionConfig()
    categories = [c.value for c in config.categories]
    dts = _sorted_by_sweep_and_category(dts, categories, DTS_COLUMNS)
    gts = _sorted_by_sweep_and_category(gts, categories, GTS_COLUMNS)

    keys = ["log_id", "timestamp_ns", "category"]
    groups = pl.concat([dts.select(keys), gts.select(keys)]).unique().sort(keys).with_row_index("group")
    dts = dts.join(groups, on=keys, how="left", maintain_order="left")
    gts = gts.join(groups, on=keys, how="left", maintain_order="left")
    num_groups = groups.height
    category_of_group = (
        groups["category"].replace_strict(categories, list(range(len(categories))), return_dtype=pl.Int64).to_numpy()
    )

    dt_group = dts["group"].to_numpy().astype(np.int64)
    gt_group = gts["group"].to_numpy().astype(np.int64)
    dt_box = dts.select(BOX_COLUMNS).to_numpy().astype(float)
    gt_box = gts.select(BOX_COLUMNS).to_numpy().astype(float)
    dt_score = dts["score"].to_numpy().astype(float)

    # Evaluated masks. Detections: in range, and within the first `max_dts_per_category`
    # in-range detections of their group in score order.
    rank_order = _score_rank_order(dt_group, dt_score)
    in_range = np.linalg.norm(dt_box[:, :3], axis=1) < config.max_range_m
    ranked_in_range = in_range[rank_order].astype(np.int64)
    dt_start, _ = _group_bounds(dt_group, num_groups)
    running = np.cumsum(ranked_in_range)
    ranked_group = dt_group[rank_order]
    before_group = np.where(dt_start[ranked_group] > 0, running[np.maximum(dt_start[ranked_group] - 1, 0)], 0)
    within_cap = np.empty(len(dt_group), dtype=bool)
    within_cap[rank_order] = running - before_group <= config.max_dts_per_category
    dt_evaluated = in_range & within_cap
    num_interior = gts["num_interior_pts"].to_numpy().astype(float).astype(np.int64)
    gt_evaluated = (np.linalg.norm(gt_box[:, :3], axis=1) < config.max_range_m) & (num_interior > 0)
    if rois is not None:
        # The cap above counts in-range detections whether or not they are in the ROI, as av2's does.
        dt_evaluated &= cuboids_in_roi(dt_box, dts["log_id"].to_numpy(), dts["timestamp_ns"].to_numpy(), rois)
        gt_evaluated &= cuboids_in_roi(gt_box, gts["log_id"].to_numpy(), gts["timestamp_ns"].to_numpy(), rois)

    # Assignment: every evaluated detection picks its nearest evaluated ground-truth box of
    # its group; the best-ranked detection that picked a box keeps it.
    cand = rank_order[dt_evaluated[rank_order]]  # evaluated detections, by group then rank
    gt_index = np.flatnonzero(gt_evaluated)  # evaluated ground truth, by group, input order
    gt_start, gt_count = _group_bounds(gt_group[gt_index], num_groups)
    pairs_per_dt = gt_count[dt_group[cand]]
    pair_dt = np.repeat(np.arange(len(cand)), pairs_per_dt)
    first_pair = np.concatenate([[0], np.cumsum(pairs_per_dt)[:-1]])
    pair_gt = gt_index[np.repeat(gt_start[dt_group[cand]] - first_pair, pairs_per_dt) + np.arange(len(pair_dt))]
    delta = dt_box[cand[pair_dt], :3] - gt_box[pair_gt, :3]
    distance = np.sqrt(delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1] + delta[:, 2] * delta[:, 2])

    has_pairs = pairs_per_dt > 0
    nearest_distance = np.full(len(cand), np.inf)
    nearest_gt = np.full(len(cand), -1)
    if len(pair_dt):
        nearest_distance[has_pairs] = np.minimum.reduceat(distance, first_pair[has_pairs])
        is_nearest = distance == nearest_distance[pair_dt]
        dts_with_nearest, first_nearest = np.unique(pair_dt[is_nearest], return_index=True)
        nearest_gt[dts_with_nearest] = pair_gt[is_nearest][first_nearest]
    matched = np.zeros(len(cand), dtype=bool)
    picked = np.flatnonzero(has_pairs)
    _, first_pick = np.unique(nearest_gt[picked], return_index=True)
    matched[picked[first_pick]] = True

    thresholds = np.asarray(config.affinity_thresholds_m)
    is_tp = np.zeros((len(dt_group), len(thresholds)), dtype=bool)
    is_tp[cand] = matched[:, None] & (-nearest_distance[:, None] > -thresholds[None, :])

    # True-positive errors at the TP threshold.
    middle = len(thresholds) // 2
    tp_dt = np.flatnonzero(is_tp[:, middle])
    tp_gt = np.empty(len(dt_group), dtype=np.int64)
    tp_gt[cand[matched]] = nearest_gt[matched]
    tp_gt = tp_gt[tp_dt]
    ate = np.linalg.norm(dt_box[tp_dt, :3] - gt_box[tp_gt, :3], axis=1)
    dims_dt, dims_gt = dt_box[tp_dt, 3:6], gt_box[tp_gt, 3:6]
    ase = 1 - np.minimum(dims_dt, dims_gt).prod(axis=1) / np.maximum(dims_dt, dims_gt).prod(axis=1)
    aoe = wrap_angles(yaw_from_quaternion(dt_box[tp_dt, 6:10]) - yaw_from_quaternion(gt_box[tp_gt, 6:10]))
    tp_errors_per_dt = np.zeros((len(dt_group), 3))
    tp_errors_per_dt[tp_dt] = np.column_stack([ate, ase, aoe])

    # Summary per category, over all sweeps.
    num_categories = len(categories)
    dt_category = category_of_group[dt_group]
    gt_category = category_of_group[gt_group]
    num_gts = np.bincount(gt_category[gt_evaluated], minlength=num_categories)
    num_dts = np.bincount(dt_category[dt_evaluated], minlength=num_categories)
    ap = np.zeros((num_categories, len(thresholds)))
    tp_errors = np.tile(config.tp_error_defaults, (num_categories, 1))
    cds = np.zeros(num_categories)
    evaluated = np.flatnonzero(dt_evaluated)
    by_score = evaluated[np.lexsort((evaluated, -dt_score[evaluated], dt_category[evaluated]))]
    bounds = np.searchsorted(dt_category[by_score], np.arange(num_categories + 1))
    for c in range(num_categories):
        if num_gts[c] == 0:
            continue
        ranked = by_score[bounds[c] : bounds[c + 1]]
        if len(ranked):
            ap[c] = [
                average_precision(is_tp[ranked, t], int(num_gts[c]), config.num_recall_samples)
                for t in range(len(thresholds))
            ]
            true_positives = ranked[is_tp[ranked, middle]]
            if len(true_positives):
                tp_errors[c] = [np.mean(tp_errors_per_dt[true_positives, k]) for k in range(3)]
        cds[c] = ap[c].mean() * np.mean(1 - tp_errors[c] / config.tp_error_defaults)

    per_sweep = _per_sweep_counts(dts, gts, dt_evaluated, gt_evaluated, is_tp, thresholds)
    return AV2DetectionResult(config, ap, tp_errors, cds, num_gts, num_dts, per_sweep)


def _per_sweep_counts(
    dts: pl.DataFrame,
    gts: pl.DataFrame,
    dt_evaluated: np.ndarray,
    gt_evaluated: np.ndarray,
    is_tp: np.ndarray,
    thresholds: np.ndarray,
) -> pl.DataFrame:
    tp_columns = [f"tp_{t:g}m".replace(".", "_") for t in thresholds]
    dt_rows = dts.select(SWEEP_COLUMNS).with_columns(
        pl.Series("num_dts", dt_evaluated.astype(np.int64)),
        *(pl.Series(name, is_tp[:, i].astype(np.int64)) for i, name in enumerate(tp_columns)),
    )
    gt_rows = gts.select(SWEEP_COLUMNS).with_columns(pl.Series("num_gts", gt_evaluated.astype(np.int64)))
    dt_counts = dt_rows.group_by(SWEEP_COLUMNS).agg(pl.all().sum())
    gt_counts = gt_rows.group_by(SWEEP_COLUMNS).agg(pl.all().sum())
    return (
        gt_counts.join(dt_counts, on=list(SWEEP_COLUMNS), how="full", coalesce=True)
        .fill_null(0)
        .select(*SWEEP_COLUMNS, "num_gts", "num_dts", *tp_columns)
        .sort(list(SWEEP_COLUMNS))
    )


# --------------------------------------------------------------------------------------
# region of interest (av2's ROI filter)
# --------------------------------------------------------------------------------------

#: Cell size (m) of av2's online drivable-area raster.
ROI_RESOLUTION_M = 0.1
#: av2's ROI is the drivable area dilated by this (m).
ROI_DILATION_M = 5.0


@dataclass(frozen=True, slots=True)
class RegionOfInterest:
    """av2's ROI raster of one log: the drivable area at 0.1 m, dilated by 5 m (L2).

    As av2's, the raster only spans the drivable area's bounds plus 1 m, so the dilation stops
    at its edge, and points are located by truncating toward zero (a point up to 0.1 m before
    the raster's corner still reads cell 0).

    Attributes
    ----------
    mask
        (H, W) bool; ``mask[row, col]`` covers city ``x in [x_min + col / 10, ...)``, ``y in
        [y_min + row / 10, ...)``.
    origin_m
        City ``(x_min, y_min)`` (m) of the raster's corner: the floor of the drivable area's
        smallest vertex coordinates.

    Examples
    --------
    >>> square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0], [0.0, 0.0]])
    >>> roi = RegionOfInterest.from_drivable_areas([square])
    >>> roi.contains(np.array([[1.0, 1.0], [2.95, 1.0], [3.05, 1.0], [-0.05, 1.0], [-0.15, 1.0]])).tolist()
    [True, True, False, True, False]
    """

    mask: np.ndarray
    origin_m: tuple[float, float]

    @classmethod
    def from_drivable_areas(cls, polygons: Sequence[np.ndarray]) -> RegionOfInterest:
        """Rasterise (N, 2+) city-frame drivable-area polygons (m) as av2's ``RoiMapLayer`` does.

        The raster spans the floor/ceil of the vertices' bounds plus 1 m; vertices are scaled to
        cells and rounded; polygons are filled with :func:`fill_polygon_like_pillow` (av2 draws
        them with Pillow); the ROI keeps every cell within 5 m (50 cells, exact Euclidean
        distance transform) of a drivable cell.
        """
        x_min = float(np.floor(min(p[:, 0].min() for p in polygons)))
        y_min = float(np.floor(min(p[:, 1].min() for p in polygons)))
        x_max = float(np.ceil(max(p[:, 0].max() for p in polygons)))
        y_max = float(np.ceil(max(p[:, 1].max() for p in polygons)))
        scale = 1 / ROI_RESOLUTION_M
        height, width = int((y_max - y_min + 1) * scale), int((x_max - x_min + 1) * scale)
        drivable = np.zeros((height, width), dtype=np.uint8)
        for polygon in polygons:
            cells = np.round((polygon[:, :2] + np.array([-x_min, -y_min])) * scale).astype(np.int64)
            fill_polygon_like_pillow(drivable, cells)
        import cv2  # here, not at module level: only the ROI filter needs it, and it costs a scoring run's start-up

        distance = cv2.distanceTransform(1 - drivable, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        return cls(distance.astype(np.float32) <= np.float32(ROI_DILATION_M * scale), (x_min, y_min))

    @classmethod
    def from_map_json(cls, path: str | PathLike[str]) -> RegionOfInterest:
        """From an av2 vector map (``log_map_archive_*.json``): its ``drivable_areas``, each closed."""
        path = Path(path)
        try:
            areas = json.loads(path.read_text())["drivable_areas"].values()
        except (OSError, ValueError, KeyError, AttributeError) as exc:
            raise InputError(path, "drivable_areas", "an av2 vector map JSON", got=str(exc)) from None
        polygons = [np.array([[v["x"], v["y"]] for v in [*a["area_boundary"], a["area_boundary"][0]]]) for a in areas]
        if not polygons:
            raise InputError(path, "drivable_areas", "at least one drivable area")
        return cls.from_drivable_areas(polygons)

    def contains(self, xy_city: np.ndarray) -> np.ndarray:
        """(N,) bool: the (N, 2) city points (m) whose cell (truncated, as av2 indexes) is in the ROI."""
        cells = ((xy_city[:, :2] + np.array([-self.origin_m[0], -self.origin_m[1]])) / ROI_RESOLUTION_M).astype(
            np.int64
        )
        rows, cols = self.mask.shape
        inside = (cells[:, 1] >= 0) & (cells[:, 1] < rows) & (cells[:, 0] >= 0) & (cells[:, 0] < cols)
        out = np.zeros(len(cells), dtype=bool)
        out[inside] = self.mask[cells[inside, 1], cells[inside, 0]]
        return out


@dataclass(frozen=True, slots=True)
class LogRegionOfInterest:
    """One log's ROI and its ego poses in the city frame.

    Attributes
    ----------
    roi
        The log's :class:`RegionOfInterest`.
    timestamps_ns
        (T,) sorted pose timestamps.
    rotations, translations
        (T, 3, 3) and (T, 3) city-from-ego rotation and translation (m).
    """

    roi: RegionOfInterest
    timestamps_ns: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray

    @classmethod
    def from_log_dir(cls, log_dir: str | PathLike[str]) -> LogRegionOfInterest:
        """From an av2 sensor log folder: ``map/log_map_archive_*.json`` and ``city_SE3_egovehicle.feather``."""
        log_dir = Path(log_dir)
        maps = sorted((log_dir / "map").glob("log_map_archive_*.json"))
        if len(maps) != 1:
            raise InputError(log_dir / "map", None, "exactly one log_map_archive_*.json", got=f"{len(maps)}")
        poses_path = log_dir / "city_SE3_egovehicle.feather"
        if not poses_path.is_file():
            raise InputError(poses_path, None, "the log's city_SE3_egovehicle.feather")
        poses = pl.read_ipc(poses_path).sort("timestamp_ns")
        quaternions = poses.select("qw", "qx", "qy", "qz").to_numpy()
        quaternions = quaternions / np.linalg.norm(quaternions, axis=1, keepdims=True)
        return cls(
            RegionOfInterest.from_map_json(maps[0]),
            poses["timestamp_ns"].to_numpy(),
            quaternion_to_matrix(quaternions),
            poses.select("tx_m", "ty_m", "tz_m").to_numpy(),
        )


def load_rois(dataset_dir: str | PathLike[str], log_ids: Sequence[str]) -> dict[str, LogRegionOfInterest]:
    """The ROI of each log under an av2 split folder (``DATASET_DIR/<log_id>/``)."""
    return {log_id: LogRegionOfInterest.from_log_dir(Path(dataset_dir) / log_id) for log_id in log_ids}


def cuboids_in_roi(
    boxes: np.ndarray, log_ids: np.ndarray, timestamps_ns: np.ndarray, rois: Mapping[str, LogRegionOfInterest]
) -> np.ndarray:
    """(N,) bool: cuboids with any of their 8 vertices in their log's ROI (av2's ``compute_objects_in_roi_mask``).

    Parameters
    ----------
    boxes
        (N, 10) ``BOX_COLUMNS`` in the ego frame of each box's sweep.
    log_ids, timestamps_ns
        (N,) the sweep of each box; every sweep needs an exact pose timestamp.
    """
    out = np.zeros(len(boxes), dtype=bool)
    corners = np.array(
        [[1, 1, 1], [1, -1, 1], [1, -1, -1], [1, 1, -1], [-1, 1, 1], [-1, -1, 1], [-1, -1, -1], [-1, 1, -1]]
    )
    for log_id in np.unique(log_ids):
        if log_id not in rois:
            raise InputError(str(log_id), None, "a map and poses for every log (pass its dataset folder)")
        log = rois[log_id]
        rows = np.flatnonzero(log_ids == log_id)
        pose = np.searchsorted(log.timestamps_ns, timestamps_ns[rows])
        found = (pose < len(log.timestamps_ns)) & (
            log.timestamps_ns[np.minimum(pose, len(log.timestamps_ns) - 1)] == timestamps_ns[rows]
        )
        if not found.all():
            raise InputError(
                str(log_id),
                "timestamp_ns",
                "an ego pose at every sweep",
                got=f"none at {timestamps_ns[rows][~found][0]}",
            )
        q = boxes[rows, 6:10]
        ego_from_box = quaternion_to_matrix(q / np.linalg.norm(q, axis=1, keepdims=True))
        city_from_ego = log.rotations[pose]
        city_from_box = city_from_ego @ ego_from_box
        centre = np.einsum("nij,nj->ni", city_from_ego, boxes[rows, :3]) + log.translations[pose]
        local = corners[None] * (boxes[rows, None, 3:6] / 2.0)
        vertices = np.einsum("nkj,nij->nki", local, city_from_box) + centre[:, None]
        out[rows] = log.roi.contains(vertices.reshape(-1, 3)).reshape(-1, 8).any(axis=1)
    return out


def _round_half_up_f32(values: NDArray[np.float32] | np.float32) -> NDArray[np.int64]:
    """Pillow's ``ROUND_UP`` on float32: halves away from zero (a 0-d array for a scalar)."""
    half = np.float32(0.5)
    rounded: NDArray[np.int64] = np.where(
        values >= 0, np.floor(values + half), -np.floor(np.abs(values) + half)
    ).astype(np.int64)
    return rounded


def _round_half_down_f32(values: NDArray[np.float32] | np.float32) -> NDArray[np.int64]:
    """Pillow's ``ROUND_DOWN`` on float32: halves towards zero (a 0-d array for a scalar)."""
    half = np.float32(0.5)
    rounded: NDArray[np.int64] = np.where(values >= 0, np.ceil(values - half), -np.ceil(np.abs(values) - half)).astype(
        np.int64
    )
    return rounded


def fill_polygon_like_pillow(mask: np.ndarray, vertices: np.ndarray) -> None:
    """Set to 1 the cells Pillow 10.4's ``ImageDraw.polygon(fill=1)`` fills, for integer vertices.

    av2 rasterises the drivable area with Pillow, whose scan-line filler has its own rounding
    (float32 crossings, spans from round-half-up to round-half-down), keeps each horizontal
    edge, and adjusts crossings at some corners; OpenCV's ``fillPoly`` differs from it on
    thousands of cells of a real log's map. This reproduces the filler row by row, vectorised
    over the edges.

    Parameters
    ----------
    mask
        (H, W) uint8 raster, modified in place; ``mask[y, x]``.
    vertices
        (N, 2) integer (x, y) vertices; a closing edge is added unless the last repeats the first.

    Examples
    --------
    >>> m = np.zeros((6, 8), np.uint8)
    >>> fill_polygon_like_pillow(m, np.array([[1, 1], [6, 1], [6, 4], [1, 4]]))
    >>> int(m.sum()), m[1:5, 1:7].all()
    (24, np.True_)
    """
    edges = _pillow_edges([(int(x), int(y)) for x, y in vertices])
    if not edges:
        return
    height, width = mask.shape
    e = np.array(edges, dtype=np.float64)  # xmin, xmax, ymin, ymax, x0, y0, x1, y1
    xmin, xmax, ymin, ymax, x0, y0, x1, y1 = (e[:, k].astype(np.int64) for k in range(8))
    flat = ymin == ymax
    for k in np.flatnonzero(flat):
        _pillow_hline(mask, int(xmin[k]), int(ymin[k]), int(xmax[k]))
    top = max(min(height - 1, int(ymin.min())), 0)
    bottom = min(max(0, int(ymax.max())), height)
    slanted = ~flat
    ex0, ey0, eymin, eymax = x0[slanted], y0[slanted], ymin[slanted], ymax[slanted]
    dx = (np.float32(1) * (x1[slanted] - x0[slanted]).astype(np.float32)) / (y1[slanted] - y0[slanted]).astype(
        np.float32
    )
    if not len(dx):
        return
    rows = np.arange(top, bottom + 1)
    crossing = ((rows[:, None] - ey0[None]).astype(np.float32) * dx[None]).astype(np.float32) + ex0[None].astype(
        np.float32
    )
    active = (rows[:, None] >= eymin[None]) & (rows[:, None] <= eymax[None])
    repeated = active & (rows[:, None] == eymax[None]) & (rows[:, None] < bottom)
    # Corner adjustments happen only where a crossing is an integer at an edge's end row.
    corner_rows = np.flatnonzero(
        (
            active
            & ~repeated
            & (dx[None] != 0)
            & (np.round(crossing) == crossing)
            & ((rows[:, None] == eymin[None]) | (rows[:, None] == eymax[None]))
        ).any(axis=1)
    )
    values = np.where(np.concatenate([active, repeated], axis=1), np.concatenate([crossing, crossing], axis=1), np.inf)
    values.sort(axis=1)
    present = np.isfinite(values[:, 1::2])
    values[~np.isfinite(values)] = 0
    starts, ends = (
        _round_half_up_f32(values[:, 0::2].astype(np.float32)),
        _round_half_down_f32(values[:, 1::2].astype(np.float32)),
    )
    span_rows = np.broadcast_to(rows[:, None], present.shape)
    regular = np.ones(len(rows), dtype=bool)
    regular[corner_rows] = False
    keep = present & regular[:, None]
    _pillow_hlines(mask, span_rows[keep], starts[keep], ends[keep])
    for r in corner_rows:
        xx = _pillow_row_crossings(int(rows[r]), bottom, ex0, ey0, eymin, eymax, dx)
        for a, b in zip(xx[0::2], xx[1::2], strict=False):
            _pillow_hline(
                mask, int(_round_half_up_f32(np.float32(a))), int(rows[r]), int(_round_half_down_f32(np.float32(b)))
            )


def _pillow_edges(xy: list[tuple[int, int]]) -> list[tuple[int, ...]]:
    """Pillow's edge list: consecutive same-direction horizontal edges merged, closing edge added."""
    edges: list[list[int]] = []
    for i in range(len(xy) - 1):
        (xa, ya), (xb, yb) = xy[i], xy[i + 1]
        if ya == yb and i != 0 and ya == xy[i - 1][1]:
            if xb > xa > xy[i - 1][0]:
                edges[-1][1] = xb
                continue
            if xb < xa < xy[i - 1][0]:
                edges[-1][0] = xb
                continue
        edges.append([min(xa, xb), max(xa, xb), min(ya, yb), max(ya, yb), xa, ya, xb, yb])
    if xy and xy[-1] != xy[0]:
        (xa, ya), (xb, yb) = xy[-1], xy[0]
        edges.append([min(xa, xb), max(xa, xb), min(ya, yb), max(ya, yb), xa, ya, xb, yb])
    return [tuple(edge) for edge in edges]


def _pillow_row_crossings(
    y: int, bottom: int, x0: np.ndarray, y0: np.ndarray, ymin: np.ndarray, ymax: np.ndarray, dx: np.ndarray
) -> list[np.float32]:
    """One row's sorted crossings with Pillow's corner adjustments (which rewrite entries by edge index)."""

    def at(k: int, row: int) -> np.float32:
        return np.float32(np.float32(np.float32(row - y0[k]) * dx[k]) + np.float32(x0[k]))

    xx = [np.float32(0)] * (2 * len(dx))
    j = 0
    for i in range(len(dx)):
        if not ymin[i] <= y <= ymax[i]:
            continue
        xx[j] = at(i, y)
        j += 1
        if y == ymax[i] and y < bottom:
            xx[j] = xx[j - 1]
            j += 1
        elif dx[i] != 0 and float(xx[j - 1]).is_integer():
            for k in range(i):
                if (dx[i] > 0 and dx[k] <= 0) or (dx[i] < 0 and dx[k] >= 0):
                    continue
                same_end = (y == ymin[i] and y == ymin[k]) or (y == ymax[i] and y == ymax[k])
                if same_end and xx[j - 1] == at(k, y):
                    step = -1 if y == bottom else 1
                    a, b = float(at(i, y + step)), float(at(k, y + step))
                    if y == ymax[i]:
                        xx[k] = np.float32(max(a, b) + 1) if dx[i] > 0 else np.float32(min(a, b) - 1)
                    else:
                        xx[k] = np.float32(min(a, b)) if dx[i] > 0 else np.float32(max(a, b) + 1)
                    break
    return sorted(xx[:j])


def _pillow_hline(mask: np.ndarray, x0: int, y: int, x1: int) -> None:
    height, width = mask.shape
    if not 0 <= y < height or x0 >= width or x1 < 0:
        return
    x0, x1 = max(x0, 0), min(x1, width - 1)
    if x0 <= x1:
        mask[y, x0 : x1 + 1] = 1


def _pillow_hlines(mask: np.ndarray, rows: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> None:
    """Many ``_pillow_hline`` at once, through a per-row difference array."""
    height, width = mask.shape
    ok = (rows >= 0) & (rows < height) & (starts < width) & (ends >= 0)
    rows, starts, ends = rows[ok], np.maximum(starts[ok], 0), np.minimum(ends[ok], width - 1)
    ok = starts <= ends
    rows, starts, ends = rows[ok], starts[ok], ends[ok]
    if not len(rows):
        return
    # Only the window the spans cover.
    r0, c0 = int(rows.min()), int(starts.min())
    shape = (int(rows.max()) - r0 + 1, int(ends.max()) - c0 + 2)
    diff = np.zeros(shape, dtype=np.int32)
    np.add.at(diff, (rows - r0, starts - c0), 1)
    np.add.at(diff, (rows - r0, ends + 1 - c0), -1)
    window = mask[r0 : r0 + shape[0], c0 : c0 + shape[1] - 1]
    window[np.cumsum(diff[:, :-1], axis=1) > 0] = 1
