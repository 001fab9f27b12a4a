"""The one sample schema shared by every adapter, model and metric.

One :class:`Sample` per keyframe, keyed by a globally unique ``token``. The Python API is
typed, frozen dataclasses (this module); on disk a converted dataset is a set of Parquet
tables whose polars schemas are defined here too (``SAMPLES_SCHEMA`` and friends), so the
two can never drift apart: :mod:`cmmi_bench.core.store` converts between them.

Frames and units (see :mod:`cmmi_bench.core.geometry`)
-------------------------------------------------
* **Ego frame**: origin at the centre of the rear axle on the ground, x forward, y left,
  z up; yaw counter-clockwise about +z from +x, radians. Everything per sample (boxes,
  trajectories, velocities) is in the ego frame of *that* sample's keyframe.
* **Global frame**: the dataset's map/city frame, metres, z up. Only ``EgoState.pose``,
  sensor-free map geometry (:class:`MapElement`) and nothing else is global.
* Times are integer microseconds (``timestamp_us``); speeds m/s; accelerations m/s^2.
* Boxes are centred on the box's geometric centre (not the rear axle), size is
  ``(length, width, height)`` along the box's (x, y, z) axes.
* Trajectories are sampled at ``TRAJECTORY_HZ`` (2 Hz): ``PAST_STEPS`` poses at
  t = -2.0 ... -0.5 s and ``FUTURE_STEPS`` poses at t = 0.5 ... 4.0 s, each ``(x, y, heading)``
  with a validity flag; the current pose is the origin by definition and not stored.

Examples
--------
>>> import numpy as np
>>> ego = EgoState(Pose.identity(), velocity=(5.0, 0.0), acceleration=(0.0, 0.0), yaw_rate=0.0)
>>> ego.speed
5.0
>>> FUTURE_TIMES_S.tolist()
[0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from enum import Enum
from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl
from numpy.typing import ArrayLike, NDArray
from polars.datatypes import DataType, DataTypeClass

from cmmi_bench.core.geometry import quaternion_to_matrix, yaw_from_quaternion
from cmmi_bench.core.taxonomy import Category

if TYPE_CHECKING:  # shapely loads where map geometry is read or compared, not with the schema
    import shapely

#: Version of the on-disk tables and of this module's dataclasses. Bump the major part
#: for changes a reader of the previous version cannot read.
#: 1.1.0 added ``SensorRef.role`` (the ``role`` column of ``sensors``); 1.0 datasets are read with
#: the roles :func:`default_sensor_role` gives their channels.
SCHEMA_VERSION = "1.1.0"

TRAJECTORY_HZ = 2
PAST_STEPS = 4
FUTURE_STEPS = 8
#: (4,) seconds relative to the keyframe of the past poses: -2.0, -1.5, -1.0, -0.5.
PAST_TIMES_S = np.arange(-PAST_STEPS, 0) / TRAJECTORY_HZ
#: (8,) seconds relative to the keyframe of the future poses: 0.5 ... 4.0.
FUTURE_TIMES_S = np.arange(1, FUTURE_STEPS + 1) / TRAJECTORY_HZ


#: Suffix of the ``split`` of a context frame: a keyframe converted only for the history and
#: future around the scenes a benchmark defines (e.g. NAVSIM's scene filter), never scored.
CONTEXT_SPLIT_SUFFIX = "-context"


class SourceDataset(str, Enum):
    """Where a sample came from."""

    nuscenes = "nuscenes"
    lyft = "lyft"
    av2 = "av2"
    navsim = "navsim"
    bench2drive = "bench2drive"
    mcap = "mcap"
    synthetic = "synthetic"


class DrivingCommand(str, Enum):
    """The high-level navigation command (NAVSIM's one-hot order: left, straight, right, unknown)."""

    left = "left"
    straight = "straight"
    right = "right"
    unknown = "unknown"


class TrafficLightState(str, Enum):
    """State of the traffic light that governs one lane connector."""

    green = "green"
    yellow = "yellow"
    red = "red"
    unknown = "unknown"


class MapLayer(str, Enum):
    """Vector map layers; polygons unless noted."""

    drivable_area = "drivable_area"
    roadblock = "roadblock"
    lane = "lane"  # polygon, with a centreline and lane-graph links
    lane_connector = "lane_connector"  # polygon through an intersection, with a centreline
    intersection = "intersection"
    ped_crossing = "ped_crossing"
    walkway = "walkway"
    stop_line = "stop_line"
    carpark = "carpark"
    road_divider = "road_divider"  # linestring
    lane_divider = "lane_divider"  # linestring
    road_boundary = "road_boundary"  # linestring


#: Layers whose geometry is a line rather than an area.
LINE_LAYERS = frozenset({MapLayer.road_divider, MapLayer.lane_divider, MapLayer.road_boundary})


class SensorModality(str, Enum):
    camera = "camera"
    lidar = "lidar"
    radar = "radar"


class SensorRole(str, Enum):
    """What a model uses a sensor for: the front camera and the reference LiDAR, one of each per
    sample at most; every other sensor (side cameras, LiDAR sweeps before the keyframe, radar) is
    ``other``. Adapters set it (:func:`default_sensor_role`; MCAP from its ``--topic`` roles), and
    models pick sensors by role, never by channel name."""

    front_camera = "front_camera"
    reference_lidar = "reference_lidar"
    other = "other"


#: Per source, the channel of the front camera and of the reference LiDAR.
#: nuScenes / Lyft: the devkit channels; NAVSIM: ``CAM_F0`` and ``LIDAR_PC``, OpenScene's merged
#: point cloud of the five LiDARs; AV2: ``ring_front_center`` and ``lidar`` (both roof LiDARs, one
#: sweep); Bench2Drive: ``CAM_FRONT`` (``rgb_front``) and ``LIDAR_TOP``; MCAP: the ``cam_front`` and
#: ``lidar`` topic roles (``--topic``), stored as ``CAM_FRONT`` and ``LIDAR_TOP``; synthetic likewise.
ROLE_CHANNELS: dict[SourceDataset, dict[SensorRole, str]] = {
    SourceDataset.nuscenes: {SensorRole.front_camera: "CAM_FRONT", SensorRole.reference_lidar: "LIDAR_TOP"},
    SourceDataset.lyft: {SensorRole.front_camera: "CAM_FRONT", SensorRole.reference_lidar: "LIDAR_TOP"},
    SourceDataset.navsim: {SensorRole.front_camera: "CAM_F0", SensorRole.reference_lidar: "LIDAR_PC"},
    SourceDataset.av2: {SensorRole.front_camera: "ring_front_center", SensorRole.reference_lidar: "lidar"},
    SourceDataset.bench2drive: {SensorRole.front_camera: "CAM_FRONT", SensorRole.reference_lidar: "LIDAR_TOP"},
    SourceDataset.mcap: {SensorRole.front_camera: "CAM_FRONT", SensorRole.reference_lidar: "LIDAR_TOP"},
    SourceDataset.synthetic: {SensorRole.front_camera: "CAM_FRONT", SensorRole.reference_lidar: "LIDAR_TOP"},
}
_MODALITY_OF_ROLE = {SensorRole.front_camera: SensorModality.camera, SensorRole.reference_lidar: SensorModality.lidar}


def default_sensor_role(dataset: SourceDataset | str, channel: str, modality: SensorModality | str) -> SensorRole:
    """The role of a source's sensor channel (:data:`ROLE_CHANNELS`): exact channel and modality match.

    Examples
    --------
    >>> default_sensor_role("navsim", "CAM_F0", "camera").value
    'front_camera'
    >>> default_sensor_role("nuscenes", "LIDAR_TOP_sweep_1", "lidar").value
    'other'
    """
    for role, name in ROLE_CHANNELS[SourceDataset(dataset)].items():
        if channel == name and SensorModality(modality) is _MODALITY_OF_ROLE[role]:
            return role
    return SensorRole.other


# --------------------------------------------------------------------------------------
# dataclasses
# --------------------------------------------------------------------------------------


def _array(value: ArrayLike, shape: tuple[int, ...], dtype: Any, name: str) -> NDArray[Any]:
    arr = np.array(value, dtype=dtype, copy=True)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    arr.flags.writeable = False
    return arr


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def _values_equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (
            isinstance(a, np.ndarray)
            and isinstance(b, np.ndarray)
            and a.shape == b.shape
            and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
        )
    import shapely

    if isinstance(a, shapely.Geometry) or isinstance(b, shapely.Geometry):
        return (
            isinstance(a, shapely.Geometry)
            and isinstance(b, shapely.Geometry)
            and bool(shapely.equals_exact(a, b, 0.0))
        )
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (a != a and b != b)  # NaN marks "unknown" and equals itself here
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_values_equal(x, y) for x, y in zip(a, b))
    return bool(a == b)


