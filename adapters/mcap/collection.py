"""One pass over a recording: its small messages (TF, odometry, calibrations, boxes, sample
info) decoded, its sensor messages kept by reference, and the maps of its attachments.

The ego pose comes from the TF tree, with odometry added as an edge
``header.frame_id -> child_frame_id``.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.adapters.mcap.files import LogTimeWindow, iter_messages, map_attachments
from cmmi_bench.adapters.mcap.messages import (
    MessageDecoders,
    message_field,
    pose_arrays,
    quaternion_array,
    stamp_and_frame,
    vector3_array,
)
from cmmi_bench.adapters.mcap.topics import TopicListing, TopicRole
from cmmi_bench.adapters.mcap.transforms import FrameTree
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import MapElement


@dataclass(frozen=True, slots=True)
class MessageRef:
    """A sensor message by its file, topic and log time: decoded only when a keyframe picks it."""

    path: Path
    topic: str
    log_time: int


@dataclass
class CollectedMessages:
    """The small messages of a recording, decoded; the sensor messages by reference."""

    tree: FrameTree = field(default_factory=FrameTree)
    twists: list[tuple[int, float, float, float]] = field(default_factory=list)  # t, vx, vy, yaw rate (ego frame)
    calibrations: dict[str, dict[str, Any]] = field(default_factory=dict)  # frame id or channel -> K, size
    boxes: list[tuple[int, Any]] = field(default_factory=list)  # (t, SceneUpdate)
    infos: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    sensor_times: dict[str, list[MessageRef]] = field(default_factory=lambda: defaultdict(list))
    maps: dict[str, list[MapElement]] = field(default_factory=dict)
    odometry_frames: list[str] = field(default_factory=list)


def collect_messages(
    files: Sequence[Path], listing: Sequence[TopicListing], decoders: MessageDecoders, window: LogTimeWindow
) -> CollectedMessages:
    """Read ``files`` once (within ``window``): decode the messages of the small topics of ``listing``, keep
    the sensor topics' messages by reference, add odometry to the TF tree and gather the map attachments."""
    roles = {t.topic: t for t in listing if t.role is not None}
    sensors = {t for t, r in roles.items() if r.role in (TopicRole.lidar, TopicRole.camera)}
    out = CollectedMessages()
    odometry: list[tuple[int, str, str, NDArray[np.float64], NDArray[np.float64]]] = []
    for path in files:
        # every message, not only the used topics': reading each chunk is what finds a corrupt one
        for schema, channel, message in iter_messages(path, None, window):
            topic = channel.topic
            if topic not in roles:
                continue
            if topic in sensors:
                out.sensor_times[topic].append(MessageRef(path, topic, message.log_time))
                continue
            msg = decoders.decode(path, schema, channel, message.data, message.log_time)
            role = roles[topic].role
            try:
                if role is TopicRole.tf:
                    static = "static" in topic
                    transforms = message_field(msg, "transforms", default=None)
                    for tf in transforms if transforms is not None else [msg]:
                        inner = message_field(tf, "transform", default=tf)
                        t, parent = stamp_and_frame(tf)  # ROS: the header's frame; Foxglove: parent_frame_id
                        parent = str(message_field(tf, "parent_frame_id", default=parent))
                        out.tree.add(
                            message.log_time if t is None else t,
                            parent,
                            str(message_field(tf, "child_frame_id")),
                            vector3_array(message_field(inner, "translation")),
                            quaternion_array(message_field(inner, "rotation")),
                            static,
                        )
                elif role is TopicRole.odometry:
                    t, parent = stamp_and_frame(msg)
                    t = message.log_time if t is None else t
                    trans, rot = pose_arrays(message_field(message_field(msg, "pose"), "pose"))
                    twist = message_field(message_field(msg, "twist"), "twist")
                    lin, ang = (
                        vector3_array(message_field(twist, "linear")),
                        vector3_array(message_field(twist, "angular")),
                    )
                    odometry.append((t, parent, str(message_field(msg, "child_frame_id")), trans, rot))
                    out.twists.append((t, float(lin[0]), float(lin[1]), float(ang[2])))
                elif role is TopicRole.calibration:
                    t, frame = stamp_and_frame(msg)
                    k = np.asarray(message_field(msg, "K", "k"), dtype=np.float64)
                    key = roles[topic].channel or frame
                    if k.shape == (9,) and key not in out.calibrations:
                        out.calibrations[key] = {
                            "K": k.reshape(3, 3),
                            "width": int(message_field(msg, "width", default=0)),
                            "height": int(message_field(msg, "height", default=0)),
                        }
                elif role is TopicRole.boxes:
                    out.boxes.append((message.log_time, msg))
                elif role is TopicRole.sample_info:
                    out.infos.append((message.log_time, msg))
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(
                    path,
                    topic,
                    f"a complete {roles[topic].schema_name} message",
                    record=f"log_time {message.log_time}",
                    got=f"missing or bad field {exc}",
                ) from None
        out.maps.update(map_attachments(path))
    out.odometry_frames = sorted({child for _, _, child, _, _ in odometry})
    for t, parent, child, trans, rot in odometry:
        if child not in out.tree.edges or out.tree.edges[child].parent == parent:
            out.tree.add(t, parent, child, trans, rot, False)
    out.tree.freeze()
    out.twists.sort()
    out.boxes.sort(key=lambda b: b[0])
    out.infos.sort(key=lambda b: b[0])
    return out
