"""NAVSIM / OpenScene logs as an adapter: ``cmmi-bench convert navsim LOGS OUT --maps MAPS``.

Input
-----
``LOGS/*.pkl``: one pickle per nuPlan log (OpenScene's ``navsim_logs/<split>/``), a list of
frame dicts at 2 Hz (every 10th 20 Hz LiDAR sweep), in time order, as OpenScene's
``create_openscene_metadata.py`` writes them and NAVSIM's ``navsim/common/dataclasses.py``
reads them: ``token``, ``timestamp`` (µs), ``log_name``, ``scene_token``, ``map_location``,
``roadblock_ids`` (the route), ``traffic_lights`` ``[(lane_connector_id, is_red)]``,
``driving_command`` (one-hot left / straight / right / unknown), ``ego2global_translation``,
``ego2global_rotation`` (w, x, y, z), ``ego_dynamic_state`` ``[vx, vy, ax, ay]``, ``anns``
(``gt_boxes`` (N, 7) x, y, z, length, width, height, yaw; ``gt_names``; ``gt_velocity_3d``;
``instance_tokens``; ``track_tokens``), ``lidar2ego_translation`` / ``_rotation``,
``lidar_path`` and ``cams`` (``CAM_F0`` ... ``CAM_B0``: ``data_path``,
``sensor2lidar_rotation`` (3, 3), ``sensor2lidar_translation``, ``cam_intrinsic``,
``distortion``). Pickles are read with :func:`cmmi_bench.core.safe_pickle.load_pickle` (no code runs).
``MAPS``: the nuPlan maps root (:mod:`cmmi_bench.adapters.nuplan_map`).

Frames
------
* ``ego2global`` is the pose of the **rear axle**: NAVSIM builds its ego state with
  ``EgoState.build_from_rear_axle(ego_pose)`` (``navsim_scenario.py``) and OpenScene copies
  the nuPlan ``ego_pose``, which nuPlan defines at the rear axle; ``ego_dynamic_state`` is the
  rear-axle velocity and acceleration in the ego frame. It is our ego frame as it is.
* ``gt_boxes`` are box centres and headings in that ego frame (OpenScene rotates the global
  box offset by the inverse ego rotation and subtracts the ego yaw); ``gt_velocity_3d[:, :2]``
  is read as the ego-frame velocity, as NAVSIM does (it rotates it by the ego heading only).
  OpenScene also applies the inverse lidar-to-ego rotation to it, which is close to identity on
  nuPlan's vehicles; NAVSIM ignores it and so do we, so that the scorer sees what NAVSIM sees.
* Cameras: ``sensor_to_ego = lidar2ego @ sensor2lidar`` (the fields' names); nuPlan images are
  1920 x 1080 pixels (not stored in the pickles).

What each sample holds
----------------------
* One sample per frame; a log is one scene of the dataset: ``scene_token`` is the log's file
  name (OpenScene's ``scene_token``, nuPlan's ~20 s scene, is not kept; NAVSIM's windows cross
  it too). ``prev_token`` / ``next_token`` link neighbouring converted frames of the log.
* ``ego_past`` / ``ego_future`` and each box's ``future`` come from the neighbouring frames; a
  pose is valid when that frame exists and lies within 0.1 s of its 0.5 s slot.
* ``yaw_rate`` is the central difference of the logged heading (the pickles carry none).
* ``map_location`` is the nuPlan map name (``las_vegas`` becomes ``us-nv-las-vegas-strip``, as
  NAVSIM maps it).
* ``route_lane_ids``: the lanes and lane connectors inside the frame's ``roadblock_ids`` after
  NAVSIM's ``route_roadblock_correction`` at the frame's ego pose (:func:`correct_route`), the
  ``interior_edges`` PDM-Closed puts in ``_route_lane_dict`` and the metric cache stores.
* Traffic lights: red where ``is_red``, green otherwise (NAVSIM's reading).

Scene filters
-------------
A :class:`SceneFilter` cuts each log into windows exactly as NAVSIM's ``filter_scenes``:
``frames[i : i + num_frames]`` for ``i`` in ``range(0, len, frame_interval)``, dropping short
windows, windows whose current frame (index ``num_history_frames - 1``) has no route
(``has_route``) and, with ``tokens``, windows whose current frame is not listed. Only the frames
of the kept windows are converted; the current frames get the ``split`` name, the other
frames of the windows (history and future context the metrics read) ``<split>-context``.
Without a filter every frame is converted and gets ``split``.

Examples
--------
>>> f = SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1)
>>> frames = [{"token": f"t{i}", "roadblock_ids": ["1"]} for i in range(20)]
>>> [w.start for w in scene_windows(frames, f)]
[0, 1, 2, 3, 4, 5, 6]
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence, Sized
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.adapters.nuplan_map import LOCATION_ALIASES, MAPS_VERSION, load_nuplan_map, resolve_map
from cmmi_bench.core.adapter import Adapter, SceneData, SensorFiles
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    se2_from_frame,
    se2_to_frame,
    wrap_angle,
    yaw_from_quaternion,
)
from cmmi_bench.core.safe_pickle import load_pickle
from cmmi_bench.core.schema import (
    CONTEXT_SPLIT_SUFFIX,
    FUTURE_STEPS,
    PAST_STEPS,
    Box3D,
    DrivingCommand,
    EgoState,
    MapElement,
    MapLayer,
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
from cmmi_bench.core.store import Manifest, SourceInfo
from cmmi_bench.core.taxonomy import UnknownLabel, unify
from cmmi_bench.sensors.point_cloud import PointCloudFormat

#: Frame spacing of the OpenScene logs, µs, and the tolerance a neighbouring frame may deviate by.
FRAME_INTERVAL_US = 500_000
FRAME_TOLERANCE_US = 100_000
#: nuPlan camera image size (width, height), pixels.
CAMERA_SIZE = (1920, 1080)
#: NAVSIM's one-hot driving-command order.
COMMANDS = (DrivingCommand.left, DrivingCommand.straight, DrivingCommand.right, DrivingCommand.unknown)


@dataclass(frozen=True, slots=True)
class SceneFilter:
    """NAVSIM's ``SceneFilter`` (``navsim/common/dataclasses.py``), without ``max_scenes``.

    ``frame_interval`` defaults to ``num_frames`` (non-overlapping windows), as NAVSIM's does;
    navtest uses 4 history frames, 10 future frames and ``frame_interval=1`` plus its token list.
    """

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    log_names: frozenset[str] | None = None
    tokens: frozenset[str] | None = None

    def __post_init__(self) -> None:
        if self.num_history_frames < 1 or self.num_future_frames < 0:
            raise ValueError("SceneFilter: num_history_frames must be >= 1 and num_future_frames >= 0")
        if self.frame_interval is None:
            object.__setattr__(self, "frame_interval", self.num_frames)
        if self.frame_interval < 1:  # type: ignore[operator]
            raise ValueError("SceneFilter: frame_interval must be >= 1")
        for name in ("log_names", "tokens"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, frozenset(value))

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames

    def to_options(self) -> dict[str, Any]:
        """The filter as JSON-able manifest options (token and log lists by count and digest)."""

        def digest(values: frozenset[str] | None) -> str | None:
            return None if values is None else hashlib.sha1("\n".join(sorted(values)).encode()).hexdigest()[:16]

        return {
            "num_history_frames": self.num_history_frames,
            "num_future_frames": self.num_future_frames,
            "frame_interval": self.frame_interval,
            "has_route": self.has_route,
            "log_names": None
            if self.log_names is None
            else {"count": len(self.log_names), "sha1": digest(self.log_names)},
            "tokens": None if self.tokens is None else {"count": len(self.tokens), "sha1": digest(self.tokens)},
        }


#: The navtest windows (its official token list is passed separately with ``tokens``).
NAVTEST = SceneFilter(num_history_frames=4, num_future_frames=10, frame_interval=1, has_route=True)


def scene_windows(frames: Sequence[Mapping[str, Any]], scene_filter: SceneFilter) -> list[range]:
    """The frame-index windows of one log that ``scene_filter`` keeps, as NAVSIM's ``filter_scenes``."""
    windows = []
    current = scene_filter.num_history_frames - 1
    for start in range(0, len(frames), scene_filter.frame_interval):  # type: ignore[arg-type]
        window = range(start, min(start + scene_filter.num_frames, len(frames)))
        if len(window) < scene_filter.num_frames:
            continue
        frame = frames[window[current]]
        if scene_filter.has_route and len(frame.get("roadblock_ids") or ()) == 0:
            continue
        if scene_filter.tokens is not None and frame.get("token") not in scene_filter.tokens:
            continue
        windows.append(window)
    return windows