class _Record:
    """Field-by-field equality that treats arrays (NaN == NaN) and geometries by value."""

    __slots__ = ()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_values_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))  # type: ignore[arg-type]

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, slots=True, eq=False)
class Pose(_Record):
    """A rigid pose: ``translation`` (3,) metres and ``rotation`` (4,) unit quaternion (w, x, y, z)."""

    translation: NDArray[np.float64]
    rotation: NDArray[np.float64]

    def __post_init__(self) -> None:
        _set(self, "translation", _array(self.translation, (3,), np.float64, "translation"))
        _set(self, "rotation", _array(self.rotation, (4,), np.float64, "rotation"))

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))

    @property
    def yaw(self) -> float:
        """Heading about +z, radians."""
        return float(yaw_from_quaternion(self.rotation))

    @property
    def matrix(self) -> NDArray[np.float64]:
        """(4, 4) homogeneous transform from this frame to its parent."""
        m = np.eye(4)
        m[:3, :3] = quaternion_to_matrix(self.rotation)
        m[:3, 3] = self.translation
        return m


@dataclass(frozen=True, slots=True, eq=False)
class EgoState(_Record):
    """The ego vehicle at a keyframe.

    ``pose``: global pose of the rear-axle ego frame. ``velocity`` (2,) and
    ``acceleration`` (2,) are (longitudinal, lateral) in the ego frame, m/s and m/s^2;
    ``yaw_rate`` rad/s, counter-clockwise positive.
    """

    pose: Pose
    velocity: NDArray[np.float64]
    acceleration: NDArray[np.float64]
    yaw_rate: float

    def __post_init__(self) -> None:
        _set(self, "velocity", _array(self.velocity, (2,), np.float64, "velocity"))
        _set(self, "acceleration", _array(self.acceleration, (2,), np.float64, "acceleration"))
        _set(self, "yaw_rate", float(self.yaw_rate))

    @property
    def speed(self) -> float:
        return float(np.hypot(*self.velocity))


