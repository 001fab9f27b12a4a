"""Scorer inputs from a converted dataset (:class:`cmmi_bench.core.store.Dataset`).

What NAVSIM's metric cache holds, rebuilt from our schema:

* **initial state**: the sample's rear-axle pose (global), ``ego.velocity`` and
  ``ego.acceleration`` (ego frame), steering / yaw rate / yaw acceleration 0, as the cache's
  ``EgoState`` from ``ego_dynamic_state``;
* **observation**: the annotated boxes of the sample and of the following 2 Hz samples
  (``next_token`` chain, 0 ... 5 s for v1.1, 0 ... 4 s for v2), matched by ``track_id`` and moved
  to the global frame, then :func:`~cmmi_bench.metrics.navsim.observation.interpolate_keyframes`.
  Objects of the nuPlan ``Agent`` types (vehicles, pedestrians, bicycles; motorcycles count as
  vehicles) are agents, everything else static. Keyframes after the dataset's last sample
  come from that sample's box futures (the logged positions of the objects it holds), as
  NAVSIM only scores frames whose future frames are in the log;
* **drivable map**: roadblock, lane, lane connector, intersection and carpark elements within
  100 m of the ego centre (``_map_radius = 100``); lanes and connectors whose id is in
  ``route_lane_ids`` are on route;
* **centreline**: the route lanes' centrelines chained from the route lane under the ego
  (smallest heading error, else the closest) along ``successors`` within the route, up to 30
  lanes. NAVSIM's PDM-Closed runs a Dijkstra search over route roadblocks; on a dataset whose
  route lanes form a chain the two agree;
* **expert**: ``ego_future`` (8 poses, ego frame).

EP needs the reference planner's trajectory of every scene (PDM-Closed in NAVSIM). By default
:func:`evaluate` plans it with :func:`~cmmi_bench.metrics.navsim.pdm_closed.plan_pdm_closed`
(10 Hz poses, used as they are, as NAVSIM samples its cached trajectory); it may instead take
a second set of 8-pose trajectories (for example a PDM-Closed run's ``predictions.parquet``),
interpolated from 2 Hz like the agent's, an approximation of the official reference.
PDM-Closed also needs the objects' t0 velocities, the starting lane's ``speed_limit_mps`` and
the red lights at t0 (in v1.1 too).

v2 extras: red-light polygons (on-route lane connectors whose ``traffic_lights`` state is red,
held from 2 Hz), the logged history (the 3 previous samples, see :func:`_history`) and the
previous frame (``prev_token``, for EC when its trajectory is known and at most 0.55 s older).
The v2 human filter uses ``ego_future`` as the human trajectory.

Examples
--------
>>> is_agent_category("car"), is_agent_category("traffic_cone")
(True, False)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
import polars as pl
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.console import progress_bar
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.executors import Executor, LocalExecutor
from cmmi_bench.core.scenes import HISTORY_KEYFRAMES, navtest_tokens
from cmmi_bench.core.schema import FUTURE_STEPS, MapElement, MapLayer, TrafficLightState
from cmmi_bench.core.store import Dataset
from cmmi_bench.metrics.navsim.accumulator import NavsimAccumulator
from cmmi_bench.metrics.navsim.drivable import DrivableLayer, DrivableMap
from cmmi_bench.metrics.navsim.footprint import PACIFICA
from cmmi_bench.metrics.navsim.interpolation import interp1d_linear, principal_value, reference_poses
from cmmi_bench.metrics.navsim.keyframes import Keyframes, is_agent_category, read_keyframes
from cmmi_bench.metrics.navsim.observation import HORIZON_V1_S, HORIZON_V2_S, KEYFRAME_INTERVAL_S, interpolate_keyframes
from cmmi_bench.metrics.navsim.pdm_closed import PlannerInputs, plan_pdm_closed
from cmmi_bench.metrics.navsim.pipeline import TrajectoryScores, previous_frame_states, score_trajectories
from cmmi_bench.metrics.navsim.scorer import RedLights, SceneBatch
from cmmi_bench.metrics.navsim.state import NUM_STATES, initial_state_array
from cmmi_bench.metrics.protocols import NAVSIM_BATCH_SCENES, NavsimVersion

MAP_RADIUS_M = 100.0
MAX_ROUTE_LANES = 30
#: v2 EC compares with the previous frame only if it is at most 0.55 s older (``run_pdm_score_one_stage.py``).
EC_MAX_GAP_US = 550_000
_LAYERS = {
    MapLayer.roadblock: DrivableLayer.roadblock,
    MapLayer.lane: DrivableLayer.lane,
    MapLayer.lane_connector: DrivableLayer.lane_connector,
    MapLayer.intersection: DrivableLayer.intersection,
    MapLayer.carpark: DrivableLayer.carpark,
}
__all__ = ["NavsimInputs", "evaluate", "is_agent_category", "load_inputs", "route_centerline", "starting_lane"]


@dataclass(frozen=True, slots=True)
class NavsimInputs:
    """Everything :func:`~cmmi_bench.metrics.navsim.pipeline.score_trajectories` needs for B samples.

    Attributes
    ----------
    tokens : the B sample tokens, in row order.
    initial_states : (B, 11) ego states at t0 (rear axle, global frame).
    timestamp_us : (B,) t0 in µs.
    expert : (B, 8, 3) the logged future (``ego_future``), ego frame; ``expert_valid`` (B,) all 8 poses valid.
    scenes : observation, drivable map and centrelines (v2: red lights and history too).
    previous_tokens, previous_initial_states, previous_timestamp_us, previous_expert : the
        sample 0.5 s earlier (``prev_token``; ``None`` / NaN / -1 where there is none), for v2 EC.
    object_velocity : (B, N, 2) vx, vy (m/s, global frame) of the observation's objects at t0 (PDM-Closed).
    speed_limit_mps : (B,) speed limit of the route lane the centreline starts on, NaN if unknown (PDM-Closed).
    red_lights : red on-route lane connectors, both versions (PDM-Closed's obstacles; v2 also scores TLC).
    """

    tokens: tuple[str, ...]
    initial_states: NDArray[np.float64]
    timestamp_us: NDArray[np.int64]
    expert: NDArray[np.float64]
    expert_valid: NDArray[np.bool_]
    scenes: SceneBatch
    previous_tokens: tuple[str | None, ...]
    previous_initial_states: NDArray[np.float64]
    previous_timestamp_us: NDArray[np.int64]
    previous_expert: NDArray[np.float64]
    object_velocity: NDArray[np.float64]
    speed_limit_mps: NDArray[np.float64]
    red_lights: RedLights


def _keyframe_boxes(
    frames: Keyframes,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[np.bool_]]:
    """(B, K, N, 5) boxes, (B, K, N, 2) velocities, (B, K, N) presence and (B, N) agent flags, global frame.

    Keyframe k of a chain is its k-th sample; past the chain's last sample (a dataset that
    ends before the observation horizon) it is completed from that sample's box futures
    (see :func:`_completed_keyframes`). Each chain numbers its tracks in the order they
    first appear (keyframe, then box order); a track's agent flag is its category at its
    first keyframe; a track listed twice in one sample keeps its last box.
    """
    chains, known = frames.forward, frames.forward >= 0
    b, k = chains.shape
    start = frames.boxes.start
    chain, keyframe = np.nonzero(known)  # chain by chain, keyframes in order
    row = chains[chain, keyframe]
    count = start[row + 1] - start[row]
    entry_chain, entry_keyframe = np.repeat(chain, count), np.repeat(keyframe, count)
    entry_box = np.arange(int(count.sum())) + np.repeat(start[row] - (np.cumsum(count) - count), count)

    # each chain's tracks in order of first appearance
    tracks = int(frames.boxes.track.max()) + 1 if len(frames.boxes.track) else 1
    key, first, entry_pair = np.unique(
        entry_chain * tracks + frames.boxes.track[entry_box], return_index=True, return_inverse=True
    )
    pair_chain = key // tracks
    per_chain = np.bincount(pair_chain, minlength=b)
    by_appearance = np.lexsort((first, pair_chain))
    rank = np.empty(len(key), dtype=np.int64)
    rank[by_appearance] = np.arange(len(key)) - np.repeat(np.cumsum(per_chain) - per_chain, per_chain)
    slot = rank[entry_pair]
    n = int(per_chain.max()) if b else 0

    boxes = np.zeros((b, k, n, 5))
    velocity = np.zeros((b, k, n, 2))
    present = np.zeros((b, k, n), dtype=bool)
    is_agent = np.zeros((b, n), dtype=bool)
    boxes[entry_chain, entry_keyframe, slot] = frames.boxes.boxes[entry_box]
    velocity[entry_chain, entry_keyframe, slot] = frames.boxes.velocity[entry_box]
    present[entry_chain, entry_keyframe, slot] = True
    at_first = entry_keyframe == entry_keyframe[first][entry_pair]
    is_agent[entry_chain[at_first], slot[at_first]] = frames.boxes.is_agent[entry_box[at_first]]
    _completed_keyframes(known, entry_chain, entry_keyframe, entry_box, slot, frames, boxes, present)
    return boxes, velocity, present, is_agent


def _completed_keyframes(
    known: NDArray[np.bool_],
    entry_chain: NDArray[np.int64],
    entry_keyframe: NDArray[np.int64],
    entry_box: NDArray[np.int64],
    slot: NDArray[np.int64],
    frames: Keyframes,
    boxes: NDArray[np.float64],
    present: NDArray[np.bool_],
) -> None:
    """Fill the keyframes after each chain's last sample from that sample's box futures, in place.

    ``boxes`` (B, K, N, 5) and ``present`` (B, K, N); the entries list every (chain,
    keyframe, box) with its track slot. NAVSIM never scores a frame without its logged
    future frames (the navtest filter asks for 10), but a converted dataset's last frames
    have valid ego futures and no later samples. Left empty, every track of such a frame
    would be seen in a single keyframe, and the metric cache's rule for those (the box
    inserted, unchanged, into all 10 Hz frames) would freeze moving vehicles in the ego's
    path. The boxes' own futures (``Box3D.future``, 0.5 ... 4.0 s, ego frame of their
    keyframe) are the logged positions of those keyframes; objects that only come into
    range later stay unseen. Velocities are left 0: the observation reads an object's speed
    at its first keyframe only, which is never a completed one.
    """
    k = known.shape[1]
    last = k - 1 - np.argmax(known[:, ::-1], axis=1)  # the chain starts with the scored sample
    on_last = np.flatnonzero(entry_keyframe == last[entry_chain])
    chain, box, where = entry_chain[on_last], entry_box[on_last], slot[on_last]
    for offset in range(1, FUTURE_STEPS + 1):
        fill = (last[chain] + offset < k) & frames.boxes.future_valid[box, offset - 1]
        boxes[chain[fill], last[chain[fill]] + offset, where[fill]] = frames.boxes.future[box[fill], offset - 1]
        present[chain[fill], last[chain[fill]] + offset, where[fill]] = True


def _heading_at(line: shapely.LineString, point: shapely.Point) -> float:
    coords = np.asarray(line.coords)
    distance = line.project(point)
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(coords, axis=0).T))])
    segment = int(np.clip(np.searchsorted(along, distance, side="right") - 1, 0, len(coords) - 2))
    dx, dy = coords[segment + 1] - coords[segment]
    return float(np.arctan2(dy, dx))


def _route_lanes(elements: Sequence[MapElement], route_lane_ids: Sequence[str]) -> dict[str, MapElement]:
    route = set(route_lane_ids)
    return {
        e.element_id: e
        for e in elements
        if e.element_id in route and e.centerline is not None and e.layer in (MapLayer.lane, MapLayer.lane_connector)
    }


def starting_lane(
    elements: Sequence[MapElement], route_lane_ids: Sequence[str], pose: NDArray[np.float64]
) -> MapElement | None:
    """The route lane under the ego with the smallest heading error, else the closest; ``None`` without route lanes."""
    lanes = _route_lanes(elements, route_lane_ids)
    if not lanes:
        return None
    point = shapely.Point(pose[0], pose[1])
    under = [e for e in lanes.values() if e.geometry.intersects(point)]
    if len(under) == 1:
        return under[0]
    if under:
        return min(under, key=lambda e: abs(np.angle(np.exp(1j * (_heading_at(e.centerline, point) - pose[2])))))
    return min(lanes.values(), key=lambda e: e.geometry.distance(point))


def route_centerline(
    elements: Sequence[MapElement], route_lane_ids: Sequence[str], pose: NDArray[np.float64]
) -> shapely.LineString | None:
    """The route's centreline from :func:`starting_lane` (see the module notes); ``None`` without route lanes."""
    start = starting_lane(elements, route_lane_ids, pose)
    return None if start is None else _chained_centerline(start, _route_lanes(elements, route_lane_ids))


