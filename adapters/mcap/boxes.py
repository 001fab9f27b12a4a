"""Box tracks: the cubes of ``foxglove.SceneUpdate`` messages as the boxes of keyframes.

Every cube is a box, placed in the global frame through the TF pose of its entity's frame.
Box futures come from the box metadata when it carries them (a recording ``export-mcap``
wrote), else off the boxes' tracks (entity ids) at the keyframes on the future times.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.adapters.mcap.collection import CollectedMessages
from cmmi_bench.adapters.mcap.messages import NS_PER_S, message_field, pose_arrays, stamp_and_frame, vector3_array
from cmmi_bench.core.geometry import (
    quaternion_multiply,
    quaternion_to_matrix,
    se2_to_frame,
    wrap_angle,
    yaw_from_quaternion,
)
from cmmi_bench.core.schema import FUTURE_STEPS, FUTURE_TIMES_S, Box3D, Trajectory
from cmmi_bench.core.taxonomy import Category


def _metadata(entity: Any) -> dict[str, str]:
    return {
        str(message_field(kv, "key")): str(message_field(kv, "value"))
        for kv in message_field(entity, "metadata", default=[]) or []
    }


def _float(text: str | None, default: float) -> float:
    try:
        return default if text is None or text == "" else float(text)
    except ValueError:
        return default


@dataclass(frozen=True, slots=True)
class _TrackedBox:
    entity: str
    meta: dict[str, str]
    center: NDArray[np.float64]  # global
    yaw: float  # global
    size: NDArray[np.float64]


def tracked_boxes(
    got: CollectedMessages, drafts: Sequence[Any], tol_ns: float, ego: str, world: str
) -> list[list[_TrackedBox]]:
    """Per keyframe, its boxes (cubes of the nearest SceneUpdate) in the global frame."""
    out: list[list[_TrackedBox]] = []
    times = np.array([t for t, _ in got.boxes], dtype=np.int64)
    for t_key, t_log, _, _, _ in drafts:
        boxes: list[_TrackedBox] = []
        frames: dict[tuple[str, int], Any] = {}  # (frame, stamp) -> (translation, rotation matrix, yaw) in the world
        if len(times):
            j = int(np.argmin(np.abs(times - t_log)))
            if abs(int(times[j]) - t_log) <= tol_ns:
                for entity in message_field(got.boxes[j][1], "entities", default=[]) or []:
                    stamp, frame = stamp_and_frame(entity)
                    key = (frame or ego, t_key if stamp is None else stamp)
                    if key not in frames:
                        tf = got.tree.pose(key[0], world, key[1], -1)
                        frames[key] = None if tf is None else (tf[0], quaternion_to_matrix(tf[1]), tf[1])
                    if frames[key] is None:
                        continue
                    f_trans, f_rot, f_quat = frames[key]
                    meta = _metadata(entity)
                    cubes = list(message_field(entity, "cubes", default=[]) or [])
                    for c, cube in enumerate(cubes):
                        pos, q = pose_arrays(message_field(cube, "pose", default=None))
                        center = f_trans + f_rot @ pos
                        yaw = float(yaw_from_quaternion(quaternion_multiply(f_quat, q)))
                        eid = str(message_field(entity, "id", default=""))
                        boxes.append(
                            _TrackedBox(
                                eid if len(cubes) == 1 else f"{eid}-{c}",
                                meta,
                                center,
                                yaw,
                                vector3_array(message_field(cube, "size")),
                            )
                        )
        out.append(boxes)
    return out


def _category(value: str | None) -> Category:
    try:
        return Category(value)
    except ValueError:
        return Category.other  # no label map for MCAP: an unknown label is "other"; source_label keeps it


#: How close (ns) a keyframe must be to a future time to supply a track's future pose there.
_FUTURE_MATCH_NS = 50_000_000


def sample_boxes(
    tracks: list[list[_TrackedBox]],
    key_times: NDArray[np.int64],
    i: int,
    sample_token: str,
    origin: NDArray[np.float64],
    ego_t: NDArray[np.float64],
    ego_q: NDArray[np.float64],
) -> list[Box3D]:
    """Keyframe ``i``'s boxes in its ego frame (``origin``: its SE(2) pose, ``ego_t``/``ego_q`` its
    full pose); futures from the box metadata, else from the track's boxes at the keyframes
    that fall on the future times (within ``_FUTURE_MATCH_NS``)."""
    boxes = []
    ego_r = quaternion_to_matrix(ego_q)
    later: list[list[_TrackedBox]] = []
    for dt in FUTURE_TIMES_S:
        target = int(key_times[i]) + int(round(dt * NS_PER_S))
        m = int(np.argmin(np.abs(key_times - target)))
        later.append(tracks[m] if abs(int(key_times[m]) - target) <= _FUTURE_MATCH_NS else [])
    for b in tracks[i]:
        center = ego_r.T @ (b.center - ego_t)
        meta = b.meta
        track = meta.get("track_id", b.entity)
        if "future" in meta:
            fut = Trajectory(
                np.asarray(json.loads(meta["future"]), float).reshape(FUTURE_STEPS, 3),
                np.asarray(json.loads(meta["future_valid"]), bool),
            )
        else:
            poses, valid = np.zeros((FUTURE_STEPS, 3)), np.zeros(FUTURE_STEPS, dtype=bool)
            for j, boxes_j in enumerate(later):
                match = next((o for o in boxes_j if o.meta.get("track_id", o.entity) == track), None)
                if match is not None:
                    poses[j] = se2_to_frame(np.array([match.center[0], match.center[1], match.yaw]), origin)
                    valid[j] = True
            fut = Trajectory(poses, valid)
        boxes.append(
            Box3D(
                token=meta.get("token", f"{sample_token}-{b.entity}"),
                track_id=track,
                category=_category(meta.get("category")),
                source_label=meta.get("source_label", meta.get("label", "")),
                center=center,
                size=b.size,
                yaw=float(wrap_angle(b.yaw - origin[2])),
                velocity=np.array(
                    [_float(meta.get("velocity_x"), float("nan")), _float(meta.get("velocity_y"), float("nan"))]
                ),
                num_lidar_points=int(_float(meta.get("num_lidar_points"), -1)),
                num_radar_points=int(_float(meta.get("num_radar_points"), -1)),
                attribute=meta.get("attribute", ""),
                visibility=meta.get("visibility", ""),
                future=fut,
            )
        )
    return boxes
