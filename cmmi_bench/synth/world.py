"""The synthetic world end to end: a scene's map, traffic, ego expert and sensors, as samples.

A scene is fully determined by ``(seed, index, config)``: its random generator comes from
``numpy.random.SeedSequence(seed, spawn_key=(index,))``, so scenes can be generated in any
order, by any number of worker processes, and still come out byte-identical.

Timeline of a scene (seconds, scene clock): the simulation runs at 10 Hz from -2.0 s (the
history of the first keyframe) to 4.0 s after the last keyframe (its future); keyframes are
at 0.0, 0.5, ... (2 Hz), ``config.keyframes`` of them.

Each keyframe becomes a :class:`Sample`: ego pose (global), velocity and acceleration (ego
frame), past and future poses (ego frame), the boxes of every road user within
``config.box_range_m`` with their futures (ego frame of the keyframe), the light of every
lane connector, route lanes, the driving command and the navigation prompt, and a front
camera image and a LiDAR sweep stored inside the dataset (``payloads/<scene>/...``).

A draw whose expert NAVSIM's tracker cannot replay on the road, clear of every road user
and off red connectors is not generated: :func:`simulate_scene` draws the index again.

Examples
--------
>>> cfg = SynthConfig(duration_s=2.0, sensors=False)
>>> scene = generate_scene(0, 0, cfg)
>>> len(scene.samples), scene.samples[0].next_token == scene.samples[1].token
(4, True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import shapely
import shapely.ops
from numpy.typing import NDArray

from cmmi_bench.core.geometry import quaternion_from_yaw, se2_from_frame, se2_to_frame
from cmmi_bench.core.prompt import navigation_prompt
from cmmi_bench.core.schema import (
    FUTURE_STEPS,
    LINE_LAYERS,
    PAST_STEPS,
    TRAJECTORY_HZ,
    Box3D,
    EgoState,
    MapElement,
    MapLayer,
    Pose,
    Sample,
    SensorRef,
    SourceDataset,
    TrafficLight,
    TrafficLightState,
    Trajectory,
)
from cmmi_bench.core.store import PAYLOAD_DIR
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.metrics.navsim.footprint import Corner, ego_corners
from cmmi_bench.metrics.navsim.geometry import rectangles_intersect
from cmmi_bench.metrics.navsim.interpolation import reference_poses
from cmmi_bench.metrics.navsim.simulation import simulate
from cmmi_bench.metrics.navsim.state import NUM_STATES, StateIndex, initial_state_array
from cmmi_bench.sensors.image import encode_jpeg
from cmmi_bench.sensors.point_cloud import encode_pcd_bin
from cmmi_bench.synth.camera import FRONT_CAMERA_CHANNEL, default_front_camera, render_camera
from cmmi_bench.synth.events import EVENT_REACH_M, EVENTS, EventKind, EventPlan, KeepClear, lane_stretches, plan_event
from cmmi_bench.synth.expert import (
    EGO_FRONT_M,
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    PREDICTION_S,
    EgoExpert,
    EgoRoute,
    build_ego_route,
    driving_command,
    navigation_instruction,
)
from cmmi_bench.synth.ground import rasterize_ground
from cmmi_bench.synth.lidar import LIDAR_CHANNEL, LidarConfig, raycast_lidar
from cmmi_bench.synth.roads import SPEED_LIMITS_MPS, RoadNetwork, Topology, Turn, build_road_network
from cmmi_bench.synth.traffic import SIM_DT_S, SignalPlan, Traffic, TrafficDensity, plan_signals, populate_traffic

#: Version of the generator: part of every dataset's ``SourceInfo``; bump it when the same
#: seed and config would give different scenes.
GENERATOR_VERSION = "1.3.0"
#: Seconds of simulated history before the first keyframe, and of future after the last.
HISTORY_S = PAST_STEPS / TRAJECTORY_HZ
FUTURE_S = FUTURE_STEPS / TRAJECTORY_HZ
#: Keyframe timestamps start at this epoch (microseconds); scene ``i`` starts ``i`` hours later.
EPOCH_US = 1_600_000_000_000_000
_SCENE_SPACING_US = 3_600_000_000
_STEPS_PER_KEYFRAME = round(1.0 / (TRAJECTORY_HZ * SIM_DT_S))
#: Light of a connector by signal code (0 green, 1 yellow, 2 red).
_LIGHTS = (TrafficLightState.green, TrafficLightState.yellow, TrafficLightState.red)
#: The part of the ground (ego frame x0, y0, x1, y1, metres) handed to the camera renderer:
#: what the 70 deg front camera can see, out to where markings shrink below a pixel or two.
_CAMERA_VIEW_M = (-2.0, -55.0, 80.0, 55.0)
_MARKINGS_VIEW_M = 55.0
#: Pixel side (metres) of the ground reflectivity raster the LiDAR reads, and how far beyond
#: the raster its map is taken (areas are cut to that view: the cuts fall outside the raster).
_LIDAR_GROUND_RESOLUTION_M = 0.2
_LIDAR_GROUND_VIEW_MARGIN_M = 1.0
#: Painted lines are cut into pieces this long (four 9 m dash periods) for the sensors.
_LINE_PIECE_M = 36.0
_GROUND_LAYERS = frozenset(
    {
        MapLayer.walkway,
        MapLayer.carpark,
        MapLayer.drivable_area,
        MapLayer.intersection,
        MapLayer.ped_crossing,
        MapLayer.stop_line,
        *LINE_LAYERS,
    }
)
#: Every way out of the map centre is at least this long (metres): room for the ego's start
#: before a junction when an event is staged there, and for its history.
_MIN_ROAD_M = EVENT_REACH_M + 130.0
#: Road users farther than this from the ego (metres) are not watched by the expert.
_WATCH_RADIUS_M = 100.0
#: When the ego's signal group turns green (scene clock, seconds): soon enough that the ego
#: usually crosses the junction within a scene, late enough that it often meets a red light.
_EGO_GREEN_WITHIN_S = (-6.0, 12.0)
#: How often the ego's route turns left, goes straight or turns right at a junction: mostly
#: turns, where a planner must follow the lane connector's curve.
_TURN_SHARES = {Turn.left: 0.35, Turn.straight: 0.3, Turn.right: 0.35}
#: Share of scenes where the ego starts from standstill; the others start at 50-100 % of the
#: speed limit, but never faster than a stop at ``_START_STOP_DECEL_MPS2`` before the stop line.
_STANDSTILL_START_SHARE = 0.1
_START_STOP_DECEL_MPS2 = 1.2
#: Distance (metres) from the ego's path within which background traffic is placed.
_TRAFFIC_RADIUS_M = 90.0
#: Draws of one scene index before generation gives up (see :func:`simulate_scene`).
MAX_DRAWS = 32
#: Clearance (metres) the NAVSIM replay of the expert keeps from the drivable area's edge and
#: from every road user's box: a margin over the float rounding of the stored scene.
_REPLAY_MARGIN_M = 0.01
#: Seams between drivable polygons narrower than twice this (metres) are closed before the margin is taken.
_SEAM_M = 0.001
#: The topologies with a signalised junction.
_JUNCTIONS = frozenset({Topology.four_way, Topology.t_junction})
#: Map layers whose union NAVSIM counts as drivable (roadblocks, intersections, car parks).
_DRIVABLE_LAYERS = (MapLayer.roadblock, MapLayer.intersection, MapLayer.carpark)


@dataclass(frozen=True, slots=True)
class SynthConfig:
    """Everything that shapes a synthetic dataset besides the seed and the scene count.

    Attributes
    ----------
    duration_s : keyframe span of a scene, seconds (keyframes every 0.5 s).
    event_share : share of scenes with a long-tail event, in [0, 1]; event scenes are
        spread evenly over the scene indices and take the kinds in ``events`` in turn.
    events : the event kinds to draw.
    topologies : the road layouts to draw from (uniformly; an event at a junction draws from
        those with one).
    density : how much background traffic.
    sensors : render the front camera and (with ``lidar``) the LiDAR sweep.
    lidar : include the LiDAR sweep (with ``sensors``).
    image_width, image_height : camera image size, pixels.
    lidar_azimuth_resolution_deg : angle between LiDAR firings (must divide 360); coarser
        than the real sensor by default to keep sweeps small.
    jpeg_quality : camera JPEG quality.
    box_range_m : road users farther than this from the ego (metres) get no box.
    val_fraction : share of scenes in the ``val`` split (spread evenly), the rest ``train``.

    Examples
    --------
    >>> SynthConfig(duration_s=20.0).keyframes
    40
    """

    duration_s: float = 20.0
    event_share: float = 0.5
    events: tuple[EventKind, ...] = EVENTS
    topologies: tuple[Topology, ...] = tuple(Topology)
    density: TrafficDensity = field(default_factory=TrafficDensity)
    sensors: bool = True
    lidar: bool = True
    image_width: int = 256
    image_height: int = 256
    lidar_azimuth_resolution_deg: float = 1.5
    jpeg_quality: int = 85
    box_range_m: float = 60.0
    val_fraction: float = 0.2

    def __post_init__(self) -> None:
        if not 1.0 / TRAJECTORY_HZ <= self.duration_s < math.inf:  # written so that NaN fails too
            raise ValueError(
                f"duration_s must be at least one keyframe interval ({1.0 / TRAJECTORY_HZ} s) and finite, got "
                f"{self.duration_s}"
            )
        if not 0.0 <= self.event_share <= 1.0 or not 0.0 <= self.val_fraction <= 1.0:
            raise ValueError("event_share and val_fraction must lie in [0, 1]")
        if not 0.0 < self.box_range_m < math.inf:
            raise ValueError(f"box_range_m must be a positive finite distance, got {self.box_range_m}")
        if self.event_share > 0.0 and not self.events:
            raise ValueError("event_share > 0 needs at least one event kind")
        if not self.topologies:
            raise ValueError("topologies must not be empty")
        object.__setattr__(self, "events", tuple(EventKind(e) for e in self.events))
        object.__setattr__(self, "topologies", tuple(Topology(t) for t in self.topologies))
        if (
            self.event_share > 0.0
            and any(e.needs_junction for e in self.events)
            and not set(self.topologies) & _JUNCTIONS
        ):
            raise ValueError(
                f"events {[e.value for e in self.events if e.needs_junction]} need a junction topology "
                f"({', '.join(sorted(t.value for t in _JUNCTIONS))})"
            )

    @property
    def keyframes(self) -> int:
        """Keyframes per scene."""
        return max(int(round(self.duration_s * TRAJECTORY_HZ)), 1)

    def to_options(self) -> dict[str, Any]:
        """JSON-ready options for the dataset's ``SourceInfo`` (everything that changes the output)."""
        out = asdict(self)
        out["events"] = [e.value for e in self.events]
        out["topologies"] = [t.value for t in self.topologies]
        return out


