"""Topic roles: which topics of a recording the adapter reads, and as what.

Understood messages, by schema name:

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

Examples
--------
>>> parse_topic_mapping(["lidar=/points", "cam_front=/camera/image/compressed"])
(('lidar', '/points'), ('cam_front', '/camera/image/compressed'))
>>> camera_channel("/camera/front_left/image_raw/compressed")
'CAM_FRONT_LEFT'
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from mcap.reader import NonSeekingReader, SeekingReader
from mcap.records import Channel, Schema

from cmmi_bench.adapters.mcap.files import READ_ERRORS, check_complete, corrupt_file_error
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.mcap_layout import SAMPLE_INFO_SCHEMA

#: The store channel of the LiDAR topic (nuScenes naming, as the synthetic world uses).
LIDAR_CHANNEL = "LIDAR_TOP"


class TopicRole(str, Enum):
    """What the adapter uses a topic for."""

    lidar = "lidar"
    camera = "camera"
    calibration = "calibration"
    odometry = "odometry"
    tf = "tf"
    boxes = "boxes"
    sample_info = "sample_info"


class MessageKind(str, Enum):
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
KIND_OF_SCHEMA: Mapping[str, MessageKind] = {
    "sensor_msgs/PointCloud2": MessageKind.pointcloud2,
    "foxglove.PointCloud": MessageKind.foxglove_pointcloud,
    "sensor_msgs/CompressedImage": MessageKind.compressed_image,
    "foxglove.CompressedImage": MessageKind.compressed_image,
    "sensor_msgs/Image": MessageKind.raw_image,
    "foxglove.RawImage": MessageKind.raw_image,
    "sensor_msgs/CameraInfo": MessageKind.camera_info,
    "foxglove.CameraCalibration": MessageKind.camera_info,
    "tf2_msgs/TFMessage": MessageKind.tf,
    "foxglove.FrameTransform": MessageKind.tf,
    "foxglove.FrameTransforms": MessageKind.tf,
    "nav_msgs/Odometry": MessageKind.odometry,
    "foxglove.SceneUpdate": MessageKind.scene_update,
    SAMPLE_INFO_SCHEMA: MessageKind.sample_info,
}
_ROLE_OF_KIND: Mapping[MessageKind, TopicRole] = {
    MessageKind.pointcloud2: TopicRole.lidar,
    MessageKind.foxglove_pointcloud: TopicRole.lidar,
    MessageKind.compressed_image: TopicRole.camera,
    MessageKind.raw_image: TopicRole.camera,
    MessageKind.camera_info: TopicRole.calibration,
    MessageKind.tf: TopicRole.tf,
    MessageKind.odometry: TopicRole.odometry,
    MessageKind.scene_update: TopicRole.boxes,
    MessageKind.sample_info: TopicRole.sample_info,
}
#: (message encoding, schema encoding) pairs this adapter decodes.
_DECODABLE = frozenset({("cdr", "ros2msg"), ("protobuf", "protobuf"), ("json", "jsonschema"), ("json", "")})
_MAPPING_ROLES = ("lidar", "odom", "tf", "boxes")
_CAMERA_WORDS = frozenset(
    {
        "cam",
        "camera",
        "cameras",
        "image",
        "image_raw",
        "image_rect",
        "image_color",
        "image_rect_color",
        "compressed",
        "raw",
        "rgb",
        "color",
    }
)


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
            raise ValueError(
                f"unknown role {role!r} in {pair!r}: expected one of {', '.join(_MAPPING_ROLES)}, cam_<name>, "
                "calib_<name>"
            )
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


def read_channels(path: Path) -> list[_Channel]:
    """Every channel of one MCAP file with its schema and message count (from the summary,
    or from a full scan when the file has no summary). :class:`InputError` if corrupt."""
    check_complete(path)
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
    except READ_ERRORS as exc:
        raise corrupt_file_error(path, exc) from None


def _channel(ch: Channel, schema: Schema | None, count: int | None) -> _Channel:
    return _Channel(
        ch.topic,
        "" if schema is None else schema.name,
        "" if schema is None else schema.encoding,
        ch.message_encoding,
        count,
    )


def _merge_channels(per_file: Sequence[Sequence[_Channel]]) -> list[_Channel]:
    """Channels of split files of one recording, one per topic, counts summed."""
    merged: dict[str, _Channel] = {}
    for channels in per_file:
        for ch in channels:
            old = merged.get(ch.topic)
            if old is None:
                merged[ch.topic] = ch
            else:
                count = (
                    None
                    if old.message_count is None or ch.message_count is None
                    else old.message_count + ch.message_count
                )
                merged[ch.topic] = _Channel(
                    old.topic, old.schema_name, old.schema_encoding, old.message_encoding, count
                )
    return list(merged.values())


def _kind(ch: _Channel) -> MessageKind | None:
    return KIND_OF_SCHEMA.get(normalise_schema_name(ch.schema_name))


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
            raise InputError(
                None,
                f"--topic {role}",
                f"a topic of the recording ({', '.join(sorted(by_topic)) or 'none'})",
                got=topic,
            )
        ch = by_topic[topic]
        kind = _kind(ch)
        wanted = {
            "lidar": TopicRole.lidar,
            "odom": TopicRole.odometry,
            "tf": TopicRole.tf,
            "boxes": TopicRole.boxes,
        }.get(role)
        if wanted is None:
            wanted = TopicRole.camera if role.startswith("cam_") else TopicRole.calibration
        if kind is None or _ROLE_OF_KIND[kind] is not wanted:
            raise InputError(
                None,
                f"--topic {role}",
                f"a topic whose schema is a {wanted.value} message",
                record=topic,
                got=ch.schema_name or "no schema",
            )
        channel = (
            LIDAR_CHANNEL
            if wanted is TopicRole.lidar
            else ("CAM_" + role.split("_", 1)[1].upper() if role.startswith(("cam_", "calib_")) else "")
        )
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
    for ch in sorted(
        candidates.get(TopicRole.camera, []), key=lambda c: (_kind(c) is not MessageKind.compressed_image, c.topic)
    ):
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
        picked: tuple[TopicRole | None, str] = chosen.get(ch.topic, (None, ""))
        listed_role, channel = picked
        listing.append(
            TopicListing(
                ch.topic,
                ch.schema_name,
                ch.schema_encoding,
                ch.message_encoding,
                ch.message_count,
                listed_role,
                channel,
                reasons.get(ch.topic, ""),
            )
        )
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
