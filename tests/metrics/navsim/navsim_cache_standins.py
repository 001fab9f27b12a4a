"""Writes NAVSIM metric caches and submission pickles in the official pickle layout (test helper).

Run as a script in a separate process (``python navsim_cache_standins.py SPEC.pkl OUT``): it
registers stand-in modules under the real navsim / nuPlan module names, whose classes pickle
as the originals do (same module and qualified name, same ``__reduce__`` or ``__dict__``
state; sources listed in ``cmmi_bench/metrics/navsim/metric_cache_pickle.py``), builds a
``MetricCache`` per scene described in SPEC (plain data written by the test), and dumps it as
``MetricCache.dump`` does (``lzma.compress(pickle.dumps(cache, HIGHEST_PROTOCOL), preset=0)``)
to ``OUT/<log>/unknown/<token>/metric_cache.pkl`` plus ``OUT/metadata/metric_cache.csv``.
The process that loads the files never has these modules.
"""

from __future__ import annotations

import lzma
import pickle
import sys
import types
from dataclasses import dataclass
from enum import Enum, IntEnum
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import shapely

#: nuPlan SemanticMapLayer values (nuplan/common/maps/maps_datatypes.py) of our drivable layers.
SEMANTIC_LAYER = {"roadblock": 17, "lane": 0, "lane_connector": 11, "intersection": 1, "carpark": 15}


def _register(module: str, *classes: type) -> None:
    parts = module.split(".")
    for depth in range(1, len(parts)):  # pickle imports the module path: its parents must exist too
        sys.modules.setdefault(".".join(parts[:depth]), types.ModuleType(".".join(parts[:depth])))
    mod = sys.modules.setdefault(module, types.ModuleType(module))
    for cls in classes:
        cls.__module__ = module
        setattr(mod, cls.__qualname__, cls)


# nuplan/common/actor_state/state_representation.py: slotted classes, pickled as (None, slots)
@dataclass
class TimePoint:
    time_us: int
    __slots__ = "time_us"


@dataclass
class Point2D:
    x: float
    y: float
    __slots__ = "x", "y"


@dataclass
class StateSE2(Point2D):
    heading: float
    __slots__ = "heading"


class StateVector2D:
    __slots__ = "_x", "_y", "_array"

    def __init__(self, x: float, y: float) -> None:
        self._x, self._y = x, y
        self._array = np.array([x, y], dtype=np.float64)


# nuplan/common/actor_state/vehicle_parameters.py
class VehicleParameters:
    def __init__(
        self,
        width,
        front_length,
        rear_length,
        cog_position_from_rear_axle,
        wheel_base,
        vehicle_name,
        vehicle_type,
        height=None,
    ):
        self.width, self.front_length, self.rear_length = width, front_length, rear_length
        self.wheel_base, self.length = wheel_base, front_length + rear_length
        self.cog_position_from_rear_axle, self.height = cog_position_from_rear_axle, height
        self.vehicle_name, self.vehicle_type = vehicle_name, vehicle_type

    def __reduce__(self):
        return self.__class__, (
            self.width,
            self.front_length,
            self.rear_length,
            self.cog_position_from_rear_axle,
            self.wheel_base,
            self.vehicle_name,
            self.vehicle_type,
            self.height,
        )

    @property
    def rear_axle_to_center(self) -> float:
        return self.length / 2.0 - self.rear_length


def _translate(pose: StateSE2, lon: float, lat: float = 0.0) -> StateSE2:
    half_pi = np.pi / 2.0  # translate_longitudinally_and_laterally
    return StateSE2(
        pose.x + lat * np.cos(pose.heading + half_pi) + lon * np.cos(pose.heading),
        pose.y + lat * np.sin(pose.heading + half_pi) + lon * np.sin(pose.heading),
        pose.heading,
    )


# nuplan/common/actor_state/oriented_box.py
class OrientedBox:
    def __init__(self, center: StateSE2, length: float, width: float, height: float) -> None:
        self._center, self._length, self._width, self._height = center, length, width, height

    @cached_property
    def geometry(self) -> shapely.Polygon:
        hl, hw = self._length / 2.0, self._width / 2.0
        corners = [
            _translate(self._center, lon, lat) for lon, lat in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
        ]  # FL, RL, RR, FR
        return shapely.Polygon([(c.x, c.y) for c in corners])