@dataclass(frozen=True, slots=True, eq=False)
class Trajectory(_Record):
    """``poses`` (T, 3) x, y (metres), heading (radians) in a sample's ego frame, with ``valid`` (T,)."""

    poses: NDArray[np.float64]
    valid: NDArray[np.bool_]

    def __post_init__(self) -> None:
        poses = np.asarray(self.poses, dtype=np.float64)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"trajectory poses: expected shape (T, 3), got {poses.shape}")
        _set(self, "poses", _array(poses, poses.shape, np.float64, "poses"))
        _set(self, "valid", _array(self.valid, (poses.shape[0],), np.bool_, "valid"))

    @classmethod
    def invalid(cls, steps: int) -> Trajectory:
        """A trajectory with no valid pose (zeros, all flags false)."""
        return cls(np.zeros((steps, 3)), np.zeros(steps, dtype=bool))


@dataclass(frozen=True, slots=True, eq=False)
class Box3D(_Record):
    """One annotated object at a keyframe, in that keyframe's ego frame.

    Attributes
    ----------
    center : (3,) box centre, metres.
    size : (3,) length, width, height, metres.
    yaw : heading of the box's +x axis, radians.
    velocity : (2,) vx, vy in m/s; NaN where the source cannot tell (nuScenes does this).
    category : the unified category; ``source_label`` keeps the dataset's own label.
    track_id : stable across keyframes of one scene (nuScenes instance token, AV2 track uuid).
    num_lidar_points, num_radar_points : points inside the box, -1 where unknown.
    attribute : e.g. ``vehicle.moving``; empty when the source has none.
    visibility : the source's visibility level (nuScenes ``1``..``4``); empty when unknown.
    future : this track's future box centres and yaw at ``FUTURE_TIMES_S``, ego frame.
    """

    token: str
    track_id: str
    category: Category
    source_label: str
    center: NDArray[np.float64]
    size: NDArray[np.float64]
    yaw: float
    velocity: NDArray[np.float64]
    num_lidar_points: int = -1
    num_radar_points: int = -1
    attribute: str = ""
    visibility: str = ""
    future: Trajectory = field(default_factory=lambda: Trajectory.invalid(FUTURE_STEPS))

    def __post_init__(self) -> None:
        _set(self, "category", Category(self.category))
        _set(self, "center", _array(self.center, (3,), np.float64, "center"))
        _set(self, "size", _array(self.size, (3,), np.float64, "size"))
        _set(self, "velocity", _array(self.velocity, (2,), np.float64, "velocity"))
        _set(self, "yaw", float(self.yaw))
        _set(self, "num_lidar_points", int(self.num_lidar_points))
        _set(self, "num_radar_points", int(self.num_radar_points))
        if self.future.poses.shape[0] != FUTURE_STEPS:
            raise ValueError(f"box future: expected {FUTURE_STEPS} poses, got {self.future.poses.shape[0]}")