@dataclass(frozen=True, slots=True)
class _Frame:
    """The fields of one log frame, checked and typed."""

    token: str
    timestamp_us: int
    log_name: str
    map_location: str
    translation: NDArray[np.float64]
    rotation: NDArray[np.float64]
    pose: NDArray[np.float64]  # (3,) x, y, yaw global
    velocity: NDArray[np.float64]
    acceleration: NDArray[np.float64]
    command: DrivingCommand
    roadblock_ids: tuple[str, ...]
    traffic_lights: tuple[TrafficLight, ...]
    boxes: NDArray[np.float64]  # (N, 7) ego frame
    names: tuple[str, ...]
    box_velocity: NDArray[np.float64]  # (N, 2) ego frame
    instance_tokens: tuple[str, ...]
    track_tokens: tuple[str, ...]
    raw: Mapping[str, Any]


class _Reader:
    """Field access with errors that name the log file, the frame and the field."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, field: str, expected: str, record: str | int, got: Any = None) -> InputError:
        return InputError(self.path, field, expected, record=record, got=None if got is None else repr(got)[:80])

    def get(self, raw: Mapping[str, Any], field: str, record: str | int) -> Any:
        if field not in raw:
            raise self.fail(field, "a value (the field is missing)", record)
        return raw[field]

    def floats(self, value: Any, field: str, record: str | int, shape: tuple[int, ...]) -> NDArray[np.float64]:
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(field, f"numbers of shape {shape}", record, value) from None
        if arr.shape != shape or not np.isfinite(arr).all():
            raise self.fail(field, f"finite numbers of shape {shape}", record, f"shape {arr.shape}")
        return arr

    def frame(self, raw: Any, index: int) -> _Frame:
        if not isinstance(raw, Mapping):
            raise self.fail("frame", "a frame dict", index, type(raw).__name__)
        token = self.get(raw, "token", index)
        if not isinstance(token, str) or not token:
            raise self.fail("token", "a non-empty string", index, token)
        rotation = self.floats(self.get(raw, "ego2global_rotation", token), "ego2global_rotation", token, (4,))
        norm = float(np.linalg.norm(rotation))
        if abs(norm - 1.0) > 1e-3:
            raise self.fail("ego2global_rotation", "a unit quaternion (w, x, y, z)", token, f"norm {norm:.6g}")
        rotation = rotation / norm
        translation = self.floats(self.get(raw, "ego2global_translation", token), "ego2global_translation", token, (3,))
        dynamic = self.floats(self.get(raw, "ego_dynamic_state", token), "ego_dynamic_state", token, (4,))
        command = np.asarray(self.get(raw, "driving_command", token)).reshape(-1)
        if command.shape != (4,) or not np.isin(command, (0, 1)).all() or command.sum() > 1:
            raise self.fail(
                "driving_command", "a one-hot (left, straight, right, unknown) vector of 4", token, command.tolist()
            )
        lights = []
        for entry in self.get(raw, "traffic_lights", token) or ():
            try:
                connector, is_red = entry
            except (TypeError, ValueError):
                raise self.fail("traffic_lights", "(lane_connector_id, is_red) pairs", token, entry) from None
            connector_id = str(int(connector)) if isinstance(connector, (int, np.integer)) else str(connector)
            lights.append(
                TrafficLight(connector_id, TrafficLightState.red if bool(is_red) else TrafficLightState.green)
            )
        try:
            timestamp = int(self.get(raw, "timestamp", token))
        except (TypeError, ValueError):
            raise self.fail("timestamp", "an integer (µs)", token, raw.get("timestamp")) from None
        anns = raw.get("anns") or {}  # test-split logs carry no annotations
        if not isinstance(anns, Mapping):
            raise self.fail(
                "anns",
                "a dict of gt_boxes, gt_names, gt_velocity_3d, instance_tokens, track_tokens",
                token,
                type(anns).__name__,
            )
        boxes = self.rows(anns.get("gt_boxes", ()), "anns.gt_boxes", token, 7)
        if not np.isfinite(boxes).all():
            raise self.fail("anns.gt_boxes", "finite x, y, z, length, width, height, yaw", token)
        n = len(boxes)
        velocity = self.rows(anns.get("gt_velocity_3d", np.zeros((n, 3))), "anns.gt_velocity_3d", token, 3)
        try:
            fields = {
                name: [str(v) for v in anns.get(name, ())] for name in ("gt_names", "instance_tokens", "track_tokens")
            }
        except TypeError:  # not a sequence
            raise self.fail(
                "anns",
                "gt_names, instance_tokens and track_tokens as sequences",
                token,
                {k: type(anns.get(k)).__name__ for k in anns},
            ) from None
        per_box: dict[str, Sized] = {**fields, "gt_velocity_3d": velocity}
        for name, values in per_box.items():
            if len(values) != n:
                raise self.fail(f"anns.{name}", f"{n} entries, one per gt_box", token, f"{len(values)}")
        return _Frame(
            token=token,
            timestamp_us=timestamp,
            log_name=str(self.get(raw, "log_name", token)),
            map_location=LOCATION_ALIASES.get(str(self.get(raw, "map_location", token)), str(raw["map_location"])),
            translation=translation,
            rotation=rotation,
            pose=np.array([translation[0], translation[1], float(yaw_from_quaternion(rotation))]),
            velocity=dynamic[:2],
            acceleration=dynamic[2:],
            command=COMMANDS[int(np.argmax(command))] if command.sum() == 1 else DrivingCommand.unknown,
            roadblock_ids=tuple(str(r) for r in self.get(raw, "roadblock_ids", token) or ()),
            traffic_lights=tuple(lights),
            boxes=boxes,
            names=tuple(fields["gt_names"]),
            box_velocity=velocity[:, :2],
            instance_tokens=tuple(fields["instance_tokens"]),
            track_tokens=tuple(fields["track_tokens"]),
            raw=raw,
        )

    def rows(self, value: Any, field: str, record: str, width: int) -> NDArray[np.float64]:
        """An (N, width) float array; an empty value is (0, width)."""
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(field, f"an (N, {width}) array of numbers", record, value) from None
        arr = arr.reshape(0, width) if arr.size == 0 else arr
        if arr.ndim != 2 or arr.shape[1] != width:
            raise self.fail(field, f"an (N, {width}) array", record, f"shape {arr.shape}")
        return arr

    def pose(self, rotation: Any, translation: Any, field: str, record: str) -> Pose:
        """A sensor pose from a (3, 3) rotation matrix or a (w, x, y, z) quaternion and a translation."""
        rot = np.asarray(rotation, dtype=np.float64)
        if rot.shape == (3, 3):
            rot = matrix_to_quaternion(rot)
        quat = self.floats(rot, f"{field}_rotation", record, (4,))
        return Pose(self.floats(translation, f"{field}_translation", record, (3,)), quat / np.linalg.norm(quat))


def _offsets(times: NDArray[np.int64], index: int, steps: Sequence[int]) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
    """Frame indices ``index + k`` and whether each exists within tolerance of ``k`` 0.5 s slots."""
    idx = index + np.asarray(steps)
    inside = (idx >= 0) & (idx < len(times))
    safe = np.clip(idx, 0, len(times) - 1)
    on_time = np.abs(times[safe] - times[index] - np.asarray(steps) * FRAME_INTERVAL_US) <= FRAME_TOLERANCE_US
    return safe, inside & on_time


def _trajectory(poses: NDArray[np.float64], times: NDArray[np.int64], index: int, steps: Sequence[int]) -> Trajectory:
    idx, valid = _offsets(times, index, steps)
    relative = se2_to_frame(poses[idx], poses[index])
    return Trajectory(np.where(valid[:, None], relative, 0.0), valid)


def _box_global(frame: _Frame) -> NDArray[np.float64]:
    """(N, 3) box centre x, y and yaw in the global frame."""
    local = np.column_stack([frame.boxes[:, 0], frame.boxes[:, 1], frame.boxes[:, 6]])
    return se2_from_frame(local, frame.pose)


def _sensors(reader: _Reader, frame: _Frame, blobs: Path, files: SensorFiles) -> tuple[SensorRef, ...]:
    """The frame's LiDAR and cameras whose files are under ``blobs`` (the others go to ``files``)."""
    raw = frame.raw
    lidar2ego = reader.pose(
        reader.get(raw, "lidar2ego_rotation", frame.token),
        reader.get(raw, "lidar2ego_translation", frame.token),
        "lidar2ego",
        frame.token,
    )
    sensors = []
    if raw.get("lidar_path") and files.present(
        blobs / str(raw["lidar_path"]),
        sample_token=frame.token,
        channel="LIDAR_PC",
        rel=str(raw["lidar_path"]),
        expected="the LiDAR file lidar_path names",
    ):
        sensors.append(
            SensorRef(
                "LIDAR_PC",
                SensorModality.lidar,
                str(raw["lidar_path"]),
                PointCloudFormat.pcd.value,
                frame.timestamp_us,
                lidar2ego,
                role=SensorRole.reference_lidar,
            )
        )
    l2e_r = quaternion_to_matrix(lidar2ego.rotation)
    for channel, cam in sorted((raw.get("cams") or {}).items()):
        record = f"{frame.token}/{channel}"
        if not isinstance(cam, Mapping) or not cam.get("data_path"):
            raise reader.fail("cams", "a camera dict with data_path", record, cam)
        s2l = reader.pose(
            reader.get(cam, "sensor2lidar_rotation", record),
            reader.get(cam, "sensor2lidar_translation", record),
            "sensor2lidar",
            record,
        )
        to_ego = Pose(
            l2e_r @ s2l.translation + lidar2ego.translation,
            matrix_to_quaternion(l2e_r @ quaternion_to_matrix(s2l.rotation)),
        )
        intrinsics = reader.floats(reader.get(cam, "cam_intrinsic", record), "cam_intrinsic", record, (3, 3))
        path = str(cam["data_path"])
        if not files.present(
            blobs / path,
            sample_token=frame.token,
            channel=str(channel),
            rel=path,
            expected="the image data_path names",
            record=record,
        ):
            continue
        sensors.append(
            SensorRef(
                str(channel),
                SensorModality.camera,
                path,
                Path(path).suffix.lstrip(".") or "jpg",
                frame.timestamp_us,
                to_ego,
                CAMERA_SIZE[0],
                CAMERA_SIZE[1],
                intrinsics,
                role=default_sensor_role(SourceDataset.navsim, str(channel), SensorModality.camera),
            )
        )
    return tuple(sensors)