@dataclass(frozen=True, slots=True, eq=False)
class SceneRun:
    """A simulated scene at 10 Hz, before it is cut into keyframes (global frame).

    Attributes
    ----------
    scene_id, index, split, event : identity of the scene and its long-tail event.
    network, route, signals : the map, the ego's route and the light program.
    times_s : (T,) simulation times, seconds (keyframes at multiples of 0.5 from 0).
    ego_pose : (T, 3) rear-axle x, y, heading; ``ego_speed``, ``ego_accel``, ``ego_yaw_rate``,
        ``ego_lat_accel``, ``ego_s`` (T,) along the path.
    track_ids, categories, sizes, attributes : the other road users, (N,) / (N, 3);
        ``attributes`` is the fixed nuScenes attribute of static objects ("" otherwise).
    actor_pose : (T, N, 3) box centre x, y and yaw; ``actor_velocity`` (T, N, 2); ``actor_active`` (T, N).
    signal_codes : (T, G) light of every signal group: 0 green, 1 yellow, 2 red.
    event_actor_ids : track ids of the road users that make the event.
    """

    scene_id: str
    index: int
    split: str
    event: EventKind
    network: RoadNetwork
    route: EgoRoute
    signals: SignalPlan
    times_s: NDArray[np.float64]
    ego_pose: NDArray[np.float64]
    ego_speed: NDArray[np.float64]
    ego_accel: NDArray[np.float64]
    ego_yaw_rate: NDArray[np.float64]
    ego_lat_accel: NDArray[np.float64]
    ego_s: NDArray[np.float64]
    track_ids: tuple[str, ...]
    categories: tuple[Category, ...]
    sizes: NDArray[np.float64]
    attributes: tuple[str, ...]
    actor_pose: NDArray[np.float64]
    actor_velocity: NDArray[np.float64]
    actor_active: NDArray[np.bool_]
    signal_codes: NDArray[np.int8]
    event_actor_ids: tuple[str, ...]


