"""Bench2Drive: base-dataset clips and CARLA-leaderboard result files.

``cmmi-bench convert bench2drive SRC OUT`` takes either

* **clips** of the Bench2Drive base dataset (``SRC`` holds folders with ``anno/*.json.gz``),
  converted into the sample schema by :class:`Bench2DriveAdapter`; or
* **leaderboard results** (a merged ``*.json`` with ``_checkpoint.records``, or a folder of
  per-route leaderboard-2.0 ``checkpoint_endpoint.json`` files), turned by
  :func:`write_routes_table` into ``OUT/routes.parquet`` (one row per route record) and
  ``OUT/routes.json`` (what was read). Records are parsed by
  :func:`cmmi_bench.core.leaderboard.read_leaderboard_results`, the parser the closed-loop
  metrics use; this module only adds the scenario type and writes the table.

Clip layout and frames
----------------------
A clip, as ``tools/data_collect.py`` of Thinklab-SJTU/Bench2Drive writes it (``docs/anno.md``)::

    <clip>/anno/00000.json.gz         one JSON per frame, 10 Hz (CARLA's fixed 0.1 s step)
    <clip>/camera/rgb_front/00000.jpg (rgb_front_left, rgb_front_right, rgb_back, rgb_back_left, rgb_back_right)
    <clip>/lidar/00000.laz            LAS point format 0, points in the CARLA ego frame

CARLA's frames are **left-handed**: x forward, y right, z up, yaw in **degrees**, positive
clockwise seen from above; rotations are ``[pitch, roll, yaw]`` degrees. A point ``(x, y, z)``
is ``(x, -y, z)`` in this toolkit's right-handed frames, a yaw ``psi`` degrees is ``-radians(psi)``
and a 4x4 transform ``M`` becomes ``S M S`` with ``S = diag(1, -1, 1, 1)``.

The ego frame origin is the CARLA actor origin of the ego vehicle (the point its
``world2ego`` transform is relative to), **not** the rear axle: the clips do not record where
the axle is. Everything per sample is relative to that origin.

Fields mapped (per frame JSON; others are ignored)
--------------------------------------------------
* ``bounding_boxes[class == "ego_vehicle"]``: ``world2ego`` (4x4, CARLA world to ego) gives the
  ego pose; ``speed`` (forward speed, m/s) the longitudinal velocity (lateral velocity is not
  recorded and stored as 0); the top-level ``speed`` (speedometer) replaces it when absent.
* ``acceleration`` (IMU accelerometer, m/s^2, left-handed ego axes) -> ``(a_x, -a_y)``;
  ``angular_velocity`` (IMU gyroscope, rad/s) -> yaw rate ``-omega_z``.
* ``command_near`` (CARLA ``RoadOption``: 1 left, 2 right, 3 straight, 4 lane follow,
  5/6 lane change left/right) -> :class:`DrivingCommand` (left, right, straight, straight,
  left, right; anything else unknown).
* Every other ``bounding_boxes`` entry is a box: ``center`` (world, box centre) moved into the
  ego frame, ``2 * extent`` as size (CARLA extents are half sizes), heading ``-radians(rotation[2])``
  relative to the ego heading, ``id`` as track id, ``type_id`` as source label (unified by
  :func:`cmmi_bench.core.taxonomy.unify_carla`; parked "static" vehicles, whose ``type_id`` is a mesh
  path, by the vehicle kind named in that path), ``num_points`` as lidar point count, the
  vehicle ``state`` (``dynamic``/``static``) or the traffic-light state as attribute.
  Velocity: vehicles their recorded forward ``speed`` along the box heading; walkers the
  centred difference of their centres in the neighbouring frames (CARLA reports 0 for walkers,
  ``docs/anno.md``), NaN without a neighbour; traffic lights and signs 0.
* ``traffic_light`` entries also give :class:`TrafficLight` states (``state`` 0 red, 1 yellow,
  2 green, CARLA's ``TrafficLightState``; 3 off and 4 unknown -> unknown), keyed by the light's
  actor id, since the clips carry no lane graph.
* ``sensors.CAM_*``: ``intrinsic`` (3x3) and ``image_size_x/y`` and ``cam2ego`` (CARLA ego from
  UE4 camera axes) -> ``sensor_to_ego`` of the optical camera frame (x right, y down, z forward):
  ``S @ cam2ego @ U`` with ``U`` the optical-to-UE4 axis permutation.
* ``lidar/<frame>.laz`` is referenced with format :data:`LIDAR_FORMAT`: its points are already
  in the (left-handed) CARLA ego frame, so ``sensor_to_ego`` is the identity and
  :func:`cmmi_bench.sensors.point_cloud.decode_point_cloud` returns them in the right-handed ego frame (y negated).

Keyframes are every ``stride``-th frame (default 5: 2 Hz); ego past/future and box futures
come from the 10 Hz frames 0.5 s apart (valid where the frame exists).

Examples
--------
>>> carla_to_right_handed(np.array([1.0, 2.0, 3.0])).tolist()
[1.0, -2.0, 3.0]
"""