@dataclass(frozen=True, slots=True)
class RoadblockGraph:
    """The roadblock graph of one nuPlan map, as NAVSIM's route utilities walk it.

    ``blocks``: roadblocks and roadblock connectors by id, in map-table order (roadblock
    connectors are the ``drivable_area`` elements of :mod:`cmmi_bench.adapters.nuplan_map`);
    their ``predecessors`` / ``successors`` are nuPlan's ``incoming_edges`` / ``outgoing_edges``.
    ``interior``: each block's lanes / lane connectors (``interior_edges``), in table order.
    """

    blocks: Mapping[str, MapElement]
    interior: Mapping[str, tuple[MapElement, ...]]
    tree: shapely.STRtree
    order: tuple[str, ...]

    @classmethod
    def from_elements(cls, elements: Sequence[MapElement]) -> RoadblockGraph:
        blocks = {e.element_id: e for e in elements if e.layer in (MapLayer.roadblock, MapLayer.drivable_area)}
        interior: dict[str, list[MapElement]] = {}
        for e in elements:
            if e.layer in (MapLayer.lane, MapLayer.lane_connector) and e.parent_id is not None:
                interior.setdefault(e.parent_id, []).append(e)
        order = tuple(blocks)
        tree = shapely.STRtree([blocks[b].geometry for b in order])
        return cls(blocks, {k: tuple(v) for k, v in interior.items()}, tree, order)

    def edges(self, block: str, forward: bool) -> tuple[str, ...]:
        element = self.blocks[block]
        return element.successors if forward else element.predecessors