# nuplan/common/actor_state/car_footprint.py
class CarFootprint(OrientedBox):
    def __init__(self, center: StateSE2, vehicle_parameters: VehicleParameters) -> None:
        super().__init__(center, vehicle_parameters.length, vehicle_parameters.width, vehicle_parameters.height)
        self._vehicle_parameters = vehicle_parameters

    @cached_property
    def rear_axle(self) -> StateSE2:
        return _translate(self._center, -float(self._vehicle_parameters.rear_axle_to_center))


# nuplan/common/actor_state/dynamic_car_state.py
class DynamicCarState:
    def __init__(
        self,
        rear_axle_to_center_dist,
        rear_axle_velocity_2d,
        rear_axle_acceleration_2d,
        angular_velocity=0.0,
        angular_acceleration=0.0,
        tire_steering_rate=0.0,
    ):
        self._rear_axle_to_center_dist = rear_axle_to_center_dist
        self._angular_velocity, self._angular_acceleration = angular_velocity, angular_acceleration
        self._rear_axle_velocity_2d, self._rear_axle_acceleration_2d = rear_axle_velocity_2d, rear_axle_acceleration_2d
        self._tire_steering_rate = tire_steering_rate


# nuplan/common/actor_state/ego_state.py
class EgoState:
    def __init__(self, car_footprint, dynamic_car_state, tire_steering_angle, is_in_auto_mode, time_point):
        self._car_footprint, self._tire_steering_angle = car_footprint, tire_steering_angle
        self._is_in_auto_mode, self._time_point, self._dynamic_car_state = (
            is_in_auto_mode,
            time_point,
            dynamic_car_state,
        )

    @classmethod
    def build_from_rear_axle(cls, state: np.ndarray, time_us: int, touch_rear_axle: bool) -> EgoState:
        """From an 11-column state array (``StateIndex``); ``touch_rear_axle`` caches ``rear_axle`` as code reading it
        does."""
        vehicle = PACIFICA
        footprint = CarFootprint(_translate(StateSE2(*state[:3]), vehicle.rear_axle_to_center), vehicle)
        if touch_rear_axle:
            footprint.rear_axle  # noqa: B018 -- fills the cached_property, as PDM-Closed does
        dynamic = DynamicCarState(
            float(vehicle.rear_axle_to_center),
            StateVector2D(*state[3:5]),
            StateVector2D(*state[5:7]),
            angular_velocity=state[9],
            angular_acceleration=state[10],
            tire_steering_rate=state[8],
        )
        return cls(footprint, dynamic, state[7], True, TimePoint(int(time_us)))


PACIFICA = VehicleParameters(1.1485 * 2.0, 4.049, 1.127, 1.67, 3.089, "pacifica", "gen1", 1.777)


# nuplan/common/actor_state/tracked_objects_types.py
class TrackedObjectType(Enum):
    VEHICLE = 0, "vehicle"
    PEDESTRIAN = 1, "pedestrian"
    BICYCLE = 2, "bicycle"
    TRAFFIC_CONE = 3, "traffic_cone"
    BARRIER = 4, "barrier"
    CZONE_SIGN = 5, "czone_sign"
    GENERIC_OBJECT = 6, "generic_object"
    EGO = 7, "ego"

    def __new__(cls, value: int, name: str) -> TrackedObjectType:
        member = object.__new__(cls)
        member._value_ = value
        member.fullname = name
        return member


# nuplan/common/actor_state/scene_object.py, agent.py, static_object.py, tracked_objects.py
@dataclass(frozen=True)
class SceneObjectMetadata:
    timestamp_us: int
    token: str
    track_id: int | None
    track_token: str | None
    category_name: str | None = None


class SceneObject:
    def __init__(self, tracked_object_type, oriented_box, metadata) -> None:
        self._metadata, self.instance_token, self._tracked_object_type, self._box = (
            metadata,
            None,
            tracked_object_type,
            oriented_box,
        )


