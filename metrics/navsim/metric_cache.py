"""Scorer inputs from official NAVSIM metric caches, read without navsim or nuplan-devkit.

A metric cache folder (``run_metric_caching.py``) holds one file per scene,
``ROOT/<log>/<scenario_type>/<token>/metric_cache.pkl``, indexed by ``ROOT/metadata/*.csv``
(a header line, then one path per line; ``MetricCacheLoader`` keys each path by its parent
folder, the token). Each file is an lzma-compressed pickle of navsim's ``MetricCache``,
unpickled here by :mod:`.metric_cache_pickle` into inert records, then converted into what
the batched scorer (:func:`~cmmi_bench.metrics.navsim.pipeline.score_trajectories`) takes,
following ``navsim/evaluate/pdm_score.py`` (v2: 4de93c56; v1.1: the same functions):

* **initial state** ``ego_state`` -> ``ego_state_to_state_array``: rear-axle pose (the
  footprint's cached ``rear_axle``, else its centre moved back by ``rear_axle_to_center``
  as nuPlan's ``translate_longitudinally`` does), rear-axle velocity and acceleration, tire
  steering angle and rate, yaw rate and yaw acceleration;
* **reference** ``trajectory`` (PDM-Closed's ``InterpolatedTrajectory``) ->
  ``get_trajectory_as_array``: sampled at ``int((k * 0.1 + t0_s) * 1e6)`` µs, k = 0..40,
  clipped to the trajectory's span; x, y linear, heading unwrapped then ``principal_value``;
* **observation** ``observation._occupancy_maps`` (10 Hz, 51 frames in v1.1, 41 in v2): each
  frame's polygons by track token, read back as boxes (the polygons are ``OrientedBox``
  rings FL, RL, RR, FR: centre = corner mean, heading = RL -> FL, length = |FL - RL|,
  width = |FL - FR|); ``_unique_objects`` (the first-seen object of each token) gives the
  type (nuPlan ``AGENT_TYPES`` = agents) and first-seen speed. Tokens containing
  ``red_light`` are v2's red-light polygons (TLC), present in a frame while red. v2's
  log-replay policy drops the objects meeting the ego at t0 inside the scorer, as
  ``LogReplayTrafficAgents`` does with ``observation.detections_tracks``;
* **drivable map** ``drivable_area_map`` (``PDMDrivableMap``: tokens, ``SemanticMapLayer``
  types, polygons) with ``route_lane_ids`` marking the on-route lanes and connectors;
* **centreline** ``centerline`` (``PDMPath``): the ``discrete_path`` poses as a LineString;
* v2 only: **history** ``past_human_trajectory`` sampled at ``arange(start_us, end_us,
  100000)[:-1]`` (HC), **human trajectory** ``human_trajectory`` (the human filter, ORIGINAL
  scenes only, as ``pdm_score`` checks ``scene_type``), and for EC the previous frame found
  as ``run_pdm_score_one_stage.infer_start_adjacent_mapping`` does: among the scored ORIGINAL
  scenes of a log sorted by start time, the preceding one if at most 0.55 s earlier.

Without ``ROOT/metadata`` the files are found by globbing the layout above. Paths listed in
a CSV that do not exist (a cache moved since it was written) are looked up under ``ROOT``
by their last four parts.

Examples
--------
>>> from pathlib import Path
>>> metric_cache_index(Path("no-such-folder"))
Traceback (most recent call last):
...
cmmi_bench.core.errors.InputError: no-such-folder: expected a NAVSIM metric cache folder
(metadata/*.csv or <log>/<type>/<token>/metric_cache.pkl), got no such folder
"""

from __future__ import annotations

import lzma
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import chain, repeat
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.navsim.accumulator import NavsimAccumulator
from cmmi_bench.metrics.navsim.dataset import EC_MAX_GAP_US
from cmmi_bench.metrics.navsim.drivable import DrivableLayer, DrivableMap
from cmmi_bench.metrics.navsim.interpolation import interp1d_linear, principal_value, sample_times_us
from cmmi_bench.metrics.navsim.metric_cache_pickle import (
    PickledObject,
    collection_paused,
    is_record,
    parse_geometries,
    polygon_rings,
    record_type,
    unpickle,
)
from cmmi_bench.metrics.navsim.observation import Observation
from cmmi_bench.metrics.navsim.pipeline import TrajectoryScores, previous_frame_states, score_trajectories
from cmmi_bench.metrics.navsim.scorer import SUB_SCORES, RedLights, SceneBatch
from cmmi_bench.metrics.navsim.state import NUM_STATES, STATE_SIZE, StateIndex
from cmmi_bench.metrics.protocols import NAVSIM_BATCH_SCENES, NavsimVersion