from __future__ import annotations

import gzip
import json
import math
import re
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from numpy.typing import NDArray

from cmmi_bench.core import atomic
from cmmi_bench.core.adapter import Adapter, SceneData, SensorFiles
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import matrix_to_quaternion, se2_to_frame, wrap_angle
from cmmi_bench.core.leaderboard import LeaderboardResults, read_leaderboard_results
from cmmi_bench.core.schema import (
    FUTURE_TIMES_S,
    PAST_TIMES_S,
    Box3D,
    DrivingCommand,
    EgoState,
    Pose,
    Sample,
    SensorModality,
    SensorRef,
    SensorRole,
    SourceDataset,
    TrafficLight,
    TrafficLightState,
    Trajectory,
    default_sensor_role,
)
from cmmi_bench.core.store import SourceInfo
from cmmi_bench.core.taxonomy import Category, UnknownLabel, unify_carla
from cmmi_bench.sensors.image import check_jpeg_whole
from cmmi_bench.sensors.point_cloud import PointCloudFormat

#: The clip layout version this adapter reads (Bench2Drive ``tools/data_collect.py``).
BENCH2DRIVE_CLIP_VERSION = "base-v0"
#: CARLA's fixed simulation step in Bench2Drive data collection.
FRAME_RATE_HZ = 10
#: ``SensorRef.format`` of the clip LiDAR files: LAZ with points in CARLA's left-handed ego frame.
LIDAR_FORMAT = PointCloudFormat.laz_carla.value
LIDAR_CHANNEL = "LIDAR_TOP"
ROUTES_FILE = "routes.parquet"
ROUTES_SUMMARY_FILE = "routes.json"
#: Camera channel -> image folder under ``camera/`` (the six cameras Bench2Drive models use).
CAMERA_FOLDERS: Mapping[str, str] = {
    "CAM_FRONT": "rgb_front",
    "CAM_FRONT_LEFT": "rgb_front_left",
    "CAM_FRONT_RIGHT": "rgb_front_right",
    "CAM_BACK": "rgb_back",
    "CAM_BACK_LEFT": "rgb_back_left",
    "CAM_BACK_RIGHT": "rgb_back_right",
}
#: CARLA ``RoadOption`` value -> command.
ROAD_OPTION_COMMANDS: Mapping[int, DrivingCommand] = {
    1: DrivingCommand.left,
    2: DrivingCommand.right,
    3: DrivingCommand.straight,
    4: DrivingCommand.straight,
    5: DrivingCommand.left,
    6: DrivingCommand.right,
}
#: CARLA ``TrafficLightState`` value -> state (3 = Off and 4 = Unknown are unknown).
TRAFFIC_LIGHT_STATES: Mapping[int, TrafficLightState] = {
    0: TrafficLightState.red,
    1: TrafficLightState.yellow,
    2: TrafficLightState.green,
}

#: ``S``: mirrors CARLA's left-handed axes into right-handed ones (and back).
MIRROR_Y = np.diag([1.0, -1.0, 1.0])
#: ``U``: optical camera axes (x right, y down, z forward) into UE4 camera axes (x forward, y right, z up).
UE4_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
_TOWN = re.compile(r"Town\d+[A-Za-z0-9]*")
#: What a converted frame keeps of its JSON, and of each actor entry.
_FRAME_KEYS = ("speed", "acceleration", "angular_velocity", "command_near", "sensors")
_ACTOR_KEYS = ("class", "id", "type_id", "base_type", "state", "speed", "num_points", "extent")
_STATIC_VEHICLE_KINDS = (
    ("Truck", Category.truck),
    ("Bus", Category.bus),
    ("Motorcycle", Category.motorcycle),
    ("Bicycle", Category.bicycle),
)