class StaticObject(SceneObject):
    def __init__(self, tracked_object_type, oriented_box, metadata) -> None:
        super().__init__(tracked_object_type, oriented_box, metadata)
        self.predictions, self.past_trajectory, self.velocity = None, None, StateVector2D(0.0, 0.0)


class Agent(SceneObject):
    def __init__(self, tracked_object_type, oriented_box, velocity, metadata) -> None:
        self._initial_time_stamp = TimePoint(metadata.timestamp_us)  # AgentTemporalState
        self._predictions, self._past_trajectory = [], None
        super().__init__(tracked_object_type, oriented_box, metadata)
        self._velocity, self._angular_velocity = velocity, None


class TrackedObjects:
    def __init__(self, tracked_objects) -> None:
        self.tracked_objects = sorted(tracked_objects, key=lambda agent: agent._tracked_object_type.value)


# nuplan/planning/simulation/observation/observation_type.py
@dataclass
class DetectionsTracks:
    tracked_objects: TrackedObjects


# nuplan/common/maps/maps_datatypes.py
class SemanticMapLayer(IntEnum):
    LANE = 0
    INTERSECTION = 1
    STOP_LINE = 2
    TURN_STOP = 3
    CROSSWALK = 4
    DRIVABLE_AREA = 5
    YIELD = 6
    TRAFFIC_LIGHT = 7
    STOP_SIGN = 8
    EXTENDED_PUDO = 9
    SPEED_BUMP = 10
    LANE_CONNECTOR = 11
    BASELINE_PATHS = 12
    BOUNDARIES = 13
    WALKWAYS = 14
    CARPARK_AREA = 15
    PUDO = 16
    ROADBLOCK = 17
    ROADBLOCK_CONNECTOR = 18


# nuplan/planning/simulation/trajectory/{interpolated_trajectory,trajectory_sampling}.py
class InterpolatedTrajectory:
    def __init__(self, trajectory: list) -> None:
        self._trajectory = trajectory
        self._fixed_state = [PACIFICA]  # the real class also builds scipy interpolators here

    def __reduce__(self):
        return self.__class__, (self._trajectory,)


@dataclass
class TrajectorySampling:
    num_poses: int | None = None
    time_horizon: float | None = None
    interval_length: float | None = None

    def __hash__(self) -> int:
        return hash((self.num_poses, self.time_horizon, self.interval_length))


# navsim/planning/simulation/planner/pdm_planner/...
class PDMOccupancyMap:
    def __init__(self, tokens, geometries, node_capacity: int = 10) -> None:
        self._tokens, self._geometries, self._node_capacity = tokens, geometries, node_capacity
        self._token_to_idx = {token: i for i, token in enumerate(tokens)}
        self._str_tree = shapely.STRtree(geometries, node_capacity)

    def __reduce__(self):
        return self.__class__, (self._tokens, self._geometries, self._node_capacity)


class PDMDrivableMap(PDMOccupancyMap):
    def __init__(self, tokens, map_types, geometries, node_capacity: int = 10) -> None:
        super().__init__(tokens, geometries, node_capacity)
        self._map_types = map_types

    def __reduce__(self):
        return self.__class__, (self._tokens, self._map_types, self._geometries, self._node_capacity)


class PDMPath:
    def __init__(self, discrete_path: list) -> None:
        self._discrete_path = discrete_path
        self._linestring = shapely.LineString([(p.x, p.y) for p in discrete_path])

    def __reduce__(self):
        return self.__class__, (self._discrete_path,)