CACHE_FILE = "metric_cache.pkl"
#: Observation frames each version's scorer reads (``PDMObservation`` of the metric cache).
FRAMES = {NavsimVersion.V1: 51, NavsimVersion.V2: 41}
#: ``SemanticMapLayer`` values (nuplan/common/maps/maps_datatypes.py) of the drivable-map layers.
SEMANTIC_LAYERS = {
    17: DrivableLayer.roadblock,
    0: DrivableLayer.lane,
    11: DrivableLayer.lane_connector,
    1: DrivableLayer.intersection,
    15: DrivableLayer.carpark,
}
#: ``TrackedObjectType`` values of nuPlan's ``AGENT_TYPES`` (vehicle, pedestrian, bicycle, ego).
AGENT_TYPE_VALUES = frozenset({0, 1, 2, 7})
RED_LIGHT_TOKEN = "red_light"
HISTORY_STEP_US = 100_000
_NUPLAN_ACTOR = "nuplan.common.actor_state"
_PDM = "navsim.planning.simulation.planner.pdm_planner"


@dataclass(frozen=True, slots=True)
class CachedScene:
    """One metric cache as plain arrays (global frame, rear axle, SI units).

    Attributes
    ----------
    token, path, log_name : identity; ``layout`` is the cache's version (v2 has the extra fields).
    timestamp_us : t0 (the ego state's time point).
    original : v2 ``scene_type`` is ORIGINAL (always true for v1.1 caches).
    initial_state : (11,) ego state at t0.
    reference : (41, 3) PDM-Closed poses at t0 + 0.0 ... 4.0 s.
    boxes : (T, N, 5) object boxes per 10 Hz frame (centre x, y, heading, length, width);
        ``present`` (T, N); ``is_agent``, ``first_speed``, ``first_heading`` (N,).
    polygons, layers, on_route : the drivable map, (M,) each.
    centerline : the route centreline.
    red_polygons : (K,) red-light polygons; ``red`` (K, T) whether each is red in frame t.
    history : (H, 11) logged states before t0 at 0.1 s (v2), else ``None``.
    human : (8, 3) the logged human trajectory in the ego frame (v2 original scenes), else ``None``.
    """

    token: str
    path: str
    layout: NavsimVersion
    log_name: str
    timestamp_us: int
    original: bool
    initial_state: NDArray[np.float64]
    reference: NDArray[np.float64]
    boxes: NDArray[np.float64]
    present: NDArray[np.bool_]
    is_agent: NDArray[np.bool_]
    first_speed: NDArray[np.float64]
    first_heading: NDArray[np.float64]
    polygons: NDArray[np.object_]
    layers: tuple[DrivableLayer, ...]
    on_route: NDArray[np.bool_]
    centerline: shapely.LineString
    red_polygons: NDArray[np.object_]
    red: NDArray[np.bool_]
    history: NDArray[np.float64] | None
    human: NDArray[np.float64] | None