def _allclose(a: NDArray[np.float64], b: NDArray[np.float64]) -> bool:
    """``np.allclose(a, b)`` of two points, on Python floats (a point's few coordinates: no array calls)."""
    return all(
        abs(x - y) <= 1e-8 + 1e-5 * abs(y) if math.isfinite(x) and math.isfinite(y) else x == y
        for x, y in zip(a.tolist(), b.tolist())
    )


def _chained_centerline(start: MapElement, lanes: dict[str, MapElement]) -> shapely.LineString:
    """``start``'s centreline followed by its successors' among the route ``lanes``, up to :data:`MAX_ROUTE_LANES`."""
    assert start.centerline is not None  # _route_lanes keeps only lanes with a centreline
    coords = [np.asarray(start.centerline.coords)]
    visited = {start.element_id}
    current = start
    for _ in range(MAX_ROUTE_LANES - 1):
        nxt = next((lanes[s] for s in current.successors if s in lanes and s not in visited), None)
        if nxt is None:
            break
        visited.add(nxt.element_id)
        assert nxt.centerline is not None  # _route_lanes keeps only lanes with a centreline
        part = np.asarray(nxt.centerline.coords)
        coords.append(part[1:] if _allclose(part[0], coords[-1][-1]) else part)
        current = nxt
    return shapely.LineString(np.concatenate(coords)[:, :2])