class PDMObservation:
    """``__init__`` + ``update_detections_tracks`` as the metric cache runs them (observation_sample_res=1)."""

    def __init__(self, frames: list, lights: list | None) -> None:
        self._sample_interval, self._observation_samples = 0.1, len(frames) - 1
        self._map_radius, self._observation_sample_res = 100, 1
        self._global_to_local_idcs = list(range(len(frames)))
        self._collided_track_ids, self._red_light_token = [], "red_light"
        self._occupancy_maps, self._unique_objects, self._initialized = [], {}, True
        if lights is not None:  # v2 layout
            self._occupancy_maps_tl, self._detections_tracks = [], frames
        for t, detections in enumerate(frames):
            tokens, polygons = [], []
            for tracked in detections.tracked_objects.tracked_objects:
                tokens.append(tracked._metadata.track_token)
                polygons.append(tracked._box.geometry)
                self._unique_objects.setdefault(tracked._metadata.track_token, tracked)
            if lights is not None:
                light_tokens = [token for token, _ in lights[t]]
                light_polygons = np.array([polygon for _, polygon in lights[t]], dtype=np.object_)
                tokens += light_tokens
                polygons = np.concatenate([np.array(polygons, dtype=np.object_), light_polygons], axis=0)
                self._occupancy_maps_tl.append((light_tokens, light_polygons))
            self._occupancy_maps.append(PDMOccupancyMap(tokens, polygons))


# navsim/common/enums.py, navsim/common/dataclasses.py, navsim/planning/metric_caching/metric_cache.py
class SceneFrameType(IntEnum):
    ORIGINAL = 0
    SYNTHETIC = 1


@dataclass
class Trajectory:
    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = TrajectorySampling(num_poses=8, time_horizon=4.0, interval_length=0.5)


@dataclass
class MapParameters:
    map_root: str
    map_version: str
    map_name: str


@dataclass
class MetricCacheV1:
    file_path: Path
    trajectory: InterpolatedTrajectory
    ego_state: EgoState
    observation: PDMObservation
    centerline: PDMPath
    route_lane_ids: list
    drivable_area_map: PDMDrivableMap


@dataclass
class MetricCacheV2:
    file_path: Path
    log_name: str
    timepoint: TimePoint
    scene_type: SceneFrameType
    trajectory: InterpolatedTrajectory
    human_trajectory: Trajectory | None
    past_human_trajectory: InterpolatedTrajectory
    ego_state: EgoState
    observation: PDMObservation
    centerline: PDMPath
    route_lane_ids: list
    drivable_area_map: PDMDrivableMap
    past_detections_tracks: list
    current_tracked_objects: list
    future_tracked_objects: list
    map_parameters: MapParameters


_ACTOR = "nuplan.common.actor_state"
_PDM = "navsim.planning.simulation.planner.pdm_planner"
_register(f"{_ACTOR}.state_representation", TimePoint, Point2D, StateSE2, StateVector2D)
_register(f"{_ACTOR}.vehicle_parameters", VehicleParameters)
_register(f"{_ACTOR}.oriented_box", OrientedBox)
_register(f"{_ACTOR}.car_footprint", CarFootprint)
_register(f"{_ACTOR}.dynamic_car_state", DynamicCarState)
_register(f"{_ACTOR}.ego_state", EgoState)
_register(f"{_ACTOR}.tracked_objects_types", TrackedObjectType)
_register(f"{_ACTOR}.scene_object", SceneObjectMetadata, SceneObject)
_register(f"{_ACTOR}.static_object", StaticObject)
_register(f"{_ACTOR}.agent", Agent)
_register(f"{_ACTOR}.tracked_objects", TrackedObjects)
_register("nuplan.planning.simulation.observation.observation_type", DetectionsTracks)
_register("nuplan.common.maps.maps_datatypes", SemanticMapLayer)
_register("nuplan.planning.simulation.trajectory.interpolated_trajectory", InterpolatedTrajectory)
_register("nuplan.planning.simulation.trajectory.trajectory_sampling", TrajectorySampling)
_register(f"{_PDM}.observation.pdm_occupancy_map", PDMOccupancyMap, PDMDrivableMap)
_register(f"{_PDM}.observation.pdm_observation", PDMObservation)
_register(f"{_PDM}.utils.pdm_path", PDMPath)
_register("navsim.common.enums", SceneFrameType)
_register("navsim.common.dataclasses", Trajectory)
for _cls in (MetricCacheV1, MetricCacheV2):  # one class name in the real module, two layouts here
    _cls.__qualname__ = _cls.__name__ = "MetricCache"
_register("navsim.planning.metric_caching.metric_cache", MapParameters)


