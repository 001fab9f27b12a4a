"""MCAP recordings as an adapter: ``cmmi-bench convert mcap SRC OUT``.

Reads ROS 2 (CDR, ``ros2msg`` schemas, via ``mcap-ros2-support``), protobuf (via
``mcap-protobuf-support``) and JSON-schema channels. Understood messages, by schema name:

==========================  ==================================================================
role                        schemas
==========================  ==================================================================
``lidar``                   ``sensor_msgs/PointCloud2``, ``foxglove.PointCloud``
``cam_<name>``              ``sensor_msgs/CompressedImage``, ``sensor_msgs/Image``,
                            ``foxglove.CompressedImage``, ``foxglove.RawImage``
calibration                 ``sensor_msgs/CameraInfo``, ``foxglove.CameraCalibration`` (paired
                            with a camera by ``frame_id``, or ``--topic calib_<name>=TOPIC``)
``tf``                      ``tf2_msgs/TFMessage``, ``foxglove.FrameTransform(s)``
``odom``                    ``nav_msgs/Odometry`` (ego pose and twist)
``boxes``                   ``foxglove.SceneUpdate``: every cube is a box
sample info                 ``cmmi_bench.SampleInfo`` (written by ``export-mcap``: tokens and
                            the sample fields no standard message carries)
==========================  ==================================================================

Topics are assigned to roles by schema name, or explicitly with ``ROLE=TOPIC`` pairs
(:func:`parse_topic_mapping`); every other topic is listed with the reason it was skipped
(:func:`list_topics`), never decoded.

Frames: the ego frame is ``ego_frame`` (``base_link``, ROS's rear-axle vehicle frame), the
global frame is ``map_frame`` (``map``) or, when the TF tree has no such frame, the root of
the ego frame's tree. The ego pose comes from the TF tree (with odometry added as an edge
``header.frame_id -> child_frame_id``), interpolated linearly (translation) and by slerp
(rotation); sensor mounts are the TF pose of the message's ``frame_id`` in the ego frame.

Keyframes: the ``cmmi_bench.SampleInfo`` messages when present; otherwise the messages of
the lidar (else the first camera, the boxes, the pose stream), thinned to ``rate_hz``. Each
sensor contributes its message nearest to the keyframe within half a keyframe period.
Ego past/future (2 Hz) are read off the pose stream; box futures off the boxes' tracks
(entity ids) unless the box metadata carries them. Sensor payloads are stored in the
dataset as the synthetic adapter stores them: LiDAR as nuScenes ``.pcd.bin`` (x, y, z,
intensity, ring float32, sensor frame), images as their JPEG/PNG bytes (raw images as PNG).

Scenes: one per ``.mcap`` file, one per rosbag2 folder (a folder with ``metadata.yaml``:
its split files together), and one per ``scene_token`` of the sample-info messages of a
file that ``export-mcap`` wrote with several scenes. A scene is the unit of work of
``--workers`` and ``--executor ray``: a task reads its recording's files, or, for an exported
scene, only the chunks of the file that the chunk index places in the scene's time window
(the windows are found once, by the driver, when it lists the scenes).

Examples
--------
>>> parse_topic_mapping(["lidar=/points", "cam_front=/camera/image/compressed"])
(('lidar', '/points'), ('cam_front', '/camera/image/compressed'))
>>> camera_channel("/camera/front_left/image_raw/compressed")
'CAM_FRONT_LEFT'
"""

from __future__ import annotations

import base64
import io
import json
import re
import struct
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Schema
from numpy.typing import NDArray

from cmmi_bench.core.adapter import Adapter, SceneData
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import (
    quaternion_multiply,
    quaternion_to_matrix,
    se2_to_frame,
    wrap_angle,
    yaw_from_quaternion,
)
from cmmi_bench.core.mcap_layout import MAP_ATTACHMENT_MEDIA_TYPE, SAMPLE_INFO_SCHEMA
from cmmi_bench.core.prompt import COMMAND_RULE, command_from_future
from cmmi_bench.core.schema import (
    FUTURE_STEPS,
    FUTURE_TIMES_S,
    PAST_TIMES_S,
    ROLE_CHANNELS,
    Box3D,
    EgoState,
    MapElement,
    Pose,
    Sample,
    SensorModality,
    SensorRef,
    SensorRole,
    SourceDataset,
    TrafficLight,
    Trajectory,
    default_sensor_role,
)
from cmmi_bench.core.store import SourceInfo, payload_path
from cmmi_bench.core.tables import frame_to_map
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.sensors.image import encode_png
from cmmi_bench.sensors.point_cloud import PCD_BIN_FORMAT, decode_packed_points, encode_pcd_bin

ADAPTER_VERSION = "1"
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: Largest gap (seconds) of the pose stream that is interpolated across; wider gaps make poses invalid.
MAX_POSE_GAP_S = 1.0
#: How far (seconds) past the ends of the pose stream a keyframe's own ego pose may be held.
POSE_HOLD_S = 0.1
#: The store channel of the LiDAR topic (nuScenes naming, as the synthetic world uses).
LIDAR_CHANNEL = "LIDAR_TOP"
_NS = 1_000_000_000


class TopicRole(str, Enum):
    """What the adapter uses a topic for."""

    lidar = "lidar"
    camera = "camera"
    calibration = "calibration"
    odometry = "odometry"
    tf = "tf"
    boxes = "boxes"
    sample_info = "sample_info"


class _Kind(str, Enum):
    pointcloud2 = "pointcloud2"
    foxglove_pointcloud = "foxglove_pointcloud"
    compressed_image = "compressed_image"
    raw_image = "raw_image"
    camera_info = "camera_info"
    tf = "tf"
    odometry = "odometry"
    scene_update = "scene_update"
    sample_info = "sample_info"


# Schema names, normalised (``pkg/msg/Name`` -> ``pkg/Name``, ``foxglove_msgs/Name`` -> ``foxglove.Name``).
_KINDS: Mapping[str, _Kind] = {
    "sensor_msgs/PointCloud2": _Kind.pointcloud2,
    "foxglove.PointCloud": _Kind.foxglove_pointcloud,
    "sensor_msgs/CompressedImage": _Kind.compressed_image,
    "foxglove.CompressedImage": _Kind.compressed_image,
    "sensor_msgs/Image": _Kind.raw_image,
    "foxglove.RawImage": _Kind.raw_image,
    "sensor_msgs/CameraInfo": _Kind.camera_info,
    "foxglove.CameraCalibration": _Kind.camera_info,
    "tf2_msgs/TFMessage": _Kind.tf,
    "foxglove.FrameTransform": _Kind.tf,
    "foxglove.FrameTransforms": _Kind.tf,
    "nav_msgs/Odometry": _Kind.odometry,
    "foxglove.SceneUpdate": _Kind.scene_update,
    SAMPLE_INFO_SCHEMA: _Kind.sample_info,
}
_ROLE_OF_KIND: Mapping[_Kind, TopicRole] = {
    _Kind.pointcloud2: TopicRole.lidar,
    _Kind.foxglove_pointcloud: TopicRole.lidar,
    _Kind.compressed_image: TopicRole.camera,
    _Kind.raw_image: TopicRole.camera,
    _Kind.camera_info: TopicRole.calibration,
    _Kind.tf: TopicRole.tf,
    _Kind.odometry: TopicRole.odometry,
    _Kind.scene_update: TopicRole.boxes,
    _Kind.sample_info: TopicRole.sample_info,
}
#: (message encoding, schema encoding) pairs this adapter decodes.
_DECODABLE = frozenset({("cdr", "ros2msg"), ("protobuf", "protobuf"), ("json", "jsonschema"), ("json", "")})
_MAPPING_ROLES = ("lidar", "odom", "tf", "boxes")
_CAMERA_WORDS = frozenset({"cam", "camera", "cameras", "image", "image_raw", "image_rect", "image_color", "image_rect_color", "compressed", "raw", "rgb", "color"})


