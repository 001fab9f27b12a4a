"""Pieces shared by the nuScenes-family adapters (devkit tables and mmdetection3d info pickles).

Both sources give poses at discrete times (ego poses, 2 Hz annotations); the schema wants
them at fixed offsets from each keyframe (:data:`~cmmi_bench.core.schema.PAST_TIMES_S`,
:data:`~cmmi_bench.core.schema.FUTURE_TIMES_S`) in that keyframe's ego frame. The functions here
resample a track, turn it into trajectories and ego dynamics, and map the labels of either
source onto the unified taxonomy.

Frames: a *track* is ``(N, 4)`` (x, y, z, heading) in the **global** frame, metres and
radians; what comes back is in the 3D ego frame of the keyframe (rear axle, x forward, y
left), the same transform that puts the keyframe's boxes there, so a box's future at
t = 0 would be exactly its centre and yaw.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from enum import Enum
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmmi_bench.core.geometry import (
    matrix_to_quaternion,
    points_to_frame,
    quaternion_to_matrix,
    wrap_angle,
    yaw_from_quaternion,
)
from cmmi_bench.core.schema import FUTURE_TIMES_S, PAST_TIMES_S, Pose, Trajectory
from cmmi_bench.core.taxonomy import LYFT, NUSCENES, Category

#: Two consecutive poses further apart than this (seconds) are not interpolated between
#: (a track that disappears behind an occluder and comes back is not bridged).
MAX_GAP_S = 1.0
#: A requested time at most this far (seconds) outside the track is extrapolated from its end
#: segment: nuScenes keyframes are 0.5 s apart only on average (0.45 ... 0.55 s).
EDGE_TOLERANCE_S = 0.1
#: Half-width (seconds) of the central differences that give ego velocity, acceleration and yaw rate.
DYNAMICS_STEP_S = 0.5


class Flavour(str, Enum):
    """Which dataset the nuScenes-schema tables hold (their label sets differ)."""

    nuscenes = "nuscenes"
    lyft = "lyft"


def unify_label(flavour: Flavour, name: str) -> Category | None:
    """The unified category of a nuScenes-family label, or ``None`` when it is unknown.

    Accepts the flavour's table category names (``vehicle.car``, Lyft's ``car``) and the
    detection class names mmdetection3d info pickles use (``car``, ``traffic_cone`` ...,
    which are unified category names themselves).

    Examples
    --------
    >>> unify_label(Flavour.nuscenes, "vehicle.bus.rigid").value, unify_label(Flavour.nuscenes, "traffic_cone").value
    ('bus', 'traffic_cone')
    >>> unify_label(Flavour.lyft, "other_vehicle").value
    'other_vehicle'
    """
    table = LYFT if flavour is Flavour.lyft else NUSCENES
    if name in table:
        return table[name]
    try:
        return Category(name)
    except ValueError:
        return None


def file_signature(*paths: Path) -> tuple[tuple[int, int], ...]:
    """(mtime ns, size) of each file, (-1, -1) when missing: a cache key that changes with the files."""
    out = []
    for path in paths:
        try:
            stat = path.stat()
            out.append((stat.st_mtime_ns, stat.st_size))
        except OSError:
            out.append((-1, -1))
    return tuple(out)


def pose_from_matrix(matrix: ArrayLike) -> Pose:
    """A :class:`Pose` from a (4, 4) homogeneous transform (child frame to parent)."""
    m = np.asarray(matrix, dtype=np.float64)
    return Pose(m[:3, 3], matrix_to_quaternion(m[:3, :3]))


def pose_matrix(translation: ArrayLike, rotation: ArrayLike) -> NDArray[np.float64]:
    """(4, 4) homogeneous transform of a translation (3,) and unit quaternion (w, x, y, z)."""
    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(rotation)
    m[:3, 3] = np.asarray(translation, dtype=np.float64)
    return m


def interpolate_track(
    times_s: ArrayLike,
    track: ArrayLike,
    query_s: ArrayLike,
    *,
    max_gap_s: float = MAX_GAP_S,
    tolerance_s: float = EDGE_TOLERANCE_S,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Resample a track of poses at ``query_s`` by linear interpolation.

    Parameters
    ----------
    times_s
        (N,) strictly increasing times, seconds.
    track
        (N, D) poses at those times whose last column is a heading (radians, interpolated
        along the shorter arc): (x, y, heading) or (x, y, z, heading).
    query_s
        (Q,) times to sample, seconds.
    max_gap_s, tolerance_s
        A query is valid when its bracketing poses are at most ``max_gap_s`` apart, or when it
        lies at most ``tolerance_s`` before the first / after the last pose (extrapolated
        from the end segment; a single pose is held).

    Returns
    -------
    (Q, D) poses and (Q,) validity flags (invalid rows hold the nearest computed value).

    Examples
    --------
    >>> poses, valid = interpolate_track([0.0, 1.0], [[0, 0, 0], [2, 0, 0]], [0.25, 1.05, 2.0])
    >>> poses[:, 0].tolist(), valid.tolist()
    ([0.5, 2.1, 4.0], [True, True, False])
    """
    t = np.asarray(times_s, dtype=np.float64)
    p = np.asarray(track, dtype=np.float64)
    p = p.reshape(len(t), p.shape[-1] if p.ndim == 2 else 3)
    q = np.atleast_1d(np.asarray(query_s, dtype=np.float64))
    if len(t) == 0:
        return np.zeros((len(q), p.shape[1])), np.zeros(len(q), dtype=bool)
    inside = (q >= t[0] - tolerance_s) & (q <= t[-1] + tolerance_s)
    if len(t) == 1:
        return np.repeat(p, len(q), axis=0), inside & (np.abs(q - t[0]) <= tolerance_s)
    j = np.clip(np.searchsorted(t, q, side="right") - 1, 0, len(t) - 2)
    gap = t[j + 1] - t[j]
    frac = (q - t[j]) / gap
    delta = p[j + 1] - p[j]
    delta[:, -1] = wrap_angle(delta[:, -1])
    out = p[j] + frac[:, None] * delta
    out[:, -1] = wrap_angle(out[:, -1])
    return out, inside & (gap <= max_gap_s)