def _lane_errors(lane: MapElement, pose: NDArray[np.float64]) -> tuple[float, float]:
    """Displacement and heading error of the baseline-path point closest to ``pose``
    (``get_current_roadblock_candidates``)."""
    assert lane.centerline is not None  # the callers skip lanes without one
    coords = np.asarray(lane.centerline.coords)[:, :2]
    heading = np.arctan2(*np.diff(coords, axis=0)[:, ::-1].T)
    heading = np.append(heading, heading[-1])  # nuPlan's compute_linestring_heading pads the last point
    distance = np.hypot(*(coords - pose[:2]).T)
    nearest = int(np.argmin(distance))
    return float(distance[nearest]), float(abs(wrap_angle(heading[nearest] - pose[2])))


def _current_block(graph: RoadblockGraph, pose: NDArray[np.float64], route: Sequence[str]) -> tuple[str, list[str]]:
    """NAVSIM's ``get_current_roadblock_candidates``: the most promising block under the ego and the candidates."""
    x, y = pose[:2]
    hits = sorted(graph.tree.query(shapely.box(x - 1.0, y - 1.0, x + 1.0, y + 1.0), predicate="intersects"))
    candidates = [graph.order[k] for k in hits]
    if not candidates:  # the nearest roadblock and the nearest roadblock connector
        point = shapely.Point(x, y)
        for layer in (MapLayer.roadblock, MapLayer.drivable_area):
            ids = [b for b in graph.order if graph.blocks[b].layer is layer]
            if ids:
                candidates.append(min(ids, key=lambda b: graph.blocks[b].geometry.distance(point)))
    on_route: list[str] = []
    others: list[str] = []
    on_route_err: list[float] = []
    others_err: list[float] = []
    block_err: list[float] = []
    for block in candidates:
        best = np.inf
        for lane in graph.interior.get(block, ()):
            if lane.centerline is None:
                continue
            displacement, heading = _lane_errors(lane, pose)
            best = min(best, displacement)
            if heading < np.pi / 4 and displacement < 3.0:
                (on_route if block in route else others).append(block)
                (on_route_err if block in route else others_err).append(displacement)
        block_err.append(best)
    if on_route:
        return on_route[int(np.argmin(on_route_err))], on_route
    if others:
        return others[int(np.argmin(others_err))], others
    return candidates[int(np.argmin(block_err))], candidates


