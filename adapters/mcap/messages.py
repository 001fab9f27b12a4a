"""Decoded messages: field access (ROS 2 objects, protobuf objects and JSON dicts alike), the
decoder of each channel, and the point clouds and images that sensor messages carry.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from mcap.decoder import DecoderFactory
from mcap.records import Channel, Schema
from numpy.typing import NDArray

from cmmi_bench.adapters.mcap.topics import MessageKind
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_to_matrix
from cmmi_bench.sensors.image import encode_png
from cmmi_bench.sensors.point_cloud import decode_packed_points

#: Nanoseconds per second: stamps and log times are integer nanoseconds.
NS_PER_S = 1_000_000_000

_MISSING = object()


def message_field(msg: Any, *names: str, default: Any = _MISSING) -> Any:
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


def stamp_ns(stamp: Any) -> int:
    """Nanoseconds of a ROS ``Time`` or a protobuf/JSON ``Timestamp``; a missing part is 0."""
    return int(message_field(stamp, "sec", "seconds", default=0)) * NS_PER_S + int(
        message_field(stamp, "nsec", "nanosec", "nanos", default=0)
    )


def stamp_and_frame(msg: Any) -> tuple[int | None, str]:
    """(stamp in ns or None, frame id) of a ROS header or a Foxglove ``timestamp``/``frame_id``."""
    header = message_field(msg, "header", default=None)
    if header is not None:
        return stamp_ns(message_field(header, "stamp")), str(message_field(header, "frame_id", default=""))
    stamp = message_field(msg, "timestamp", default=None)
    return (None if stamp is None else stamp_ns(stamp)), str(message_field(msg, "frame_id", default=""))


def _bytes(value: Any) -> bytes:
    if isinstance(value, str):
        return base64.b64decode(value)  # JSON encodes bytes fields as base64
    if isinstance(value, np.ndarray):
        return value.tobytes()
    return bytes(value)


def vector3_array(v: Any) -> NDArray[np.float64]:
    """(x, y, z) of a vector or point message; a missing component is 0."""
    return np.array(
        [
            float(message_field(v, "x", default=0.0)),
            float(message_field(v, "y", default=0.0)),
            float(message_field(v, "z", default=0.0)),
        ]
    )


def quaternion_array(v: Any) -> NDArray[np.float64]:
    """(w, x, y, z) of a ROS/Foxglove quaternion (x, y, z, w); a missing one is the identity."""
    if v is None:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.array(
        [
            float(message_field(v, "w", default=1.0)),
            float(message_field(v, "x", default=0.0)),
            float(message_field(v, "y", default=0.0)),
            float(message_field(v, "z", default=0.0)),
        ]
    )


def pose_arrays(p: Any) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(translation, rotation w-x-y-z) of a pose message; a missing pose is the identity."""
    if p is None:
        return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    return vector3_array(message_field(p, "position", default=None) or {}), quaternion_array(
        message_field(p, "orientation", default=None)
    )


class _JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        return json.loads if message_encoding == "json" else None


def _decoder_factories() -> list[DecoderFactory]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    return [_JsonDecoderFactory(), Ros2DecoderFactory(), ProtobufDecoderFactory()]


class MessageDecoders:
    """Decodes messages with the JSON, ROS 2 or protobuf decoder of their channel, chosen once per file and
    channel; a message that does not decode is an :class:`InputError`."""

    def __init__(self) -> None:
        self.factories = _decoder_factories()
        self.cache: dict[tuple[str, int], Callable[[bytes], Any]] = {}

    def decode(self, path: Path, schema: Schema | None, channel: Channel, data: bytes, log_time: int) -> Any:
        key = (str(path), channel.id)
        fn = self.cache.get(key)
        try:
            if fn is None:
                fn = next(
                    (
                        f
                        for f in (fac.decoder_for(channel.message_encoding, schema) for fac in self.factories)
                        if f is not None
                    ),
                    None,
                )
                if fn is None:
                    raise ValueError(f"no decoder for {channel.message_encoding}")
                self.cache[key] = fn
            return fn(data)
        except Exception as exc:  # any decoder failure is a malformed message of a topic we read
            raise InputError(
                path,
                channel.topic,
                f"a decodable {schema.name if schema else channel.message_encoding} message",
                record=f"log_time {log_time}",
                got=f"{type(exc).__name__}: {exc}"[:200],
            ) from None