def _ego_trajectory(times_us: np.ndarray, states: np.ndarray) -> InterpolatedTrajectory:
    return InterpolatedTrajectory(
        [EgoState.build_from_rear_axle(s, t, touch_rear_axle=False) for t, s in zip(times_us, states)]
    )


def _frames(scene: dict[str, Any]) -> list[DetectionsTracks]:
    out = []
    for objects in scene["frames"]:
        tracked = []
        for token, box, type_value, velocity in objects:
            kind = TrackedObjectType(type_value)
            metadata = SceneObjectMetadata(scene["timestamp_us"], f"{token}-ann", None, token)
            oriented = OrientedBox(StateSE2(*box[:3]), box[3], box[4], 1.5)
            if kind.value in (0, 1, 2):
                tracked.append(Agent(kind, oriented, StateVector2D(*velocity), metadata))
            else:
                tracked.append(StaticObject(kind, oriented, metadata))
        out.append(DetectionsTracks(TrackedObjects(tracked)))
    return out


def build_cache(scene: dict[str, Any], path: Path) -> Any:
    """A ``MetricCache`` of the stand-in classes for one scene of the spec."""
    v2 = scene["version"] == "v2"
    frames = _frames(scene)
    observation = PDMObservation(frames, scene["red"] if v2 else None)
    ego = EgoState.build_from_rear_axle(scene["initial"], scene["timestamp_us"], touch_rear_axle=True)
    drivable = PDMDrivableMap(
        [t for t, _, _ in scene["drivable"]],
        [SemanticMapLayer(SEMANTIC_LAYER[k]) for _, k, _ in scene["drivable"]],
        [g for _, _, g in scene["drivable"]],
    )
    centerline = PDMPath([StateSE2(*p) for p in scene["centerline"]])
    common = dict(
        file_path=path,
        trajectory=_ego_trajectory(scene["reference_times_us"], scene["reference_states"]),
        ego_state=ego,
        observation=observation,
        centerline=centerline,
        route_lane_ids=list(scene["route_lane_ids"]),
        drivable_area_map=drivable,
    )
    if not v2:
        return MetricCacheV1(**common)
    human = None if scene["human"] is None else Trajectory(np.asarray(scene["human"], dtype=np.float64))
    return MetricCacheV2(
        log_name=scene["log_name"],
        timepoint=TimePoint(scene["timestamp_us"]),
        scene_type=SceneFrameType(scene["scene_type"]),
        human_trajectory=human,
        past_human_trajectory=_ego_trajectory(scene["history_times_us"], scene["history_states"]),
        past_detections_tracks=[],
        current_tracked_objects=frames[:1],
        future_tracked_objects=frames[1:],
        map_parameters=MapParameters("/maps", "nuplan-maps-v1.0", "us-nv-las-vegas-strip"),
        **common,
    )


def write(spec: dict[str, Any], out: Path) -> None:
    rows = []
    for scene in spec["scenes"]:
        path = out / scene["log_name"] / "unknown" / scene["token"] / "metric_cache.pkl"
        path.parent.mkdir(parents=True, exist_ok=True)
        cache = build_cache(scene, path)
        _register("navsim.planning.metric_caching.metric_cache", type(cache))
        path.write_bytes(lzma.compress(pickle.dumps(cache, protocol=pickle.HIGHEST_PROTOCOL), preset=0))
        rows.append(str(path))
    (out / "metadata").mkdir(parents=True, exist_ok=True)
    (out / "metadata" / "metric_cache.csv").write_text("file_name\n" + "\n".join(rows) + "\n")
    if spec.get("submission"):
        output = {
            token: Trajectory(
                np.asarray(poses, dtype=np.float32),
                TrajectorySampling(num_poses=8, time_horizon=4.0, interval_length=0.5),
            )
            for token, poses in spec["submission"].items()
        }
        submission = {
            "team_name": "t",
            "authors": ["a"],
            "email": "e",
            "institution": "i",
            "country / region": "c",
            "predictions": [output],
        }
        with open(out / "submission.pkl", "wb") as file:
            pickle.dump(submission, file)


if __name__ == "__main__":
    with open(sys.argv[1], "rb") as spec_file:
        write(pickle.load(spec_file), Path(sys.argv[2]))
