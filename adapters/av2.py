"""Argoverse 2 sensor-dataset logs: ``cmmi-bench convert av2 SRC OUT``.

Reads the AV2 on-disk layout directly with polars (no ``av2`` package)::

    SRC/[train|val|test/]<log id>/
      annotations.feather            cuboids at the annotated lidar-sweep timestamps (absent in test)
      city_SE3_egovehicle.feather    ego poses in the city frame (~tens of Hz)
      calibration/intrinsics.feather, calibration/egovehicle_SE3_sensor.feather
      sensors/lidar/<timestamp_ns>.feather
      sensors/cameras/<camera>/<timestamp_ns>.jpg
      map/log_map_archive_*.json     the log's vector map (see :mod:`cmmi_bench.adapters.av2_map`)

One scene per log; ``SRC`` may be the dataset root (``sensor/<split>/<log id>``), a folder of
splits, a split folder or one log folder.

What is mapped, and how
-----------------------
* **Keyframes** are the distinct ``timestamp_ns`` of ``annotations.feather`` (a log without
  annotations, as in the test split, uses its lidar sweep timestamps). ``timestamp_us`` is
  ``timestamp_ns // 1000``; the token ``<log id>_<timestamp_ns>`` keeps the nanoseconds.
* **Frames.** AV2's egovehicle frame is x forward, y left, z up, and is taken to have its
  origin at the centre of the rear axle (how AV2's egovehicle frame is commonly described; the
  av2-api sources and READMEs searched for this adapter name the "egovehicle reference frame"
  and its axes but do not state the origin). That is this toolkit's ego frame, so nothing is
  shifted. The city frame is the global frame.
* **Ego pose** at any time comes from ``city_SE3_egovehicle.feather`` by
  :func:`interpolate_poses`: the exact row when the timestamp is in the table, else linear in
  translation and spherical-linear (slerp) in rotation between the two bracketing rows; a time
  outside the table's span has no pose. Keyframe poses outside that span are an error.
* **Ego dynamics** are finite differences of interpolated poses ``h = 0.1 s`` either side of
  the keyframe (clamped to the pose table's span): velocity ``(p(t+h) - p(t-h)) / 2h``,
  acceleration the second difference (0 where one side is clamped away), yaw rate the wrapped
  yaw difference over ``2h``; velocity and acceleration rotated into the keyframe's ego frame.
* **Ego past/future** at 2 Hz (``PAST_TIMES_S``, ``FUTURE_TIMES_S``) from interpolated poses,
  valid where the pose table covers the time.
* **Boxes** are the keyframe's rows of ``annotations.feather`` in file order, already in the
  ego frame: centre ``(tx_m, ty_m, tz_m)``, size ``(length_m, width_m, height_m)``, yaw of the
  ``(qw, qx, qy, qz)`` rotation, ``category`` as ``source_label`` (unified with
  :func:`cmmi_bench.core.taxonomy.unify`), ``track_uuid`` as track id, ``num_interior_pts`` as lidar
  point count.
* **Box velocity**: AV2 stores none. It is the nuScenes devkit's ``box_velocity`` rule on the
  track's neighbouring annotations: the difference of the city-frame centres of the previous
  and next annotation of the track over their time gap (one-sided at the track's ends), NaN
  when the track has a single annotation or the gap exceeds 1.5 s (3 s for a centred
  difference); rotated into the keyframe's ego frame.
* **Box future** at ``FUTURE_TIMES_S``: the track's city-frame centre and yaw, linear between
  the two annotations that bracket the time when they are at most
  :data:`MAX_TRACK_GAP_S` apart, in the keyframe's ego frame; invalid elsewhere.
* **Sensors** (paths relative to ``SRC``): the keyframe's lidar sweep ``sensors/lidar/<ts>.feather``
  (points are already in the egovehicle frame, so ``sensor_to_ego`` is the identity), and per
  camera of ``intrinsics.feather`` the image nearest in time within ``camera_tolerance_ms``
  with its pinhole intrinsics (the radial distortion ``k1..k3`` has no field in the schema and
  is not kept) and its ``egovehicle_SE3_sensor`` pose (camera axes: x right, y down, z forward).
  A sensor file that is absent is left out of the sample and counted in the manifest
  (:class:`~cmmi_bench.core.adapter.SensorFiles`), unless ``require_sensors``, which turns a
  keyframe without its lidar sweep, or a camera without an image in tolerance, into an error. A present but truncated
  file (a feather without its footer, a JPEG without its end marker) is always an error.
* **Map**: the log's vector map, once per log, as ``map_id`` :func:`~cmmi_bench.adapters.av2_map.map_id_of`.

Examples
--------
>>> import tempfile, pathlib
>>> adapter = AV2Adapter(pathlib.Path(tempfile.mkdtemp()))
>>> adapter.scenes()
[]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from numpy.typing import ArrayLike, NDArray

from cmmi_bench.adapters.av2_map import city_of, map_archive_path, read_map_archive
from cmmi_bench.core.adapter import Adapter, SceneData, SensorFiles
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import (
    quaternion_multiply,
    quaternion_to_matrix,
    se2_to_frame,
    wrap_angle,
    yaw_from_quaternion,
)
from cmmi_bench.core.prompt import COMMAND_RULE, command_from_future
from cmmi_bench.core.schema import (
    FUTURE_TIMES_S,
    PAST_TIMES_S,
    Box3D,
    EgoState,
    Pose,
    Sample,
    SensorModality,
    SensorRef,
    SensorRole,
    SourceDataset,
    Trajectory,
    default_sensor_role,
)
from cmmi_bench.core.store import SourceInfo
from cmmi_bench.core.taxonomy import UnknownLabel, unify
from cmmi_bench.core.validate import MAX_BOX_SIZE_M
from cmmi_bench.sensors.image import check_jpeg_whole
from cmmi_bench.sensors.point_cloud import PointCloudFormat

#: The AV2 sensor-dataset release whose layout this adapter reads.
AV2_SENSOR_VERSION = "2.0"
#: Half-window of the ego-dynamics finite differences, seconds.
EGO_DIFFERENCE_S = 0.1
#: The nuScenes devkit's ``max_time_diff`` for box velocities, seconds (doubled when centred).
MAX_VELOCITY_TIME_DIFF_S = 1.5
#: Two annotations of a track farther apart than this are not interpolated between, seconds.
MAX_TRACK_GAP_S = 0.25
#: Lidar channel name (AV2 merges its two 32-beam lidars into one sweep).
LIDAR_CHANNEL = "lidar"
SPLITS = ("train", "val", "test")
#: The folder of the sensor dataset in an AV2 download (``av2/sensor/<split>/<log id>``).
SENSOR_DATASET = "sensor"

ANNOTATION_COLUMNS = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "length_m",
    "width_m",
    "height_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
    "tz_m",
    "num_interior_pts",
)
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
INTRINSICS_COLUMNS = ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "height_px", "width_px")
EXTRINSICS_COLUMNS = ("sensor_name", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


# --------------------------------------------------------------------------------------
# pose tables and interpolation (pure functions)
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PoseTable:
    """Poses sorted by time: ``timestamps_ns`` (T,) int64, ``translations`` (T, 3) metres and
    ``rotations`` (T, 4) unit quaternions (w, x, y, z), parent-from-child (city from ego)."""

    timestamps_ns: NDArray[np.int64]
    translations: NDArray[np.float64]
    rotations: NDArray[np.float64]


def slerp(q0: ArrayLike, q1: ArrayLike, alpha: ArrayLike) -> NDArray[np.float64]:
    """Spherical linear interpolation of ``(..., 4)`` unit quaternions at fractions ``alpha`` (...,).

    Takes the shorter arc (``q1`` is negated when the two are more than 90 degrees apart in
    quaternion space) and falls back to a normalised linear blend when they nearly coincide.

    Examples
    --------
    >>> from cmmi_bench.core.geometry import quaternion_from_yaw
    >>> q = slerp(quaternion_from_yaw(0.0), quaternion_from_yaw(1.0), 0.25)
    >>> round(float(yaw_from_quaternion(q)), 12)
    0.25
    """
    q0 = np.asarray(q0, dtype=np.float64)
    q1 = np.asarray(q1, dtype=np.float64)
    alpha = np.asarray(alpha, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.clip(np.abs(dot), 0.0, 1.0)
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-9
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - alpha, np.sin((1.0 - alpha) * theta) / safe)
    w1 = np.where(near, alpha, np.sin(alpha * theta) / safe)
    q = w0 * q0 + w1 * q1
    unit: NDArray[np.float64] = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return unit


def interpolate_poses(
    table: PoseTable, query_ns: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Poses at ``query_ns`` (Q,) int64: ``(translations (Q, 3), rotations (Q, 4), valid (Q,))``.

    A query equal to a table timestamp returns that row exactly; one strictly between two rows
    is linear in translation and :func:`slerp` in rotation; one outside the table's span is
    invalid (its pose is the nearest row's, clamped, and must not be used).

    Examples
    --------
    >>> from cmmi_bench.core.geometry import quaternion_from_yaw
    >>> table = PoseTable(np.array([0, 100]), np.array([[0.0, 0, 0], [10.0, 0, 0]]),
    ...                   quaternion_from_yaw(np.array([0.0, 0.5])))
    >>> t, q, valid = interpolate_poses(table, np.array([0, 25, 100, 101]))
    >>> t[:, 0].tolist(), valid.tolist()
    ([0.0, 2.5, 10.0, 10.0], [True, True, True, False])
    >>> round(float(yaw_from_quaternion(q[1])), 12)
    0.125
    """
    ts = table.timestamps_ns
    query = np.asarray(query_ns, dtype=np.int64)
    valid = (query >= ts[0]) & (query <= ts[-1])
    clamped = np.clip(query, ts[0], ts[-1])
    hi = np.clip(np.searchsorted(ts, clamped, side="left"), 0, len(ts) - 1)
    exact = ts[hi] == clamped
    lo = np.where(exact, hi, np.maximum(hi - 1, 0))
    span = (ts[hi] - ts[lo]).astype(np.float64)
    alpha = np.where(span > 0, (clamped - ts[lo]).astype(np.float64) / np.where(span > 0, span, 1.0), 0.0)
    translations = table.translations[lo] + alpha[:, None] * (table.translations[hi] - table.translations[lo])
    rotations = slerp(table.rotations[lo], table.rotations[hi], alpha)
    rotations[exact] = table.rotations[hi[exact]]
    translations[exact] = table.translations[hi[exact]]
    return translations, rotations, valid