# --------------------------------------------------------------------------------------
# sensor payloads
# --------------------------------------------------------------------------------------

# ROS PointField datatypes and Foxglove NumericType codes -> numpy kinds
_ROS_POINT_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_FOXGLOVE_NUMERIC_TYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}


def decode_point_cloud(kind: MessageKind, msg: Any, path: Path, topic: str) -> NDArray[np.float32]:
    """The ``(N, 5)`` points (:func:`~cmmi_bench.sensors.point_cloud.decode_packed_points`) of a ``PointCloud2``
    or a Foxglove ``PointCloud`` message, the latter moved by its ``pose`` into its frame."""
    data = _bytes(message_field(msg, "data"))
    if kind is MessageKind.pointcloud2:
        fields = {
            str(message_field(f, "name")): (
                int(message_field(f, "offset")),
                _ROS_POINT_TYPES.get(int(message_field(f, "datatype")), "u1"),
            )
            for f in message_field(msg, "fields")
        }
        width, height = int(message_field(msg, "width")), int(message_field(msg, "height"))
        step, row_step = int(message_field(msg, "point_step")), int(message_field(msg, "row_step"))
        if height > 1 and row_step != width * step:
            data = b"".join(data[r * row_step : r * row_step + width * step] for r in range(height))
        return decode_packed_points(
            data,
            fields,
            step,
            width * height,
            big_endian=bool(message_field(msg, "is_bigendian", default=False)),
            path=path,
            record=topic,
        )
    fields = {
        str(message_field(f, "name")): (
            int(message_field(f, "offset")),
            _FOXGLOVE_NUMERIC_TYPES.get(int(message_field(f, "type")), "u1"),
        )
        for f in message_field(msg, "fields")
    }
    stride = int(message_field(msg, "point_stride"))
    points = decode_packed_points(data, fields, stride, len(data) // stride if stride else 0, path=path, record=topic)
    trans, rot = pose_arrays(message_field(msg, "pose", default=None))
    if np.any(trans != 0.0) or np.any(rot != np.array([1.0, 0.0, 0.0, 0.0])):
        points[:, :3] = (points[:, :3].astype(np.float64) @ quaternion_to_matrix(rot).T + trans).astype(np.float32)
    return points


def decode_image(kind: MessageKind, msg: Any, path: Path, topic: str) -> tuple[bytes, str]:
    """(file bytes, format) of an image message: compressed bytes as they are, raw pixels as PNG."""
    data = _bytes(message_field(msg, "data"))
    if kind is MessageKind.compressed_image:
        if data[:8] == b"\x89PNG\r\n\x1a\n":
            return data, "png"
        if data[:2] == b"\xff\xd8":
            return data, "jpg"
        fmt = str(message_field(msg, "format", default="")).lower()
        return data, next((f for f in ("webp", "avif", "png") if f in fmt), "jpg")
    width, height, step = (
        int(message_field(msg, "width")),
        int(message_field(msg, "height")),
        int(message_field(msg, "step")),
    )
    encoding = str(message_field(msg, "encoding")).lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(encoding)
    if channels is None or len(data) < step * height or step < width * channels:
        raise InputError(
            path,
            "encoding",
            "an 8-bit rgb8/bgr8/rgba8/bgra8/mono8 image of step x height bytes",
            record=topic,
            got=f"{encoding}, {len(data)} bytes",
        )
    rows = np.frombuffer(data, dtype=np.uint8, count=step * height).reshape(height, step)[:, : width * channels]
    pixels = rows.reshape(height, width, channels)
    if channels == 1:
        rgb = np.repeat(pixels, 3, axis=2)
    elif encoding.startswith("bgr"):
        rgb = pixels[:, :, 2::-1]
    else:
        rgb = pixels[:, :, :3]
    return encode_png(np.ascontiguousarray(rgb)), "png"


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) of encoded image bytes; (0, 0) when OpenCV cannot decode them."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    return (0, 0) if img is None else (int(img.shape[1]), int(img.shape[0]))