def _maps(
    dataset: Dataset, frames: Keyframes, scored: NDArray[np.int64], pose: NDArray[np.float64]
) -> tuple[DrivableMap, NDArray[np.object_], list[dict[str, MapElement]], NDArray[np.float64]]:
    """Drivable polygons within 100 m of each ego centre, each scored sample's route centreline,
    nearby elements by id and starting-lane speed limit; ``scored`` (B,) rows of ``frames``."""
    centre = pose[:, :2] + PACIFICA.rear_axle_to_center * np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
    polygons: list[shapely.Geometry] = []
    layers: list[DrivableLayer] = []
    scenes: list[int] = []
    on_route: list[bool] = []
    centerlines = np.empty(len(scored), dtype=object)
    nearby: list[dict[str, MapElement]] = [{} for _ in scored]
    speed_limit = np.full(len(scored), np.nan)
    by_map: dict[str, list[int]] = {}
    for i, sample in enumerate(scored):
        map_id = frames.map_id[sample]
        if map_id is None:
            raise InputError(
                dataset.root,
                "map_id",
                "samples with a map (NAVSIM scores against the drivable area)",
                record=frames.tokens[sample],
            )
        by_map.setdefault(map_id, []).append(i)
    # only the elements whose bounds come within the radius (and 1 m, against rounding) of some
    # ego centre of the batch: a superset of those within the radius, read in one scan
    reach = MAP_RADIUS_M + 1.0
    regions = [
        (map_id, (*(centre[rows].min(axis=0) - reach), *(centre[rows].max(axis=0) + reach)))
        for map_id, rows in by_map.items()
    ]
    loaded = dataset.map_regions(regions, layers=list(_LAYERS))
    for map_id, rows in by_map.items():
        elements = loaded.get(map_id, [])
        if not elements:
            raise InputError(
                dataset.root,
                "map",
                f"roadblock / lane / lane_connector / intersection / carpark elements of map {map_id!r}",
            )
        geometries = np.array([e.geometry for e in elements], dtype=object)
        near_idx, element_idx = shapely.STRtree(geometries).query(
            shapely.points(centre[rows]), predicate="dwithin", distance=MAP_RADIUS_M
        )
        # each scene's elements in map-table order, whatever part of the map was read
        order = np.lexsort((element_idx, near_idx))
        near_idx, element_idx = near_idx[order], element_idx[order]
        bounds = np.searchsorted(
            near_idx, np.arange(len(rows) + 1)
        )  # the k-th scene's pairs: bounds[k] .. bounds[k + 1]
        for k, row in enumerate(rows):
            local = [elements[j] for j in element_idx[bounds[k] : bounds[k + 1]]]
            nearby[row] = {e.element_id: e for e in local}
            route_ids = frames.route_lane_ids[scored[row]]
            route = set(route_ids)
            for e in local:
                polygons.append(e.geometry)
                layers.append(_LAYERS[e.layer])
                scenes.append(row)
                on_route.append(e.layer in (MapLayer.lane, MapLayer.lane_connector) and e.element_id in route)
            start = starting_lane(local, route_ids, pose[row])
            if start is None:
                raise InputError(
                    dataset.root,
                    "route_lane_ids",
                    "route lanes with centrelines in the map near the ego",
                    record=frames.tokens[scored[row]],
                )
            centerlines[row] = _chained_centerline(start, _route_lanes(local, route_ids))
            speed_limit[row] = start.speed_limit_mps
    return DrivableMap.from_polygons(polygons, layers, scenes, on_route), centerlines, nearby, speed_limit


