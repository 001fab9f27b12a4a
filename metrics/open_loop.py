"""nuScenes open-loop planning metrics: L2, collision rate and road-boundary intersection rate.

Five published conventions are reproduced, each with the grid, ego box and aggregation of its
reference code (read at the commits listed in ``shared/reference/nuscenes_av2_bevseg_bench2drive_metrics.md``):

======================  ===========================================================================
``uniad``               OpenDriveLab/UniAD ``planning_head_plugin/planning_metrics.py`` with
                        ``planning_evaluation_strategy="uniad"`` (``nuscenes_e2e_dataset.py``).
``stp3``                the same ``PlanningMetric`` (UniAD copied it from OpenDriveLab/ST-P3
                        ``stp3/metrics.py``) with the ST-P3 aggregation, on UniAD's grid layout.
                        (ST-P3's own repository negates its first trajectory axis once, in
                        ``evaluate_coll``; which lateral sign its dataset uses is not checked here.)
``vad``                 hustvl/VAD ``VAD/planner/metric_stp3.py`` and ``VAD.py``
                        ``compute_planner_metric_stp3``.
``bev-planner``         NVlabs/BEV-Planner ``fbbev/planner_head/metric_stp3.py`` (the
                        ``ignore_gt=False`` path of ``AD_mlp``).
``omnidrive``           NVlabs/OmniDrive ``evaluation/eval_planning.py`` + ``planning_utils.py``.
======================  ===========================================================================

Inputs and frames
-----------------
Trajectories are ``(N, T, 2)`` float arrays of waypoints at 0.5 s (``T = 6``: 0.5 s ... 3.0 s), in
metres, in the reference's planning frame expressed as **x forward, y left**. That frame's origin
is the current LIDAR_TOP sensor for ``uniad``/``stp3``/``vad`` (whose code works in the nuScenes
lidar axes, x right / y forward: :func:`to_reference_axes` rotates the input into them), and the
ego (IMU) origin for ``bev-planner``/``omnidrive`` (whose code works in x forward / y left).

Occupancy is ``(N, T, H, W)`` bool, ``occupancy[n, t]`` the obstacles at future step ``t + 1``,
laid out exactly as each reference indexes its segmentation input (``d`` = resolution):

* ``uniad``, ``stp3`` (200 x 200, 0.5 m): ``occupancy[n, t, row, col]``, ``row`` along lidar +y
  (**forward**), ``col`` along lidar +x (**right**), both increasing with the coordinate; cell ``k``
  is centred at ``-49.75 + 0.5 k`` m (``bx``), so row 0 is 50 m behind, col 0 is 50 m to the left.
* ``vad`` (200 x 200, 0.5 m): the rows are **flipped** (``r = 200 - ...``, the lidar-to-OpenCV
  y-flip of its ``_get_poly_region_in_image``): ``row`` 0 is 50 m **ahead**, ``row`` grows backward;
  ``col`` along lidar +x (right) as above.
* ``bev-planner``, ``omnidrive`` (1000 x 1000, 0.1 m): ``occupancy[n, t, row, col]`` with ``row``
  along ego **+y (left)** and ``col`` along ego **+x (forward)** (the code reads
  ``segmentation[t, cc, rr]`` with ``rr`` from x), cell ``k`` centred at ``-49.95 + 0.1 k`` m.

What the occupancy holds is the caller's (it is not rasterised here): UniAD vehicles only (car, bus,
construction_vehicle, bicycle, motorcycle, truck, trailer; ``occflow_label.py``), ST-P3 and VAD
vehicles OR pedestrians, BEV-Planner vehicles {car, truck, construction_vehicle, bus, trailer,
motorcycle, bicycle}, OmniDrive vehicles only (``category_index`` 8..17).

The road masks are ``(N, H, W)`` bool in the same layout as that convention's occupancy, one per
sample for all steps: ``bev-planner``'s ``boundary`` (True on the rasterised boundary lines,
``gt_fut_segmentations_plus``), ``omnidrive``'s ``drivable`` (True on the drivable area, as its
``get_drivable_area`` returns it: the code compares it element by element with a cv2 raster whose
rows are y and columns x). ``uniad``, ``stp3`` and ``vad`` have no intersection metric (``None``).

The ego-box test (collision, and ``bev-planner``'s intersection)
----------------------------------------------------------------
The footprint (length 4.084 m along the heading, width 1.85 m, centre ``offset_m`` ahead of the
origin) is rasterised once at the origin with skimage's ``polygon`` (cells whose integer
coordinates lie inside; for these axis-aligned rectangles the edges never fall on an integer, so
that is the cells strictly inside, 8 x 4 at 0.5 m, 41 x 18 at 0.1 m), then shifted by
``waypoint / d`` (float32, as the reference's torch tensors are) and truncated to int.
A step collides when any footprint cell is occupied. Quirks reproduced on purpose:

* **Q1 no yaw** (``uniad``/``stp3``/``vad``): the footprint is axis-aligned, never rotated.
* **Q2 0.5 m offset**: the footprint centre is 0.5 m ahead of the origin (UniAD/ST-P3/VAD
  ``evaluate_single_coll``); ``bev-planner``/``omnidrive`` add the lidar-to-IMU 0.985793 m
  (1.485793 m in all).
* **Q3 clipping**: out-of-grid cell indices are clipped to the border cells (``np.clip``) and then
  tested, so a far trajectory tests the grid's edge row/column.
* **Q4 GT exclusion**: a step counts only when the GT trajectory's own box does not collide at that
  step (``m2 = ~gt_box_coll``); the step still counts in the denominator.
* **Q5 yaw from the displacement** (``bev-planner``/``omnidrive``): step ``i``'s heading is
  ``atan2(dy, dx)`` of ``traj[i] - traj[i-1]`` (``traj[-1]`` = origin), set to 0 (not carried
  over) when the displacement is shorter than 1 m. The footprint cells, taken relative to the grid
  centre, are rotated about the origin, rounded (half to even, ``np.round``), then shifted.

Aggregation over 1 s / 2 s / 3 s (steps 2 / 4 / 6)
--------------------------------------------------
* **Q6** ``uniad``: the per-step rate **at** step ``2k`` (``value[i]``); ``stp3``: the **mean** of the
  per-step rates of steps ``1..2k`` (``value[:i+1].mean()``; ST-P3's ``evaluate.py`` builds one
  ``PlanningMetric(n_future=2k)`` per horizon). Both divide by **all** samples.
* **Q7 masked L2** (``uniad``/``stp3``): ``sqrt(sum((pred - gt)**2 * mask))``: an invalid GT step
  contributes an L2 of 0 and still counts in the denominator.
* **Q8 valid samples only** (``vad``/``bev-planner``/``omnidrive``): a sample counts only when all 6
  GT steps are valid (``fut_valid_flag``); L2 at horizon k is the ADE over steps ``1..2k``.
  ``vad`` collision: the per-sample mean over steps ``1..2k`` (``obj_box_coll.mean()``);
  ``bev-planner``/``omnidrive``: **any** hit within steps ``1..2k`` (``obj_box_coll.max()``).
* ``avg`` is the plain mean of the 1 s, 2 s and 3 s numbers. Collision and intersection are in
  percent, L2 in metres.

``omnidrive``'s intersection (``plan_boundary``)
------------------------------------------------
* **Q9** the ego footprints are drawn with ``cv2.fillPoly`` (corners rounded) at the origin (t = 0,
  heading 0) and at the 6 predicted waypoints, the box centre being the waypoint **plus
  (1.485793, 0)** in the ego frame (not rotated with the heading), the heading the trajectory
  tangent (``atan2(p0)`` for the first step, then of the successive differences; no 1 m rule). Its
  corner formula takes ``length, width = box[4], box[3]`` (1.85, 4.08) and the matrix
  ``[[-sin, cos], [cos, sin]]``: the two swaps cancel, so the 4.08 m side lies along the heading.
* **Q10** a sample counts at horizon k when any footprint pixel of steps ``1..2k`` lies off the
  drivable area **and** the t = 0 footprint is fully on it; there is no GT exclusion.

Not reproduced: ``bev-planner``'s ``ignore_gt=True`` default of ``motion_planner_head.get_traj``
(it adds the GT's collisions instead of the prediction's); the point-collision ``obj_col``.

Examples
--------
>>> gt = np.tile(np.arange(1, 7, dtype=float)[None, :, None] * [1.0, 0.0], (2, 1, 1))
>>> pred = gt + [0.0, 1.0]
>>> occupancy = np.zeros((2, 6, 200, 200), dtype=bool)
>>> result = evaluate_open_loop(pred, gt, occupancy=occupancy, convention="uniad")
>>> result.summary()["l2_avg"], result.summary()["collision_avg"]
(1.0, 0.0)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import TypedDict, cast

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.metrics.protocols import Convention

#: Future steps (0.5 s ... 3.0 s at 2 Hz) and the horizons in seconds (steps 2, 4, 6).
NUM_STEPS = 6
HORIZONS_S = (1, 2, 3)
_STEP_S = 0.5

#: The lidar-to-IMU distance BEV-Planner and OmniDrive add to the 0.5 m box offset.
LIDAR_TO_IMU_M = 0.985793


class Aggregation(str, Enum):
    """How per-step values become the 1 s / 2 s / 3 s numbers."""

    AT_STEP = "at-step"  # UniAD: the value at step 2k
    MEAN_TO_HORIZON = "mean-to-horizon"  # ST-P3 / VAD: mean over steps 1..2k
    ANY_WITHIN_HORIZON = "any-within-horizon"  # BEV-Planner / OmniDrive: any hit in steps 1..2k


class GridLayout(str, Enum):
    """How the ego-box cells index ``occupancy[n, t, row, col]`` (see the module docs)."""

    ROWS_FORWARD = "rows-forward"  # UniAD / ST-P3: row = lidar +y, col = lidar +x
    ROWS_FLIPPED = "rows-flipped"  # VAD: row = 200 - (...), col = lidar +x
    ROWS_LEFT = "rows-left"  # BEV-Planner / OmniDrive: row = ego +y, col = ego +x


class RoadTest(str, Enum):
    """The road-boundary test a convention defines, if any."""

    NONE = "none"
    BOUNDARY_BOX_HIT = "boundary-box-hit"  # BEV-Planner: the collision box test on the boundary lines
    OFF_DRIVABLE = "off-drivable"  # OmniDrive: any cv2 footprint pixel off the drivable area


@dataclass(frozen=True, slots=True)
class ConventionSpec:
    """One convention's constants.

    Attributes
    ----------
    grid_size : cells per side of the square BEV grid (±50 m).
    resolution_m : cell size ``d`` in metres.
    ego_length_m, ego_width_m : the ego footprint (m); ``ego_length_m`` is along the heading.
    ego_offset_m : how far ahead of the origin the footprint centre lies (m).
    layout : how footprint cells index the occupancy (:class:`GridLayout`).
    yawed : whether the footprint turns with the displacement heading (quirk Q5).
    aggregation : how the horizons are formed (quirk Q6 / Q8).
    valid_samples_only : count only samples whose 6 GT steps are all valid (Q8), else all samples.
    road_test : the intersection metric, if any.
    """

    convention: Convention
    grid_size: int
    resolution_m: float
    ego_length_m: float
    ego_width_m: float
    ego_offset_m: float
    layout: GridLayout
    yawed: bool
    aggregation: Aggregation
    valid_samples_only: bool
    road_test: RoadTest

    @property
    def cell_centre_origin_m(self) -> float:
        """Centre of cell 0 (``bx`` = lower bound + d / 2), as the reference's float32 tensor holds it."""
        return float(np.float32(-50.0 + self.resolution_m / 2.0))