def _bfs(
    graph: RoadblockGraph, start: str, targets: Sequence[str], max_depth: int, forward: bool
) -> tuple[list[str], bool]:
    """NAVSIM's ``BreadthFirstSearchRoadBlock``: the block path from ``start`` to one of ``targets`` (start first when
    forward)."""
    level, depth = [start], 1
    parent: dict[tuple[str, int], str | None] = {(start, 1): None}
    end, end_depth = start, 1
    found = False
    while level and depth <= max_depth:
        nxt: list[str] = []
        for block in level:
            if block in targets:
                end, end_depth, found = block, depth, True
                break
            for neighbour in graph.edges(block, forward):
                if neighbour in graph.blocks:
                    nxt.append(neighbour)
                    parent[(neighbour, depth + 1)] = block
                    end, end_depth = neighbour, depth + 1
        if found:
            break
        level, depth = nxt, depth + 1
    path = [end]
    while parent.get((path[-1], end_depth)) is not None:
        path.append(parent[(path[-1], end_depth)])  # type: ignore[arg-type]
        end_depth -= 1
    return (path[::-1] if forward else path), found


def _remove_loops(graph: RoadblockGraph, route: list[str]) -> list[str]:
    """NAVSIM's ``remove_route_loops``: cut the route at a roadblock connector overlapping an earlier one by > 1 m^2."""
    seen: list[shapely.Geometry] = []
    for index, block in enumerate(route):
        if graph.blocks[block].layer is not MapLayer.drivable_area:
            continue
        polygon = graph.blocks[block].geometry
        if any(polygon.intersects(g) and polygon.intersection(g).area > 1.0 for g in seen):
            return route[:index]
        seen.append(polygon)
    return route