@dataclass(frozen=True, slots=True, eq=False)
class GeneratedScene:
    """One scene ready for the store: its map, its samples and the sensor files they refer to.

    ``payloads`` maps a path below the dataset's ``payloads/`` folder to the file's bytes.
    """

    scene_id: str
    map_id: str
    event: EventKind
    map_elements: tuple[MapElement, ...]
    samples: tuple[Sample, ...]
    payloads: tuple[tuple[str, bytes], ...]


def scene_id(seed: int, index: int) -> str:
    """The id of scene ``index`` of a dataset generated with ``seed``.

    Examples
    --------
    >>> scene_id(7, 12)
    'synthetic-7-00012'
    """
    return f"synthetic-{seed}-{index:05d}"


def _evenly(index: int, share: float) -> bool:
    """Whether ``index`` is one of the ``share`` of indices picked evenly (exact for every prefix)."""
    return int(np.floor((index + 1) * share + 1e-9)) > int(np.floor(index * share + 1e-9))


def scene_event(index: int, config: SynthConfig) -> EventKind:
    """The event of scene ``index``: event scenes are spread evenly and cycle through ``config.events``.

    Examples
    --------
    >>> [scene_event(i, SynthConfig(event_share=0.5)).value for i in range(4)]
    ['none', 'cut_in', 'none', 'pedestrian_step_out']
    """
    if not _evenly(index, config.event_share):
        return EventKind.none
    previous = int(np.floor(index * config.event_share + 1e-9))
    return config.events[previous % len(config.events)]


def simulate_scene(seed: int, index: int, config: SynthConfig) -> SceneRun:
    """Build scene ``index`` of a dataset with ``seed`` and simulate it at 10 Hz.

    A scene the expert cannot drive by NAVSIM's rules is not generated: when
    :func:`replay_faults` finds a keyframe whose logged future, replayed by NAVSIM's tracker,
    leaves the drivable area, touches a road user or a red light's connector (a collision
    the world did not avoid, or a yellow light met too close to stop and too far to clear),
    the next draw of the same index is simulated, up to :data:`MAX_DRAWS`. Draw 0 uses the
    index's own random stream, so scenes that pass are those of the first draw.

    Examples
    --------
    >>> config = SynthConfig(duration_s=2.0, sensors=False)
    >>> run = simulate_scene(0, 1, config)
    >>> run.ego_pose.shape, bool(np.isclose(run.times_s[0], -HISTORY_S)), replay_faults(run, config.keyframes)
    ((76, 3), True, ())
    """
    for draw in range(MAX_DRAWS):
        run = _simulate_draw(seed, index, config, draw)
        if not replay_faults(run, config.keyframes):
            return run
    raise RuntimeError(
        f"{scene_id(seed, index)}: no draw of {MAX_DRAWS} whose expert NAVSIM's tracker replays without a fault"
    )