class _Family(TypedDict):
    """The :class:`ConventionSpec` fields a family of conventions shares."""

    grid_size: int
    resolution_m: float
    ego_length_m: float
    ego_width_m: float
    ego_offset_m: float
    yawed: bool


_STP3_FAMILY = _Family(
    grid_size=200, resolution_m=0.5, ego_length_m=4.084, ego_width_m=1.85, ego_offset_m=0.5, yawed=False
)
_NVLABS_FAMILY = _Family(
    grid_size=1000,
    resolution_m=0.1,
    ego_length_m=4.084,
    ego_width_m=1.85,
    ego_offset_m=0.5 + LIDAR_TO_IMU_M,
    yawed=True,
)

CONVENTIONS: dict[Convention, ConventionSpec] = {
    Convention.UNIAD: ConventionSpec(
        Convention.UNIAD,
        **_STP3_FAMILY,
        layout=GridLayout.ROWS_FORWARD,
        aggregation=Aggregation.AT_STEP,
        valid_samples_only=False,
        road_test=RoadTest.NONE,
    ),
    Convention.STP3: ConventionSpec(
        Convention.STP3,
        **_STP3_FAMILY,
        layout=GridLayout.ROWS_FORWARD,
        aggregation=Aggregation.MEAN_TO_HORIZON,
        valid_samples_only=False,
        road_test=RoadTest.NONE,
    ),
    Convention.VAD: ConventionSpec(
        Convention.VAD,
        **_STP3_FAMILY,
        layout=GridLayout.ROWS_FLIPPED,
        aggregation=Aggregation.MEAN_TO_HORIZON,
        valid_samples_only=True,
        road_test=RoadTest.NONE,
    ),
    Convention.BEV_PLANNER: ConventionSpec(
        Convention.BEV_PLANNER,
        **_NVLABS_FAMILY,
        layout=GridLayout.ROWS_LEFT,
        aggregation=Aggregation.ANY_WITHIN_HORIZON,
        valid_samples_only=True,
        road_test=RoadTest.BOUNDARY_BOX_HIT,
    ),
    Convention.OMNIDRIVE: ConventionSpec(
        Convention.OMNIDRIVE,
        **_NVLABS_FAMILY,
        layout=GridLayout.ROWS_LEFT,
        aggregation=Aggregation.ANY_WITHIN_HORIZON,
        valid_samples_only=True,
        road_test=RoadTest.OFF_DRIVABLE,
    ),
}