@dataclass(frozen=True, slots=True, eq=False)
class TrafficLight(_Record):
    """The state of the light governing one lane connector at a keyframe."""

    lane_connector_id: str
    state: TrafficLightState

    def __post_init__(self) -> None:
        _set(self, "state", TrafficLightState(self.state))


@dataclass(frozen=True, slots=True, eq=False)
class SensorRef(_Record):
    """A sensor payload by reference.

    ``path`` is relative to the dataset's sensor root (the manifest's ``sensor_root``, or
    the dataset folder itself when payloads were copied in). ``sensor_to_ego`` is the
    sensor's pose in the ego frame. ``intrinsics`` (3, 3) pinhole matrix in pixels for
    cameras, ``None`` otherwise; ``width``/``height`` in pixels (0 for non-cameras). ``role``
    marks the front camera and the reference LiDAR (:class:`SensorRole`); ``None`` stands for the
    source's role of the channel (:func:`default_sensor_role`), which the :class:`Sample` holding
    the reference fills in (and what a dataset of schema 1.0, which stored no roles, reads as).
    """

    channel: str
    modality: SensorModality
    path: str
    format: str
    timestamp_us: int
    sensor_to_ego: Pose
    width: int = 0
    height: int = 0
    intrinsics: NDArray[np.float64] | None = None
    role: SensorRole | None = None

    def __post_init__(self) -> None:
        _set(self, "modality", SensorModality(self.modality))
        _set(self, "timestamp_us", int(self.timestamp_us))
        if self.intrinsics is not None:
            _set(self, "intrinsics", _array(self.intrinsics, (3, 3), np.float64, "intrinsics"))
        if self.role is not None:
            _set(self, "role", SensorRole(self.role))
            if self.role is not SensorRole.other and self.modality is not _MODALITY_OF_ROLE[self.role]:
                raise ValueError(
                    f"sensor {self.channel}: role {self.role.value} needs modality "
                    f"{_MODALITY_OF_ROLE[self.role].value}, got {self.modality.value}"
                )