def metric_cache_index(root: str | Path) -> dict[str, Path]:
    """token -> cache file of the metric cache folder ``root`` (see the module notes)."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(
            root,
            None,
            "a NAVSIM metric cache folder (metadata/*.csv or <log>/<type>/<token>/metric_cache.pkl)",
            got="no such folder",
        )
    index: dict[str, Path] = {}
    csvs = sorted((root / "metadata").glob("*.csv"))
    for csv in csvs:
        lines = csv.read_text().splitlines()[1:]
        for number, line in enumerate(lines, start=2):
            listed = Path(line.strip())
            if not line.strip():
                continue
            path = listed if listed.is_file() else root.joinpath(*listed.parts[-4:])
            if path.name != CACHE_FILE or not path.is_file():
                raise InputError(
                    csv, None, f"paths of existing {CACHE_FILE} files", record=f"line {number}", got=line.strip()[:200]
                )
            index[path.parent.name] = path
    if not csvs:
        index = {path.parent.name: path for path in sorted(root.glob(f"*/*/*/{CACHE_FILE}"))}
    if not index:
        raise InputError(
            root, None, f"metric caches (metadata/*.csv or <log>/<type>/<token>/{CACHE_FILE})", got="none found"
        )
    return index


class _Fields:
    """Attribute access on pickled records with errors naming the file, token and field."""

    def __init__(self, path: str, token: str) -> None:
        self.path, self.token = path, token

    def fail(self, field: str, expected: str, got: str | None = None) -> InputError:
        return InputError(self.path, field, expected, record=self.token, got=got)

    def record(self, value: Any, field: str, *names: str) -> PickledObject:
        if not is_record(value, *names):
            raise self.fail(
                field,
                f"a pickled {' / '.join(names)}",
                got=type(value).__name__ if not isinstance(value, PickledObject) else value.type_name,
            )
        return value

    def get(self, value: Any, field: str, attribute: str, *names: str, default: Any = ...) -> Any:
        record = self.record(value, field, *names)
        if attribute in record.state:
            return record.state[attribute]
        if default is not ...:
            return default
        raise self.fail(f"{field}.{attribute}", f"the attribute {attribute!r} of {record.type_name}", got="missing")

    def arg(self, value: Any, field: str, index: int, *names: str) -> Any:
        record = self.record(value, field, *names)
        if len(record.args) <= index:
            raise self.fail(
                field,
                f"{record.type_name} pickled with at least {index + 1} constructor arguments",
                got=f"{len(record.args)}",
            )
        return record.args[index]

    def number(self, value: Any, field: str) -> float:
        if (
            isinstance(value, (bool, np.bool_))
            or not isinstance(value, (int, float, np.integer, np.floating))
            or not np.isfinite(value)
        ):
            raise self.fail(field, "a finite number", got=repr(value)[:80])
        return float(value)

    def pose(self, value: Any, field: str) -> tuple[float, float, float]:
        x, y, heading = (
            self.number(self.get(value, field, k, "StateSE2"), f"{field}.{k}") for k in ("x", "y", "heading")
        )
        return x, y, heading

    def vector(self, value: Any, field: str) -> tuple[float, float]:
        return self.number(self.get(value, field, "_x", "StateVector2D"), f"{field}._x"), self.number(
            self.get(value, field, "_y", "StateVector2D"), f"{field}._y"
        )

    def enum_value(self, value: Any, field: str, name: str) -> int:
        return int(self.number(self.arg(value, field, 0, name), field))


def _ego_state(f: _Fields, ego: Any, field: str) -> tuple[NDArray[np.float64], int]:
    """(11,) state array (``ego_state_to_state_array``) and time in µs of a pickled EgoState."""
    footprint = f.get(ego, field, "_car_footprint", "EgoState")
    dynamic = f.get(ego, field, "_dynamic_car_state", "EgoState")
    if "rear_axle" in f.record(footprint, f"{field}._car_footprint", "CarFootprint").state:
        x, y, heading = f.pose(footprint.state["rear_axle"], f"{field}.rear_axle")
    else:
        cx, cy, heading = f.pose(
            f.get(footprint, f"{field}._car_footprint", "_center", "CarFootprint"), f"{field}._center"
        )
        vehicle = f.get(footprint, f"{field}._car_footprint", "_vehicle_parameters", "CarFootprint")
        front = f.number(
            f.arg(vehicle, f"{field}._vehicle_parameters", 1, "VehicleParameters"), f"{field}.front_length"
        )
        rear = f.number(f.arg(vehicle, f"{field}._vehicle_parameters", 2, "VehicleParameters"), f"{field}.rear_length")
        back = -(
            (front + rear) / 2.0 - rear
        )  # CarFootprint.rear_axle: translate_longitudinally(center, -rear_axle_to_center)
        x, y = cx + back * np.cos(heading), cy + back * np.sin(heading)
    dyn = f"{field}._dynamic_car_state"
    state = np.zeros(STATE_SIZE)
    state[: StateIndex.HEADING + 1] = x, y, heading
    state[StateIndex.VELOCITY_X : StateIndex.VELOCITY_Y + 1] = f.vector(
        f.get(dynamic, dyn, "_rear_axle_velocity_2d", "DynamicCarState"), f"{dyn}.velocity"
    )
    state[StateIndex.ACCELERATION_X : StateIndex.ACCELERATION_Y + 1] = f.vector(
        f.get(dynamic, dyn, "_rear_axle_acceleration_2d", "DynamicCarState"), f"{dyn}.acceleration"
    )
    state[StateIndex.STEERING_ANGLE] = f.number(
        f.get(ego, field, "_tire_steering_angle", "EgoState"), f"{field}._tire_steering_angle"
    )
    state[StateIndex.STEERING_RATE] = f.number(
        f.get(dynamic, dyn, "_tire_steering_rate", "DynamicCarState", default=0.0), f"{dyn}._tire_steering_rate"
    )
    state[StateIndex.ANGULAR_VELOCITY] = f.number(
        f.get(dynamic, dyn, "_angular_velocity", "DynamicCarState", default=0.0), f"{dyn}._angular_velocity"
    )
    state[StateIndex.ANGULAR_ACCELERATION] = f.number(
        f.get(dynamic, dyn, "_angular_acceleration", "DynamicCarState", default=0.0), f"{dyn}._angular_acceleration"
    )
    time_us = f.get(f.get(ego, field, "_time_point", "EgoState"), f"{field}._time_point", "time_us", "TimePoint")
    if not isinstance(time_us, (int, np.integer)) or time_us < 0:
        raise f.fail(f"{field}._time_point.time_us", "a non-negative integer (µs)", got=repr(time_us)[:80])
    return state, int(time_us)


_EGO_STATE = record_type(f"{_NUPLAN_ACTOR}.ego_state", "EgoState")
_CAR_FOOTPRINT = record_type(f"{_NUPLAN_ACTOR}.car_footprint", "CarFootprint")
_DYNAMIC_CAR_STATE = record_type(f"{_NUPLAN_ACTOR}.dynamic_car_state", "DynamicCarState")
_STATE_SE2 = record_type(f"{_NUPLAN_ACTOR}.state_representation", "StateSE2")
_STATE_VECTOR_2D = record_type(f"{_NUPLAN_ACTOR}.state_representation", "StateVector2D")
_TIME_POINT = record_type(f"{_NUPLAN_ACTOR}.state_representation", "TimePoint")
_OCCUPANCY_MAP = record_type(f"{_PDM}.observation.pdm_occupancy_map", "PDMOccupancyMap")


def _plain_ego_states(points: list[Any]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """:func:`_ego_state` of every EgoState at once, for states as navsim pickles them: every field a
    record of its nuPlan class, the footprint's ``rear_axle`` cached, every number a finite ``float``
    and every time an ``int`` >= 0. Returns the (K,) times in µs (float) and (K, 11) states, equal
    to :func:`_ego_state`'s; ``None`` for anything else, which :func:`_ego_state` then reads field
    by field (it accepts other number types, and names the field it refuses)."""
    rows, times = [], []
    try:
        for point in points:
            ego = point.state
            footprint, dynamic = ego["_car_footprint"], ego["_dynamic_car_state"]
            time_point = ego["_time_point"]
            rear_axle = footprint.state["rear_axle"]
            velocity, acceleration = (
                dynamic.state["_rear_axle_velocity_2d"],
                dynamic.state["_rear_axle_acceleration_2d"],
            )
            if not (
                type(point) is _EGO_STATE
                and type(footprint) is _CAR_FOOTPRINT
                and type(dynamic) is _DYNAMIC_CAR_STATE
                and type(rear_axle) is _STATE_SE2
                and type(velocity) is _STATE_VECTOR_2D
                and type(acceleration) is _STATE_VECTOR_2D
                and type(time_point) is _TIME_POINT
            ):
                return None
            pose, motion, rates = rear_axle.state, dynamic.state, (velocity.state, acceleration.state)
            rows.append(
                (  # in StateIndex order
                    pose["x"],
                    pose["y"],
                    pose["heading"],
                    rates[0]["_x"],
                    rates[0]["_y"],
                    rates[1]["_x"],
                    rates[1]["_y"],
                    ego["_tire_steering_angle"],
                    motion.get("_tire_steering_rate", 0.0),
                    motion.get("_angular_velocity", 0.0),
                    motion.get("_angular_acceleration", 0.0),
                )
            )
            times.append(time_point.state["time_us"])
    except (AttributeError, KeyError):  # not a record, or a field missing
        return None
    # isinstance over the values without a Python frame per value (numpy float64 is a float, as navsim pickles
    # the footprint's rear axle); the times plain ints (not bools, not numpy integers)
    floats = all(map(isinstance, chain.from_iterable(rows), repeat(float)))
    if not floats or set(map(type, times)) != {int} or min(times, default=0) < 0:
        return None
    states = np.array(rows, dtype=np.float64).reshape(-1, STATE_SIZE)
    if not np.isfinite(states).all():
        return None
    return np.array(times, dtype=np.float64), states


def _trajectory_states(f: _Fields, trajectory: Any, field: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Knot times (K,) as float µs and states (K, 11) of a pickled InterpolatedTrajectory of EgoStates."""
    points = f.arg(trajectory, field, 0, "InterpolatedTrajectory")
    if not isinstance(points, list) or len(points) < 2:
        raise f.fail(
            field,
            "an InterpolatedTrajectory of at least 2 EgoStates",
            got=f"{type(points).__name__} of {len(points) if isinstance(points, list) else '?'}",
        )
    plain = _plain_ego_states(points)
    if plain is not None:
        times, states = plain
    else:
        parsed = [_ego_state(f, point, f"{field}[{i}]") for i, point in enumerate(points)]
        times, states = np.array([t for _, t in parsed], dtype=np.float64), np.stack([s for s, _ in parsed])
    if not (np.diff(times) > 0).all():
        raise f.fail(field, "states with increasing time points", got="a repeated or decreasing time point")
    return times, states