#: OmniDrive's ``ego_boxes``: centre x, and the (box[3], box[4]) = (4.08, 1.85) its corner formula
#: reads as (width, length) (quirk Q9).
_OMNIDRIVE_BOX_X_M = 0.5 + LIDAR_TO_IMU_M
_OMNIDRIVE_BOX_3, _OMNIDRIVE_BOX_4 = 4.08, 1.85


def convention_spec(convention: Convention | str) -> ConventionSpec:
    """The constants of ``convention`` (a :class:`Convention` or its value, e.g. ``"bev-planner"``).

    Examples
    --------
    >>> convention_spec("vad").layout.value, convention_spec("omnidrive").grid_size
    ('rows-flipped', 1000)
    """
    return CONVENTIONS[Convention(convention)]


def to_reference_axes(traj: np.ndarray, spec: ConventionSpec) -> np.ndarray:
    """Waypoints ``(..., 2)`` in x forward / y left → the axes the reference code works in.

    UniAD, ST-P3 and VAD work in the nuScenes lidar axes (x right, y forward): ``(-y, x)``;
    BEV-Planner and OmniDrive in x forward / y left (unchanged).

    Examples
    --------
    >>> to_reference_axes(np.array([2.0, 1.0]), convention_spec("uniad")).tolist()
    [-1.0, 2.0]
    """
    if spec.layout is GridLayout.ROWS_LEFT:
        return np.asarray(traj, dtype=np.float64)
    return np.stack([-traj[..., 1], traj[..., 0]], axis=-1).astype(np.float64)