# --------------------------------------------------------------------------------------
# frames (pure functions)
# --------------------------------------------------------------------------------------


def carla_to_right_handed(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(..., 3)`` CARLA (left-handed) coordinates as right-handed ones: y negated."""
    flipped: NDArray[np.float64] = np.asarray(points, dtype=np.float64) * np.array([1.0, -1.0, 1.0])
    return flipped


def carla_transform_to_pose(parent_from_child: NDArray[np.floating[Any]]) -> Pose:
    """A CARLA 4x4 parent-from-child transform (left-handed frames) as a right-handed :class:`Pose`.

    Examples
    --------
    >>> yaw = np.radians(30.0)   # CARLA yaw +30 deg: clockwise seen from above
    >>> m = np.eye(4); m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]; m[:3, 3] = [1, 2, 3]
    >>> pose = carla_transform_to_pose(m)
    >>> pose.translation.tolist(), round(float(np.degrees(pose.yaw)), 9)
    ([1.0, -2.0, 3.0], -30.0)
    """
    m = np.asarray(parent_from_child, dtype=np.float64)
    rotation = MIRROR_Y @ m[:3, :3] @ MIRROR_Y
    return Pose(MIRROR_Y @ m[:3, 3], matrix_to_quaternion(rotation))


def camera_pose(cam2ego: NDArray[np.float64]) -> Pose:
    """``sensor_to_ego`` of the optical camera frame from Bench2Drive's ``cam2ego`` (CARLA ego from UE4 camera)."""
    m = np.asarray(cam2ego, dtype=np.float64)
    return Pose(MIRROR_Y @ m[:3, 3], matrix_to_quaternion(MIRROR_Y @ m[:3, :3] @ UE4_FROM_OPTICAL))


# --------------------------------------------------------------------------------------
# reading one clip
# --------------------------------------------------------------------------------------