def _se2(translations: NDArray[np.float64], rotations: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.column_stack([translations[:, 0], translations[:, 1], yaw_from_quaternion(rotations)])


def _to_frames(poses: NDArray[np.float64], origins: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, K, 3) SE(2) poses relative to one origin (N, 3) each: row-wise :func:`se2_to_frame`."""
    c, s = np.cos(origins[:, 2])[:, None], np.sin(origins[:, 2])[:, None]
    dx, dy = poses[..., 0] - origins[:, None, 0], poses[..., 1] - origins[:, None, 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - origins[:, None, 2])], axis=-1)


def ego_dynamics(
    table: PoseTable, timestamp_ns: int, half_window_s: float = EGO_DIFFERENCE_S
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """``(velocity (2,), acceleration (2,), yaw_rate)`` at ``timestamp_ns`` in that time's ego frame.

    Finite differences of :func:`interpolate_poses` at ``t - h, t, t + h`` (clamped to the
    table's span): velocity the centred first difference, acceleration the second difference
    (0 when one side is clamped away), yaw rate (rad/s, CCW positive) the wrapped yaw difference.

    Examples
    --------
    >>> from cmmi_bench.core.geometry import quaternion_from_yaw
    >>> ts = np.arange(0, 1_000_000_001, 50_000_000)           # 20 Hz for 1 s
    >>> x = 2.0 * (ts / 1e9) ** 2                                # a = 4 m/s^2 along x
    >>> table = PoseTable(ts, np.column_stack([x, 0 * x, 0 * x]), quaternion_from_yaw(0.0 * x))
    >>> v, a, r = ego_dynamics(table, 500_000_000)
    >>> np.round(v, 9).tolist(), np.round(a, 9).tolist(), r
    ([2.0, 0.0], [4.0, 0.0], 0.0)
    """
    h = int(round(half_window_s * 1e9))
    times = np.clip(
        np.array([timestamp_ns - h, timestamp_ns, timestamp_ns + h], dtype=np.int64),
        table.timestamps_ns[0],
        table.timestamps_ns[-1],
    )
    t, q, _ = interpolate_poses(table, times)
    dt = np.diff(times).astype(np.float64) / 1e9
    world_to_ego = quaternion_to_matrix(q[1]).T
    span = dt.sum()
    velocity = (t[2] - t[0]) / span if span > 0 else np.zeros(3)
    if dt[0] > 0 and dt[1] > 0:
        acceleration = 2.0 * ((t[2] - t[1]) / dt[1] - (t[1] - t[0]) / dt[0]) / span
    else:
        acceleration = np.zeros(3)
    yaw = yaw_from_quaternion(q)
    yaw_rate = float(wrap_angle(yaw[2] - yaw[0]) / span) if span > 0 else 0.0
    return (world_to_ego @ velocity)[:2], (world_to_ego @ acceleration)[:2], yaw_rate


def relative_trajectory(table: PoseTable, timestamp_ns: int, offsets_s: ArrayLike) -> Trajectory:
    """The ego's poses at ``timestamp_ns + offsets_s`` as (x, y, heading) in the ego frame at ``timestamp_ns``."""
    offsets = np.rint(np.asarray(offsets_s, dtype=np.float64) * 1e9).astype(np.int64)
    t, q, valid = interpolate_poses(table, np.concatenate([[timestamp_ns], timestamp_ns + offsets]))
    se2 = _se2(t, q)
    poses = se2_to_frame(se2[1:], se2[0])
    poses[~valid[1:]] = 0.0
    return Trajectory(poses, valid[1:])


# --------------------------------------------------------------------------------------
# reading the tables
# --------------------------------------------------------------------------------------


def _read_feather(path: Path, columns: Sequence[str]) -> pl.DataFrame:
    if not path.is_file():
        raise InputError(path, None, "an existing AV2 feather table")
    try:
        table = pl.read_ipc(path)
    except Exception as exc:  # polars raises several error types for bad Arrow files
        raise InputError(
            path, None, "a readable feather (Arrow IPC) file", got=f"{type(exc).__name__}: {exc}"[:200]
        ) from None
    missing = [c for c in columns if c not in table.columns]
    if missing:
        raise InputError(path, missing[0], f"the AV2 columns {', '.join(columns)}", got=f"columns {table.columns}")
    return table.select(columns)


def _finite(table: pl.DataFrame, columns: Sequence[str], path: Path, record_column: str) -> None:
    values = table.select([pl.col(c).cast(pl.Float64) for c in columns]).to_numpy()
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise InputError(
            path, columns[col], "a finite number", record=str(table[record_column][int(row)]), got=str(values[row, col])
        )


#: The largest value of the schema's int32 columns (point counts, image sizes).
INT32_MAX = int(np.iinfo(np.int32).max)


def _integers_in(
    table: pl.DataFrame, column: str, low: int, high: int, path: Path, record_of: Sequence[str]
) -> NDArray[np.int64]:
    """``column`` as int64 (N,), after checking that it holds whole numbers in ``[low, high]``.

    ``record_of`` are the columns that name a row in the error (``timestamp_ns``, ``track_uuid``).
    A value the schema cannot hold must not reach the store, where polars would fail without
    naming the file or the record.
    """
    values = table[column].cast(pl.Float64).to_numpy()
    bad = np.flatnonzero(~((values >= low) & (values <= high) & (np.floor(values) == values)))
    if bad.size:
        row = table.row(int(bad[0]), named=True)
        raise InputError(
            path,
            column,
            f"a whole number in [{low}, {high}]",
            record="/".join(str(row[c]) for c in record_of),
            got=str(row[column]),
        )
    return values.astype(np.int64)


def read_pose_table(path: Path) -> PoseTable:
    """``city_SE3_egovehicle.feather`` as a :class:`PoseTable` (sorted; duplicate timestamps keep the first row).

    Quaternions are normalised and made sign-continuous so that neighbouring rows interpolate
    along the short arc.
    """
    table = _read_feather(path, POSE_COLUMNS)
    if table.height == 0:
        raise InputError(path, None, "at least one ego pose", got="an empty table")
    _finite(table, POSE_COLUMNS[1:], path, "timestamp_ns")
    table = table.unique("timestamp_ns", keep="first", maintain_order=True).sort("timestamp_ns")
    rotations = table.select("qw", "qx", "qy", "qz").to_numpy().astype(np.float64)
    norms = np.linalg.norm(rotations, axis=1)
    if (np.abs(norms - 1.0) > 1e-3).any():
        row = int(np.argmax(np.abs(norms - 1.0)))
        raise InputError(
            path,
            "qw,qx,qy,qz",
            "a unit quaternion",
            record=int(table["timestamp_ns"][row]),
            got=f"norm {norms[row]:.6f}",
        )
    rotations /= norms[:, None]
    flips = np.cumsum(np.concatenate([[0], (np.sum(rotations[1:] * rotations[:-1], axis=1) < 0).astype(np.int64)])) % 2
    rotations[flips == 1] *= -1.0
    return PoseTable(
        table["timestamp_ns"].to_numpy().astype(np.int64),
        table.select("tx_m", "ty_m", "tz_m").to_numpy().astype(np.float64),
        rotations,
    )


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    """One camera: pinhole ``intrinsics`` (3, 3) px, image ``width``/``height`` px, ``sensor_to_ego`` pose."""

    intrinsics: NDArray[np.float64]
    width: int
    height: int
    sensor_to_ego: Pose


def read_cameras(log_dir: Path) -> dict[str, CameraCalibration]:
    """Camera calibrations of a log (``calibration/intrinsics.feather`` joined with
    ``egovehicle_SE3_sensor.feather``), by AV2 camera name."""
    intrinsics_path = log_dir / "calibration" / "intrinsics.feather"
    extrinsics_path = log_dir / "calibration" / "egovehicle_SE3_sensor.feather"
    intrinsics = _read_feather(intrinsics_path, INTRINSICS_COLUMNS)
    extrinsics = _read_feather(extrinsics_path, EXTRINSICS_COLUMNS)
    _finite(intrinsics, INTRINSICS_COLUMNS[1:], intrinsics_path, "sensor_name")
    for column in ("width_px", "height_px"):
        _integers_in(intrinsics, column, 1, INT32_MAX, intrinsics_path, ("sensor_name",))
    _finite(extrinsics, EXTRINSICS_COLUMNS[1:], extrinsics_path, "sensor_name")
    poses = {row["sensor_name"]: row for row in extrinsics.iter_rows(named=True)}
    cameras = {}
    for row in intrinsics.iter_rows(named=True):
        name = row["sensor_name"]
        if name not in poses:
            raise InputError(
                extrinsics_path,
                "sensor_name",
                "a pose for every camera of intrinsics.feather",
                record=name,
                got="missing",
            )
        pose = poses[name]
        rotation = np.array([pose["qw"], pose["qx"], pose["qy"], pose["qz"]], dtype=np.float64)
        k = np.array([[row["fx_px"], 0.0, row["cx_px"]], [0.0, row["fy_px"], row["cy_px"]], [0.0, 0.0, 1.0]])
        cameras[name] = CameraCalibration(
            k,
            int(row["width_px"]),
            int(row["height_px"]),
            Pose(
                np.array([pose["tx_m"], pose["ty_m"], pose["tz_m"]], dtype=np.float64),
                rotation / np.linalg.norm(rotation),
            ),
        )
    return cameras


def _sensor_timestamps(folder: Path, suffix: str) -> NDArray[np.int64]:
    if not folder.is_dir():
        return np.zeros(0, dtype=np.int64)
    stamps = sorted(
        int(p.name.removesuffix(suffix))
        for p in folder.iterdir()
        if p.name.endswith(suffix) and p.name.removesuffix(suffix).isdigit()
    )
    return np.array(stamps, dtype=np.int64)


def _check_feather_whole(path: Path, record: str) -> None:
    try:
        pl.read_ipc_schema(path)  # the schema sits in the footer: a truncated file has none
    except Exception as exc:  # polars raises several error types for bad Arrow files
        raise InputError(
            path,
            None,
            "a whole feather file (a truncated file lacks its footer)",
            record=record,
            got=f"{type(exc).__name__}: {exc}"[:160],
        ) from None


# --------------------------------------------------------------------------------------
# boxes
# --------------------------------------------------------------------------------------


def box_velocities(
    track: NDArray[np.int64], timestamps_ns: NDArray[np.int64], centers_city: NDArray[np.float64]
) -> NDArray[np.float64]:
    """City-frame velocities (N, 3) m/s of annotations by the nuScenes-devkit rule (NaN = unknown).

    ``track`` (N,) integer track codes, ``timestamps_ns`` (N,), ``centers_city`` (N, 3). Each
    annotation uses the previous and next annotation of its track (itself where there is none):
    ``(next - prev) / dt``; NaN with neither neighbour or when ``dt`` exceeds 1.5 s (3 s when both
    neighbours exist).

    Examples
    --------
    >>> v = box_velocities(np.array([0, 0, 0, 1]), np.array([0, 10**8, 2 * 10**8, 0]),
    ...                    np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [5.0, 5, 0]]))
    >>> v[:, 0].tolist()[:3], bool(np.isnan(v[3]).all())
    ([10.0, 10.0, 10.0], True)
    """
    order = np.lexsort((timestamps_ns, track))
    tr, ts, c = track[order], timestamps_ns[order], centers_city[order]
    n = len(order)
    has_prev = np.zeros(n, dtype=bool)
    has_next = np.zeros(n, dtype=bool)
    if n > 1:
        has_prev[1:] = tr[1:] == tr[:-1]
        has_next[:-1] = tr[:-1] == tr[1:]
    first = np.where(has_prev, np.arange(n) - 1, np.arange(n))
    last = np.where(has_next, np.arange(n) + 1, np.arange(n))
    dt = (ts[last] - ts[first]).astype(np.float64) / 1e9
    limit = np.where(has_prev & has_next, 2.0 * MAX_VELOCITY_TIME_DIFF_S, MAX_VELOCITY_TIME_DIFF_S)
    known = (has_prev | has_next) & (dt > 0) & (dt <= limit)
    velocity = np.full((n, 3), np.nan)
    velocity[known] = (c[last[known]] - c[first[known]]) / dt[known, None]
    out = np.empty_like(velocity)
    out[order] = velocity
    return out


def track_futures(
    track: NDArray[np.int64], timestamps_ns: NDArray[np.int64], se2_city: NDArray[np.float64], offsets_s: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Each annotation's own track at ``timestamp + offsets_s``: city (x, y, yaw) (N, K, 3) and valid (N, K).

    Linear between the two annotations of the track that bracket the time (yaw along the
    shorter turn), valid only where they are at most :data:`MAX_TRACK_GAP_S` apart.

    Examples
    --------
    >>> se2, valid = track_futures(np.array([0, 0]), np.array([0, 10**9]),
    ...                            np.array([[0.0, 0, 0], [4.0, 0, 0]]), [0.5, 1.0])
    >>> valid.tolist()      # +0.5 s falls in a 1 s gap (too long); +1.0 s is the second annotation
    [[False, True], [False, False]]
    >>> se2[0, 1].tolist()
    [4.0, 0.0, 0.0]
    """
    offsets = np.rint(np.asarray(offsets_s, dtype=np.float64) * 1e9).astype(np.int64)
    n, k = len(track), len(offsets)
    future = np.zeros((n, k, 3))
    valid = np.zeros((n, k), dtype=bool)
    max_gap = int(round(MAX_TRACK_GAP_S * 1e9))
    for code in np.unique(track):
        rows = np.flatnonzero(track == code)
        rows = rows[np.argsort(timestamps_ns[rows], kind="stable")]
        ts = timestamps_ns[rows]
        targets = ts[:, None] + offsets[None, :]
        hi = np.clip(np.searchsorted(ts, targets, side="left"), 0, len(ts) - 1)
        exact = ts[hi] == targets
        lo = np.where(exact, hi, np.maximum(hi - 1, 0))
        inside = (targets >= ts[0]) & (targets <= ts[-1]) & (exact | (ts[hi] - ts[lo] <= max_gap))
        span = np.where(ts[hi] > ts[lo], ts[hi] - ts[lo], 1).astype(np.float64)
        alpha = np.where(exact, 0.0, (targets - ts[lo]) / span)[..., None]
        a, b = se2_city[rows][lo], se2_city[rows][hi]
        xy = a[..., :2] + alpha * (b[..., :2] - a[..., :2])
        yaw = wrap_angle(a[..., 2] + alpha[..., 0] * wrap_angle(b[..., 2] - a[..., 2]))
        future[rows] = np.concatenate([xy, yaw[..., None]], axis=-1)
        valid[rows] = inside
    return future, valid


# --------------------------------------------------------------------------------------
# the adapter
# --------------------------------------------------------------------------------------


def _is_log_dir(path: Path) -> bool:
    # a log that lost its pose table is still a log (its conversion fails and is counted), not a folder to pass over
    return any(
        (path / name).exists()
        for name in ("city_SE3_egovehicle.feather", "annotations.feather", "calibration", "sensors")
    )


def _find_logs(folder: Path) -> list[Path]:
    """The log folders in ``folder``, looking inside the ``sensor`` and split folders on the way down."""
    logs = []
    for child in sorted(p for p in folder.iterdir() if p.is_dir()):
        if _is_log_dir(child):
            logs.append(child)
        elif child.name in (*SPLITS, SENSOR_DATASET):
            logs += _find_logs(child)
    return logs


class AV2Adapter(Adapter):
    """Argoverse 2 sensor logs under ``root`` (a log, a split folder, a folder of splits, or
    the dataset root holding ``sensor/<split>/``).

    Parameters
    ----------
    root
        Where the logs are; sensor paths of the converted samples are relative to it (or to
        its parent when ``root`` is one log folder).
    split
        The split name to store; by default the name of each log's parent folder when it is
        ``train``, ``val`` or ``test``, else ``""``.
    camera_tolerance_ms
        A camera image farther than this from a keyframe is not attached to it.
    require_sensors
        Treat a keyframe without its lidar sweep, or a calibrated camera without an image in
        tolerance, as bad input instead of leaving the sensor out.
    """

    name = SourceDataset.av2.value

    def __init__(
        self,
        root: str | Path,
        *,
        split: str | None = None,
        camera_tolerance_ms: float = 50.0,
        require_sensors: bool = False,
    ) -> None:
        self.root = Path(root).resolve()
        self.base = self.root.parent if _is_log_dir(self.root) else self.root
        self.split = split
        self.camera_tolerance_ms = float(camera_tolerance_ms)
        self.require_sensors = bool(require_sensors)

    def source_info(self) -> SourceInfo:
        options = {
            "split": self.split,
            "camera_tolerance_ms": self.camera_tolerance_ms,
            "require_sensors": self.require_sensors,
            "command_rule": COMMAND_RULE,
        }
        return SourceInfo(self.name, AV2_SENSOR_VERSION, str(self.root), options)

    @property
    def sensor_root(self) -> Path:
        return self.base

    def scenes(self) -> list[str]:
        """Log folders relative to the sensor root (``sensor/val/<log id>``, ``val/<log id>`` or ``<log id>``),
        sorted."""
        if _is_log_dir(self.root):
            return [self.root.name]
        if not self.root.is_dir():
            return []
        return sorted(p.relative_to(self.base).as_posix() for p in _find_logs(self.root))

    def convert_scene(self, scene_id: str) -> SceneData:
        log_dir = self.base / scene_id
        log_id = log_dir.name
        split = self.split if self.split is not None else (log_dir.parent.name if log_dir.parent.name in SPLITS else "")
        poses = read_pose_table(log_dir / "city_SE3_egovehicle.feather")
        archive = map_archive_path(log_dir)
        map_id, map_elements = read_map_archive(archive)
        lidar_stamps = _sensor_timestamps(log_dir / "sensors" / "lidar", ".feather")
        annotations_path = log_dir / "annotations.feather"
        if annotations_path.is_file():
            annotations = _read_feather(annotations_path, ANNOTATION_COLUMNS)
            _finite(annotations, ANNOTATION_COLUMNS[3:], annotations_path, "track_uuid")
            keyframes = np.unique(annotations["timestamp_ns"].to_numpy().astype(np.int64))
        else:
            annotations = None
            keyframes = lidar_stamps
        if len(keyframes) == 0:
            raise InputError(
                log_dir, "annotations.feather", "annotations or lidar sweeps to take keyframes from", got="neither"
            )
        ego_t, ego_q, covered = interpolate_poses(poses, keyframes)
        if not covered.all():
            ts = int(keyframes[np.argmin(covered)])
            raise InputError(
                log_dir / "city_SE3_egovehicle.feather",
                "timestamp_ns",
                "an ego pose span covering every keyframe",
                record=ts,
                got="keyframe outside the pose table",
            )
        boxes = (
            self._boxes(annotations, annotations_path, keyframes, ego_t, ego_q, log_id)
            if annotations is not None
            else [() for _ in keyframes]
        )
        files = SensorFiles(self.require_sensors)
        sensors = self._sensors(log_dir, scene_id, keyframes, lidar_stamps, log_id, files)
        tokens = [f"{log_id}_{int(ts)}" for ts in keyframes]
        samples = []
        for i, ts in enumerate(keyframes):
            velocity, acceleration, yaw_rate = ego_dynamics(poses, int(ts))
            future = relative_trajectory(poses, int(ts), FUTURE_TIMES_S)
            samples.append(
                Sample(
                    token=tokens[i],
                    dataset=SourceDataset.av2,
                    split=split,
                    scene_token=scene_id,  # the scene's key in the dataset (``val/<log id>`` from a folder of splits)
                    log_name=log_id,
                    map_location=city_of(archive),
                    timestamp_us=int(ts) // 1000,
                    frame_index=i,
                    ego=EgoState(Pose(ego_t[i], ego_q[i]), velocity, acceleration, yaw_rate),
                    prev_token=tokens[i - 1] if i > 0 else None,
                    next_token=tokens[i + 1] if i + 1 < len(tokens) else None,
                    map_id=map_id,
                    command=command_from_future(future),  # AV2 logs no command
                    ego_past=relative_trajectory(poses, int(ts), PAST_TIMES_S),
                    ego_future=future,
                    boxes=boxes[i],
                    sensors=sensors[i],
                )
            )
        return SceneData(samples, {map_id: map_elements}, absent_sensors=tuple(files.absent))

    def _boxes(
        self,
        table: pl.DataFrame,
        path: Path,
        keyframes: NDArray[np.int64],
        ego_t: NDArray[np.float64],
        ego_q: NDArray[np.float64],
        log_id: str,
    ) -> list[tuple[Box3D, ...]]:
        duplicated = table.filter(pl.struct("timestamp_ns", "track_uuid").is_duplicated())
        if duplicated.height:
            row = duplicated.row(0, named=True)
            raise InputError(
                path,
                "track_uuid",
                "one cuboid per track and timestamp",
                record=f"{row['timestamp_ns']}/{row['track_uuid']}",
                got="two",
            )
        labels = {}
        for label in table["category"].unique().to_list():
            try:
                labels[label] = unify("av2", label)
            except UnknownLabel:
                raise InputError(
                    path, "category", "an AV2 category of the taxonomy", record=label, got=repr(label)
                ) from None
        frame = np.searchsorted(keyframes, table["timestamp_ns"].to_numpy().astype(np.int64))
        centers = table.select("tx_m", "ty_m", "tz_m").to_numpy().astype(np.float64)
        sizes = table.select("length_m", "width_m", "height_m").to_numpy().astype(np.float64)
        quats = table.select("qw", "qx", "qy", "qz").to_numpy().astype(np.float64)
        norms = np.linalg.norm(quats, axis=1)
        bad = np.flatnonzero((np.abs(norms - 1.0) > 1e-3) | ~((sizes > 0) & (sizes <= MAX_BOX_SIZE_M)).all(axis=1))
        if bad.size:  # a cuboid that is not one: a scale in its rotation, or no sensible extent
            row = table.row(int(bad[0]), named=True)
            raise InputError(
                path,
                "qw,qx,qy,qz / length_m,width_m,height_m",
                f"a unit quaternion and sizes in (0, {MAX_BOX_SIZE_M:g}] m",
                record=f"{row['timestamp_ns']}/{row['track_uuid']}",
                got=f"norm {norms[bad[0]]:.6f}, size {sizes[bad[0]].tolist()}",
            )
        quats /= norms[:, None]
        ego_r = quaternion_to_matrix(ego_q)
        centers_city = np.einsum("nij,nj->ni", ego_r[frame], centers) + ego_t[frame]
        yaw_city = yaw_from_quaternion(quaternion_multiply(ego_q[frame], quats))
        track = table["track_uuid"].rank("dense").to_numpy().astype(np.int64)
        timestamps = table["timestamp_ns"].to_numpy().astype(np.int64)
        velocity_city = box_velocities(track, timestamps, centers_city)
        velocity = np.einsum("nji,nj->ni", ego_r[frame], velocity_city)[:, :2]  # R^T v, NaN stays NaN
        future_city, future_valid = track_futures(
            track, timestamps, np.column_stack([centers_city[:, :2], yaw_city]), FUTURE_TIMES_S
        )
        future = _to_frames(future_city, _se2(ego_t, ego_q)[frame])
        future[~future_valid] = 0.0
        yaw = yaw_from_quaternion(quats)
        per_frame: list[list[Box3D]] = [[] for _ in keyframes]
        uuids = table["track_uuid"].to_list()
        categories = table["category"].to_list()
        points = _integers_in(table, "num_interior_pts", 0, INT32_MAX, path, ("timestamp_ns", "track_uuid"))
        for n in range(table.height):
            f = int(frame[n])
            per_frame[f].append(
                Box3D(
                    token=f"{log_id}_{int(keyframes[f])}:{uuids[n]}",
                    track_id=uuids[n],
                    category=labels[categories[n]],
                    source_label=categories[n],
                    center=centers[n],
                    size=sizes[n],
                    yaw=float(yaw[n]),
                    velocity=velocity[n],
                    num_lidar_points=int(points[n]),
                    future=Trajectory(future[n], future_valid[n]),
                )
            )
        return [tuple(f) for f in per_frame]

    def _sensors(
        self,
        log_dir: Path,
        scene_id: str,
        keyframes: NDArray[np.int64],
        lidar_stamps: NDArray[np.int64],
        log_id: str,
        files: SensorFiles,
    ) -> list[tuple[SensorRef, ...]]:
        camera_root = log_dir / "sensors" / "cameras"
        cameras = read_cameras(log_dir) if (log_dir / "calibration").is_dir() else {}
        image_stamps = {name: _sensor_timestamps(camera_root / name, ".jpg") for name in cameras}
        if camera_root.is_dir() and not cameras and any(camera_root.iterdir()):
            raise InputError(
                log_dir / "calibration",
                None,
                "camera calibration for the log's camera images",
                got="no calibration folder",
            )
        tolerance = int(round(self.camera_tolerance_ms * 1e6))
        lidar = set(lidar_stamps.tolist())
        out = []
        for ts in keyframes.tolist():
            record = f"{log_id}_{ts}"
            refs = []
            rel = f"{scene_id}/sensors/lidar/{ts}.feather"
            if ts in lidar:
                _check_feather_whole(self.base / rel, record)
                refs.append(
                    SensorRef(
                        LIDAR_CHANNEL,
                        SensorModality.lidar,
                        rel,
                        PointCloudFormat.feather.value,
                        ts // 1000,
                        Pose.identity(),
                        role=SensorRole.reference_lidar,
                    )
                )
            else:
                files.missing(
                    self.base / rel,
                    sample_token=record,
                    channel=LIDAR_CHANNEL,
                    rel=rel,
                    expected="the keyframe's lidar sweep",
                    record=record,
                )
            for name, calibration in cameras.items():
                stamps = image_stamps[name]
                nearest = int(stamps[np.argmin(np.abs(stamps - ts))]) if len(stamps) else None
                if nearest is None or abs(nearest - ts) > tolerance:
                    files.missing(
                        camera_root / name,
                        sample_token=record,
                        channel=name,
                        rel=f"{scene_id}/sensors/cameras/{name}/",
                        expected=f"an image within {self.camera_tolerance_ms:g} ms of the keyframe",
                        record=record,
                        got="none",
                    )
                    continue
                rel = f"{scene_id}/sensors/cameras/{name}/{nearest}.jpg"
                check_jpeg_whole(self.base / rel, record)
                refs.append(
                    SensorRef(
                        name,
                        SensorModality.camera,
                        rel,
                        "jpg",
                        nearest // 1000,
                        calibration.sensor_to_ego,
                        calibration.width,
                        calibration.height,
                        calibration.intrinsics,
                        role=default_sensor_role(SourceDataset.av2, name, SensorModality.camera),
                    )
                )
            out.append(tuple(refs))
        return out