def ego_footprint_cells(spec: ConventionSpec) -> np.ndarray:
    """The ego box rasterised at the origin: ``(K, 2)`` int64 ``(a, b)`` grid coordinates.

    ``a`` runs along the footprint's length (the reference's ``rr``), ``b`` along its width
    (``cc``), both as absolute cell indices of a box at the origin, computed from the float32
    ``bx``/``d`` the reference holds. The cells are the integer points strictly inside the
    rectangle (skimage ``polygon``; no edge falls on an integer for these constants).

    Examples
    --------
    >>> cells = ego_footprint_cells(convention_spec("uniad"))
    >>> len(cells), sorted(set(cells[:, 0].tolist())), sorted(set(cells[:, 1].tolist()))
    (32, [97, 98, 99, 100, 101, 102, 103, 104], [98, 99, 100, 101])
    """
    bx = np.float64(np.float32(spec.cell_centre_origin_m))
    d = np.float64(np.float32(spec.resolution_m))
    half_l, half_w = spec.ego_length_m / 2.0, spec.ego_width_m / 2.0
    a_lo, a_hi = (np.array([-half_l, half_l]) + spec.ego_offset_m - bx) / d
    b_lo, b_hi = (np.array([-half_w, half_w]) - bx) / d
    a = np.arange(np.floor(a_lo) + 1, np.ceil(a_hi), dtype=np.int64)
    b = np.arange(np.floor(b_lo) + 1, np.ceil(b_hi), dtype=np.int64)
    aa, bb = np.meshgrid(a, b, indexing="ij")
    return np.stack([aa.ravel(), bb.ravel()], axis=-1)


def displacement_yaw(traj: np.ndarray) -> np.ndarray:
    """BEV-Planner's box heading per step (quirk Q5): ``(N, T, 2)`` x-fwd/y-left → ``(N, T)`` float32 rad.

    ``atan2(dy, dx)`` of the displacement from the previous waypoint (the origin before step 1),
    0 where the displacement is shorter than 1 m. Computed in float32 as the reference's tensors.

    Examples
    --------
    >>> displacement_yaw(np.array([[[2.0, 2.0], [2.5, 2.0]]])).astype(float).round(4).tolist()
    [[0.7854, 0.0]]
    """
    pts = np.asarray(traj, dtype=np.float32)
    delta = np.diff(np.concatenate([np.zeros_like(pts[:, :1]), pts], axis=1), axis=1)
    yaw = np.arctan2(delta[..., 1], delta[..., 0])
    return np.where(np.linalg.norm(delta, axis=-1) < 1, np.float32(0), yaw).astype(np.float32)