def _simulate_draw(seed: int, index: int, config: SynthConfig, draw: int) -> SceneRun:
    """Draw ``draw`` of scene ``index``: the layout, traffic and events from its own random stream, simulated."""
    # (index, 1) is the sensors' stream (generate_scene), so later draws branch off (index, 0, draw)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index,) if draw == 0 else (index, 0, draw)))
    event = scene_event(index, config)
    sid = scene_id(seed, index)
    last_keyframe_s = (config.keyframes - 1) / TRAJECTORY_HZ
    times = np.round(np.arange(-HISTORY_S, last_keyframe_s + FUTURE_S + 1e-9, SIM_DT_S), 6)
    reach = max(SPEED_LIMITS_MPS) * (times[-1] - times[0]) + 40.0
    network, lanes, start_s, speed = _layout(rng, f"map-{sid}", config, event, reach)
    plan = plan_event(event, network, lanes, start_s, speed, rng)
    route = build_ego_route(network, plan.route, plan.lane_change)
    start_path_s = route.to_path_s(start_s)
    green = _EGO_GREEN_WITHIN_S if plan.green_at_s is None else (plan.green_at_s, plan.green_at_s)
    signals = plan_signals(network, rng, group=route.signal_group, green_within_s=green)

    front = start_s + EGO_FRONT_M
    keep: list[KeepClear] = [*plan.keep_clear]
    for lanes_of in [plan.route] if plan.lane_change is None else [plan.route, list(plan.lane_change.from_lanes)]:
        keep += lane_stretches(network, lanes_of, front - EGO_LENGTH_M - 20.0 - 1.5 * speed, front + 12.0 + 2.0 * speed)
    # traffic goes where the ego can see it: around the stretch of its path it can drive
    limit = network.lanes[plan.route[0]].speed_limit_mps
    ahead = min(reach, 1.1 * limit * (times[-1] - times[0]) + 30.0)
    seen = route.path[int(max(start_path_s - 60.0, 0.0) / route.step) : int((start_path_s + ahead) / route.step) + 2]
    region = shapely.LineString(seen).buffer(_TRAFFIC_RADIUS_M)
    vehicles, pedestrians, statics = populate_traffic(
        network,
        rng,
        config.density,
        region=region,
        keep_clear=[(k.lane_id, k.s_from, k.s_to) for k in keep],
        signals=signals,
        t0=float(times[0]),
        reach_m=reach,
    )
    traffic = Traffic(
        network,
        signals,
        [*vehicles, *plan.vehicles],
        [*pedestrians, *plan.pedestrians],
        [*statics, *plan.statics],
        dict(route.lane_offsets),
        route.path,
    )
    expert = EgoExpert(route, start_path_s, speed)
    return _run(sid, index, config, event, network, route, signals, traffic, expert, times, plan)