@dataclass(frozen=True, slots=True, eq=False)
class Sample(_Record):
    """One keyframe: identity, ego state and trajectories, boxes, sensors, route and lights.

    The map is not copied into every sample: ``map_id`` keys the dataset's map table,
    whose elements are stored once in the global frame (see :mod:`cmmi_bench.core.store`).
    """

    token: str
    dataset: SourceDataset
    split: str
    scene_token: str
    log_name: str
    map_location: str
    timestamp_us: int
    frame_index: int
    ego: EgoState
    prev_token: str | None = None
    next_token: str | None = None
    map_id: str | None = None
    command: DrivingCommand = DrivingCommand.unknown
    prompt: str = ""
    ego_past: Trajectory = field(default_factory=lambda: Trajectory.invalid(PAST_STEPS))
    ego_future: Trajectory = field(default_factory=lambda: Trajectory.invalid(FUTURE_STEPS))
    route_lane_ids: tuple[str, ...] = ()
    traffic_lights: tuple[TrafficLight, ...] = ()
    boxes: tuple[Box3D, ...] = ()
    sensors: tuple[SensorRef, ...] = ()

    def __post_init__(self) -> None:
        _set(self, "dataset", SourceDataset(self.dataset))
        _set(self, "command", DrivingCommand(self.command))
        _set(self, "timestamp_us", int(self.timestamp_us))
        _set(self, "frame_index", int(self.frame_index))
        _set(self, "route_lane_ids", tuple(self.route_lane_ids))
        _set(self, "traffic_lights", tuple(self.traffic_lights))
        _set(self, "boxes", tuple(self.boxes))
        _set(
            self,
            "sensors",
            tuple(
                s if s.role is not None else replace(s, role=default_sensor_role(self.dataset, s.channel, s.modality))
                for s in self.sensors
            ),
        )
        roles = [s.role for s in self.sensors if s.role is not None and s.role is not SensorRole.other]
        if len(roles) != len(set(roles)):
            raise ValueError(
                f"sample {self.token}: more than one sensor with role "
                f"{next(r for r in roles if roles.count(r) > 1).value}"
            )
        if self.ego_past.poses.shape[0] != PAST_STEPS:
            raise ValueError(f"ego_past: expected {PAST_STEPS} poses, got {self.ego_past.poses.shape[0]}")
        if self.ego_future.poses.shape[0] != FUTURE_STEPS:
            raise ValueError(f"ego_future: expected {FUTURE_STEPS} poses, got {self.ego_future.poses.shape[0]}")

    def sensor(self, role: SensorRole) -> SensorRef | None:
        """The sensor with ``role`` (:class:`SensorRole`, not ``other``); ``None`` when the sample has none."""
        return next((s for s in self.sensors if s.role is role), None)

    @property
    def lidar(self) -> SensorRef | None:
        """The sample's reference LiDAR (role ``reference_lidar``), ``None`` without one."""
        return self.sensor(SensorRole.reference_lidar)

    @property
    def front_camera(self) -> SensorRef | None:
        """The sample's front camera (role ``front_camera``), ``None`` without one."""
        return self.sensor(SensorRole.front_camera)


@dataclass(frozen=True, slots=True, eq=False)
class MapElement(_Record):
    """One vector map element in the **global** frame of its map.

    ``geometry`` is a shapely Polygon/MultiPolygon for area layers and a LineString for
    :data:`LINE_LAYERS`. Lanes and lane connectors carry a ``centerline`` (LineString in
    driving direction) and their lane-graph links; ``parent_id`` is the roadblock (or
    roadblock connector) a lane belongs to; ``speed_limit_mps`` is NaN where unknown.
    """

    map_id: str
    element_id: str
    layer: MapLayer
    geometry: shapely.Geometry
    centerline: shapely.LineString | None = None
    predecessors: tuple[str, ...] = ()
    successors: tuple[str, ...] = ()
    parent_id: str | None = None
    speed_limit_mps: float = float("nan")

    def __post_init__(self) -> None:
        _set(self, "layer", MapLayer(self.layer))
        _set(self, "predecessors", tuple(self.predecessors))
        _set(self, "successors", tuple(self.successors))
        _set(self, "speed_limit_mps", float(self.speed_limit_mps))


# --------------------------------------------------------------------------------------
# on-disk polars schemas
# --------------------------------------------------------------------------------------

#: A column's polars type as a schema literal holds it: a class (``pl.String``) or an instance
#: (``pl.Array(pl.Float64, 3)``).
ColumnType = DataType | DataTypeClass


def polars_schema(columns: Mapping[str, ColumnType]) -> pl.Schema:
    """The polars schema of a table, from ``{column: type}`` in column order.

    Examples
    --------
    >>> polars_schema({"token": pl.String, "xy": pl.Array(pl.Float64, 2)}).names()
    ['token', 'xy']
    """
    return pl.Schema(columns)


_F64 = pl.Float64
_VEC2 = pl.Array(_F64, 2)
_VEC3 = pl.Array(_F64, 3)
_QUAT = pl.Array(_F64, 4)