def _red_lights(frames: Keyframes, nearby: list[dict[str, MapElement]]) -> RedLights:
    """v2 red-light polygons: on-route lane connectors whose light is red, per 10 Hz frame.

    The 2 Hz statuses are held until the next keyframe (``_interpolate_traffic_light_status``).
    Past the dataset's last sample they are unknown and count as not red: holding a red would
    fail a logged ego that drives on once the light (unrecorded) turns green.
    """
    polygons, scenes, red = [], [], []
    frame_times = np.arange(NUM_STATES)
    for row, chain in enumerate(frames.forward):
        route = set(frames.route_lane_ids[chain[0]])
        status: dict[str, NDArray[np.bool_]] = {}
        for k, sample in enumerate(chain[: len(frame_times) // 5 + 1]):
            for connector, state in frames.traffic_lights[sample] if sample >= 0 else ():
                element = nearby[row].get(connector)
                if connector in route and element is not None and element.layer is MapLayer.lane_connector:
                    status.setdefault(connector, np.zeros(len(chain), dtype=bool))[k] = (
                        TrafficLightState(state) is TrafficLightState.red
                    )
        for connector, keyframes in status.items():
            polygons.append(nearby[row][connector].geometry)
            scenes.append(row)
            red.append(keyframes[frame_times // 5])
    return RedLights(
        np.array(polygons, dtype=object),
        np.array(scenes, dtype=np.int64),
        np.array(red, dtype=bool).reshape(-1, NUM_STATES),
    )


def _history(frames: Keyframes) -> NDArray[np.float64]:
    """v2 history: the logged ego states of the last 1.5 s at 10 Hz before t0, (B, H, 11), right-aligned.

    As ``get_ego_past_trajectory(0, 1.5)`` -> ``InterpolatedTrajectory`` sampled at
    ``arange(start_us, end_us, 100000)[:-1]``: pose, velocity and acceleration interpolated
    linearly (heading through unwrap), steering angle, steering rate, yaw rate and yaw
    acceleration 0 (nuPlan's ``EgoState`` split state does not carry them).
    """
    missing = (frames.backward < 0).any(axis=1)
    if missing.any():  # the scored sample (row 0 of its chain) lacks some of its previous samples
        expected = f"{HISTORY_KEYFRAMES} previous samples (1.5 s of logged history) for v2 history comfort"
        raise InputError(None, "prev_token", expected, record=frames.tokens[frames.backward[np.argmax(missing), 0]])
    past = frames.backward[:, ::-1]  # (B, K) oldest first
    knots_us = frames.timestamp_us[past]
    # arange(first knot, last knot, 0.1 s)[:-1] per scene, right-aligned in H slots; the slots
    # before a shorter one sample its first knot and are NaN in the end
    count = np.maximum(-(-(knots_us[:, -1] - knots_us[:, 0]) // 100_000) - 1, 0)
    length = int(count.max()) if len(count) else 0
    step = np.arange(length) - (length - count)[:, None]  # (B, H), negative: no sample
    times = (knots_us[:, :1] + np.maximum(step, 0) * 100_000).astype(np.float64)
    values = np.concatenate([frames.pose[past], frames.velocity[past], frames.acceleration[past]], axis=2)
    values = np.moveaxis(values, 2, 1).copy()  # (B, 7, K)
    values[:, 2] = np.unwrap(values[:, 2], axis=-1)
    out = np.zeros((len(past), length, 11))
    out[..., :7] = np.moveaxis(interp1d_linear(knots_us.astype(np.float64), values, times), 1, 2)
    out[..., 2] = principal_value(out[..., 2])
    out[step < 0] = np.nan
    return out


def load_inputs(
    dataset: Dataset | str | Path, tokens: Sequence[str], version: NavsimVersion, *, parts: Sequence[str] | None = None
) -> NavsimInputs:
    """Build the scorer inputs of ``tokens`` from a converted dataset.

    ``parts``: the scene parts (:meth:`~cmmi_bench.core.store.Dataset.sample_parts`) that hold
    ``tokens``; their files are read first (``None``: the whole dataset's). Raises
    :class:`~cmmi_bench.core.errors.InputError` for unknown tokens, samples without a map or
    route, and (v2) samples without 1.5 s of logged history.
    """
    dataset = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
    version = NavsimVersion(version)
    horizon = HORIZON_V1_S if version is NavsimVersion.V1 else HORIZON_V2_S
    steps = int(round(horizon / KEYFRAME_INTERVAL_S))
    frames = read_keyframes(dataset, tokens, forward=steps, backward=HISTORY_KEYFRAMES, parts=parts)
    scored = frames.forward[:, 0]
    pose = frames.pose[scored]
    boxes, velocity, present, is_agent = _keyframe_boxes(frames)
    observation = interpolate_keyframes(boxes, velocity, present, is_agent, horizon_s=horizon)
    drivable, centerlines, nearby, speed_limit = _maps(dataset, frames, scored, pose)
    red_lights = _red_lights(frames, nearby)
    scenes = SceneBatch(observation, drivable, centerlines)
    if version is NavsimVersion.V2:
        scenes = SceneBatch(observation, drivable, centerlines, red_lights, _history(frames))
    previous = frames.backward[:, 1]
    has_previous = previous >= 0
    previous_states = _initial_states(frames, previous)
    previous_states[~has_previous] = np.nan
    previous_expert = frames.future[previous].copy()
    # the stubs type a reduction over one axis as "scalar or array"; over axis 1 of (S, 8) it is (S,)
    expert_valid = cast(NDArray[np.bool_], frames.future_valid.all(axis=1))
    previous_expert[~(has_previous & expert_valid[previous])] = np.nan
    return NavsimInputs(
        tokens=tuple(tokens),
        initial_states=_initial_states(frames, scored),
        timestamp_us=frames.timestamp_us[scored],
        expert=frames.future[scored],
        expert_valid=expert_valid[scored],
        scenes=scenes,
        previous_tokens=tuple(frames.tokens[row] if row >= 0 else None for row in previous),
        previous_initial_states=previous_states,
        previous_timestamp_us=np.where(has_previous, frames.timestamp_us[previous], -1),
        previous_expert=previous_expert,
        object_velocity=velocity[:, 0],
        speed_limit_mps=speed_limit,
        red_lights=red_lights,
    )


def _initial_states(frames: Keyframes, rows: NDArray[np.int64]) -> NDArray[np.float64]:
    return initial_state_array(frames.pose[rows], frames.velocity[rows], frames.acceleration[rows])


def evaluate(
    dataset: Dataset | str | Path,
    trajectories: dict[str, NDArray[np.float64]] | None,
    reference: dict[str, NDArray[np.float64]] | None,
    version: NavsimVersion,
    *,
    executor: Executor | None = None,
    chunk_scenes: int = NAVSIM_BATCH_SCENES,
    progress: bool = True,
) -> NavsimAccumulator:
    """Score trajectories of a converted dataset's samples against a reference planner.

    Parameters
    ----------
    trajectories : token -> (8, 3) agent poses (ego frame, 0.5 ... 4.0 s); ``None`` scores
        the logged expert (``ego_future``) of every token in ``reference`` (of every
        :func:`navtest_tokens` sample when ``reference`` is ``None`` too).
    reference : token -> (8, 3) the reference planner's poses, same frame, interpolated like
        the agent's; ``None`` plans PDM-Closed per scene
        (:func:`~cmmi_bench.metrics.navsim.pdm_closed.plan_pdm_closed`). EP is normalised by it.
    executor : where the chunks of ``chunk_scenes`` scenes are scored (default: here, in order),
        e.g. :class:`~cmmi_bench.core.executors.RayExecutor`; a local pool of W workers gets at
        least W chunks. The scores do not depend on either.
        Memory is set by the chunk: each holds its scenes' samples, maps within 100 m and
        proposals, and only the per-scene scores outlive it.
    progress : show a progress bar on stderr (on a terminal).

    Returns
    -------
    The accumulator holding one row per token (agent rows of the two-proposal scoring).
    """
    dataset = dataset if isinstance(dataset, Dataset) else Dataset(dataset)
    if trajectories is not None:
        tokens = sorted(trajectories)
    elif reference is not None:
        tokens = sorted(reference)
    else:
        tokens = navtest_tokens(dataset)
    if trajectories is not None:
        known = set(dataset.scan("samples").select("token").collect()["token"].to_list())
        unknown = [t for t in tokens if t not in known]
        if unknown:
            raise InputError(
                dataset.root,
                "token",
                "trajectories of the dataset's samples only",
                record=unknown[0],
                got=f"{len(unknown)} unknown tokens",
            )
    missing = [] if reference is None else [t for t in tokens if t not in reference]
    if missing:
        raise InputError(
            None,
            "--reference",
            "a reference trajectory for every scored token",
            record=missing[0],
            got=f"{len(missing)} missing",
        )
    ordered, part_of = _by_place_and_time(dataset, tokens)
    executor = executor or LocalExecutor()
    if isinstance(executor, LocalExecutor) and executor.workers > 1:
        # at least one chunk per worker, so that a small evaluation still uses them all
        chunk_scenes = max(1, min(chunk_scenes, -(-len(ordered) // executor.workers)))
    chunks = [ordered[start : start + chunk_scenes] for start in range(0, len(ordered), chunk_scenes)]
    job = _ScoringJob(dataset, trajectories, reference, NavsimVersion(version))
    scored: dict[int, TrajectoryScores] = {}
    items = [(index, chunk, sorted({part_of[t] for t in chunk})) for index, chunk in enumerate(chunks)]
    with progress_bar("score NAVSIM scenes", len(tokens), enabled=progress) as advance:
        for index, scores in executor.imap_unordered(_score_numbered_chunk, job, items):
            scored[index] = scores
            advance(len(chunks[index]))
    # back to the order of ``tokens``: the summary is a mean, and its last digits follow the order
    row = {token: i for i, token in enumerate(ordered)}
    back = np.array([row[token] for token in tokens], dtype=np.int64)
    everything = [scored[index] for index in range(len(chunks))]
    accumulator = NavsimAccumulator(version)
    if everything:
        sub_scores = {
            name: np.concatenate([s.sub_scores[name] for s in everything])[back] for name in everything[0].sub_scores
        }
        accumulator.update(
            tokens,
            TrajectoryScores(NavsimVersion(version), sub_scores, np.concatenate([s.score for s in everything])[back]),
        )
    return accumulator


def _by_place_and_time(dataset: Dataset, tokens: Sequence[str]) -> tuple[list[str], dict[str, str]]:
    """``tokens`` grouped by map and log, in time order: a chunk's scenes then share their map
    regions and their keyframe samples, whatever order the tokens came in (NAVSIM's are hashes);
    and the scene part (:meth:`~cmmi_bench.core.store.Dataset.sample_parts`) of each."""
    wanted = pl.Series(list(tokens), dtype=pl.String).implode()
    rows = (
        dataset.scan("samples")
        .select("token", "map_id", "scene_token", "timestamp_us")
        .filter(pl.col("token").is_in(wanted))
        .collect()
        .sort("map_id", "scene_token", "timestamp_us", "token", nulls_last=True)
    )
    ordered = rows["token"].to_list()
    if len(ordered) < len(tokens):
        known = set(ordered)
        missing = [t for t in tokens if t not in known]
        raise InputError(
            dataset.root, "token", "tokens of samples in the dataset", record=missing[0], got=f"{len(missing)} unknown"
        )
    parts = dataset.sample_parts().filter(pl.col("token").is_in(wanted))
    return ordered, dict(zip(parts["token"].to_list(), parts["part"].to_list()))


@dataclass(frozen=True, slots=True)
class _ScoringJob:
    """What every chunk of :func:`evaluate` needs (sent once to each worker)."""

    dataset: Dataset
    trajectories: dict[str, NDArray[np.float64]] | None
    reference: dict[str, NDArray[np.float64]] | None
    version: NavsimVersion


def _score_numbered_chunk(
    job: _ScoringJob, numbered: tuple[int, Sequence[str], Sequence[str]]
) -> tuple[int, TrajectoryScores]:
    """``(index, scores)`` of the index-th chunk (its tokens and the scene parts holding them):
    chunks finish in any order, the accumulator takes them in order."""
    index, batch, parts = numbered
    return index, _score_chunk(job, batch, parts)


def _score_chunk(job: _ScoringJob, batch: Sequence[str], parts: Sequence[str] | None = None) -> TrajectoryScores:
    """The agent rows of one chunk of scenes (a module-level function: executors' workers import it)."""
    dataset, trajectories, reference, version = job.dataset, job.trajectories, job.reference, job.version
    inputs = load_inputs(dataset, batch, version, parts=parts)
    if trajectories is None:
        invalid = [t for t, ok in zip(batch, inputs.expert_valid) if not ok]
        if invalid:
            raise InputError(dataset.root, "ego_future_valid", "8 valid expert poses", record=invalid[0])
        agent = inputs.expert
    else:
        agent = np.stack([trajectories[t] for t in batch])
    if reference is None:
        planner = PlannerInputs(
            inputs.initial_states, inputs.scenes, inputs.object_velocity, inputs.speed_limit_mps, inputs.red_lights
        )
        ref = plan_pdm_closed(planner, version).poses
    else:
        ref = reference_poses(
            inputs.initial_states[:, :3], np.stack([reference[t] for t in batch])[:, None], inputs.timestamp_us
        )[:, 0]
    if version is NavsimVersion.V1:
        return score_trajectories(inputs.initial_states, inputs.timestamp_us, agent, ref, inputs.scenes, version)
    previous = _previous_states(inputs, trajectories)
    return score_trajectories(
        inputs.initial_states,
        inputs.timestamp_us,
        agent,
        ref,
        inputs.scenes,
        version,
        human_trajectories=inputs.expert,
        previous_states=previous,
    )


def _previous_states(inputs: NavsimInputs, trajectories: dict[str, NDArray[np.float64]] | None) -> NDArray[np.float64]:
    """(B, 41, 11) simulated states of the agent's trajectory of the previous frame; NaN rows where unknown."""
    b = len(inputs.tokens)
    poses = np.full((b, 8, 3), np.nan)
    for row, token in enumerate(inputs.previous_tokens):
        close = 0 < inputs.timestamp_us[row] - inputs.previous_timestamp_us[row] <= EC_MAX_GAP_US
        if token is None or not close:
            continue
        if trajectories is None:
            poses[row] = inputs.previous_expert[row]
        elif token in trajectories:
            poses[row] = trajectories[token]
    return previous_frame_states(inputs.previous_initial_states, poses, inputs.previous_timestamp_us)