def normalise_schema_name(name: str) -> str:
    """``sensor_msgs/msg/Image`` -> ``sensor_msgs/Image``; ``foxglove_msgs/msg/X`` -> ``foxglove.X``.

    Examples
    --------
    >>> normalise_schema_name("foxglove_msgs/msg/SceneUpdate")
    'foxglove.SceneUpdate'
    """
    parts = name.split("/")
    if len(parts) == 3 and parts[1] == "msg":
        parts = [parts[0], parts[2]]
    if len(parts) == 2 and parts[0] == "foxglove_msgs":
        return f"foxglove.{parts[1]}"
    return "/".join(parts)


def camera_channel(topic: str) -> str:
    """The camera channel named by a topic: its words other than camera/image words, ``CAM_`` + upper case.

    ``/cam/front`` and ``/camera/front/image/compressed`` both give ``CAM_FRONT``; a topic with no
    other word (``/camera/image_raw``) gives ``CAM_FRONT``.
    """
    words = [w for w in re.split(r"[^0-9a-zA-Z_]+", topic.lower()) if w and w not in _CAMERA_WORDS]
    return "CAM_" + ("_".join(words) or "front").upper()


def parse_topic_mapping(pairs: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """Parse ``ROLE=TOPIC`` pairs; roles: ``lidar``, ``odom``, ``tf`` (repeatable), ``boxes``,
    ``cam_<name>``, ``calib_<name>`` (the calibration of ``cam_<name>``).

    Raises :class:`ValueError` for a malformed pair or an unknown role.
    """
    out: list[tuple[str, str]] = []
    for pair in pairs:
        role, sep, topic = pair.partition("=")
        role, topic = role.strip(), topic.strip()
        if not sep or not role or not topic:
            raise ValueError(f"expected ROLE=TOPIC, got {pair!r}")
        if role not in _MAPPING_ROLES and not re.fullmatch(r"(cam|calib)_[0-9A-Za-z_]+", role):
            raise ValueError(f"unknown role {role!r} in {pair!r}: expected one of {', '.join(_MAPPING_ROLES)}, cam_<name>, calib_<name>")
        if role != "tf" and any(r == role for r, _ in out):
            raise ValueError(f"role {role!r} mapped twice")
        out.append((role, topic))
    return tuple(out)


# --------------------------------------------------------------------------------------
# channels and the topic listing
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TopicListing:
    """One topic of a recording and what the adapter does with it.

    ``message_count`` is ``None`` when the file has no statistics record; ``role`` is
    ``None`` and ``reason`` says why when the topic is skipped; ``channel`` is the sensor
    channel a lidar/camera topic becomes (``""`` otherwise).
    """

    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    message_count: int | None
    role: TopicRole | None
    channel: str = ""
    reason: str = ""


@dataclass(frozen=True, slots=True)
class _Channel:
    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    message_count: int | None


def _check_complete(path: Path) -> None:
    try:
        size = path.stat().st_size
        with open(path, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
            fh.seek(max(size - len(MCAP_MAGIC), 0))
            tail = fh.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise InputError(path, None, "a readable MCAP file", got=str(exc)) from None
    if head != MCAP_MAGIC:
        raise InputError(path, None, "an MCAP file (starting with the MCAP magic bytes)", got=repr(head))
    if size < 2 * len(MCAP_MAGIC) or tail != MCAP_MAGIC:
        raise InputError(path, None, "a complete MCAP file ending with the MCAP magic bytes", got="a truncated file")


def _corrupt(path: Path, exc: BaseException) -> InputError:
    return InputError(path, None, "a well-formed MCAP file", got=f"{type(exc).__name__}: {exc}"[:300])


# The mcap readers signal corrupt input with McapError, struct.error (short reads) and the
# decompressors' own exception types (zstandard.ZstdError, lz4's RuntimeError, ...), which
# have no common base below Exception; while reading a file, all of them mean bad input.
_READ_ERRORS: tuple[type[BaseException], ...] = (McapError, struct.error, Exception)


def read_channels(path: Path) -> list[_Channel]:
    """Every channel of one MCAP file with its schema and message count (from the summary,
    or from a full scan when the file has no summary). :class:`InputError` if corrupt."""
    _check_complete(path)
    try:
        with open(path, "rb") as fh:
            summary = SeekingReader(fh).get_summary()
            if summary is not None:
                counts = None if summary.statistics is None else summary.statistics.channel_message_counts
                return [
                    _channel(ch, summary.schemas.get(ch.schema_id), None if counts is None else counts.get(cid, 0))
                    for cid, ch in sorted(summary.channels.items())
                ]
            fh.seek(0)
            seen: dict[int, tuple[Channel, Schema | None]] = {}
            tally: dict[int, int] = defaultdict(int)
            for schema, channel, _ in NonSeekingReader(fh).iter_messages():
                seen.setdefault(channel.id, (channel, schema))
                tally[channel.id] += 1
            return [_channel(ch, sc, tally[cid]) for cid, (ch, sc) in sorted(seen.items())]
    except InputError:
        raise
    except _READ_ERRORS as exc:
        raise _corrupt(path, exc) from None


def _channel(ch: Channel, schema: Schema | None, count: int | None) -> _Channel:
    return _Channel(ch.topic, "" if schema is None else schema.name, "" if schema is None else schema.encoding, ch.message_encoding, count)


def _merge_channels(per_file: Sequence[Sequence[_Channel]]) -> list[_Channel]:
    """Channels of split files of one recording, one per topic, counts summed."""
    merged: dict[str, _Channel] = {}
    for channels in per_file:
        for ch in channels:
            old = merged.get(ch.topic)
            if old is None:
                merged[ch.topic] = ch
            else:
                count = None if old.message_count is None or ch.message_count is None else old.message_count + ch.message_count
                merged[ch.topic] = _Channel(old.topic, old.schema_name, old.schema_encoding, old.message_encoding, count)
    return list(merged.values())


def _kind(ch: _Channel) -> _Kind | None:
    return _KINDS.get(normalise_schema_name(ch.schema_name))


def _box_rank(topic: str) -> int:
    words = set(re.split(r"[^0-9a-z]+", topic.lower()))
    if words & {"pred", "prediction", "predictions", "plan", "map", "markers"}:
        return 3
    if "gt" in words:
        return 0
    return 1 if any("box" in w for w in words) else 2


def _lidar_rank(topic: str) -> int:
    name = topic.lower()
    if "radar" in name:
        return 3
    if re.search(r"lidar|velodyne|ouster|hesai|livox|pandar", name):
        return 0
    return 1 if re.search(r"points|cloud", name) else 2


def assign_topics(channels: Sequence[_Channel], mapping: Sequence[tuple[str, str]] = ()) -> tuple[TopicListing, ...]:
    """Give each channel a role (explicit ``mapping`` first, then by schema name) or a skip reason."""
    by_topic = {ch.topic: ch for ch in channels}
    explicit: dict[str, tuple[TopicRole, str]] = {}
    for role, topic in mapping:
        if topic not in by_topic:
            raise InputError(None, f"--topic {role}", f"a topic of the recording ({', '.join(sorted(by_topic)) or 'none'})", got=topic)
        ch = by_topic[topic]
        kind = _kind(ch)
        wanted = {"lidar": TopicRole.lidar, "odom": TopicRole.odometry, "tf": TopicRole.tf, "boxes": TopicRole.boxes}.get(role)
        if wanted is None:
            wanted = TopicRole.camera if role.startswith("cam_") else TopicRole.calibration
        if kind is None or _ROLE_OF_KIND[kind] is not wanted:
            raise InputError(None, f"--topic {role}", f"a topic whose schema is a {wanted.value} message", record=topic, got=ch.schema_name or "no schema")
        channel = LIDAR_CHANNEL if wanted is TopicRole.lidar else ("CAM_" + role.split("_", 1)[1].upper() if role.startswith(("cam_", "calib_")) else "")
        explicit[topic] = (wanted, channel)
    mapped_roles = {r for r, _ in explicit.values()}

    chosen: dict[str, tuple[TopicRole, str]] = dict(explicit)
    reasons: dict[str, str] = {}
    candidates: dict[TopicRole, list[_Channel]] = defaultdict(list)
    for ch in channels:
        if ch.topic in explicit:
            continue
        kind = _kind(ch)
        if kind is None:
            reasons[ch.topic] = "not a driving message"
        elif (ch.message_encoding, ch.schema_encoding) not in _DECODABLE:
            reasons[ch.topic] = f"unsupported encoding {ch.message_encoding}/{ch.schema_encoding or 'no schema'}"
        else:
            candidates[_ROLE_OF_KIND[kind]].append(ch)
    one_of = {
        TopicRole.lidar: (lambda c: (_lidar_rank(c.topic), c.topic), "lidar"),
        TopicRole.odometry: (lambda c: (c.topic,), "odom"),
        TopicRole.boxes: (lambda c: (_box_rank(c.topic), c.topic), "boxes"),
        TopicRole.sample_info: (lambda c: (c.topic,), None),
    }
    for role, (key, flag) in one_of.items():
        pool = sorted(candidates.get(role, []), key=key)
        pick = None
        if role not in mapped_roles and pool and not (role is TopicRole.boxes and _box_rank(pool[0].topic) == 3):
            pick = pool[0]
            chosen[pick.topic] = (role, LIDAR_CHANNEL if role is TopicRole.lidar else "")
        for ch in pool:
            if ch is pick:
                continue
            if role is TopicRole.boxes and _box_rank(ch.topic) == 3:
                reasons[ch.topic] = "predictions or drawings, not ground-truth boxes (map it with --topic boxes=TOPIC)"
            else:
                hint = f" (choose with --topic {flag}=TOPIC)" if flag else ""
                used = next((t for t, (r, _) in chosen.items() if r is role), "another topic")
                reasons[ch.topic] = f"{used} is the {role.value} topic{hint}"
    cams_mapped = any(r is TopicRole.camera for r, _ in explicit.values())
    # compressed before raw, so that a camera recorded both ways keeps its compressed stream
    for ch in sorted(candidates.get(TopicRole.camera, []), key=lambda c: (_kind(c) is not _Kind.compressed_image, c.topic)):
        name = camera_channel(ch.topic)
        taken = next((t for t, (r, c) in chosen.items() if r is TopicRole.camera and c == name), None)
        if cams_mapped:
            reasons[ch.topic] = "not a mapped camera (cameras were given with --topic cam_<name>=TOPIC)"
        elif taken is not None:
            reasons[ch.topic] = f"camera {name} is already read from {taken}"
        else:
            chosen[ch.topic] = (TopicRole.camera, name)
    calib_mapped = any(r is TopicRole.calibration for r, _ in explicit.values())
    for ch in candidates.get(TopicRole.calibration, []):
        if calib_mapped:
            reasons[ch.topic] = "not a mapped calibration (given with --topic calib_<name>=TOPIC)"
        else:
            chosen[ch.topic] = (TopicRole.calibration, "")
    if TopicRole.tf not in mapped_roles:
        for ch in candidates.get(TopicRole.tf, []):
            chosen[ch.topic] = (TopicRole.tf, "")
    else:
        for ch in candidates.get(TopicRole.tf, []):
            reasons[ch.topic] = "not a mapped TF topic"
    listing = []
    for ch in channels:
        role, channel = chosen.get(ch.topic, (None, ""))
        listing.append(TopicListing(ch.topic, ch.schema_name, ch.schema_encoding, ch.message_encoding, ch.message_count, role, channel, reasons.get(ch.topic, "")))
    return tuple(listing)


def list_topics(files: Sequence[str | Path], mapping: Sequence[tuple[str, str]] = ()) -> tuple[TopicListing, ...]:
    """The topics of one recording (its split files together) and what the adapter does with each.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from mcap.writer import Writer
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "chat.mcap"
    >>> with open(path, "wb") as fh:
    ...     w = Writer(fh); w.start()
    ...     cid = w.register_channel("/chatter", "json", 0)
    ...     w.add_message(cid, log_time=1, data=b"{}", publish_time=1); w.finish()
    >>> [(t.topic, t.role, t.reason) for t in list_topics([path])]
    [('/chatter', None, 'not a driving message')]
    """
    paths = [Path(f) for f in files]
    try:
        return assign_topics(_merge_channels([read_channels(p) for p in paths]), mapping)
    except InputError as exc:
        if exc.path is None:
            raise InputError(paths[0], exc.field, exc.expected, record=exc.record, got=exc.got) from None
        raise


# --------------------------------------------------------------------------------------
# decoded-message field access (ROS 2 objects, protobuf objects and JSON dicts alike)
# --------------------------------------------------------------------------------------

_MISSING = object()


def _get(msg: Any, *names: str, default: Any = _MISSING) -> Any:
    """The first present field of ``names`` (JSON dicts, ROS 2 and protobuf objects)."""
    for name in names:
        if isinstance(msg, dict):
            if name in msg:
                return msg[name]
        elif hasattr(msg, name):
            return getattr(msg, name)
    if default is _MISSING:
        raise KeyError(names[0])
    return default


def _stamp_ns(stamp: Any) -> int:
    return int(_get(stamp, "sec", "seconds", default=0)) * _NS + int(_get(stamp, "nsec", "nanosec", "nanos", default=0))


def _header(msg: Any) -> tuple[int | None, str]:
    """(stamp in ns or None, frame id) of a ROS header or a Foxglove ``timestamp``/``frame_id``."""
    header = _get(msg, "header", default=None)
    if header is not None:
        return _stamp_ns(_get(header, "stamp")), str(_get(header, "frame_id", default=""))
    stamp = _get(msg, "timestamp", default=None)
    return (None if stamp is None else _stamp_ns(stamp)), str(_get(msg, "frame_id", default=""))


def _bytes(value: Any) -> bytes:
    if isinstance(value, str):
        return base64.b64decode(value)  # JSON encodes bytes fields as base64
    if isinstance(value, np.ndarray):
        return value.tobytes()
    return bytes(value)


def _vec3(v: Any) -> NDArray[np.float64]:
    return np.array([float(_get(v, "x", default=0.0)), float(_get(v, "y", default=0.0)), float(_get(v, "z", default=0.0))])


def _quat(v: Any) -> NDArray[np.float64]:
    """(w, x, y, z) of a ROS/Foxglove quaternion (x, y, z, w); a missing one is the identity."""
    if v is None:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.array([float(_get(v, "w", default=1.0)), float(_get(v, "x", default=0.0)), float(_get(v, "y", default=0.0)), float(_get(v, "z", default=0.0))])


def _pose(p: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    if p is None:
        return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    return _vec3(_get(p, "position", default=None) or {}), _quat(_get(p, "orientation", default=None))


class _JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


def _decoder_factories() -> list[DecoderFactory]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    return [_JsonDecoderFactory(), Ros2DecoderFactory(), ProtobufDecoderFactory()]


# --------------------------------------------------------------------------------------
# the TF tree
# --------------------------------------------------------------------------------------


@dataclass
class _Edge:
    parent: str
    static: bool
    times: list[int] = field(default_factory=list)
    translations: list[NDArray[np.float64]] = field(default_factory=list)
    rotations: list[NDArray[np.float64]] = field(default_factory=list)


def _slerp(q0: NDArray[np.float64], q1: NDArray[np.float64], f: float) -> NDArray[np.float64]:
    """Spherical interpolation of unit quaternions, ``f`` in [0, 1]; equal ends come back exactly."""
    if np.array_equal(q0, q1):
        return q0
    if float(np.dot(q0, q1)) < 0.0:
        q1 = -q1
    d = min(1.0, float(np.dot(q0, q1)))
    theta = np.arccos(d)
    if theta < 1e-9:
        q = q0 + f * (q1 - q0)
    else:
        q = (np.sin((1 - f) * theta) * q0 + np.sin(f * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)


class _FrameTree:
    """Transforms ``parent <- child`` over time; poses of one frame in another at any time."""

    def __init__(self) -> None:
        self.edges: dict[str, _Edge] = {}
        self._arrays: dict[str, tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]] = {}

    def add(self, t_ns: int, parent: str, child: str, translation: NDArray[np.float64], rotation: NDArray[np.float64], static: bool) -> None:
        edge = self.edges.get(child)
        if edge is None:
            edge = self.edges[child] = _Edge(parent, static)
        elif edge.parent != parent:
            return  # a frame has one parent in a TF tree; the first one seen wins
        edge.times.append(int(t_ns))
        edge.translations.append(translation)
        norm = float(np.linalg.norm(rotation))
        edge.rotations.append(rotation if abs(norm - 1.0) < 1e-9 else rotation / norm)  # keep exact unit quaternions exact

    def freeze(self) -> None:
        for child, e in self.edges.items():
            order = np.argsort(np.asarray(e.times, dtype=np.int64), kind="stable")
            self._arrays[child] = (np.asarray(e.times, dtype=np.int64)[order], np.asarray(e.translations)[order], np.asarray(e.rotations)[order])

    def has(self, frame: str) -> bool:
        return frame in self.edges or any(e.parent == frame for e in self.edges.values())

    def root(self, frame: str) -> str:
        seen = {frame}
        while frame in self.edges:
            frame = self.edges[frame].parent
            if frame in seen:
                break
            seen.add(frame)
        return frame

    def ancestors(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.edges and self.edges[chain[-1]].parent not in chain:
            chain.append(self.edges[chain[-1]].parent)
        return chain

    def times(self, frame: str) -> NDArray[np.int64]:
        return self._arrays[frame][0] if frame in self._arrays else np.zeros(0, dtype=np.int64)

    def _edge_at(self, child: str, t: int, hold_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        times, trans, rots = self._arrays[child]
        # a transform published once (a mount, a map->odom fix) holds for all times, as on /tf_static
        static = self.edges[child].static or len(times) == 1
        i = int(np.searchsorted(times, t))
        if i < len(times) and times[i] == t:
            return trans[i], rots[i], True
        if i == 0 or i == len(times):
            j = 0 if i == 0 else len(times) - 1
            return trans[j], rots[j], static or hold_ns < 0 or abs(int(times[j]) - t) <= hold_ns
        t0, t1 = int(times[i - 1]), int(times[i])
        f = (t - t0) / (t1 - t0)
        ok = static or (t1 - t0) <= MAX_POSE_GAP_S * _NS
        return trans[i - 1] + f * (trans[i] - trans[i - 1]), _slerp(rots[i - 1], rots[i], f), ok

    def pose(self, frame: str, target: str, t: int, hold_ns: int = -1) -> tuple[NDArray[np.float64], NDArray[np.float64], bool] | None:
        """Pose (translation, rotation w-x-y-z, valid) of ``frame`` in ``target`` at ``t`` ns, or
        ``None`` if the frames are not connected. Past the ends of an edge's samples the
        nearest is held; it counts as valid only within ``hold_ns`` (``-1``: always)."""
        up, down = self.ancestors(frame), self.ancestors(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            return None
        a = self._compose(up[: up.index(common)], t, hold_ns)
        if common == target:
            return a
        b = self._compose(down[: down.index(common)], t, hold_ns)
        rb = quaternion_to_matrix(b[1])
        inv_q = b[1] * np.array([1.0, -1.0, -1.0, -1.0])
        return rb.T @ (a[0] - b[0]), quaternion_multiply(inv_q, a[1]), a[2] and b[2]

    def _compose(self, chain: list[str], t: int, hold_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """Pose of ``chain[0]`` in the parent of ``chain[-1]`` (identity for an empty chain)."""
        if not chain:
            return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), True
        trans, rot, ok = self._edge_at(chain[0], t, hold_ns)
        for child in chain[1:]:
            pt, pr, pok = self._edge_at(child, t, hold_ns)
            trans, rot, ok = pt + quaternion_to_matrix(pr) @ trans, quaternion_multiply(pr, rot), ok and pok
        return trans, rot, ok


# --------------------------------------------------------------------------------------
# sensor payloads
# --------------------------------------------------------------------------------------

# ROS PointField datatypes and Foxglove NumericType codes -> numpy kinds
_ROS_POINT_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_FOXGLOVE_NUMERIC_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}


def _decode_cloud(kind: _Kind, msg: Any, path: Path, topic: str) -> NDArray[np.float32]:
    data = _bytes(_get(msg, "data"))
    if kind is _Kind.pointcloud2:
        fields = {str(_get(f, "name")): (int(_get(f, "offset")), _ROS_POINT_TYPES.get(int(_get(f, "datatype")), "u1")) for f in _get(msg, "fields")}
        width, height = int(_get(msg, "width")), int(_get(msg, "height"))
        step, row_step = int(_get(msg, "point_step")), int(_get(msg, "row_step"))
        if height > 1 and row_step != width * step:
            data = b"".join(data[r * row_step : r * row_step + width * step] for r in range(height))
        return decode_packed_points(data, fields, step, width * height, big_endian=bool(_get(msg, "is_bigendian", default=False)), path=path, record=topic)
    fields = {str(_get(f, "name")): (int(_get(f, "offset")), _FOXGLOVE_NUMERIC_TYPES.get(int(_get(f, "type")), "u1")) for f in _get(msg, "fields")}
    stride = int(_get(msg, "point_stride"))
    points = decode_packed_points(data, fields, stride, len(data) // stride if stride else 0, path=path, record=topic)
    trans, rot = _pose(_get(msg, "pose", default=None))
    if np.any(trans != 0.0) or np.any(rot != np.array([1.0, 0.0, 0.0, 0.0])):
        points[:, :3] = (points[:, :3].astype(np.float64) @ quaternion_to_matrix(rot).T + trans).astype(np.float32)
    return points


def _decode_image(kind: _Kind, msg: Any, path: Path, topic: str) -> tuple[bytes, str]:
    """(file bytes, format) of an image message: compressed bytes as they are, raw pixels as PNG."""
    data = _bytes(_get(msg, "data"))
    if kind is _Kind.compressed_image:
        if data[:8] == b"\x89PNG\r\n\x1a\n":
            return data, "png"
        if data[:2] == b"\xff\xd8":
            return data, "jpg"
        fmt = str(_get(msg, "format", default="")).lower()
        return data, next((f for f in ("webp", "avif", "png") if f in fmt), "jpg")
    width, height, step = int(_get(msg, "width")), int(_get(msg, "height")), int(_get(msg, "step"))
    encoding = str(_get(msg, "encoding")).lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(encoding)
    if channels is None or len(data) < step * height or step < width * channels:
        raise InputError(path, "encoding", "an 8-bit rgb8/bgr8/rgba8/bgra8/mono8 image of step x height bytes", record=topic, got=f"{encoding}, {len(data)} bytes")
    rows = np.frombuffer(data, dtype=np.uint8, count=step * height).reshape(height, step)[:, : width * channels]
    pixels = rows.reshape(height, width, channels)
    if channels == 1:
        rgb = np.repeat(pixels, 3, axis=2)
    elif encoding.startswith("bgr"):
        rgb = pixels[:, :, 2::-1]
    else:
        rgb = pixels[:, :, :3]
    return encode_png(np.ascontiguousarray(rgb)), "png"


def _image_size(data: bytes) -> tuple[int, int]:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    return (0, 0) if img is None else (int(img.shape[1]), int(img.shape[0]))


# --------------------------------------------------------------------------------------
# reading one recording
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ReadOptions:
    """How a recording is read: ``mapping`` ROLE=TOPIC pairs, keyframe ``rate_hz``, the TF
    frame names of the map and the ego (rear axle), and the ``split`` samples get."""

    mapping: tuple[tuple[str, str], ...] = ()
    rate_hz: float = 2.0
    map_frame: str = "map"
    ego_frame: str = "base_link"
    split: str = "train"

    def to_options(self) -> dict[str, Any]:
        return {"topics": [list(p) for p in self.mapping], "rate_hz": self.rate_hz, "map_frame": self.map_frame, "ego_frame": self.ego_frame, "split": self.split,
                "command_rule": COMMAND_RULE}  # fmt: skip


@dataclass(frozen=True, slots=True)
class RecordingData:
    """A converted recording: its samples, their payloads, maps found in attachments, and the topic listing."""

    samples: tuple[Sample, ...]
    payloads: Mapping[str, bytes]
    maps: Mapping[str, Sequence[MapElement]]
    topics: tuple[TopicListing, ...]


@dataclass(frozen=True, slots=True)
class _MessageRef:
    path: Path
    topic: str
    log_time: int


@dataclass
class _Collected:
    """The small messages of a recording, decoded; the sensor messages by reference."""

    tree: _FrameTree = field(default_factory=_FrameTree)
    twists: list[tuple[int, float, float, float]] = field(default_factory=list)  # t, vx, vy, yaw rate (ego frame)
    calibrations: dict[str, dict[str, Any]] = field(default_factory=dict)  # frame id or channel -> K, size
    boxes: list[tuple[int, Any]] = field(default_factory=list)  # (t, SceneUpdate)
    infos: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    sensor_times: dict[str, list[_MessageRef]] = field(default_factory=lambda: defaultdict(list))
    maps: dict[str, list[MapElement]] = field(default_factory=dict)
    odometry_frames: list[str] = field(default_factory=list)


_Window = tuple[int, int] | None


def _iter_messages(path: Path, topics: Sequence[str] | None, window: _Window = None) -> Iterator[tuple[Schema | None, Channel, Any]]:
    """Messages of ``topics`` (``None``: all) in log-time order, chunk CRCs checked; corrupt data is an InputError."""
    start, end = (None, None) if window is None else window
    try:
        with open(path, "rb") as fh:
            reader = SeekingReader(fh, validate_crcs=True)
            # file order, not log-time order: callers sort what they keep, and the merge costs more than the read
            messages = reader.iter_messages(topics=None if topics is None else list(topics), starting_at=start, ending_at=end, log_time_order=False)
            for schema, channel, message in messages:
                yield schema, channel, message
    except InputError:
        raise
    except _READ_ERRORS as exc:
        raise _corrupt(path, exc) from None


class _Decoders:
    def __init__(self) -> None:
        self.factories = _decoder_factories()
        self.cache: dict[tuple[str, int], Callable[[bytes], Any]] = {}

    def decode(self, path: Path, schema: Schema | None, channel: Channel, data: bytes, log_time: int) -> Any:
        key = (str(path), channel.id)
        fn = self.cache.get(key)
        try:
            if fn is None:
                fn = next((f for f in (fac.decoder_for(channel.message_encoding, schema) for fac in self.factories) if f is not None), None)
                if fn is None:
                    raise ValueError(f"no decoder for {channel.message_encoding}")
                self.cache[key] = fn
            return fn(data)
        except Exception as exc:  # any decoder failure is a malformed message of a topic we read
            raise InputError(path, channel.topic, f"a decodable {schema.name if schema else channel.message_encoding} message", record=f"log_time {log_time}", got=f"{type(exc).__name__}: {exc}"[:200]) from None


def _collect(files: Sequence[Path], listing: Sequence[TopicListing], decoders: _Decoders, window: _Window) -> _Collected:
    roles = {t.topic: t for t in listing if t.role is not None}
    sensors = {t for t, r in roles.items() if r.role in (TopicRole.lidar, TopicRole.camera)}
    out = _Collected()
    odometry: list[tuple[int, str, str, NDArray[np.float64], NDArray[np.float64]]] = []
    for path in files:
        # every message, not only the used topics': reading each chunk is what finds a corrupt one
        for schema, channel, message in _iter_messages(path, None, window):
            topic = channel.topic
            if topic not in roles:
                continue
            if topic in sensors:
                out.sensor_times[topic].append(_MessageRef(path, topic, message.log_time))
                continue
            msg = decoders.decode(path, schema, channel, message.data, message.log_time)
            role = roles[topic].role
            try:
                if role is TopicRole.tf:
                    static = "static" in topic
                    transforms = _get(msg, "transforms", default=None)
                    for tf in transforms if transforms is not None else [msg]:
                        inner = _get(tf, "transform", default=tf)
                        t, parent = _header(tf)  # ROS: the header's frame; Foxglove: parent_frame_id
                        parent = str(_get(tf, "parent_frame_id", default=parent))
                        out.tree.add(message.log_time if t is None else t, parent, str(_get(tf, "child_frame_id")), _vec3(_get(inner, "translation")), _quat(_get(inner, "rotation")), static)
                elif role is TopicRole.odometry:
                    t, parent = _header(msg)
                    t = message.log_time if t is None else t
                    trans, rot = _pose(_get(_get(msg, "pose"), "pose"))
                    twist = _get(_get(msg, "twist"), "twist")
                    lin, ang = _vec3(_get(twist, "linear")), _vec3(_get(twist, "angular"))
                    odometry.append((t, parent, str(_get(msg, "child_frame_id")), trans, rot))
                    out.twists.append((t, float(lin[0]), float(lin[1]), float(ang[2])))
                elif role is TopicRole.calibration:
                    t, frame = _header(msg)
                    k = np.asarray(_get(msg, "K", "k"), dtype=np.float64)
                    key = roles[topic].channel or frame
                    if k.shape == (9,) and key not in out.calibrations:
                        out.calibrations[key] = {"K": k.reshape(3, 3), "width": int(_get(msg, "width", default=0)), "height": int(_get(msg, "height", default=0))}
                elif role is TopicRole.boxes:
                    out.boxes.append((message.log_time, msg))
                elif role is TopicRole.sample_info:
                    out.infos.append((message.log_time, msg))
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(path, topic, f"a complete {roles[topic].schema_name} message", record=f"log_time {message.log_time}", got=f"missing or bad field {exc}") from None
        out.maps.update(_map_attachments(path))
    out.odometry_frames = sorted({child for _, _, child, _, _ in odometry})
    for t, parent, child, trans, rot in odometry:
        if child not in out.tree.edges or out.tree.edges[child].parent == parent:
            out.tree.add(t, parent, child, trans, rot, False)
    out.tree.freeze()
    out.twists.sort()
    out.boxes.sort(key=lambda b: b[0])
    out.infos.sort(key=lambda b: b[0])
    return out


def _map_attachments(path: Path) -> dict[str, list[MapElement]]:
    maps: dict[str, list[MapElement]] = {}
    try:
        with open(path, "rb") as fh:
            for att in SeekingReader(fh).iter_attachments():
                if att.media_type == MAP_ATTACHMENT_MEDIA_TYPE:
                    elements = frame_to_map(pl.read_parquet(io.BytesIO(att.data)))
                    for e in elements:
                        maps.setdefault(e.map_id, []).append(e)
    except _READ_ERRORS as exc:
        raise _corrupt(path, exc) from None
    return maps


def _scene_window(paths: Sequence[Path], listing: Sequence[TopicListing], scene_token: str) -> _Window:
    """Log-time range (ns) holding one exported scene: its sample-info times widened by the
    ego past/future horizons and half a second for sensors."""
    topics = [t.topic for t in listing if t.role is TopicRole.sample_info]
    times = [m.log_time for p in paths for _, _, m in _iter_messages(p, topics) if json.loads(m.data).get("scene_token") == scene_token]
    return _widen(min(times), max(times)) if times else None


def _widen(first: int, last: int) -> tuple[int, int]:
    return first + int((PAST_TIMES_S[0] - 0.5) * _NS), last + int((FUTURE_TIMES_S[-1] + 0.5) * _NS)


def _keyframe_times(times: Sequence[int], rate_hz: float) -> list[int]:
    """Thin sorted times to at most ``rate_hz``: keep a time once a period (less 10 %) has passed."""
    period = _NS / rate_hz
    kept: list[int] = []
    for t in sorted(times):
        if not kept or t - kept[-1] >= 0.9 * period:
            kept.append(t)
    return kept


def _nearest(refs: Sequence[_MessageRef], times: NDArray[np.int64], t: int, tol_ns: float) -> _MessageRef | None:
    """The message of ``refs`` (sorted by log time, ``times``) nearest to ``t``, if within ``tol_ns``."""
    if not len(refs):
        return None
    i = int(np.searchsorted(times, t))
    best = min((j for j in (i - 1, i) if 0 <= j < len(refs)), key=lambda j: abs(int(times[j]) - t))
    return refs[best] if abs(int(times[best]) - t) <= tol_ns else None


def _metadata(entity: Any) -> dict[str, str]:
    return {str(_get(kv, "key")): str(_get(kv, "value")) for kv in _get(entity, "metadata", default=[]) or []}


def _float(text: str | None, default: float) -> float:
    try:
        return default if text is None or text == "" else float(text)
    except ValueError:
        return default


def read_recording(
    files: Sequence[str | Path],
    options: ReadOptions = ReadOptions(),
    *,
    scene_token: str | None = None,
    scene_name: str | None = None,
    window: tuple[int, int] | None = None,
) -> RecordingData:
    """Convert one recording (its split files, in order) into samples.

    Parameters
    ----------
    files
        The ``.mcap`` files of the recording.
    options
        Topic mapping, keyframe rate, frame names, split.
    scene_token
        Of a file with several exported scenes: read only the keyframes of this scene.
    scene_name
        The scene token given to samples without sample info (default: the first file's stem).
    window
        Log-time range (ns) holding ``scene_token``'s messages, if known (else found from the sample info).

    Returns
    -------
    RecordingData
        No samples (and the listing) when the recording has no ego pose stream.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from mcap.writer import Writer
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "empty.mcap"
    >>> with open(path, "wb") as fh:
    ...     w = Writer(fh); w.start(); w.finish()
    >>> read_recording([path]).samples
    ()
    """
    paths = [Path(f) for f in files]
    listing = list_topics(paths, options.mapping)
    decoders = _Decoders()
    if scene_token is not None and window is None:
        window = _scene_window(paths, listing, scene_token)
    got = _collect(paths, listing, decoders, window)
    scene = scene_name or paths[0].stem
    by_role: dict[TopicRole, list[TopicListing]] = defaultdict(list)
    for t in listing:
        if t.role is not None:
            by_role[t.role].append(t)
    ego = options.ego_frame
    if not got.tree.has(ego) and got.odometry_frames:
        ego = got.odometry_frames[0]  # the odometry's child frame is the vehicle
    if not got.tree.has(ego):
        return RecordingData((), {}, {}, listing)
    root = got.tree.root(ego)
    world = options.map_frame if options.map_frame in got.tree.ancestors(ego) else root
    period_ns = _NS / options.rate_hz
    tol_ns = 0.5 * period_ns

    infos = [(t, i) for t, i in got.infos if scene_token is None or i.get("scene_token") == scene_token]
    if infos:
        keyframes = [(_stamp_ns(i["timestamp"]) if "timestamp" in i else t, t, i) for t, i in infos]
    else:
        reference = next((by_role[r][0].topic for r in (TopicRole.lidar, TopicRole.camera) if by_role.get(r)), None)
        if reference is not None:
            ref_times = [r.log_time for r in got.sensor_times.get(reference, [])]
        elif got.boxes:
            ref_times = [t for t, _ in got.boxes]
        else:
            pose_frames = [f for f in got.tree.ancestors(ego)[:-1] if not got.tree.edges[f].static]
            ref_times = got.tree.times(pose_frames[0]).tolist() if pose_frames else []
        keyframes = [(t, t, None) for t in _keyframe_times(ref_times, options.rate_hz)]

    cameras = sorted(by_role.get(TopicRole.camera, []), key=lambda t: t.channel)
    lidars = by_role.get(TopicRole.lidar, [])
    sensor_refs = {top.topic: sorted(got.sensor_times.get(top.topic, []), key=lambda r: r.log_time) for top in [*cameras, *lidars]}
    sensor_clock = {topic: np.array([r.log_time for r in refs], dtype=np.int64) for topic, refs in sensor_refs.items()}
    chosen: list[dict[str, tuple[str, int]]] = []  # per keyframe: topic -> (topic, log_time) of its message
    for _, t_log, _ in keyframes:
        picks = {}
        for top in [*cameras, *lidars]:
            ref = _nearest(sensor_refs[top.topic], sensor_clock[top.topic], t_log, tol_ns)
            if ref is not None:
                picks[top.topic] = (ref.topic, ref.log_time)
        chosen.append(picks)
    decoded = _decode_sensors(paths, listing, {key for picks in chosen for key in picks.values()}, decoders, window)

    def ego_pose(t: int, hold_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool] | None:
        return got.tree.pose(ego, world, t, hold_ns)

    drafts = []
    for k, (t_key, t_log, info) in enumerate(keyframes):
        sensors = {topic: decoded[key] for topic, key in chosen[k].items()}
        if infos:
            t_key_sample = t_key
        else:
            ref_topic = next((top.topic for top in [*lidars, *cameras] if top.topic in sensors), None)
            t_key_sample = sensors[ref_topic][0] if ref_topic is not None else t_key
        pose = ego_pose(t_key_sample, int(POSE_HOLD_S * _NS))
        if pose is None or not pose[2]:
            continue  # no ego pose at this keyframe
        drafts.append((t_key_sample, t_log, info, pose, sensors))

    tokens = [
        str(info["token"]) if info is not None else f"{scene}-{i:04d}"
        for i, (_, _, info, _, _) in enumerate(drafts)
    ]
    payloads: dict[str, bytes] = {}
    samples = []
    box_tracks = _box_tracks(got, drafts, tol_ns, ego, world)
    key_times = np.array([d[0] for d in drafts], dtype=np.int64)
    for i, (t_key, t_log, info, (trans, rot, _), sensors) in enumerate(drafts):
        info = info or {}
        scene_tok = str(info.get("scene_token", scene))
        origin = np.array([trans[0], trans[1], float(yaw_from_quaternion(rot))])
        past = _trajectory(ego_pose, t_key, PAST_TIMES_S, origin)
        future = _trajectory(ego_pose, t_key, FUTURE_TIMES_S, origin)
        velocity, accel, yaw_rate = _motion(got, ego_pose, t_key, rot)
        if "velocity" in info:
            velocity, accel, yaw_rate = np.asarray(info["velocity"], float), np.asarray(info["acceleration"], float), float(info["yaw_rate"])
        refs = []
        source = info.get("dataset", SourceDataset.mcap.value)
        for top in [*cameras, *lidars]:
            if top.topic not in sensors:
                continue
            t_sensor, frame, data, fmt, size = sensors[top.topic]
            mount = got.tree.pose(frame, ego, t_sensor, -1) if frame else None
            sensor_to_ego = Pose.identity() if mount is None else Pose(mount[0], mount[1])
            rel = f"{scene_tok}/{top.channel}/{tokens[i]}.{fmt}"
            payloads[rel] = data
            if top.role is TopicRole.lidar:
                # the one lidar topic is the reference LiDAR whatever source the recording was exported from
                refs.append(SensorRef(top.channel, SensorModality.lidar, payload_path(rel), fmt, t_sensor // 1000, sensor_to_ego, role=SensorRole.reference_lidar))
            else:
                calib = got.calibrations.get(top.channel) or got.calibrations.get(frame)
                if calib is None and len(got.calibrations) == 1 and len(cameras) == 1:
                    calib = next(iter(got.calibrations.values()))
                width, height = (calib["width"], calib["height"]) if calib and calib["width"] else size()
                refs.append(SensorRef(top.channel, SensorModality.camera, payload_path(rel), fmt, t_sensor // 1000, sensor_to_ego, width, height,
                                      None if calib is None else calib["K"], role=_camera_role(source, top.channel)))  # fmt: skip
        map_id = info.get("map_id")
        try:
            sample = Sample(
                token=tokens[i],
                dataset=SourceDataset(info.get("dataset", SourceDataset.mcap.value)),
                split=str(info.get("split", options.split)),
                scene_token=scene_tok,
                log_name=str(info.get("log_name", scene)),
                map_location=str(info.get("map_location", "")),
                timestamp_us=t_key // 1000,
                frame_index=int(info.get("frame_index", i)),
                ego=EgoState(Pose(trans, rot), velocity, accel, yaw_rate),
                prev_token=info["prev_token"] if "token" in info else (tokens[i - 1] if i > 0 else None),
                next_token=info["next_token"] if "token" in info else (tokens[i + 1] if i + 1 < len(tokens) else None),
                map_id=map_id if map_id in got.maps else None,
                command=info["command"] if "command" in info else command_from_future(future),  # a plain recording logs no command
                prompt=str(info.get("prompt", "")),
                ego_past=past,
                ego_future=future,
                route_lane_ids=tuple(info.get("route_lane_ids", ())),
                traffic_lights=tuple(TrafficLight(tl["lane_connector_id"], tl["state"]) for tl in info.get("traffic_lights", ())),
                boxes=tuple(_boxes(box_tracks, key_times, i, tokens[i], origin, trans, rot)),
                sensors=tuple(refs),
            )
        except (KeyError, TypeError, ValueError) as exc:  # a hand-edited sample-info or box-metadata field
            raise InputError(paths[0], SAMPLE_INFO_SCHEMA, "sample fields of the schema's types", record=tokens[i], got=f"{type(exc).__name__}: {exc}"[:200]) from None
        samples.append(sample)
    used_maps = {s.map_id for s in samples if s.map_id is not None}
    return RecordingData(tuple(samples), payloads, {m: got.maps[m] for m in sorted(used_maps)}, listing)


def _decode_sensors(
    paths: Sequence[Path], listing: Sequence[TopicListing], wanted: set[tuple[str, int]], decoders: _Decoders, window: _Window
) -> dict[tuple[str, int], Any]:
    """(stamp ns, frame id, payload bytes, format, size()) of each wanted sensor message."""
    by_topic = {t.topic: t for t in listing}
    topics = sorted({t for t, _ in wanted})
    out: dict[tuple[str, int], Any] = {}
    if not topics:
        return out
    for path in paths:
        for schema, channel, message in _iter_messages(path, topics, window):
            key = (channel.topic, message.log_time)
            if key not in wanted or key in out:
                continue
            msg = decoders.decode(path, schema, channel, message.data, message.log_time)
            kind = _KINDS[normalise_schema_name(by_topic[channel.topic].schema_name)]
            try:
                t, frame = _header(msg)
                t = message.log_time if t is None else t
                if by_topic[channel.topic].role is TopicRole.lidar:
                    data, fmt = encode_pcd_bin(_decode_cloud(kind, msg, path, channel.topic)), PCD_BIN_FORMAT
                    out[key] = (t, frame, data, fmt, lambda: (0, 0))
                else:
                    data, fmt = _decode_image(kind, msg, path, channel.topic)
                    out[key] = (t, frame, data, fmt, lambda d=data: _image_size(d))
            except InputError:
                raise
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(path, channel.topic, "a complete sensor message", record=f"log_time {message.log_time}", got=f"missing or bad field {exc}") from None
    return out


def _camera_role(source: str, channel: str) -> SensorRole:
    """Front camera: the ``cam_front`` topic role (channel ``CAM_FRONT``), or the front channel of the
    source an exported recording came from (``CAM_F0`` of a NAVSIM dataset, say)."""
    if channel == ROLE_CHANNELS[SourceDataset.mcap][SensorRole.front_camera]:
        return SensorRole.front_camera
    try:
        return default_sensor_role(source, channel, SensorModality.camera)
    except ValueError:  # an unknown source name: the Sample constructor reports it
        return SensorRole.other


def _trajectory(ego_pose: Callable[[int, int], Any], t_key: int, offsets_s: NDArray[np.float64], origin: NDArray[np.float64]) -> Trajectory:
    poses = np.zeros((len(offsets_s), 3))
    valid = np.zeros(len(offsets_s), dtype=bool)
    for j, dt in enumerate(offsets_s):
        p = ego_pose(t_key + int(round(dt * _NS)), 0)
        if p is not None and p[2]:
            poses[j] = [p[0][0], p[0][1], float(yaw_from_quaternion(p[1]))]
            valid[j] = True
    local = se2_to_frame(poses, origin)
    local[~valid] = 0.0
    return Trajectory(local, valid)


def _motion(got: _Collected, ego_pose: Callable[[int, int], Any], t: int, rot: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Ego-frame velocity (2,), acceleration (2,) and yaw rate at ``t``: from odometry twists when
    present, else central differences of the pose stream over +-0.25 s; zeros where unknown."""
    half = _NS // 4
    if got.twists:
        tw = np.asarray(got.twists, dtype=np.float64)
        times = tw[:, 0]

        def at(tt: float) -> NDArray[np.float64]:
            return np.array([np.interp(tt, times, tw[:, c]) for c in (1, 2, 3)])

        v = at(t)
        a = (at(t + half)[:2] - at(t - half)[:2]) / (2 * half / _NS) if times[0] <= t - half and t + half <= times[-1] else np.zeros(2)
        return v[:2], a, float(v[2])
    before, after = ego_pose(t - half, 0), ego_pose(t + half, 0)
    if before is None or after is None or not (before[2] and after[2]):
        return np.zeros(2), np.zeros(2), 0.0
    dt = 2 * half / _NS
    r = quaternion_to_matrix(rot)[:2, :2]
    v_global = (after[0][:2] - before[0][:2]) / dt
    yaw_rate = float(wrap_angle(yaw_from_quaternion(after[1]) - yaw_from_quaternion(before[1]))) / dt
    return r.T @ v_global, np.zeros(2), yaw_rate


@dataclass(frozen=True, slots=True)
class _TrackedBox:
    entity: str
    meta: dict[str, str]
    center: NDArray[np.float64]  # global
    yaw: float  # global
    size: NDArray[np.float64]


def _box_tracks(got: _Collected, drafts: Sequence[Any], tol_ns: float, ego: str, world: str) -> list[list[_TrackedBox]]:
    """Per keyframe, its boxes (cubes of the nearest SceneUpdate) in the global frame."""
    out: list[list[_TrackedBox]] = []
    times = np.array([t for t, _ in got.boxes], dtype=np.int64)
    for t_key, t_log, _, _, _ in drafts:
        boxes: list[_TrackedBox] = []
        frames: dict[tuple[str, int], Any] = {}  # (frame, stamp) -> (translation, rotation matrix, yaw) in the world
        if len(times):
            j = int(np.argmin(np.abs(times - t_log)))
            if abs(int(times[j]) - t_log) <= tol_ns:
                for entity in _get(got.boxes[j][1], "entities", default=[]) or []:
                    stamp, frame = _header(entity)
                    key = (frame or ego, t_key if stamp is None else stamp)
                    if key not in frames:
                        tf = got.tree.pose(key[0], world, key[1], -1)
                        frames[key] = None if tf is None else (tf[0], quaternion_to_matrix(tf[1]), tf[1])
                    if frames[key] is None:
                        continue
                    f_trans, f_rot, f_quat = frames[key]
                    meta = _metadata(entity)
                    cubes = list(_get(entity, "cubes", default=[]) or [])
                    for c, cube in enumerate(cubes):
                        pos, q = _pose(_get(cube, "pose", default=None))
                        center = f_trans + f_rot @ pos
                        yaw = float(yaw_from_quaternion(quaternion_multiply(f_quat, q)))
                        eid = str(_get(entity, "id", default=""))
                        boxes.append(_TrackedBox(eid if len(cubes) == 1 else f"{eid}-{c}", meta, center, yaw, _vec3(_get(cube, "size"))))
        out.append(boxes)
    return out


def _category(value: str | None) -> Category:
    try:
        return Category(value)
    except ValueError:
        return Category.other  # no label map for MCAP: an unknown label is "other"; source_label keeps it


#: How close (ns) a keyframe must be to a future time to supply a track's future pose there.
_FUTURE_MATCH_NS = 50_000_000


def _boxes(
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
        target = int(key_times[i]) + int(round(dt * _NS))
        m = int(np.argmin(np.abs(key_times - target)))
        later.append(tracks[m] if abs(int(key_times[m]) - target) <= _FUTURE_MATCH_NS else [])
    for b in tracks[i]:
        center = ego_r.T @ (b.center - ego_t)
        meta = b.meta
        track = meta.get("track_id", b.entity)
        if "future" in meta:
            fut = Trajectory(np.asarray(json.loads(meta["future"]), float).reshape(FUTURE_STEPS, 3), np.asarray(json.loads(meta["future_valid"]), bool))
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
                velocity=np.array([_float(meta.get("velocity_x"), float("nan")), _float(meta.get("velocity_y"), float("nan"))]),
                num_lidar_points=int(_float(meta.get("num_lidar_points"), -1)),
                num_radar_points=int(_float(meta.get("num_radar_points"), -1)),
                attribute=meta.get("attribute", ""),
                visibility=meta.get("visibility", ""),
                future=fut,
            )
        )
    return boxes


# --------------------------------------------------------------------------------------
# the adapter
# --------------------------------------------------------------------------------------


def _natural_key(path: Path) -> list[Any]:
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", path.name)]


def discover_recordings(src: str | Path) -> list[tuple[str, tuple[Path, ...]]]:
    """(recording id, files) of every recording under ``src``: the file itself, each rosbag2
    folder (``metadata.yaml`` beside its split ``.mcap`` files) as one, each other ``.mcap`` alone."""
    src = Path(src)
    if src.is_file():
        return [(src.stem, (src,))]
    if not src.is_dir():
        raise InputError(src, None, "an .mcap file or a folder of recordings")
    out = []
    bag_dirs = sorted({p.parent for p in src.rglob("metadata.yaml")})
    for d in bag_dirs:
        files = tuple(sorted(d.glob("*.mcap"), key=_natural_key))
        if files:
            out.append((d.relative_to(src).as_posix() if d != src else d.name, files))
    for f in sorted(src.rglob("*.mcap")):
        if f.parent not in bag_dirs:
            out.append((f.relative_to(src).with_suffix("").as_posix(), (f,)))
    return sorted(out)


def _exported_scenes(path: Path) -> dict[str, _Window]:
    """Scene token -> log-time window (:func:`_scene_window`) of each scene of a file written by
    ``export-mcap`` (empty for any other file)."""
    try:
        topics = [c.topic for c in read_channels(path) if normalise_schema_name(c.schema_name) == SAMPLE_INFO_SCHEMA]
        times: dict[str, list[int]] = defaultdict(list)
        for _, _, message in _iter_messages(path, topics) if topics else ():
            times[str(json.loads(message.data).get("scene_token"))].append(message.log_time)
    except (InputError, json.JSONDecodeError, AttributeError):
        return {}  # convert_scene reports a corrupt file as a skipped scene
    return {scene: _widen(min(t), max(t)) for scene, t in sorted(times.items(), key=lambda kv: min(kv[1]))}


class McapAdapter(Adapter):
    """Every recording under ``src`` (see :func:`discover_recordings`), read with ``options``."""

    name = "mcap"

    def __init__(self, src: str | Path, options: ReadOptions = ReadOptions()) -> None:
        if options.rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {options.rate_hz}")
        self.src = Path(src)
        self.options = options
        self._recordings = dict(discover_recordings(self.src))
        self._scene_index: dict[str, tuple[str, str | None, _Window]] | None = None

    def source_info(self) -> SourceInfo:
        return SourceInfo(SourceDataset.mcap.value, ADAPTER_VERSION, str(self.src.resolve()), self.options.to_options())

    def recordings(self) -> dict[str, tuple[Path, ...]]:
        return dict(self._recordings)

    def _index(self) -> dict[str, tuple[str, str | None, _Window]]:
        """Scene id -> (recording id, scene token and log-time window of an exported file's scene or
        ``None``); a scene id is the samples' ``scene_token``: the exported scene's own, else the recording id."""
        if self._scene_index is None:
            index: dict[str, tuple[str, str | None, _Window]] = {}
            for rid, files in self._recordings.items():
                exported = _exported_scenes(files[0]) if len(files) == 1 else {}
                entries = [(scene, (rid, scene, w)) for scene, w in exported.items()] or [(rid.replace("/", "__"), (rid, None, None))]
                for scene, entry in entries:
                    if scene in index:
                        raise InputError(files[0], "scene_token", "scene tokens found in one recording only", record=scene, got=f"also in {index[scene][0]}")
                    index[scene] = entry
            self._scene_index = index
        return self._scene_index

    def scenes(self) -> list[str]:
        return sorted(self._index())

    def convert_scene(self, scene_id: str) -> SceneData:
        rid, token, window = self._index()[scene_id]
        data = read_recording(self._recordings[rid], self.options, scene_token=token, scene_name=scene_id, window=window)
        return SceneData(data.samples, data.maps, data.payloads)