def correct_route(graph: RoadblockGraph, pose: NDArray[np.float64], roadblock_ids: Sequence[str]) -> list[str]:
    """NAVSIM's ``route_roadblock_correction`` of a frame's route at the ego rear-axle ``pose`` (x, y, heading).

    Fix 1: a route the ego is not on is extended backwards to the ego's block (BFS, depth 15),
    else re-joined forwards from it to one of the first three route blocks (depth 30). Fix 2:
    consecutive route blocks that are not linked get the blocks between them (BFS, depth 30).
    Fix 3: the route is cut where a roadblock connector overlaps an earlier one (a loop).
    """
    route = list(dict.fromkeys(roadblock_ids))
    if not route:
        return route
    start, candidates = _current_block(graph, pose, route)
    if start not in route:
        path, found = _bfs(graph, route[0], candidates, 15, forward=False)
        if found:
            route = path[:-1] + route
        else:
            path, found = _bfs(graph, start, route[:3], 30, forward=True)
            if found:
                route = path + route[route.index(path[-1]) + 1 :]
    linked = [route[0]]
    for previous, block in zip(route, route[1:]):
        if previous not in graph.edges(block, forward=False):
            path, found = _bfs(graph, previous, [block], 30, forward=True)
            if found and len(path) >= 3:
                linked.extend(path[1:-1])
        linked.append(block)
    return _remove_loops(graph, linked)