def ego_box_cells(traj: np.ndarray, spec: ConventionSpec) -> tuple[np.ndarray, np.ndarray]:
    """Cells the ego box covers at each waypoint: ``(rows, cols)``, each ``(N, T, K)`` int64.

    ``traj`` is ``(N, T, 2)`` x forward / y left (m). ``occupancy[n, t, rows[n, t], cols[n, t]]``
    are the cells the reference's ``evaluate_single_coll`` reads, out-of-grid indices clipped to the
    border (Q3).

    Examples
    --------
    >>> rows, cols = ego_box_cells(np.zeros((1, 1, 2)), convention_spec("vad"))
    >>> int(rows.min()), int(rows.max()), int(cols.min()), int(cols.max())
    (96, 103, 98, 101)
    """
    native = to_reference_axes(np.asarray(traj), spec)
    d32 = np.float32(spec.resolution_m)
    # The reference divides the float32 trajectory tensor by the float32 resolution, then numpy
    # adds the integer footprint in float64 (planning_metrics.py: ``trajs / self.dx`` + ``rc``).
    scaled = (native.astype(np.float32) / d32).astype(np.float64)
    footprint = ego_footprint_cells(spec)
    last = spec.grid_size - 1
    if spec.layout is GridLayout.ROWS_LEFT:
        centre = np.float64(np.float32(spec.cell_centre_origin_m) / d32)  # bx / dx in float32, ~ -499.5
        relative = footprint + centre  # ``rc_ori``: cells relative to the grid centre, pixel units
        yaw = -displacement_yaw(traj)  # metric_stp3.py: rotate_angle = -atan2(...)
        cos, sin = np.cos(yaw), np.sin(yaw)
        rot = np.stack([np.stack([cos, -sin], -1), np.stack([sin, cos], -1)], -2)  # (N, T, 2, 2) float32
        rotated = np.round(np.einsum("kj,ntjl->ntkl", relative, rot.astype(np.float64)) - centre).astype(np.int64)
        along_x = np.trunc(scaled[..., None, 0] + rotated[..., 0])
        along_y = np.trunc(scaled[..., None, 1] + rotated[..., 1])
        # ``segmentation[t, cc, rr]``: rows from y, columns from x.
        return np.clip(along_y, 0, last).astype(np.int64), np.clip(along_x, 0, last).astype(np.int64)
    # UniAD/ST-P3/VAD swap the lidar (x, y) to (y, x): rows follow lidar y (forward), cols lidar x.
    rows = scaled[..., None, 1] + footprint[:, 0]
    cols = np.trunc(scaled[..., None, 0] + footprint[:, 1])
    if spec.layout is GridLayout.ROWS_FLIPPED:
        rows = spec.grid_size - rows  # VAD: ``r = bev_dimension[0] - trajs_[:, :, 0]``
    return np.clip(np.trunc(rows), 0, last).astype(np.int64), np.clip(cols, 0, last).astype(np.int64)


def box_hits(traj: np.ndarray, occupancy: np.ndarray, spec: ConventionSpec) -> NDArray[np.bool_]:
    """Whether the ego box at each waypoint touches an occupied cell: ``(N, T)`` bool.

    ``traj`` ``(N, T, 2)`` x forward / y left (m); ``occupancy`` ``(N, T, H, W)`` bool in the
    convention's layout, or ``(N, H, W)`` for one mask shared by all steps.

    Examples
    --------
    >>> occ = np.zeros((1, 1, 200, 200), dtype=bool); occ[0, 0, 104, 98] = True
    >>> box_hits(np.zeros((1, 1, 2)), occ, convention_spec("uniad")).tolist()
    [[True]]
    """
    rows, cols = ego_box_cells(traj, spec)
    n, t, _ = rows.shape
    sample = np.arange(n)[:, None, None]
    if occupancy.ndim == 3:
        shared_mask_hits: NDArray[np.bool_] = occupancy[sample, rows, cols].any(axis=-1)
        return shared_mask_hits
    hits: NDArray[np.bool_] = occupancy[sample, np.arange(t)[None, :, None], rows, cols].any(axis=-1)
    return hits