def _sample(
    knots_us: NDArray[np.float64], states: NDArray[np.float64], times_us: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``InterpolatedTrajectory.get_state_at_times`` then ``ego_states_to_state_array``: (S, 11).

    x, y, velocity, acceleration and tire steering angle are linear (scipy ``interp1d``), the
    heading is unwrapped, interpolated and wrapped (``AngularInterpolator``); steering rate,
    yaw rate and yaw acceleration are 0, as ``EgoState.from_split_state`` leaves them.
    """
    linear = [
        StateIndex.X,
        StateIndex.Y,
        StateIndex.VELOCITY_X,
        StateIndex.VELOCITY_Y,
        StateIndex.ACCELERATION_X,
        StateIndex.ACCELERATION_Y,
        StateIndex.STEERING_ANGLE,
    ]
    values = np.concatenate([states[:, linear], np.unwrap(states[:, StateIndex.HEADING])[:, None]], axis=1)
    sampled = interp1d_linear(knots_us[None], values.T[None], times_us[None])[0].T  # one call: column by column alike
    out = np.zeros((len(times_us), STATE_SIZE))
    out[:, linear] = sampled[:, :-1]
    out[:, StateIndex.HEADING] = principal_value(sampled[:, -1])
    return out


def _geometries(f: _Fields, values: Sequence[Any], field: str) -> NDArray[np.object_]:
    """Shapely geometries of the pickled ones in ``values`` (:func:`.metric_cache_pickle.parse_geometries`)."""
    try:
        return parse_geometries(values)
    except ValueError as exc:
        raise f.fail(field, "shapely geometries", got=str(exc)) from None


def _boxes(f: _Fields, values: Sequence[Any], field: str) -> NDArray[np.float64]:
    """(M, 5) centre x, y, heading, length, width of pickled ``OrientedBox`` polygons (rings FL, RL, RR, FR)."""
    if len(values) == 0:
        return np.zeros((0, 5))
    ring = polygon_rings(values)  # the corners straight from the WKB, as navsim pickles boxes
    if ring is None:
        polygons = _geometries(f, values, field)
        ok = shapely.is_geometry(polygons)
        ok[ok] = (shapely.get_type_id(polygons[ok]) == shapely.GeometryType.POLYGON) & (
            shapely.get_num_interior_rings(polygons[ok]) == 0
        )
        ok[ok] = shapely.get_num_coordinates(polygons[ok]) == 5
        if not ok.all():
            raise f.fail(
                field,
                "object boxes as 4-corner polygons (nuPlan OrientedBox.geometry)",
                got=f"{int((~ok).sum())} other geometries",
            )
        ring = shapely.get_coordinates(shapely.get_exterior_ring(polygons)).reshape(-1, 5, 2)
    front_left, rear_left, front_right = ring[:, 0], ring[:, 1], ring[:, 3]
    along = front_left - rear_left
    centre = ring[:, :4].mean(axis=1)
    return np.column_stack(
        [centre, np.arctan2(along[:, 1], along[:, 0]), np.hypot(*along.T), np.hypot(*(front_left - front_right).T)]
    )


def _observation(
    f: _Fields, observation: Any, frames: int
) -> tuple[
    NDArray[np.float64],
    NDArray[np.bool_],
    NDArray[np.bool_],
    NDArray[np.float64],
    NDArray[np.float64],
    NDArray[np.object_],
    NDArray[np.bool_],
]:
    """Boxes (T, N, 5), presence (T, N), agent flags, first speed and heading (N,), red-light polygons (K,)
    and red (K, T)."""
    field = "observation"
    maps = f.get(observation, field, "_occupancy_maps", "PDMObservation")
    unique = f.get(observation, field, "_unique_objects", "PDMObservation")
    if not isinstance(maps, list) or len(maps) < frames:
        raise f.fail(
            f"{field}._occupancy_maps",
            f"{frames} occupancy maps (10 Hz; v1.1 caches hold 51, v2 caches 41)",
            got=f"{len(maps) if isinstance(maps, list) else type(maps).__name__}",
        )
    if not isinstance(unique, dict):
        raise f.fail(f"{field}._unique_objects", "a dict of tracked objects by token", got=type(unique).__name__)
    objects: dict[str, int] = {}  # token -> slot, in order of first sight
    lights: dict[str, int] = {}
    object_at: list[tuple[int, int]] = []  # (frame, slot) of each object polygon
    object_polygons: list[Any] = []
    light_at: list[tuple[int, int]] = []
    light_polygons: list[Any] = []  # each light's polygon as first seen, by slot
    for t, occupancy in enumerate(maps[:frames]):
        args = occupancy.args if type(occupancy) is _OCCUPANCY_MAP else ()
        if len(args) < 2:  # f.arg names what it refuses
            f.arg(occupancy, f"{field}._occupancy_maps[{t}]", 1, "PDMOccupancyMap")
        tokens, geoms = args[0], args[1]
        if not isinstance(tokens, list) or len(tokens) != len(geoms) or not all(map(isinstance, tokens, repeat(str))):
            raise f.fail(f"{field}._occupancy_maps[{t}]", "equally long lists of string tokens and polygons")
        for token, geometry in zip(tokens, geoms):
            if RED_LIGHT_TOKEN in token:
                slot = lights.setdefault(token, len(lights))
                if slot == len(light_polygons):
                    light_polygons.append(geometry)
                light_at.append((t, slot))
            else:
                object_at.append((t, objects.setdefault(token, len(objects))))
                object_polygons.append(geometry)
    n, k = len(objects), len(lights)
    object_frame, object_slot = np.array(object_at, dtype=np.int64).reshape(-1, 2).T
    boxes = np.zeros((frames, n, 5))
    present = np.zeros((frames, n), dtype=bool)
    boxes[object_frame, object_slot] = _boxes(f, object_polygons, f"{field}._occupancy_maps")
    present[object_frame, object_slot] = True
    light_frame, light_slot = np.array(light_at, dtype=np.int64).reshape(-1, 2).T
    red = np.zeros((k, frames), dtype=bool)
    red[light_slot, light_frame] = True
    red_polygons = _geometries(f, light_polygons, f"{field}._occupancy_maps")
    is_agent, speed, heading = np.zeros(n, dtype=bool), np.zeros(n), np.zeros(n)
    for token, slot in objects.items():
        where = f"{field}._unique_objects[{token!r}]"
        tracked = unique.get(token)
        if tracked is None:
            raise f.fail(
                f"{field}._unique_objects", "an entry for every token of the occupancy maps", got=f"none for {token!r}"
            )
        names = ("Agent", "StaticObject", "SceneObject")
        kind = f.enum_value(
            f.get(tracked, where, "_tracked_object_type", *names), f"{where}._tracked_object_type", "TrackedObjectType"
        )
        is_agent[slot] = kind in AGENT_TYPE_VALUES
        if "_velocity" in tracked.state and tracked.state["_velocity"] is not None:
            speed[slot] = float(np.hypot(*f.vector(tracked.state["_velocity"], f"{where}._velocity")))
        box = f.get(tracked, where, "_box", *names)
        heading[slot] = f.pose(f.get(box, f"{where}._box", "_center", "OrientedBox"), f"{where}._box._center")[2]
    return boxes, present, is_agent, speed, heading, red_polygons, red


def _drivable(
    f: _Fields, drivable: Any, route_lane_ids: Any
) -> tuple[NDArray[np.object_], tuple[DrivableLayer, ...], NDArray[np.bool_]]:
    field = "drivable_area_map"
    tokens = f.arg(drivable, field, 0, "PDMDrivableMap")
    types = f.arg(drivable, field, 1, "PDMDrivableMap")
    pickled_polygons = f.arg(drivable, field, 2, "PDMDrivableMap")
    if not (len(tokens) == len(types) == len(pickled_polygons)):
        raise f.fail(field, "equally long tokens, map types and polygons")
    if not isinstance(route_lane_ids, list) or not all(isinstance(t, str) for t in route_lane_ids):
        raise f.fail("route_lane_ids", "a list of lane ids")
    layers = []
    for i, kind in enumerate(types):
        value = f.enum_value(kind, f"{field}.map_types[{i}]", "SemanticMapLayer")
        if value not in SEMANTIC_LAYERS:
            raise f.fail(
                f"{field}.map_types[{i}]",
                f"a SemanticMapLayer of {sorted(SEMANTIC_LAYERS)} (roadblock, lane, lane connector, intersection, "
                "carpark)",
                got=str(value),
            )
        layers.append(SEMANTIC_LAYERS[value])
    polygons = _geometries(f, list(pickled_polygons), f"{field}.geometries")
    if len(polygons) and not (
        shapely.is_geometry(polygons).all() and np.isin(shapely.get_type_id(polygons), [3, 6]).all()
    ):
        raise f.fail(f"{field}.geometries", "polygons")
    route = set(route_lane_ids)
    lanes = (DrivableLayer.lane, DrivableLayer.lane_connector)
    on_route = np.array([layer in lanes and token in route for layer, token in zip(layers, tokens)], dtype=bool)
    return polygons, tuple(layers), on_route


def _centerline(f: _Fields, path: Any) -> shapely.LineString:
    poses = f.arg(path, "centerline", 0, "PDMPath")
    if not isinstance(poses, list) or len(poses) < 2:
        raise f.fail("centerline", "a PDMPath of at least 2 poses")
    try:  # as navsim pickles them: StateSE2 records of finite floats, read at once
        plain = [(p.state["x"], p.state["y"], p.state["heading"]) for p in poses if type(p) is _STATE_SE2]
    except KeyError:
        plain = []
    if len(plain) == len(poses) and all(map(isinstance, chain.from_iterable(plain), repeat(float))):
        values = np.array(plain, dtype=np.float64)
    else:
        values = np.full((0, 3), np.nan)
    if not (len(values) == len(poses) and np.isfinite(values).all()):  # checked pose by pose, naming what fails
        values = np.array([f.pose(p, f"centerline[{i}]") for i, p in enumerate(poses)])
    return shapely.LineString(values[:, :2])


def _relative_poses(f: _Fields, trajectory: Any, field: str) -> NDArray[np.float64]:
    """(8, 3) poses of a pickled navsim ``Trajectory`` sampled at 0.5 s over 4 s."""
    poses = f.get(trajectory, field, "poses", "Trajectory")
    sampling = f.get(trajectory, field, "trajectory_sampling", "Trajectory")
    horizon = f.get(sampling, f"{field}.trajectory_sampling", "time_horizon", "TrajectorySampling")
    interval = f.get(sampling, f"{field}.trajectory_sampling", "interval_length", "TrajectorySampling")
    poses = np.asarray(poses, dtype=np.float64) if isinstance(poses, np.ndarray) else None
    if poses is None or poses.shape != (8, 3) or not np.isfinite(poses).all():
        raise f.fail(f"{field}.poses", "(8, 3) finite x, y, heading", got=None if poses is None else str(poses.shape))
    if not (np.isclose(float(interval or 0), 0.5) and np.isclose(float(horizon or 0), 4.0)):
        raise f.fail(
            f"{field}.trajectory_sampling", "8 poses at 0.5 s over 4 s", got=f"interval {interval}, horizon {horizon}"
        )
    return poses


def _history(f: _Fields, past: Any) -> NDArray[np.float64]:
    knots, states = _trajectory_states(f, past, "past_human_trajectory")
    times = np.arange(int(knots[0]), int(knots[-1]), HISTORY_STEP_US, dtype=np.int64)[:-1].astype(np.float64)
    return _sample(knots, states, times)


def read_metric_cache(path: str | Path, version: NavsimVersion, token: str | None = None) -> CachedScene:
    """Load and convert one ``metric_cache.pkl`` for scoring with ``version``.

    Raises
    ------
    InputError
        Missing, truncated or corrupt file; a pickle naming any other class; a field missing or
        of the wrong shape; a v1.1 cache scored as v2 (no history) or a v2 cache as v1.1 (41 frames).
    """
    path = Path(path)
    # the collector paused until the records are converted and gone (they would be its young objects)
    with collection_paused():
        return _read_metric_cache(path, NavsimVersion(version), token if token is not None else path.parent.name)


def _read_metric_cache(path: Path, version: NavsimVersion, token: str) -> CachedScene:
    try:
        data = lzma.decompress(path.read_bytes())
    except FileNotFoundError:
        raise InputError(path, None, "an existing metric cache file", record=token) from None
    except (lzma.LZMAError, EOFError) as exc:
        raise InputError(
            path, None, "a complete lzma-compressed metric cache", record=token, got=f"{type(exc).__name__}: {exc}"
        ) from None
    cache = unpickle(data, str(path))
    f = _Fields(str(path), token)
    state = f.record(cache, "MetricCache", "MetricCache").state
    for name in ("trajectory", "ego_state", "observation", "centerline", "route_lane_ids", "drivable_area_map"):
        if name not in state:
            raise f.fail(name, "a MetricCache field", got="missing")
    layout = NavsimVersion.V2 if "past_human_trajectory" in state else NavsimVersion.V1
    if version is NavsimVersion.V2 and layout is NavsimVersion.V1:
        raise f.fail(
            "past_human_trajectory",
            "a NAVSIM v2 metric cache (v2 scoring needs the logged history)",
            got="a v1.1 cache",
        )
    initial, t0 = _ego_state(f, state["ego_state"], "ego_state")
    knots, states = _trajectory_states(f, state["trajectory"], "trajectory")
    samples = sample_times_us(np.array([t0]), knots[None])[0]
    reference = _sample(knots, states, samples)[:, :3]
    boxes, present, is_agent, speed, heading, red_polygons, red = _observation(f, state["observation"], FRAMES[version])
    polygons, layers, on_route = _drivable(f, state["drivable_area_map"], state["route_lane_ids"])
    original, human, history = True, None, None
    log_name = path.parent.parent.parent.name
    if layout is NavsimVersion.V2:
        stated_log_name = state.get("log_name")
        log_name = stated_log_name if isinstance(stated_log_name, str) else log_name
        original = f.enum_value(state.get("scene_type"), "scene_type", "SceneFrameType") == 0
        history = _history(f, state["past_human_trajectory"])
        if state.get("human_trajectory") is not None:
            human = _relative_poses(f, state["human_trajectory"], "human_trajectory")
    return CachedScene(
        token,
        str(path),
        layout,
        log_name,
        t0,
        original,
        initial,
        reference,
        boxes,
        present,
        is_agent,
        speed,
        heading,
        polygons,
        layers,
        on_route,
        _centerline(f, state["centerline"]),
        red_polygons,
        red,
        history,
        human,
    )


def scene_batch(scenes: Sequence[CachedScene], version: NavsimVersion) -> SceneBatch:
    """The scorer's :class:`SceneBatch` of cached scenes (objects padded to the largest scene)."""
    version = NavsimVersion(version)
    b, frames = len(scenes), FRAMES[version]
    n = max((s.boxes.shape[1] for s in scenes), default=0)
    boxes, present = np.zeros((b, frames, n, 5)), np.zeros((b, frames, n), dtype=bool)
    is_agent, speed, heading = np.zeros((b, n), dtype=bool), np.zeros((b, n)), np.zeros((b, n))
    for i, s in enumerate(scenes):
        m = s.boxes.shape[1]
        boxes[i, :, :m], present[i, :, :m] = s.boxes, s.present
        is_agent[i, :m], speed[i, :m], heading[i, :m] = s.is_agent, s.first_speed, s.first_heading
    observation = Observation(boxes, present, is_agent, heading, speed)
    drivable = DrivableMap.from_polygons(
        [p for s in scenes for p in s.polygons],
        [layer for s in scenes for layer in s.layers],
        [i for i, s in enumerate(scenes) for _ in s.polygons],
        [r for s in scenes for r in s.on_route],
    )
    centerlines = np.empty(b, dtype=object)
    centerlines[:] = [s.centerline for s in scenes]
    if version is NavsimVersion.V1:
        return SceneBatch(observation, drivable, centerlines)
    red_lights = RedLights(
        np.array([p for s in scenes for p in s.red_polygons], dtype=object),
        np.array([i for i, s in enumerate(scenes) for _ in s.red_polygons], dtype=np.int64),
        np.concatenate([s.red[:, :NUM_STATES] for s in scenes]).reshape(-1, NUM_STATES)
        if b
        else np.zeros((0, NUM_STATES), bool),
    )
    histories = [_history_of(s) for s in scenes]
    length = max(len(h) for h in histories)
    history = np.full((b, length, STATE_SIZE), np.nan)
    for i, h in enumerate(histories):
        history[i, length - len(h) :] = h
    return SceneBatch(observation, drivable, centerlines, red_lights, history)


def _history_of(scene: CachedScene) -> NDArray[np.float64]:
    """The scene's logged history, which v2 scoring needs (:class:`InputError` for a v1.1 cache)."""
    if scene.history is None:
        expected = "a NAVSIM v2 metric cache (v2 scoring needs the logged history)"
        raise InputError(scene.path, "past_human_trajectory", expected, record=scene.token, got="a v1.1 cache")
    return scene.history


def _human_of(scene: CachedScene, purpose: str) -> NDArray[np.float64]:
    """The scene's logged human trajectory (:class:`InputError` for a cache without one)."""
    if scene.human is None:
        expected = f"a logged human trajectory (v2 cache of an original scene) {purpose}"
        raise InputError(scene.path, "human_trajectory", expected, record=scene.token)
    return scene.human


def previous_scenes(scenes: Sequence[CachedScene]) -> dict[str, str]:
    """token -> the token of its previous frame, as ``infer_start_adjacent_mapping`` pairs them.

    Among the ORIGINAL scenes of each log sorted by start time, a scene's predecessor is the
    one before it when the start times differ by at most 0.55 s.
    """
    by_log: dict[str, list[CachedScene]] = {}
    for s in scenes:
        if s.original:
            by_log.setdefault(s.log_name, []).append(s)
    mapping = {}
    for group in by_log.values():
        group.sort(key=lambda s: s.timestamp_us)
        for prev, cur in zip(group, group[1:]):
            if (
                abs(cur.timestamp_us - prev.timestamp_us) <= EC_MAX_GAP_US
            ):  # infer_start_adjacent_mapping's time_gap_threshold
                mapping[cur.token] = prev.token
    return mapping


def _score(
    scenes: Sequence[CachedScene],
    trajectories: Mapping[str, NDArray[np.float64]],
    version: NavsimVersion,
    previous: Mapping[str, CachedScene],
    human_filter: bool,
) -> TrajectoryScores:
    initial = np.stack([s.initial_state for s in scenes])
    t0 = np.array([s.timestamp_us for s in scenes], dtype=np.int64)
    agent = np.stack([trajectories[s.token] for s in scenes])
    reference = np.stack([s.reference for s in scenes])
    batch = scene_batch(scenes, version)
    if version is NavsimVersion.V1:
        return score_trajectories(initial, t0, agent, reference, batch, version)
    start = np.full((len(scenes), STATE_SIZE), np.nan)
    poses = np.full((len(scenes), 8, 3), np.nan)
    start_us = np.zeros(len(scenes), dtype=np.int64)
    for row, scene in enumerate(scenes):
        if (before := previous.get(scene.token)) is not None:
            start[row], poses[row], start_us[row] = (
                before.initial_state,
                trajectories[before.token],
                before.timestamp_us,
            )
    prev_states = previous_frame_states(start, poses, start_us)
    human = np.stack([_human_of(s, "for the v2 human filter") for s in scenes]) if human_filter else None
    return score_trajectories(
        initial, t0, agent, reference, batch, version, human_trajectories=human, previous_states=prev_states
    )


def _log_batches(tokens: Sequence[str], index: Mapping[str, Path]) -> list[list[str]]:
    """Tokens grouped by log folder, whole logs per batch (EC pairs frames within a log)."""
    logs: dict[str, list[str]] = {}
    for token in tokens:
        logs.setdefault(index[token].parent.parent.parent.name, []).append(token)
    batches: list[list[str]] = [[]]
    for group in logs.values():
        if batches[-1] and len(batches[-1]) + len(group) > NAVSIM_BATCH_SCENES:
            batches.append([])
        batches[-1].extend(group)
    return [b for b in batches if b]


def evaluate_metric_cache(
    root: str | Path, trajectories: Mapping[str, NDArray[np.float64]] | None, version: NavsimVersion
) -> NavsimAccumulator:
    """Score 8-pose trajectories against a NAVSIM metric cache folder.

    Parameters
    ----------
    root : the metric cache folder (``metric_cache_path`` of ``run_metric_caching.py``).
    trajectories : token -> (8, 3) poses at 0.5 ... 4.0 s in the ego rear-axle frame at t0;
        ``None`` scores the logged human trajectory of every cached scene (v2 caches only).
    version : v1 (NAVSIM v1.1 PDMS, v1.1 caches) or v2 (EPDMS, v2 caches).

    Returns
    -------
    One row per token, in sorted token order.
    """
    version = NavsimVersion(version)
    index = metric_cache_index(root)
    tokens = sorted(trajectories) if trajectories is not None else sorted(index)
    missing = [t for t in tokens if t not in index]
    if missing:
        raise InputError(
            root,
            "token",
            "a metric cache for every predicted token",
            record=missing[0],
            got=f"{len(missing)} tokens without one",
        )
    results: dict[str, dict[str, float]] = {}
    for batch in _log_batches(tokens, index):
        scenes = [read_metric_cache(index[t], version, t) for t in batch]
        if trajectories is None:
            batch_trajectories = {s.token: _human_of(s, "to score `expert`") for s in scenes}
        else:
            batch_trajectories = {t: trajectories[t] for t in batch}
        by_token = {s.token: s for s in scenes}
        previous = {cur: by_token[prev] for cur, prev in previous_scenes(scenes).items()}
        filtered = [version is NavsimVersion.V2 and s.original and s.human is not None for s in scenes]
        for flag in (False, True):
            group = [s for s, f in zip(scenes, filtered) if f is flag]
            if not group:
                continue
            scores = _score(group, batch_trajectories, version, previous, human_filter=flag)
            for row, s in enumerate(group):
                results[s.token] = {name: float(values[row]) for name, values in scores.sub_scores.items()} | {
                    "score": float(scores.score[row])
                }
    accumulator = NavsimAccumulator(version)
    accumulator.update(
        tokens,
        TrajectoryScores(
            version,
            {name: np.array([results[t][name] for t in tokens]) for name in SUB_SCORES[version]},
            np.array([results[t]["score"] for t in tokens]),
        ),
    )
    return accumulator