class NavsimAdapter(Adapter):
    """NAVSIM / OpenScene log pickles in ``logs`` with the nuPlan maps under ``maps_root``.

    Parameters
    ----------
    logs : folder of ``<log_name>.pkl`` files.
    maps_root : the nuPlan maps root (``LOCATION/VERSION/map.gpkg``).
    split : the ``split`` of the scene frames; default the name of ``logs`` (``navtest``, ``mini``...).
    scene_filter : keep only NAVSIM scenes (see the module notes); ``None`` converts every frame.
    sensor_blobs : OpenScene's ``sensor_blobs/<split>`` root; with it, cameras and LiDAR are referenced
        (a file that is not there is left out of its frame and counted in the manifest).
    require_sensors : a sensor file missing under ``sensor_blobs`` is bad input (the log is skipped).
    """

    name = "navsim"

    def __init__(
        self,
        logs: str | Path,
        maps_root: str | Path,
        split: str | None = None,
        scene_filter: SceneFilter | None = None,
        sensor_blobs: str | Path | None = None,
        *,
        require_sensors: bool = False,
    ) -> None:
        self.logs = Path(logs)
        self.maps_root = Path(maps_root)
        self.split = split or self.logs.resolve().name
        self.scene_filter = scene_filter
        self.sensor_blobs = None if sensor_blobs is None else Path(sensor_blobs)
        self.require_sensors = require_sensors

    def source_info(self) -> SourceInfo:
        return SourceInfo(
            SourceDataset.navsim.value,
            f"openscene-logs+{MAPS_VERSION}",
            str(self.logs.resolve()),
            options={
                "maps_root": str(self.maps_root.resolve()),
                "split": self.split,
                "scene_filter": None if self.scene_filter is None else self.scene_filter.to_options(),
                "sensors": self.sensor_blobs is not None,
                "require_sensors": self.require_sensors,
            },
        )

    @property
    def sensor_root(self) -> Path | None:
        return self.sensor_blobs

    def scenes(self) -> list[str]:
        if not self.logs.is_dir():
            raise InputError(
                self.logs, None, "a folder of NAVSIM/OpenScene log pickles (<log_name>.pkl)", got="no such folder"
            )
        logs = sorted(p.stem for p in self.logs.glob("*.pkl"))
        if self.scene_filter is not None and self.scene_filter.log_names is not None:
            logs = [log for log in logs if log in self.scene_filter.log_names]
        return logs

    def load_map(self, map_id: str) -> list[MapElement]:
        """The nuPlan map ``map_id`` (``location/version``) names, from its GeoPackage."""
        location = map_id.partition("/")[0]
        map_file, resolved = resolve_map(self.maps_root, location)
        if resolved != map_id:
            raise InputError(map_file, "map_id", f"the map {map_id!r} the samples reference", got=repr(resolved))
        return list(load_nuplan_map(str(map_file), map_id))

    def convert_scene(self, scene_id: str) -> SceneData:
        path = self.logs / f"{scene_id}.pkl"
        raw_frames = load_pickle(path)
        if not isinstance(raw_frames, list):
            raise InputError(
                path, None, "a list of frame dicts (one NAVSIM/OpenScene log)", got=type(raw_frames).__name__
            )
        if not raw_frames:
            return SceneData([])
        reader = _Reader(path)
        frames = [reader.frame(raw, i) for i, raw in enumerate(raw_frames)]
        locations = {f.map_location for f in frames}
        if len(locations) != 1:
            raise reader.fail("map_location", "one map location per log", frames[0].token, sorted(locations))
        map_file, map_id = resolve_map(self.maps_root, frames[0].map_location)
        graph = RoadblockGraph.from_elements(load_nuplan_map(str(map_file), map_id))  # cached per process

        if self.scene_filter is None:
            keep, current = list(range(len(frames))), set(range(len(frames)))
        else:
            windows = scene_windows(raw_frames, self.scene_filter)
            keep = sorted({i for w in windows for i in w})
            current = {w[self.scene_filter.num_history_frames - 1] for w in windows}
        kept = set(keep)
        times = np.array([f.timestamp_us for f in frames], dtype=np.int64)
        if np.any(np.diff(times) <= 0):
            bad = int(np.flatnonzero(np.diff(times) <= 0)[0]) + 1
            raise reader.fail(
                "timestamp", "strictly increasing timestamps (frames in time order)", frames[bad].token, int(times[bad])
            )
        poses = np.array([f.pose for f in frames])
        yaw_rate = np.gradient(np.unwrap(poses[:, 2]), times * 1e-6) if len(frames) > 1 else np.zeros(1)
        global_boxes = [_box_global(f) for f in frames]
        track_rows = [{t: j for j, t in enumerate(f.track_tokens)} for f in frames]
        future_steps = list(range(1, FUTURE_STEPS + 1))
        files = SensorFiles(self.require_sensors)

        samples = []
        for i in keep:
            frame = frames[i]
            samples.append(
                Sample(
                    token=frame.token,
                    dataset=SourceDataset.navsim,
                    split=self.split if i in current else self.split + CONTEXT_SPLIT_SUFFIX,
                    scene_token=scene_id,
                    log_name=frame.log_name,
                    map_location=frame.map_location,
                    timestamp_us=frame.timestamp_us,
                    frame_index=i,
                    ego=EgoState(
                        Pose(frame.translation, frame.rotation), frame.velocity, frame.acceleration, float(yaw_rate[i])
                    ),
                    prev_token=frames[i - 1].token if i - 1 in kept else None,
                    next_token=frames[i + 1].token if i + 1 in kept else None,
                    map_id=map_id,
                    command=frame.command,
                    ego_past=_trajectory(poses, times, i, range(-PAST_STEPS, 0)),
                    ego_future=_trajectory(poses, times, i, future_steps),
                    route_lane_ids=self._route_lanes(reader, frame, graph),
                    traffic_lights=frame.traffic_lights,
                    boxes=self._boxes(reader, frames, i, times, global_boxes, track_rows, future_steps),
                    sensors=_sensors(reader, frame, self.sensor_blobs, files) if self.sensor_blobs is not None else (),
                )
            )
        return SceneData(
            samples, absent_sensors=tuple(files.absent)
        )  # the city map comes from load_map, once per dataset

    @staticmethod
    def _route_lanes(reader: _Reader, frame: _Frame, graph: RoadblockGraph) -> tuple[str, ...]:
        unknown = [b for b in frame.roadblock_ids if b not in graph.blocks]
        if unknown:
            raise reader.fail(
                "roadblock_ids", "roadblock / roadblock-connector ids of the log's map", frame.token, unknown[0]
            )
        route = correct_route(graph, frame.pose, frame.roadblock_ids)
        return tuple(lane.element_id for block in route for lane in graph.interior.get(block, ()))

    @staticmethod
    def _boxes(
        reader: _Reader,
        frames: Sequence[_Frame],
        i: int,
        times: NDArray[np.int64],
        global_boxes: Sequence[NDArray[np.float64]],
        track_rows: Sequence[dict[str, int]],
        future_steps: Sequence[int],
    ) -> tuple[Box3D, ...]:
        frame = frames[i]
        idx, on_time = _offsets(times, i, future_steps)
        boxes = []
        for j, name in enumerate(frame.names):
            try:
                category = unify("navsim", name)
            except UnknownLabel:
                raise reader.fail(
                    "anns.gt_names",
                    "a nuPlan object type (vehicle, pedestrian, bicycle, traffic_cone, barrier, "
                    "czone_sign, generic_object)",
                    frame.token,
                    name,
                ) from None
            track = frame.track_tokens[j]
            future = np.zeros((FUTURE_STEPS, 3))
            valid = np.zeros(FUTURE_STEPS, dtype=bool)
            for k, (f, ok) in enumerate(zip(idx, on_time)):
                row = track_rows[f].get(track) if ok else None
                if row is not None:
                    future[k] = se2_to_frame(global_boxes[f][row], frame.pose)
                    valid[k] = True
            box = frame.boxes[j]
            boxes.append(
                Box3D(
                    token=frame.instance_tokens[j],
                    track_id=track,
                    category=category,
                    source_label=name,
                    center=box[:3],
                    size=box[3:6],
                    yaw=float(wrap_angle(box[6])),
                    velocity=frame.box_velocity[j],
                    future=Trajectory(future, valid),
                )
            )
        return tuple(boxes)


def convert_navsim(
    logs: str | Path,
    maps_root: str | Path,
    out: str | Path,
    *,
    split: str | None = None,
    scene_filter: SceneFilter | None = None,
    sensor_blobs: str | Path | None = None,
    workers: int = 1,
    strict: bool = False,
    progress: bool = True,
    require_sensors: bool = False,
) -> Manifest:
    """Convert the NAVSIM/OpenScene logs in ``logs`` into the dataset folder ``out`` (resumable).

    Examples
    --------
    >>> import tempfile
    >>> convert_navsim(tempfile.mkdtemp(), tempfile.mkdtemp(), tempfile.mkdtemp(), progress=False).counts["samples"]
    0
    """
    adapter = NavsimAdapter(logs, maps_root, split, scene_filter, sensor_blobs, require_sensors=require_sensors)
    return convert(adapter, out, workers=workers, strict=strict, progress=progress)