def _number(value: Any, path: Path, field: str, record: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(path, field, "a finite number", record=record, got=repr(value)[:40])
    return float(value)


def _vector(value: Any, length: int, path: Path, field: str, record: str) -> NDArray[np.float64]:
    if not isinstance(value, (list, tuple)) or len(value) != length:
        raise InputError(path, field, f"a list of {length} numbers", record=record, got=repr(value)[:60])
    return np.array([_number(v, path, field, record) for v in value])


def _matrix(value: Any, path: Path, field: str, record: str) -> NDArray[np.float64]:
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise InputError(path, field, "a finite 4x4 matrix", record=record, got=repr(value)[:60])
    return m


def read_frame(path: Path) -> dict[str, Any]:
    """One ``anno/<frame>.json.gz`` as a dict (:class:`InputError` when unreadable or truncated)."""
    try:
        with gzip.open(path, "rt", encoding="utf-8") as fh:
            data = json.load(fh)
    except (
        OSError,
        EOFError,
        UnicodeDecodeError,
        json.JSONDecodeError,
        zlib.error,
    ) as exc:  # zlib.error: a corrupted deflate stream
        raise InputError(
            path, None, "a whole gzip-compressed JSON annotation", got=f"{type(exc).__name__}: {exc}"[:160]
        ) from None
    if not isinstance(data, dict) or not isinstance(data.get("bounding_boxes"), list):
        raise InputError(path, "bounding_boxes", "an annotation object with a bounding_boxes list")
    return data


@dataclass(frozen=True, slots=True)
class _Actor:
    """One non-ego entry of a frame, right-handed world frame."""

    entry: Mapping[str, Any]
    center: NDArray[np.float64]
    yaw: float


@dataclass(frozen=True, slots=True)
class _Frame:
    index: int
    path: Path
    data: Mapping[str, Any]
    ego: Pose
    ego_entry: Mapping[str, Any]
    actors: dict[str, _Actor]


def _parse_frame(index: int, path: Path) -> _Frame:
    data = read_frame(path)
    record = f"frame {index}"
    egos = [b for b in data["bounding_boxes"] if isinstance(b, Mapping) and b.get("class") == "ego_vehicle"]
    if len(egos) != 1:
        raise InputError(
            path, "bounding_boxes", "exactly one entry of class 'ego_vehicle'", record=record, got=str(len(egos))
        )
    world_from_ego = np.linalg.inv(
        _matrix(egos[0].get("world2ego"), path, "bounding_boxes.ego_vehicle.world2ego", record)
    )
    actors: dict[str, _Actor] = {}
    for entry in data["bounding_boxes"]:
        if not isinstance(entry, Mapping):
            raise InputError(path, "bounding_boxes", "objects", record=record, got=type(entry).__name__)
        if entry.get("class") == "ego_vehicle":
            continue
        actor_id = str(entry.get("id"))
        where = f"{record}, actor {actor_id}"
        center = carla_to_right_handed(_vector(entry.get("center"), 3, path, "center", where))
        yaw = -math.radians(_vector(entry.get("rotation"), 3, path, "rotation", where)[2])
        if actor_id in actors:
            raise InputError(path, "id", "one entry per actor id", record=where, got="two")
        actors[actor_id] = _Actor({key: entry[key] for key in _ACTOR_KEYS if key in entry}, center, yaw)
    kept = {key: data.get(key) for key in _FRAME_KEYS}  # a frame's JSON is mostly unused detail (bones, vertices)
    return _Frame(index, path, kept, carla_transform_to_pose(world_from_ego), {"speed": egos[0].get("speed")}, actors)


def _category(entry: Mapping[str, Any], path: Path, record: str) -> Category:
    type_id = str(entry.get("type_id", ""))
    if entry.get("class") == "vehicle" and not type_id.startswith("vehicle."):
        # parked vehicles are static meshes: their type_id is a mesh path naming the vehicle kind
        return next((category for kind, category in _STATIC_VEHICLE_KINDS if kind in type_id), Category.car)
    try:
        base_type = entry.get("base_type")
        return unify_carla(type_id, None if base_type is None else str(base_type))
    except UnknownLabel:
        raise InputError(
            path, "type_id", "a CARLA actor type of the taxonomy", record=record, got=repr(type_id)
        ) from None


def _traffic_light_state(value: Any) -> TrafficLightState:
    """CARLA's ``TrafficLightState`` as JSON wrote it (its integer value, or a name), else unknown."""
    if isinstance(value, str):
        names = {state.value: state for state in TrafficLightState}
        return names.get(value.lower(), TrafficLightState.unknown)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return TRAFFIC_LIGHT_STATES.get(int(value), TrafficLightState.unknown)
    return TrafficLightState.unknown


def _command(value: Any) -> DrivingCommand:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return ROAD_OPTION_COMMANDS.get(int(value), DrivingCommand.unknown)
    return DrivingCommand.unknown


def _frame_offsets(times_s: NDArray[np.float64]) -> list[int]:
    """Trajectory times (s) as offsets in 10 Hz frames."""
    return [int(round(t * FRAME_RATE_HZ)) for t in times_s]


def _se2(pose: Pose) -> NDArray[np.float64]:
    return np.array([pose.translation[0], pose.translation[1], pose.yaw])


class Bench2DriveAdapter(Adapter):
    """Bench2Drive base-dataset clips under ``root`` (any folder holding ``<clip>/anno/*.json.gz``).

    Parameters
    ----------
    root
        Folder of clips (searched recursively) or one clip; sensor paths are relative to it
        (to its parent for one clip).
    stride
        Keyframe every ``stride`` frames (10 Hz frames; 5 gives 2 Hz).
    split
        Split name stored in the samples.
    require_sensors
        A keyframe without its six camera images and its LiDAR file is bad input instead of
        being stored without them (and the absence counted in the manifest).
    """

    name = SourceDataset.bench2drive.value

    def __init__(self, root: str | Path, *, stride: int = 5, split: str = "", require_sensors: bool = False) -> None:
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.root = Path(root).resolve()
        self.base = self.root.parent if (self.root / "anno").is_dir() else self.root
        self.stride = int(stride)
        self.split = split
        self.require_sensors = bool(require_sensors)

    def source_info(self) -> SourceInfo:
        options = {"stride": self.stride, "split": self.split, "require_sensors": self.require_sensors}
        return SourceInfo(self.name, BENCH2DRIVE_CLIP_VERSION, str(self.root), options)

    @property
    def sensor_root(self) -> Path:
        return self.base

    def scenes(self) -> list[str]:
        """Clip folders (those with an ``anno/`` folder) relative to the sensor root, sorted."""
        if (self.root / "anno").is_dir():
            return [self.root.name]
        if not self.root.is_dir():
            return []
        return sorted(p.parent.relative_to(self.base).as_posix() for p in self.root.rglob("anno") if p.is_dir())

    def convert_scene(self, scene_id: str) -> SceneData:
        clip = self.base / scene_id
        files = {
            int(p.name.removesuffix(".json.gz")): p
            for p in (clip / "anno").glob("*.json.gz")
            if p.name.removesuffix(".json.gz").isdigit()
        }
        if not files:
            raise InputError(clip / "anno", None, "at least one <frame>.json.gz annotation")
        frames = {i: _parse_frame(i, files[i]) for i in sorted(files)}
        order = sorted(frames)
        keyframes = order[:: self.stride]
        town = _TOWN.search(scene_id)
        prefix = scene_id.replace("/", "__")
        tokens = [f"{prefix}_{i:05d}" for i in keyframes]
        samples = []
        sensor_files = SensorFiles(self.require_sensors)
        for k, i in enumerate(keyframes):
            frame = frames[i]
            samples.append(
                Sample(
                    token=tokens[k],
                    dataset=SourceDataset.bench2drive,
                    split=self.split,
                    scene_token=prefix,
                    log_name=prefix,
                    map_location=town.group(0) if town else "",
                    timestamp_us=i * 1_000_000 // FRAME_RATE_HZ,
                    frame_index=k,
                    ego=self._ego_state(frame, tokens[k]),
                    prev_token=tokens[k - 1] if k > 0 else None,
                    next_token=tokens[k + 1] if k + 1 < len(tokens) else None,
                    command=_command(frame.data.get("command_near")),
                    ego_past=self._ego_trajectory(frames, i, _frame_offsets(PAST_TIMES_S)),
                    ego_future=self._ego_trajectory(frames, i, _frame_offsets(FUTURE_TIMES_S)),
                    traffic_lights=tuple(
                        TrafficLight(actor_id, _traffic_light_state(a.entry.get("state")))
                        for actor_id, a in frame.actors.items()
                        if a.entry.get("class") == "traffic_light"
                    ),
                    boxes=self._boxes(frames, i, tokens[k]),
                    sensors=self._sensors(clip, scene_id, frame, tokens[k], sensor_files),
                )
            )
        return SceneData(samples, absent_sensors=tuple(sensor_files.absent))

    def _ego_state(self, frame: _Frame, record: str) -> EgoState:
        speed = frame.ego_entry.get("speed")
        if speed is None:  # fall back to the speedometer reading
            speed = frame.data.get("speed")
        speed = _number(speed, frame.path, "bounding_boxes.ego_vehicle.speed", record)
        acceleration = _vector(frame.data.get("acceleration"), 3, frame.path, "acceleration", record)
        angular = _vector(frame.data.get("angular_velocity"), 3, frame.path, "angular_velocity", record)
        return EgoState(
            frame.ego,
            np.array((speed, 0.0), dtype=np.float64),
            np.array((acceleration[0], -acceleration[1]), dtype=np.float64),
            -angular[2],
        )

    @staticmethod
    def _ego_trajectory(frames: Mapping[int, _Frame], i: int, offsets: Sequence[int]) -> Trajectory:
        origin = _se2(frames[i].ego)
        valid = np.array([i + d in frames for d in offsets])
        poses = np.zeros((len(offsets), 3))
        if valid.any():
            poses[valid] = se2_to_frame(
                np.stack([_se2(frames[i + d].ego) for d, v in zip(offsets, valid) if v]), origin
            )
        return Trajectory(poses, valid)

    def _boxes(self, frames: Mapping[int, _Frame], i: int, token: str) -> tuple[Box3D, ...]:
        frame = frames[i]
        ego = frame.ego
        origin = _se2(ego)
        to_ego = ego.matrix[:3, :3].T
        boxes = []
        for actor_id, actor in frame.actors.items():
            entry = actor.entry
            record = f"frame {i}, actor {actor_id}"
            center = to_ego @ (actor.center - ego.translation)
            yaw = float(wrap_angle(actor.yaw - ego.yaw))
            extent = _vector(entry.get("extent"), 3, frame.path, "extent", record)
            velocity_world = self._velocity(frames, i, actor_id, frame.path, record)
            velocity = (to_ego @ velocity_world)[:2]
            future = np.zeros((len(FUTURE_TIMES_S), 3))
            valid = np.zeros(len(FUTURE_TIMES_S), dtype=bool)
            for n, offset in enumerate(_frame_offsets(FUTURE_TIMES_S)):
                later = frames.get(i + offset)
                if later is not None and actor_id in later.actors:
                    a = later.actors[actor_id]
                    future[n] = se2_to_frame(np.array([a.center[0], a.center[1], a.yaw]), origin)
                    valid[n] = True
            if entry.get("class") == "traffic_light":
                attribute = _traffic_light_state(entry.get("state")).value
            else:
                attribute = str(entry.get("state", "")) if entry.get("class") == "vehicle" else ""
            points = entry.get("num_points", -1)
            boxes.append(
                Box3D(
                    token=f"{token}:{actor_id}",
                    track_id=actor_id,
                    category=_category(entry, frame.path, record),
                    source_label=str(entry.get("type_id", "")),
                    center=center,
                    size=2.0 * extent,
                    yaw=yaw,
                    velocity=velocity,
                    num_lidar_points=int(points)
                    if isinstance(points, (int, float)) and not isinstance(points, bool)
                    else -1,
                    attribute=attribute,
                    future=Trajectory(future, valid),
                )
            )
        return tuple(boxes)

    @staticmethod
    def _velocity(frames: Mapping[int, _Frame], i: int, actor_id: str, path: Path, record: str) -> NDArray[np.float64]:
        """World-frame (3,) velocity of an actor; see the module docstring for the rule per class."""
        actor = frames[i].actors[actor_id]
        kind = actor.entry.get("class")
        if kind in ("traffic_light", "traffic_sign"):
            return np.zeros(3)
        if kind == "vehicle":
            speed = _number(actor.entry.get("speed", 0.0), path, "speed", record)
            heading: NDArray[np.float64] = np.array([math.cos(actor.yaw), math.sin(actor.yaw), 0.0])
            return speed * heading
        neighbours = [j for j in (i - 1, i + 1) if j in frames and actor_id in frames[j].actors]
        if not neighbours:
            return np.full(3, np.nan)
        first, last = min(neighbours + [i]), max(neighbours + [i])
        dt = (last - first) / FRAME_RATE_HZ
        return (frames[last].actors[actor_id].center - frames[first].actors[actor_id].center) / dt

    def _sensors(
        self, clip: Path, scene_id: str, frame: _Frame, record: str, files: SensorFiles
    ) -> tuple[SensorRef, ...]:
        sensors = frame.data.get("sensors")
        if not isinstance(sensors, Mapping):
            raise InputError(frame.path, "sensors", "an object of sensor calibrations", record=record)
        timestamp = frame.index * 1_000_000 // FRAME_RATE_HZ
        refs = []
        for channel, folder in CAMERA_FOLDERS.items():
            rel = f"{scene_id}/camera/{folder}/{frame.index:05d}.jpg"
            calibration = sensors.get(channel)
            if not files.present(
                self.base / rel,
                sample_token=record,
                channel=channel,
                rel=rel,
                expected=f"the {channel} image",
                record=record,
            ):
                continue
            if not isinstance(calibration, Mapping):  # an image nothing says how to project is as good as absent
                files.missing(
                    frame.path,
                    sample_token=record,
                    channel=channel,
                    rel=rel,
                    expected=f"the {channel} calibration (sensors.{channel})",
                    record=record,
                    got="missing",
                )
                continue
            check_jpeg_whole(self.base / rel, record)
            k = np.array(calibration.get("intrinsic"), dtype=np.float64)
            if k.shape != (3, 3) or not np.isfinite(k).all():
                raise InputError(frame.path, f"sensors.{channel}.intrinsic", "a finite 3x3 matrix", record=record)
            width = int(_number(calibration.get("image_size_x"), frame.path, f"sensors.{channel}.image_size_x", record))
            height = int(
                _number(calibration.get("image_size_y"), frame.path, f"sensors.{channel}.image_size_y", record)
            )
            pose = camera_pose(_matrix(calibration.get("cam2ego"), frame.path, f"sensors.{channel}.cam2ego", record))
            refs.append(
                SensorRef(
                    channel,
                    SensorModality.camera,
                    rel,
                    "jpg",
                    timestamp,
                    pose,
                    width,
                    height,
                    k,
                    role=default_sensor_role(SourceDataset.bench2drive, channel, SensorModality.camera),
                )
            )
        rel = f"{scene_id}/lidar/{frame.index:05d}.laz"
        lidar = self.base / rel
        if files.present(
            lidar,
            sample_token=record,
            channel=LIDAR_CHANNEL,
            rel=rel,
            expected="the frame's LiDAR sweep",
            record=record,
        ):
            with open(lidar, "rb") as fh:
                if fh.read(4) != b"LASF":
                    raise InputError(lidar, None, "a LAS/LAZ file (signature LASF)", record=record)
            refs.append(
                SensorRef(
                    LIDAR_CHANNEL,
                    SensorModality.lidar,
                    rel,
                    LIDAR_FORMAT,
                    timestamp,
                    Pose.identity(),
                    role=SensorRole.reference_lidar,
                )
            )
        return tuple(refs)


# --------------------------------------------------------------------------------------
# leaderboard results -> routes table
# --------------------------------------------------------------------------------------

_SCENARIO_SUFFIX = re.compile(r"_\d+$")


def routes_table(results: LeaderboardResults) -> pl.DataFrame:
    """The route records of ``results`` plus ``scenario_type`` (``scenario_name`` without its ``_<n>`` suffix).

    Columns: :data:`cmmi_bench.core.leaderboard.ROUTE_RECORDS_SCHEMA` (route id, town,
    scenario name, weather, status, each infraction list with its messages and its count,
    scores, route length, durations, success) and ``scenario_type``; one row per record.

    Examples
    --------
    >>> from cmmi_bench.core.leaderboard import InfractionKind, ResultLayout, route_records_from_dicts
    >>> rec = {"route_id": "RouteScenario_3_rep0", "scenario_name": "Accident_1", "status": "Perfect",
    ...        "infractions": {k.value: [] for k in InfractionKind},
    ...        "scores": {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0},
    ...        "meta": {"route_length": 80.0, "duration_game": 9.0, "duration_system": 20.0}}
    >>> table = routes_table(LeaderboardResults(route_records_from_dicts([rec]), "<memory>", ResultLayout.FILE, 1))
    >>> table.select("route", "scenario_type", "success").row(0)
    (3, 'Accident', True)
    """
    return results.records.with_columns(
        pl.col("scenario_name").str.replace(_SCENARIO_SUFFIX.pattern, "").alias("scenario_type")
    )


def write_routes_table(results_path: str | Path, out: str | Path) -> pl.DataFrame:
    """Read leaderboard result files and write ``out/routes.parquet`` and ``out/routes.json``.

    ``routes.json`` names the source, the layout (one file or a folder), the files read, the
    files without a record (routes that never finished) and the numbers a merged file states
    about itself. Both files are written atomically.

    Returns
    -------
    polars.DataFrame
        The routes table (:func:`routes_table`).

    Raises
    ------
    InputError
        Anything :func:`cmmi_bench.core.leaderboard.read_leaderboard_results` rejects.
    """
    results = read_leaderboard_results(results_path)
    table = routes_table(results)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_path(out / ROUTES_FILE) as tmp:
        table.write_parquet(tmp, compression="zstd", statistics=True)
    summary = {
        "source": str(Path(results_path).resolve()),
        "layout": results.layout.value,
        "files_read": results.files_read,
        "files_without_records": list(results.files_without_records),
        "records": table.height,
        "stated_by_file": dict(results.stated),
    }
    atomic.write_json(out / ROUTES_SUMMARY_FILE, summary)
    return table


def looks_like_clips(path: str | Path) -> bool:
    """Whether ``path`` holds Bench2Drive clips (an ``anno/`` folder in it or below it) rather than result files."""
    path = Path(path)
    return path.is_dir() and ((path / "anno").is_dir() or any(p.is_dir() for p in path.rglob("anno")))