def replay_faults(run: SceneRun, keyframes: int) -> tuple[str, ...]:
    """Where NAVSIM's tracker, replaying the expert, breaks a rule the logged expert keeps.

    For every keyframe, the logged 8-pose future (what ``eval navsim --pred expert`` scores)
    is interpolated and tracked from the keyframe's logged state exactly as the scorer does
    (:func:`~cmmi_bench.metrics.navsim.simulation.simulate`), and the replayed Pacifica box
    at each of its 41 states, with :data:`_REPLAY_MARGIN_M` to spare, must have every corner
    in the map's roadblocks / intersections / car parks, meet no active road user at the same
    10 Hz step, and not meet the route's signalled connector while its light (held from the
    2 Hz keyframes, as NAVSIM does) is red. Returns one ``"<keyframe>: <fault>"`` per fault
    and keyframe; empty when the scene is fine.
    """
    first = int(round(HISTORY_S / SIM_DT_S))
    steps = first + _STEPS_PER_KEYFRAME * np.arange(keyframes)
    origin = run.ego_pose[steps]
    initial = initial_state_array(
        origin,
        np.column_stack([run.ego_speed[steps], np.zeros(keyframes)]),
        np.column_stack([run.ego_accel[steps], run.ego_lat_accel[steps]]),
    )
    future = np.stack([_ego_trajectory(run, int(i), range(1, FUTURE_STEPS + 1)).poses for i in steps])
    states = simulate(initial, reference_poses(origin, future[:, None], _timestamps_us(run, steps)))[
        :, 0
    ]  # (K, 41, 11)
    corners = ego_corners(states[:, None])[:, 0]  # (K, 41, 5, 2)
    faults = np.zeros((keyframes, 3), dtype=bool)

    # closed first: the seams where two drivable polygons meet (a roadblock and the junction) are
    # cracks of float width in the union, which the margin would widen into gaps
    drivable = (
        shapely.union_all([e.geometry for e in run.network.elements if e.layer in _DRIVABLE_LAYERS])
        .buffer(_SEAM_M)
        .buffer(-_SEAM_M - _REPLAY_MARGIN_M)
    )
    inside = shapely.contains_xy(drivable, corners[..., : Corner.CENTER, 0], corners[..., : Corner.CENTER, 1])
    faults[:, 0] = ~inside.all(axis=(1, 2))

    at = steps[:, None] + np.arange(NUM_STATES)  # (K, 41) simulation steps of the replay
    n = run.actor_pose.shape[1]
    ego = np.concatenate(
        [
            corners[..., Corner.CENTER, :],
            states[..., StateIndex.HEADING, None],
            np.broadcast_to([EGO_LENGTH_M + 2 * _REPLAY_MARGIN_M, EGO_WIDTH_M + 2 * _REPLAY_MARGIN_M], at.shape + (2,)),
        ],
        axis=-1,
    )
    actors = np.concatenate(
        [run.actor_pose[at], np.broadcast_to(run.sizes[:, :2], at.shape + (n, 2))], axis=-1
    )  # (K, 41, N, 5)
    hit = rectangles_intersect(np.repeat(ego[:, :, None], n, axis=2).reshape(-1, 5), actors.reshape(-1, 5)).reshape(
        at.shape + (n,)
    )
    faults[:, 1] = (hit & run.actor_active[at]).any(axis=(1, 2))

    connector = next(
        (
            lane
            for lane_id in run.route.lanes
            if (lane := run.network.lanes[lane_id]).is_connector
            and lane.signal_group is not None
            and lane.signal_group == run.route.signal_group
        ),
        None,
    )
    if connector is not None:
        held = steps[:, None] + _STEPS_PER_KEYFRAME * (np.arange(NUM_STATES) // _STEPS_PER_KEYFRAME)
        red = run.signal_codes[held, connector.signal_group] == _LIGHTS.index(TrafficLightState.red)
        boxes = shapely.polygons(corners[..., [0, 1, 2, 3, 0], :])
        faults[:, 2] = (red & shapely.intersects(boxes, connector.polygon.buffer(_REPLAY_MARGIN_M))).any(axis=1)
    names = ("off the drivable area", "meets a road user", "on a red connector")
    return tuple(f"{k}: {names[j]}" for k, j in zip(*np.nonzero(faults)))


def _layout(
    rng: np.random.Generator, map_id: str, config: SynthConfig, event: EventKind, reach: float
) -> tuple[RoadNetwork, tuple[str, ...], float, float]:
    """A road network and the ego's route, start (rear-axle arc length) and speed."""
    topologies = [t for t in config.topologies if t in _JUNCTIONS] if event.needs_junction else config.topologies
    for _ in range(50):
        topology = topologies[int(rng.integers(len(topologies)))]
        network = build_road_network(map_id, topology, rng, min_arm_length_m=max(reach, _MIN_ROAD_M))
        lanes, start_s = _ego_route(network, rng, event)
        first = network.lanes[lanes[0]]
        if event.needs_second_lane and first.left_id is None and first.right_id is None:
            continue
        limit = first.speed_limit_mps
        speed = 0.0 if rng.random() < _STANDSTILL_START_SHARE else limit * float(rng.uniform(0.5, 1.0))
        stop = _stop_line_s(network, lanes)
        if stop is not None:  # slow enough to stop gently should the light be red
            to_line = stop - start_s - EGO_FRONT_M
            speed = min(speed, float(np.sqrt(2.0 * _START_STOP_DECEL_MPS2 * max(to_line - 3.0, 0.0))))
        return network, lanes, start_s, speed
    raise RuntimeError("no road layout with a second lane for the event after 50 tries")


def _stop_line_s(network: RoadNetwork, lanes: Sequence[str]) -> float | None:
    at = 0.0
    for lane_id in lanes:
        lane = network.lanes[lane_id]
        if lane.stop_line_s is not None:
            return at + lane.stop_line_s
        at += lane.length_m
    return None


def _ego_route(network: RoadNetwork, rng: np.random.Generator, event: EventKind) -> tuple[tuple[str, ...], float]:
    """The ego's route (map edge to map edge) and its start arc length (rear axle)."""
    lanes = network.lanes
    if network.signal_groups:
        connectors = [lane for lane in lanes.values() if lane.is_connector]
        # a red light's cross traffic is the group served just before the ego's: the first group's is the pedestrian
        # phase
        arm = int(rng.integers(1 if event is EventKind.red_light else 0, network.signal_groups))
        mine = [c for c in connectors if c.signal_group == arm]
        turns = sorted({c.turn for c in mine if c.turn is not None}, key=lambda t: list(Turn).index(t))
        weights = np.array([_TURN_SHARES[t] for t in turns])
        turn = turns[int(rng.choice(len(turns), p=weights / weights.sum()))]
        options = [c for c in mine if c.turn is turn]
        if event.needs_second_lane:
            options = [
                c for c in options if lanes[c.predecessors[0]].left_id or lanes[c.predecessors[0]].right_id
            ] or options
        connector = options[int(rng.integers(len(options)))]
        back = [connector.predecessors[0]]
        while lanes[back[-1]].predecessors:
            back.append(lanes[back[-1]].predecessors[0])
        route = [*reversed(back), connector.lane_id]
        while lanes[route[-1]].successors:
            route.append(lanes[route[-1]].successors[0])
        to_line_m = float(rng.uniform(*event.start_before_stop_line_m))
        stop = _stop_line_s(network, route)
        assert stop is not None
        return tuple(route), stop - to_line_m - EGO_FRONT_M
    starts = [lane for lane in lanes.values() if not lane.predecessors and not lane.is_connector]
    first = starts[int(rng.integers(len(starts)))]
    route = [first.lane_id]
    while lanes[route[-1]].successors:
        route.append(lanes[route[-1]].successors[0])
    return tuple(route), float(rng.uniform(30.0, 80.0))


def _run(
    sid: str,
    index: int,
    config: SynthConfig,
    event: EventKind,
    network: RoadNetwork,
    route: EgoRoute,
    signals: SignalPlan,
    traffic: Traffic,
    expert: EgoExpert,
    times: NDArray[np.float64],
    plan: EventPlan,
) -> SceneRun:
    """Step the ego and the traffic together and record both."""
    n, m = len(times), len(traffic.track_ids)
    ego = np.zeros((n, 8))
    pose = np.zeros((n, m, 3))
    velocity = np.zeros((n, m, 2))
    active = np.zeros((n, m), dtype=bool)
    codes = np.zeros((n, signals.groups), dtype=np.int8)
    sizes = traffic.sizes[:, :2]
    near_route = traffic.near_path(route.path, 2.0 * EGO_WIDTH_M)
    for k, t in enumerate(times):
        state = expert.state()
        snap = traffic.snapshot()
        ego[k] = [*state.pose, state.speed, state.accel, state.yaw_rate, state.lat_accel, state.s]
        pose[k], velocity[k], active[k] = snap.pose, snap.velocity, snap.active
        codes[k] = signals.codes(float(t))
        x, y, _ = state.pose
        watch = np.flatnonzero(
            near_route & snap.active & (np.hypot(snap.pose[:, 0] - x, snap.pose[:, 1] - y) < _WATCH_RADIUS_M)
        )
        accel = expert.control(
            codes[k], snap.pose[watch], traffic.predict(PREDICTION_S, watch), sizes[watch], snap.velocity[watch]
        )
        traffic.step(float(t), expert.as_road_user())
        expert.advance(accel)
    static_attr = {s.track_id: s.attribute for s in traffic.statics}
    return SceneRun(
        scene_id=sid,
        index=index,
        split="val" if _evenly(index, config.val_fraction) else "train",
        event=event,
        network=network,
        route=route,
        signals=signals,
        times_s=times,
        ego_pose=ego[:, :3],
        ego_speed=ego[:, 3],
        ego_accel=ego[:, 4],
        ego_yaw_rate=ego[:, 5],
        ego_lat_accel=ego[:, 6],
        ego_s=ego[:, 7],
        track_ids=traffic.track_ids,
        categories=traffic.categories,
        sizes=traffic.sizes,
        attributes=tuple(static_attr.get(t, "") for t in traffic.track_ids),
        actor_pose=pose,
        actor_velocity=velocity,
        actor_active=active,
        signal_codes=codes,
        event_actor_ids=plan.actor_ids,
    )


# --------------------------------------------------------------------------------------
# keyframes
# --------------------------------------------------------------------------------------


def generate_scene(seed: int, index: int, config: SynthConfig) -> GeneratedScene:
    """Generate scene ``index`` of a dataset with ``seed``: its map elements, samples and sensor payloads.

    Examples
    --------
    >>> scene = generate_scene(3, 0, SynthConfig(duration_s=1.0, image_width=64, image_height=64))
    >>> [ref.channel for ref in scene.samples[0].sensors], len(scene.payloads)
    (['CAM_FRONT', 'LIDAR_TOP'], 4)
    """
    run = simulate_scene(seed, index, config)
    sensor_rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(index, 1)))
    samples, payloads = _keyframes(run, config, sensor_rng)
    return GeneratedScene(
        run.scene_id, run.network.map_id, run.event, run.network.elements, tuple(samples), tuple(payloads)
    )