def l2_error(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Per-step L2 distance ``(N, T)`` in metres, 0 at invalid GT steps (UniAD's mask, Q7).

    ``pred``, ``gt`` ``(N, T, 2)`` (m, any common frame); ``valid`` ``(N, T)`` bool (all valid if
    ``None``).

    Examples
    --------
    >>> l2_error(np.array([[[3.0, 4.0], [1.0, 1.0]]]), np.zeros((1, 2, 2)), np.array([[True, False]])).tolist()
    [[5.0, 0.0]]
    """
    distance = np.sqrt(np.sum((np.asarray(pred, float) - np.asarray(gt, float)) ** 2, axis=-1))
    return distance if valid is None else np.where(valid, distance, 0.0)


def counted_samples(valid: np.ndarray | None, num_samples: int, spec: ConventionSpec) -> NDArray[np.bool_]:
    """Which samples count, ``(N,)`` bool: all of them, or those whose 6 GT steps are all valid (Q8)."""
    if valid is None or not spec.valid_samples_only:
        return np.ones(num_samples, dtype=bool)
    # The stubs type a reduction over one axis as "scalar or array"; over axis 1 of (N, T) it is (N,).
    return cast(NDArray[np.bool_], np.asarray(valid, dtype=bool).all(axis=1))


def aggregate_horizons(per_step: np.ndarray, counted: np.ndarray, spec: ConventionSpec, *, any_hit: bool) -> np.ndarray:
    """Per-sample values at 1 s / 2 s / 3 s: ``(N, 3)`` float, from ``(N, T)`` per-step values.

    ``any_hit`` selects the ``max`` over steps ``1..2k`` for an ``ANY_WITHIN_HORIZON`` convention
    (its collision and intersection); L2 is always the value at step 2k (``AT_STEP``) or the mean
    over steps ``1..2k``. Samples not ``counted`` are NaN.

    Examples
    --------
    >>> hits = np.array([[0, 1, 0, 0, 0, 0]], dtype=float)
    >>> [aggregate_horizons(hits, np.array([True]), convention_spec(c), any_hit=True).tolist()[0]
    ...  for c in ("uniad", "stp3", "omnidrive")]
    [[1.0, 0.0, 0.0], [0.5, 0.25, 0.16666666666666666], [1.0, 1.0, 1.0]]
    """
    steps = np.array(HORIZONS_S) * int(1 / _STEP_S)
    if spec.aggregation is Aggregation.AT_STEP:
        values = per_step[:, steps - 1]
    elif spec.aggregation is Aggregation.ANY_WITHIN_HORIZON and any_hit:
        values = np.stack([per_step[:, :s].max(axis=1) for s in steps], axis=1)
    else:
        values = np.stack([per_step[:, :s].mean(axis=1) for s in steps], axis=1)
    return np.where(counted[:, None], values, np.nan)


def _rates(per_sample: np.ndarray, counted: np.ndarray, scale: float) -> tuple[float, float, float, float]:
    """(1 s, 2 s, 3 s, avg) means over the counted samples, times ``scale``."""
    if not counted.any():
        return (float("nan"),) * 4
    at = per_sample[counted].mean(axis=0) * scale
    return float(at[0]), float(at[1]), float(at[2]), float(at.mean())


#: The farthest a waypoint 3 s ahead may lie (m): farther is a corrupted input, whose squares would overflow.
MAX_WAYPOINT_M = 1000.0


def _check_trajectories(pred: np.ndarray, gt: np.ndarray) -> None:
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[1:] != (NUM_STEPS, 2):
        raise ValueError(f"pred and gt must both be (N, {NUM_STEPS}, 2), got {pred.shape} and {gt.shape}")
    for name, xy in (
        ("pred", pred),
        ("gt", gt),
    ):  # NaN/inf would be cast to garbage grid cells; invalid steps need any finite value
        bad = np.flatnonzero(~(np.abs(xy) <= MAX_WAYPOINT_M).all(axis=(1, 2)))
        if bad.size:
            raise ValueError(
                f"{name} must be finite and within {MAX_WAYPOINT_M:g} m (invalid gt steps too: mask them with "
                f"gt_valid), sample {int(bad[0])} is not"
            )


def _check_grid(name: str, mask: np.ndarray, ndim: int, spec: ConventionSpec, num_samples: int) -> None:
    shape = (num_samples, NUM_STEPS)[: ndim - 2] + (spec.grid_size, spec.grid_size)
    if mask.shape != shape:
        raise ValueError(f"{name} must be {shape} for {spec.convention.value}, got {mask.shape}")


def collision_per_step(
    pred: np.ndarray, gt: np.ndarray, occupancy: np.ndarray, spec: ConventionSpec
) -> NDArray[np.bool_]:
    """Counted box collisions ``(N, T)`` bool: the prediction's box hits and the GT's does not (Q4)."""
    return box_hits(pred, occupancy, spec) & ~box_hits(gt, occupancy, spec)


def collision_rate(
    pred: np.ndarray,
    gt: np.ndarray,
    occupancy: np.ndarray,
    convention: Convention | str = Convention.UNIAD,
    valid: np.ndarray | None = None,
) -> tuple[float, float, float, float]:
    """Collision rate (percent) at 1 s, 2 s, 3 s and their mean.

    Parameters
    ----------
    pred, gt : (N, 6, 2) float
        Waypoints at 0.5 s ... 3 s, x forward / y left (m), in the convention's planning frame.
    occupancy : (N, 6, H, W) bool
        Obstacles per future step in the convention's layout (module docs).
    convention : Convention or str
    valid : (N, 6) bool, optional
        GT step validity; selects the samples for ``vad``/``bev-planner``/``omnidrive``.

    Examples
    --------
    >>> occ = np.zeros((1, 6, 200, 200), dtype=bool); occ[0, 3, 110, 99] = True
    >>> pred = np.zeros((1, 6, 2)); pred[0, 3] = [3.0, 0.0]
    >>> [round(v, 2) for v in collision_rate(pred, np.zeros((1, 6, 2)), occ, "uniad")]
    [0.0, 100.0, 0.0, 33.33]
    """
    spec = convention_spec(convention)
    pred, gt = np.asarray(pred), np.asarray(gt)
    _check_trajectories(pred, gt)
    _check_grid("occupancy", occupancy, 4, spec, len(pred))
    counted = counted_samples(valid, len(pred), spec)
    per_step = collision_per_step(pred, gt, occupancy, spec).astype(float)
    return _rates(aggregate_horizons(per_step, counted, spec, any_hit=True), counted, 100.0)


def omnidrive_footprint_corners(pred: np.ndarray) -> NDArray[np.int32]:
    """OmniDrive's ego polygons (Q9): ``(N, 7, 4, 2)`` int32 ``(u = x, v = y)`` pixel corners.

    Index 0 is the box at the origin (heading 0), 1..6 the boxes at the 6 waypoints; the corners
    are rounded as ``_get_poly_region_in_image`` rounds them, for ``cv2.fillPoly`` (u = column
    from x, v = row from y).

    Examples
    --------
    >>> omnidrive_footprint_corners(np.zeros((1, 6, 2)))[0, 0].tolist()
    [[535, 509], [535, 491], [494, 491], [494, 509]]
    """
    spec = CONVENTIONS[Convention.OMNIDRIVE]
    pts = np.concatenate([np.zeros_like(np.asarray(pred, dtype=np.float64)[:, :1]), pred], axis=1)
    step = np.diff(pts, axis=1)
    # eval_planning.py append_tangent_directions: atan2 of the first point, then of the differences.
    yaw = np.concatenate([np.zeros((len(pts), 1)), np.arctan2(step[..., 1], step[..., 0])], axis=1)
    centres = pts + [_OMNIDRIVE_BOX_X_M, 0.0]  # the offset is not turned with the heading
    half_l, half_w = _OMNIDRIVE_BOX_4 / 2.0, _OMNIDRIVE_BOX_3 / 2.0  # "length" = box[4], "width" = box[3]
    corner_l = np.array([half_l, -half_l, -half_l, half_l])
    corner_w = np.array([half_w, half_w, -half_w, -half_w])
    sin, cos = np.sin(yaw)[..., None], np.cos(yaw)[..., None]
    x = -sin * corner_l + cos * corner_w + centres[..., None, 0]  # rot_mat_a = [[-sin, cos], [cos, sin]]
    y = cos * corner_l + sin * corner_w + centres[..., None, 1]
    start = np.float64(np.float32(spec.cell_centre_origin_m))
    res = np.float64(np.float32(spec.resolution_m))
    half_res = np.float64(np.float32(spec.resolution_m) / np.float32(2.0))
    corners: NDArray[np.int32] = np.round((np.stack([x, y], axis=-1) - start + half_res) / res).astype(np.int32)
    return corners


def omnidrive_off_drivable(pred: np.ndarray, drivable: np.ndarray) -> NDArray[np.bool_]:
    """Whether each OmniDrive footprint has a pixel off the drivable area: ``(N, 7)`` bool.

    ``drivable`` is ``(N, 1000, 1000)`` bool, rows y, columns x. Each polygon is filled with
    ``cv2.fillPoly`` in a canvas cropped to its bounding box inside the grid (an integer shift, so
    the same pixels as the reference's full 1000 x 1000 canvas, clipped at its edges).
    """
    import cv2  # here, not at module level: only OmniDrive's road test draws

    corners = omnidrive_footprint_corners(pred)
    size = drivable.shape[-1]
    lo = np.clip(corners.min(axis=2), 0, size - 1)
    hi = np.clip(corners.max(axis=2), 0, size - 1)
    off = np.zeros(corners.shape[:2], dtype=bool)
    for n, t in np.ndindex(*off.shape):
        (u0, v0), (u1, v1) = lo[n, t], hi[n, t]
        canvas = np.zeros((v1 - v0 + 1, u1 - u0 + 1), dtype=np.uint8)
        cv2.fillPoly(canvas, [corners[n, t] - [u0, v0]], 1)
        off[n, t] = bool((canvas.astype(bool) & ~drivable[n, v0 : v1 + 1, u0 : u1 + 1]).any())
    return off


def intersection_per_step(
    pred: np.ndarray, gt: np.ndarray, road: np.ndarray, spec: ConventionSpec
) -> NDArray[np.bool_]:
    """Counted road-boundary hits ``(N, T)`` bool for ``bev-planner`` or ``omnidrive``.

    ``bev-planner``: the box test on the ``(N, H, W)`` boundary mask, GT steps excluded (Q4).
    ``omnidrive``: any footprint pixel off the ``(N, H, W)`` drivable mask, and only for samples
    whose t = 0 footprint is fully on it (Q10).
    """
    if spec.road_test is RoadTest.BOUNDARY_BOX_HIT:
        return box_hits(pred, road, spec) & ~box_hits(gt, road, spec)
    if spec.road_test is RoadTest.OFF_DRIVABLE:
        off = omnidrive_off_drivable(pred, road)
        return off[:, 1:] & ~off[:, :1]
    raise ValueError(f"{spec.convention.value} has no intersection metric")


def intersection_rate(
    pred: np.ndarray,
    gt: np.ndarray,
    road: np.ndarray,
    convention: Convention | str = Convention.BEV_PLANNER,
    valid: np.ndarray | None = None,
) -> tuple[float, float, float, float]:
    """Road-boundary intersection rate (percent) at 1 s, 2 s, 3 s and their mean.

    Parameters
    ----------
    pred, gt : (N, 6, 2) float
        Waypoints, x forward / y left (m), ego (IMU) frame.
    road : (N, 1000, 1000) bool
        ``bev-planner``: the boundary-line mask; ``omnidrive``: the drivable-area mask; rows y,
        columns x (module docs).
    convention : ``bev-planner`` or ``omnidrive``
    valid : (N, 6) bool, optional

    Examples
    --------
    >>> drivable = np.ones((1, 1000, 1000), dtype=bool); drivable[0, :, 600:] = False  # x >= 10 m off
    >>> pred = np.array([[[2.0 * (i + 1), 0.0] for i in range(6)]])
    >>> [round(v, 2) for v in intersection_rate(pred, pred, drivable, "omnidrive")]
    [0.0, 100.0, 100.0, 66.67]
    """
    spec = convention_spec(convention)
    pred, gt = np.asarray(pred), np.asarray(gt)
    _check_trajectories(pred, gt)
    _check_grid("road mask", road, 3, spec, len(pred))
    counted = counted_samples(valid, len(pred), spec)
    per_step = intersection_per_step(pred, gt, road, spec).astype(float)
    return _rates(aggregate_horizons(per_step, counted, spec, any_hit=True), counted, 100.0)


@dataclass(frozen=True, slots=True)
class OpenLoopResult:
    """Per-sample values of one evaluation.

    Attributes
    ----------
    spec : the convention's constants.
    counted : (N,) bool, the samples that enter the rates.
    l2 : (N, 3) m at 1 s / 2 s / 3 s (NaN where not counted).
    collision, intersection : (N, 3) fraction per sample (``None`` when not computed).
    """

    spec: ConventionSpec
    counted: np.ndarray
    l2: np.ndarray
    collision: np.ndarray | None
    intersection: np.ndarray | None

    @classmethod
    def concatenate(cls, parts: Sequence[OpenLoopResult]) -> OpenLoopResult:
        """One result from the results of consecutive chunks of samples (every value is per sample)."""
        if not parts:
            raise ValueError("no results to concatenate")

        def join(name: str) -> np.ndarray | None:
            values = [getattr(p, name) for p in parts]
            return None if values[0] is None else np.concatenate(values)

        return cls(
            parts[0].spec,
            np.concatenate([p.counted for p in parts]),
            np.concatenate([p.l2 for p in parts]),
            join("collision"),
            join("intersection"),
        )

    def summary(self) -> dict[str, float | None]:
        """``l2_{1,2,3}s``, ``l2_avg`` (m), ``collision_*``, ``intersection_*`` (percent; ``None`` if absent)."""
        out: dict[str, float | None] = {}
        for name, values, scale in (
            ("l2", self.l2, 1.0),
            ("collision", self.collision, 100.0),
            ("intersection", self.intersection, 100.0),
        ):
            rates = (None,) * 4 if values is None else _rates(values, self.counted, scale)
            out |= dict(zip((f"{name}_1s", f"{name}_2s", f"{name}_3s", f"{name}_avg"), rates))
        return out

    def per_sample(self) -> dict[str, np.ndarray]:
        """Columns for ``per_sample.parquet``: ``sample_index``, ``counted`` and one per metric and horizon."""
        columns: dict[str, np.ndarray] = {"sample_index": np.arange(len(self.counted)), "counted": self.counted}
        for name, values in (("l2", self.l2), ("collision", self.collision), ("intersection", self.intersection)):
            if values is not None:
                columns |= {f"{name}_{h}s": values[:, i] for i, h in enumerate(HORIZONS_S)}
        return columns


def evaluate_open_loop(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray | None = None,
    *,
    occupancy: np.ndarray | None = None,
    road: np.ndarray | None = None,
    convention: Convention | str = Convention.UNIAD,
) -> OpenLoopResult:
    """All open-loop metrics of one convention.

    Parameters
    ----------
    pred, gt : (N, 6, 2) float, x forward / y left (m), the convention's planning frame.
    valid : (N, 6) bool, optional, GT step validity.
    occupancy : (N, 6, H, W) bool, optional (collision skipped without it).
    road : (N, H, W) bool, optional; ``bev-planner`` boundary / ``omnidrive`` drivable mask.
    convention : Convention or str

    Examples
    --------
    >>> gt = np.zeros((1, 6, 2)); pred = gt + [3.0, 4.0]
    >>> evaluate_open_loop(pred, gt, convention="vad").summary()["l2_3s"]
    5.0
    """
    spec = convention_spec(convention)
    pred, gt = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    _check_trajectories(pred, gt)
    if valid is not None and np.shape(valid) != pred.shape[:2]:
        raise ValueError(f"gt_valid must be {pred.shape[:2]}, got {np.shape(valid)}")
    counted = counted_samples(valid, len(pred), spec)
    # UniAD/ST-P3 mask invalid steps to 0 (Q7); the others only see fully valid samples (Q8).
    step_l2 = l2_error(pred, gt, None if spec.valid_samples_only else valid)
    l2 = aggregate_horizons(step_l2, counted, spec, any_hit=False)
    collision = None
    if occupancy is not None:
        _check_grid("occupancy", occupancy, 4, spec, len(pred))
        collision = aggregate_horizons(
            collision_per_step(pred, gt, occupancy, spec).astype(float), counted, spec, any_hit=True
        )
    intersection = None
    if road is not None:
        _check_grid("road mask", road, 3, spec, len(pred))
        intersection = aggregate_horizons(
            intersection_per_step(pred, gt, road, spec).astype(float), counted, spec, any_hit=True
        )
    return OpenLoopResult(spec, counted, l2, collision, intersection)