def track_point(pose: Pose) -> NDArray[np.float64]:
    """(4,) track row (x, y, z, heading) of a global :class:`Pose`."""
    return np.array([*pose.translation, float(yaw_from_quaternion(pose.rotation))])


def to_ego(track: ArrayLike, ego: Pose) -> NDArray[np.float64]:
    """(N, 4) global (x, y, z, heading) rows as (N, 3) (x, y, heading) in the 3D ego frame of ``ego``.

    The position goes through the full ego rotation; the heading turns by the ego yaw alone,
    as the boxes' headings do (so a box's future at t = 0 is its centre and yaw).
    """
    rows = np.asarray(track, dtype=np.float64).reshape(-1, 4)
    local = points_to_frame(rows[:, :3], ego.translation, ego.rotation)
    return np.column_stack([local[:, :2], wrap_angle(rows[:, 3] - yaw_from_quaternion(ego.rotation))])


def trajectory_at(times_s: ArrayLike, track: ArrayLike, t0_s: float, offsets_s: ArrayLike, ego: Pose) -> Trajectory:
    """The global (N, 4) track resampled at ``t0_s + offsets_s``, in the ego frame of ``ego``."""
    poses, valid = interpolate_track(times_s, track, t0_s + np.asarray(offsets_s, dtype=np.float64))
    local = to_ego(poses, ego)
    local[~valid] = 0.0
    return Trajectory(local, valid)


#: Per track: (K,) observation times, (K, 8, 4) global future poses from each observation, (K, 8) validity.
TrackFutures = Mapping[str, tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]]


def track_futures(tracks: Mapping[str, tuple[ArrayLike, ArrayLike]]) -> TrackFutures:
    """Every track's global future at :data:`FUTURE_TIMES_S` after each of its own observations.

    ``tracks`` maps a track id to its ((K,) seconds, (K, 4) global (x, y, z, heading)) observations.
    One interpolation per track serves all the keyframes it appears in (see :func:`futures_in_ego`).
    """
    out = {}
    for key, (times, rows) in tracks.items():
        t = np.asarray(times, dtype=np.float64)
        poses, valid = interpolate_track(t, rows, (t[:, None] + FUTURE_TIMES_S[None, :]).ravel())
        out[key] = (t, poses.reshape(len(t), len(FUTURE_TIMES_S), -1), valid.reshape(len(t), len(FUTURE_TIMES_S)))
    return out