def _keyframes(
    run: SceneRun, config: SynthConfig, rng: np.random.Generator
) -> tuple[list[Sample], list[tuple[str, bytes]]]:
    """The samples of a run's keyframes and their sensor files (path below ``payloads/``, bytes).

    ``rng`` drives the LiDAR's dropout and noise only, so the tables do not depend on
    whether sensors are rendered.
    """
    first = int(round(HISTORY_S / SIM_DT_S))
    steps = [first + k * _STEPS_PER_KEYFRAME for k in range(config.keyframes)]
    tokens = [f"{run.scene_id}-{k:03d}" for k in range(len(steps))]
    connectors = [lane for lane in run.network.lanes.values() if lane.is_connector]
    camera = default_front_camera(config.image_width, config.image_height)
    ground_map = _GroundMap(run.network) if config.sensors else None
    lidar = (
        LidarConfig(azimuth_resolution_deg=config.lidar_azimuth_resolution_deg)
        if config.sensors and config.lidar
        else None
    )
    if lidar is not None:
        # The ground raster covers every ground return: the sensor's reach around its mount, in whole pixels.
        reach = lidar.ground_reach_m() + float(np.hypot(*lidar.sensor_to_ego.translation[:2]))
        half = _LIDAR_GROUND_RESOLUTION_M * math.ceil(reach / _LIDAR_GROUND_RESOLUTION_M)
    samples, payloads = [], []
    for k, (i, token, timestamp) in enumerate(zip(steps, tokens, _timestamps_us(run, np.array(steps)).tolist())):
        origin = run.ego_pose[i]
        boxes = _boxes(run, i, token, origin, config.box_range_m)
        sensors: list[SensorRef] = []
        if ground_map is not None:
            rel = f"{run.scene_id}/{FRONT_CAMERA_CHANNEL}/{token}.jpg"
            image = render_camera(camera, ground_map.around(origin, _CAMERA_VIEW_M, _MARKINGS_VIEW_M), boxes)
            payloads.append((rel, encode_jpeg(image, config.jpeg_quality)))
            sensors.append(camera.to_sensor_ref(f"{PAYLOAD_DIR}/{rel}", timestamp))
        if lidar is not None and ground_map is not None:
            view = half + _LIDAR_GROUND_VIEW_MARGIN_M
            local = ground_map.around(origin, (-view, -view, view, view), view)
            ground = rasterize_ground(local, half_extent_m=half, resolution_m=_LIDAR_GROUND_RESOLUTION_M)
            points = raycast_lidar(lidar, boxes, rng, ground)
            ego_points = (
                points[:, :3].astype(np.float64) @ lidar.sensor_to_ego.matrix[:3, :3].T
                + lidar.sensor_to_ego.translation
            )
            boxes = [_with_points(b, n) for b, n in zip(boxes, _points_per_box(ego_points, boxes))]
            rel = f"{run.scene_id}/{LIDAR_CHANNEL}/{token}.pcd.bin"
            payloads.append((rel, encode_pcd_bin(points)))
            sensors.append(lidar.to_sensor_ref(f"{PAYLOAD_DIR}/{rel}", timestamp))
        speed, accel, lat = run.ego_speed[i], run.ego_accel[i], run.ego_lat_accel[i]
        instruction = navigation_instruction(run.route, float(run.ego_s[i]))
        sample = Sample(
            token=token,
            dataset=SourceDataset.synthetic,
            split=run.split,
            scene_token=run.scene_id,
            log_name=f"{run.scene_id}.{run.network.topology.value}.{run.event.value}",
            map_location=f"synthetic-{run.network.topology.value}",
            timestamp_us=timestamp,
            frame_index=k,
            ego=EgoState(
                Pose(np.array([origin[0], origin[1], 0.0]), quaternion_from_yaw(origin[2])),
                np.array((speed, 0.0), dtype=np.float64),
                np.array((accel, lat), dtype=np.float64),
                run.ego_yaw_rate[i],
            ),
            prev_token=tokens[k - 1] if k > 0 else None,
            next_token=tokens[k + 1] if k + 1 < len(tokens) else None,
            map_id=run.network.map_id,
            command=driving_command(run.route, float(run.ego_s[i])),
            ego_past=_ego_trajectory(run, i, range(-PAST_STEPS, 0)),
            ego_future=_ego_trajectory(run, i, range(1, FUTURE_STEPS + 1)),
            route_lane_ids=run.route.lanes_from(float(run.ego_s[i])),
            traffic_lights=tuple(
                TrafficLight(
                    c.lane_id,
                    _LIGHTS[int(run.signal_codes[i, c.signal_group])]
                    if c.signal_group is not None
                    else TrafficLightState.unknown,
                )
                for c in connectors
            ),
            boxes=tuple(boxes),
            sensors=tuple(sensors),
        )
        samples.append(replace(sample, prompt=navigation_prompt(sample, instruction)))
    return samples, payloads