SAMPLES_SCHEMA = polars_schema(
    {
        "token": pl.String,
        "dataset": pl.String,
        "split": pl.String,
        "scene_token": pl.String,
        "log_name": pl.String,
        "map_location": pl.String,
        "map_id": pl.String,
        "timestamp_us": pl.Int64,
        "frame_index": pl.Int32,
        "prev_token": pl.String,
        "next_token": pl.String,
        "ego_translation": _VEC3,
        "ego_rotation": _QUAT,
        "ego_velocity": _VEC2,
        "ego_acceleration": _VEC2,
        "ego_yaw_rate": _F64,
        "command": pl.String,
        "prompt": pl.String,
        "ego_past": pl.Array(_F64, (PAST_STEPS, 3)),
        "ego_past_valid": pl.Array(pl.Boolean, PAST_STEPS),
        "ego_future": pl.Array(_F64, (FUTURE_STEPS, 3)),
        "ego_future_valid": pl.Array(pl.Boolean, FUTURE_STEPS),
        "route_lane_ids": pl.List(pl.String),
        "traffic_lights": pl.List(pl.Struct({"lane_connector_id": pl.String, "state": pl.String})),
    }
)

BOXES_SCHEMA = polars_schema(
    {
        "sample_token": pl.String,
        "box_index": pl.Int32,
        "token": pl.String,
        "track_id": pl.String,
        "category": pl.String,
        "source_label": pl.String,
        "center": _VEC3,
        "size": _VEC3,
        "yaw": _F64,
        "velocity": _VEC2,
        "num_lidar_points": pl.Int32,
        "num_radar_points": pl.Int32,
        "attribute": pl.String,
        "visibility": pl.String,
        "future": pl.Array(_F64, (FUTURE_STEPS, 3)),
        "future_valid": pl.Array(pl.Boolean, FUTURE_STEPS),
    }
)

SENSORS_SCHEMA = polars_schema(
    {
        "sample_token": pl.String,
        "sensor_index": pl.Int32,
        "channel": pl.String,
        "modality": pl.String,
        "path": pl.String,
        "format": pl.String,
        "timestamp_us": pl.Int64,
        "width": pl.Int32,
        "height": pl.Int32,
        "intrinsics": pl.Array(_F64, (3, 3)),
        "translation": _VEC3,
        "rotation": _QUAT,
        "role": pl.String,
    }
)

MAP_SCHEMA = polars_schema(
    {
        "map_id": pl.String,
        "element_id": pl.String,
        "layer": pl.String,
        "geometry": pl.Binary,  # WKB, global frame
        "centerline": pl.Binary,  # WKB LineString or null
        "predecessors": pl.List(pl.String),
        "successors": pl.List(pl.String),
        "parent_id": pl.String,
        "speed_limit_mps": _F64,
        # bounding box of ``geometry``, so that a crop around the ego is a predicate pushdown
        "min_x": _F64,
        "min_y": _F64,
        "max_x": _F64,
        "max_y": _F64,
    }
)

#: Table name -> schema, in the order the store writes them.
TABLE_SCHEMAS: dict[str, pl.Schema] = {
    "samples": SAMPLES_SCHEMA,
    "boxes": BOXES_SCHEMA,
    "sensors": SENSORS_SCHEMA,
    "map": MAP_SCHEMA,
}

#: Columns added by a minor version: table -> column -> the schema version that added it. A dataset
#: of an older minor version lacks them; readers insert them as nulls (see :func:`table_schema`).
ADDED_COLUMNS: dict[str, dict[str, str]] = {"sensors": {"role": "1.1.0"}}


def _version_key(version: str) -> tuple[int, ...]:
    return tuple(int(p) if p.isdigit() else 0 for p in version.split("."))


def table_schema(table: str, version: str = SCHEMA_VERSION) -> pl.Schema:
    """The schema of ``table`` in a dataset written at schema ``version`` (same major version).

    Examples
    --------
    >>> "role" in table_schema("sensors", "1.0.0"), "role" in table_schema("sensors")
    (False, True)
    """
    added = ADDED_COLUMNS.get(table, {})
    return pl.Schema(
        {k: v for k, v in TABLE_SCHEMAS[table].items() if _version_key(added.get(k, "0")) <= _version_key(version)}
    )