def futures_in_ego(futures: TrackFutures, track_ids: Sequence[str], t0_s: float, ego: Pose) -> list[Trajectory | None]:
    """The futures of the tracks observed at ``t0_s``, in the ego frame of ``ego``; ``None`` for an empty track id."""
    picked: list[tuple[int, NDArray[np.float64], NDArray[np.bool_]]] = []
    for i, key in enumerate(track_ids):
        if key:
            times, poses, valid = futures[key]
            k = int(np.argmin(np.abs(times - t0_s)))
            picked.append((i, poses[k], valid[k]))
    result: list[Trajectory | None] = [None] * len(track_ids)
    if not picked:
        return result
    steps = len(FUTURE_TIMES_S)
    local = to_ego(np.concatenate([p for _, p, _ in picked]), ego).reshape(len(picked), steps, 3)
    for (i, _, valid), poses in zip(picked, local):
        poses[~valid] = 0.0
        result[i] = Trajectory(poses, valid)
    return result


def ego_motion(
    times_s: ArrayLike, track: ArrayLike, t0_s: float, ego: Pose
) -> tuple[Trajectory, Trajectory, NDArray[np.float64], NDArray[np.float64], float]:
    """Ego past and future trajectories and dynamics at a keyframe from its global pose track.

    Parameters
    ----------
    times_s, track
        The ego's global pose track, (N,) seconds and (N, 4) (x, y, z, heading).
    t0_s
        The keyframe time; ``ego`` is the keyframe's global ego pose.

    Returns
    -------
    ``(past, future, velocity, acceleration, yaw_rate)``: the 4 past and 8 future poses at
    2 Hz in the keyframe's ego frame with validity; (2,) velocity m/s and (2,) acceleration
    m/s^2 (longitudinal, lateral) in the ego frame and the yaw rate rad/s, from central
    differences over :data:`DYNAMICS_STEP_S` (one-sided at a track end, zero when the track
    has no neighbour within reach).

    Examples
    --------
    >>> t = np.arange(0.0, 10.5, 0.5)
    >>> track = np.stack([3.0 * t, np.zeros_like(t), np.zeros_like(t), np.zeros_like(t)], axis=1)  # 3 m/s along +x
    >>> past, future, v, a, w = ego_motion(t, track, 5.0, Pose(track[10, :3], [1.0, 0.0, 0.0, 0.0]))
    >>> future.poses[-1].tolist(), v.tolist(), bool(past.valid.all())
    ([12.0, 0.0, 0.0], [3.0, 0.0], True)
    """
    past = trajectory_at(times_s, track, t0_s, PAST_TIMES_S, ego)
    future = trajectory_at(times_s, track, t0_s, FUTURE_TIMES_S, ego)
    h = DYNAMICS_STEP_S
    around = trajectory_at(times_s, track, t0_s, [-h, h], ego)
    (before, after), (has_before, has_after) = around.poses, around.valid
    if has_before and has_after:
        velocity = (after[:2] - before[:2]) / (2 * h)
        acceleration = (after[:2] + before[:2]) / (h * h)  # the keyframe itself is the origin
        yaw_rate = float(wrap_angle(after[2] - before[2])) / (2 * h)
    elif has_after or has_before:
        step = after if has_after else -before
        velocity, acceleration, yaw_rate = step[:2] / h, np.zeros(2), float(step[2]) / h
    else:
        velocity, acceleration, yaw_rate = np.zeros(2), np.zeros(2), 0.0
    return past, future, velocity, acceleration, yaw_rate


def jpeg_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` in pixels from a JPEG's frame header, ``None`` when it has none.

    Reads markers up to the first start-of-frame segment, never the image data.
    """
    with open(path, "rb") as fh:
        if fh.read(2) != b"\xff\xd8":
            return None
        while True:
            marker = fh.read(2)
            if len(marker) < 2 or marker[0] != 0xFF:
                return None
            kind = marker[1]
            if kind in (0xD8, 0x01) or 0xD0 <= kind <= 0xD7:
                continue  # markers without a length
            head = fh.read(2)
            if len(head) < 2:
                return None
            (length,) = struct.unpack(">H", head)
            if kind in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                frame = fh.read(5)
                if len(frame) < 5:
                    return None
                height, width = struct.unpack(">xHH", frame)
                return int(width), int(height)
            fh.seek(length - 2, 1)