def _timestamps_us(run: SceneRun, steps: NDArray[np.int64]) -> NDArray[np.int64]:
    """(S,) µs timestamps of the samples at simulation steps ``steps`` (S,): scenes an hour apart."""
    return EPOCH_US + run.index * _SCENE_SPACING_US + np.round(run.times_s[steps] * 1e6).astype(np.int64)


def _ego_trajectory(run: SceneRun, i: int, offsets: range) -> Trajectory:
    idx = [i + o * _STEPS_PER_KEYFRAME for o in offsets]
    return Trajectory(se2_to_frame(run.ego_pose[idx], run.ego_pose[i]), np.ones(len(idx), dtype=bool))


def _boxes(run: SceneRun, i: int, token: str, origin: NDArray[np.float64], box_range_m: float) -> list[Box3D]:
    """Boxes (ego frame of step ``i``) of every active road user within range, with futures."""
    pose, active = run.actor_pose[i], run.actor_active[i]
    local = se2_to_frame(pose, origin)
    near = active & (np.hypot(local[:, 0], local[:, 1]) <= box_range_m)
    future_idx = [i + o * _STEPS_PER_KEYFRAME for o in range(1, FUTURE_STEPS + 1)]
    future = se2_to_frame(run.actor_pose[future_idx], origin)  # (F, N, 3)
    future_valid = run.actor_active[future_idx]  # (F, N)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    velocity = run.actor_velocity[i] @ np.array([[c, -s], [s, c]])  # rotate into the ego frame
    out = []
    for j in np.flatnonzero(near):
        category = run.categories[j]
        speed = float(np.hypot(*run.actor_velocity[i, j]))
        size = run.sizes[j]
        out.append(
            Box3D(
                token=f"{token}-{run.track_ids[j]}",
                track_id=run.track_ids[j],
                category=category,
                source_label=category.value,
                center=np.array((local[j, 0], local[j, 1], 0.5 * size[2]), dtype=np.float64),
                size=size,
                yaw=float(local[j, 2]),
                velocity=velocity[j],
                attribute=run.attributes[j] or _attribute(category, speed),
                future=Trajectory(np.where(future_valid[:, j, None], future[:, j], 0.0), future_valid[:, j]),
            )
        )
    return out


def _attribute(category: Category, speed: float) -> str:
    """The nuScenes attribute of a road user moving at ``speed`` m/s ("" for objects without one)."""
    if category is Category.pedestrian:
        return "pedestrian.moving" if speed > 0.1 else "pedestrian.standing"
    if category is Category.bicycle:
        return "cycle.with_rider"
    if category.is_vehicle:
        return "vehicle.moving" if speed > 0.3 else "vehicle.stopped"
    return ""


def _points_per_box(points: NDArray[np.float64], boxes: Sequence[Box3D]) -> list[int]:
    """How many of the ``(N, 3)`` ego-frame points lie inside each box (all boxes at once)."""
    if not boxes:
        return []
    centre = np.array([b.center for b in boxes])
    half = 0.5 * np.array([b.size for b in boxes])
    yaw = np.array([b.yaw for b in boxes])
    above = points[points[:, 2] > 0.1]  # boxes stand on the ground; ground returns are never inside one
    rel = above[None, :, :] - centre[:, None, :]  # (B, N, 3)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    inside = (np.abs(c * rel[..., 0] + s * rel[..., 1]) <= half[:, 0:1]) & (
        np.abs(-s * rel[..., 0] + c * rel[..., 1]) <= half[:, 1:2]
    )
    inside &= np.abs(rel[..., 2]) <= half[:, 2:3]
    counts: list[int] = inside.sum(axis=1).tolist()
    return counts


def _with_points(box: Box3D, count: int) -> Box3D:
    return Box3D(
        box.token,
        box.track_id,
        box.category,
        box.source_label,
        box.center,
        box.size,
        box.yaw,
        box.velocity,
        count,
        box.num_radar_points,
        box.attribute,
        box.visibility,
        box.future,
    )


class _GroundMap:
    """The map layers the sensors see on the ground, selected around the ego and moved into its frame.

    Painted lines are cut once into pieces of ``_LINE_PIECE_M`` (a whole number of dash
    periods) at fixed places along each line, and handed over whole: a dashed line's pattern
    starts at its first vertex, so cutting lines where the view ends would make the dashes
    crawl from frame to frame. Areas are cut to the view, which only changes what is hidden.
    """

    def __init__(self, network: RoadNetwork) -> None:
        self.elements: list[MapElement] = []
        for e in network.elements:
            if e.layer not in _GROUND_LAYERS:
                continue
            if e.layer in LINE_LAYERS:
                for k, piece in enumerate(_line_pieces(e.geometry, _LINE_PIECE_M)):
                    self.elements.append(MapElement(e.map_id, f"{e.element_id}#{k}", e.layer, piece))
            else:
                self.elements.append(e)
        self.geometries = np.array([e.geometry for e in self.elements], dtype=object)
        self.is_area = np.array(
            [
                e.layer not in LINE_LAYERS and e.layer not in (MapLayer.ped_crossing, MapLayer.stop_line)
                for e in self.elements
            ],
            dtype=bool,
        )
        self.tree = shapely.STRtree(self.geometries)

    def around(
        self, origin: NDArray[np.float64], view_m: tuple[float, float, float, float], markings_depth_m: float
    ) -> list[MapElement]:
        """Elements within ``view_m`` (x0, y0, x1, y1, ego frame, metres) of a keyframe at ``origin``
        (x, y, yaw), in its ego frame.

        Areas are taken out to the whole view; markings (lines, crossings, stop lines) only out
        to ``x = markings_depth_m`` (for the camera: beyond it they shrink below a pixel or two).
        """
        x0, y0, x1, y1 = view_m

        def view(depth: float) -> shapely.Polygon:
            corners = np.array([[x0, y0, 0.0], [depth, y0, 0.0], [depth, y1, 0.0], [x0, y1, 0.0]])
            return shapely.Polygon(se2_from_frame(corners, origin)[:, :2])

        far = self.tree.query(view(x1), predicate="intersects")
        near = self.tree.query(view(markings_depth_m), predicate="intersects")
        idx = np.union1d(far[self.is_area[far]], near)

        def to_ego(xy: NDArray[np.float64]) -> NDArray[np.float64]:
            return se2_to_frame(np.column_stack([xy, np.zeros(len(xy))]), origin)[:, :2]

        moved = shapely.transform(self.geometries[idx], to_ego)
        areas = self.is_area[idx]
        moved[areas] = shapely.clip_by_rect(moved[areas], x0, y0, x1, y1)
        out = []
        for j, geometry in zip(idx, moved):
            if not geometry.is_empty:
                e = self.elements[j]
                out.append(MapElement(e.map_id, e.element_id, e.layer, geometry))
        return out


def _line_pieces(line: shapely.Geometry, length: float) -> list[shapely.LineString]:
    """``line`` cut at every multiple of ``length`` metres of arc length from its start."""
    pieces = []
    for part in shapely.get_parts(line):
        cuts = np.append(np.arange(0.0, part.length, length), part.length)
        for a, b in zip(cuts[:-1], cuts[1:]):
            if b - a > 1e-6:
                pieces.append(shapely.ops.substring(part, a, b))
    return pieces
