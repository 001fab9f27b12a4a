"""Traffic of the synthetic world: signals, vehicles, cyclists, pedestrians and static objects.

Everything moves at ``SIM_DT_S`` (10 Hz) in the map's **global frame** (metres, radians, m/s).

* **Signals** (:class:`SignalPlan`): one signal group per junction arm, served one after the
  other (green, yellow, all-red), then a pedestrian phase with every vehicle light red. Each
  arm having its own phase means no two vehicle movements with green ever conflict.
* **Vehicles and cyclists** follow a route of lanes with the ACC car-following model (the
  intelligent driver model, IDM, calmed by the constant-acceleration heuristic):
  free-road speed from the speed limit and the curvature ahead, a leader term for anything
  that occupies a lane of their route ahead (other road users, the ego, pedestrians on a
  crossing, cones), a stop at the stop line while their light is red (or yellow, when
  they can still stop), and scripted stops (:class:`Halt`) and lane changes (:class:`CutIn`)
  of the vehicles that make an event.
* **Pedestrians** walk along sidewalk lines; crossers wait at the kerb for the pedestrian
  phase (signalised crossings) or for every approaching vehicle to be able to stop
  comfortably (mid-block crossings), scripted ones for the ego to come close.
* **Static objects** (parked cars, cones, barriers, a broken-down vehicle) stay put.

Who occupies which lane is decided geometrically each step: every footprint is tested
against the lane polygons (shrunk by ``LANE_OCCUPANCY_MARGIN_M``), so a vehicle cutting in,
a pedestrian on a crossing and a cone all block a lane the same way.

Examples
--------
>>> plan = SignalPlan(groups=2, offset_s=0.0)
>>> [state.value for state in plan.states(1.0)], [state.value for state in plan.states(11.0)]
(['green', 'red'], ['yellow', 'red'])
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np
import shapely
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from cmmi_bench.core.geometry import box_corners_2d
from cmmi_bench.core.schema import TrafficLightState
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.synth import polyline
from cmmi_bench.synth.roads import Crossing, Lane, RoadNetwork, Turn

FloatArray = NDArray[np.float64]

SIM_DT_S = 0.1
#: Agents decide every this many steps (0.2 s) and hold their acceleration in between.
DECIDE_EVERY = 2
#: Lane polygons are shrunk by this much (metres) before testing who occupies them, so a
#: road user merely grazing the neighbouring lane does not block it.
LANE_OCCUPANCY_MARGIN_M = 0.25
#: Comfortable deceleration (m/s^2) used to anticipate curves and to judge whether a
#: vehicle can still stop (for yellow lights and pedestrians' gap acceptance).
COMFORT_DECEL_MPS2 = 2.0
#: Largest deceleration an agent vehicle can apply, m/s^2.
MAX_DECEL_MPS2 = 7.0
#: Deceleration (m/s^2) of a scripted halt (:class:`Halt`): firm, a driver pulling up.
HALT_DECEL_MPS2 = 2.5
#: Lateral acceleration (m/s^2) vehicles accept in curves.
CURVE_LAT_ACCEL_MPS2 = 2.0
#: Weight of the constant-acceleration heuristic in the ACC car-following model (Kesting's c).
_ACC_COOLNESS = 0.99
#: How far ahead (metres) vehicles look for leaders and for curves.
LOOKAHEAD_M = 80.0
#: Centreline points per lane piece of the occupancy test (about 10 m).
_PIECE_POINTS = 21
#: Only lanes within this distance (metres) of the ego's path take part in occupancy tests.
_PIECE_REACH_M = 150.0

_GREEN, _YELLOW, _RED = 0, 1, 2
#: The ego's footprint (NAVSIM Pacifica), metres; its box is given per step as corners.
_EGO_LENGTH_M, _EGO_WIDTH_M = 5.176, 2.297
_STATE_NAMES = (TrafficLightState.green, TrafficLightState.yellow, TrafficLightState.red)


# --------------------------------------------------------------------------------------
# signals
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SignalPlan:
    """The fixed-time program of a junction's lights.

    Groups are served in index order, each for ``green_s + yellow_s + all_red_s``, followed
    by the pedestrian phase (``walk_s`` in which pedestrians may start, then
    ``walk_clearance_s`` for them to finish), then the cycle repeats. ``offset_s`` is the
    time (seconds, scene clock) at which group 0's green begins. ``groups == 0`` (no
    junction) has no lights.
    """

    groups: int
    offset_s: float = 0.0
    green_s: float = 10.0
    yellow_s: float = 4.0
    all_red_s: float = 2.0
    walk_s: float = 8.0
    walk_clearance_s: float = 8.0

    @property
    def group_slot_s(self) -> float:
        return self.green_s + self.yellow_s + self.all_red_s

    @property
    def cycle_s(self) -> float:
        return self.groups * self.group_slot_s + self.walk_s + self.walk_clearance_s

    def _phase(self, t: float) -> float:
        return float((t - self.offset_s) % self.cycle_s)

    def codes(self, t: float) -> NDArray[np.int8]:
        """(groups,) light of every group at time ``t``: 0 green, 1 yellow, 2 red."""
        out = np.full(self.groups, _RED, dtype=np.int8)
        if self.groups == 0:
            return out
        phase = self._phase(t)
        group = int(phase // self.group_slot_s)
        if group < self.groups:
            within = phase - group * self.group_slot_s
            if within < self.green_s:
                out[group] = _GREEN
            elif within < self.green_s + self.yellow_s:
                out[group] = _YELLOW
        return out

    def states(self, t: float) -> tuple[TrafficLightState, ...]:
        """The light of every group at time ``t``."""
        return tuple(_STATE_NAMES[c] for c in self.codes(t))

    def walk_time_left(self, t: float) -> float:
        """Seconds of the walk interval left at ``t`` (0 outside it): pedestrians may start
        crossing if they finish within this plus ``walk_clearance_s``."""
        if self.groups == 0:
            return 0.0
        into_walk = self._phase(t) - self.groups * self.group_slot_s
        return float(self.walk_s - into_walk) if 0.0 <= into_walk < self.walk_s else 0.0


def plan_signals(
    network: RoadNetwork, rng: np.random.Generator, *, group: int | None, green_within_s: tuple[float, float]
) -> SignalPlan:
    """A signal program whose ``group`` turns green at a random time in ``green_within_s``.

    The window (scene clock, seconds) lets a scene put the ego's arm on green soon enough
    that the ego usually gets through the junction within a short scene, while still
    meeting red lights, yellow lights and queues. Without a junction or a ``group`` the
    program starts at a random phase.

    Examples
    --------
    >>> from cmmi_bench.synth.roads import Topology, build_road_network
    >>> net = build_road_network("m", Topology.t_junction, np.random.default_rng(0), min_arm_length_m=80.0)
    >>> plan = plan_signals(net, np.random.default_rng(0), group=1, green_within_s=(2.0, 3.0))
    >>> plan.states(1.9)[1].value, plan.states(3.5)[1].value
    ('red', 'green')
    """
    base = SignalPlan(network.signal_groups)
    if network.signal_groups == 0 or group is None:
        return SignalPlan(network.signal_groups, offset_s=float(rng.uniform(0.0, max(base.cycle_s, 1.0))))
    start = float(rng.uniform(*green_within_s))
    return SignalPlan(network.signal_groups, offset_s=start - group * base.group_slot_s)


# --------------------------------------------------------------------------------------
# road users
# --------------------------------------------------------------------------------------


class Release(str, Enum):
    """What a pedestrian waiting at ``hold_s`` waits for."""

    signal = "signal"  # the pedestrian phase, with time to finish
    gap = "gap"  # every approaching vehicle able to stop comfortably
    ego = "ego"  # the ego's front bumper reaching ``release_ego_s`` (a scripted event)


@dataclass(frozen=True, slots=True, eq=False)
class CutIn:
    """A scripted lane change onto ``route`` once the vehicle is ``gap_m`` ahead of the ego.

    The gap is measured along the ego's path, from the ego's front bumper to the
    vehicle's rear; the change takes ``length_m`` of travel. A vehicle overtaking the ego
    changes lane once the gap has grown to ``gap_m``; with ``closing`` (a slower vehicle
    ahead that the ego catches up with) once it has shrunk to it.
    """

    route: tuple[str, ...]
    gap_m: float
    length_m: float
    closing: bool = False


@dataclass(frozen=True, slots=True)
class Halt:
    """A scripted stop: the front bumper stops at arc length ``at_s`` (metres) of the vehicle's
    route path, braking at ``HALT_DECEL_MPS2``, and the vehicle drives on ``wait_s`` seconds
    after it has come to a stand."""

    at_s: float
    wait_s: float


@dataclass(frozen=True, slots=True, eq=False)
class Vehicle:
    """A vehicle or cyclist following a route of lane ids.

    ``start_s`` is the arc length (metres) of the box centre along the route's centreline
    path; ``lateral_offset_m`` shifts it to the left of the lane centre (negative: right,
    as cyclists ride). ``attribute`` is the nuScenes attribute family, e.g. ``vehicle``.
    """

    track_id: str
    category: Category
    size: tuple[float, float, float]
    route: tuple[str, ...]
    start_s: float
    speed: float
    desired_speed: float
    lateral_offset_m: float = 0.0
    cut_in: CutIn | None = None
    halts: tuple[Halt, ...] = ()


@dataclass(frozen=True, slots=True, eq=False)
class Pedestrian:
    """A pedestrian walking ``walk`` ((Q, 2) global points) at ``speed`` m/s.

    With ``hold_s`` it stops at that arc length of its walk until ``release`` says go
    (``crossing_id`` names the crossing for signal and gap releases).
    """

    track_id: str
    size: tuple[float, float, float]
    walk: FloatArray
    speed: float
    hold_s: float | None = None
    release: Release | None = None
    crossing_id: str | None = None
    release_ego_s: float = np.inf


@dataclass(frozen=True, slots=True, eq=False)
class StaticObject:
    """Something that never moves: ``pose`` (x, y, yaw) of the box centre, global frame."""

    track_id: str
    category: Category
    size: tuple[float, float, float]
    pose: tuple[float, float, float]
    attribute: str = ""


@dataclass(frozen=True, slots=True, eq=False)
class Snapshot:
    """Every non-ego road user at one instant, global frame, in :attr:`Traffic.track_ids` order.

    ``pose`` (N, 3) box centre x, y and yaw; ``velocity`` (N, 2) m/s; ``active`` (N,)
    false once a vehicle has driven off the map.
    """

    pose: FloatArray
    velocity: FloatArray
    active: NDArray[np.bool_]


@dataclass(frozen=True, slots=True, eq=False)
class EgoState2D:
    """What traffic needs to know of the ego: footprint and motion along its path.

    ``corners`` (4, 2) global footprint; ``s_front`` arc length of the front bumper
    along the ego's path; ``speed`` m/s; ``heading`` radians.
    """

    corners: FloatArray
    s_front: float
    speed: float
    heading: float


def acc_acceleration(
    speed: FloatArray,
    desired: FloatArray,
    gap: FloatArray,
    lead_speed: FloatArray,
    *,
    a_max: FloatArray | float,
    b: float,
    headway_s: FloatArray | float,
    s0: FloatArray | float,
) -> FloatArray:
    """Car-following acceleration (m/s^2), element-wise: the ACC model of Kesting et al. (2010).

    The intelligent driver model, tempered by the constant-acceleration heuristic (CAH)
    where the IDM overreacts: to a faster vehicle cutting in close, or to an obstacle that a
    firm but ordinary stop still clears. ``gap`` is the bumper-to-obstacle distance in metres
    (``inf`` for a free road), ``lead_speed`` the obstacle's speed along the path (0 when it
    stands); the leader's acceleration is taken as zero.

    Examples
    --------
    >>> acc = dict(a_max=1.5, b=2.0, headway_s=1.5, s0=2.0)
    >>> free = acc_acceleration(np.array([10.0]), np.array([10.0]), np.array([np.inf]), np.array([0.0]), **acc)
    >>> cut_in = acc_acceleration(np.array([10.0]), np.array([12.0]), np.array([6.0]), np.array([12.0]), **acc)
    >>> float(free[0]), bool(-2.0 < cut_in[0] < 0.0)  # a faster car 6 m ahead: ease off, no hard braking
    (0.0, True)
    """
    free = 1.0 - (speed / np.maximum(desired, 0.1)) ** 4
    desired_gap = s0 + np.maximum(0.0, speed * headway_s + speed * (speed - lead_speed) / (2.0 * np.sqrt(a_max * b)))
    with np.errstate(divide="ignore", invalid="ignore"):
        finite = np.isfinite(gap)
        safe_gap = np.maximum(gap, 0.1)
        idm = a_max * (free - np.where(finite, (desired_gap / safe_gap) ** 2, 0.0))
        closing = np.maximum(speed - lead_speed, 0.0)
        cah = np.where(finite, -(closing**2) / (2.0 * safe_gap), -np.inf)
    blended = (1.0 - _ACC_COOLNESS) * idm + _ACC_COOLNESS * (cah + b * np.tanh((idm - cah) / b))
    return np.where(idm >= cah, idm, blended)


def anticipated_speed(v_cap: FloatArray, step: float, decel: float, horizon_m: float = LOOKAHEAD_M) -> FloatArray:
    """(P,) highest speed at each point of a path from which every speed cap within
    ``horizon_m`` ahead can be met braking at ``decel`` (m/s^2).

    ``v_cap`` (P,) are the caps (m/s) at points ``step`` metres apart; caps are looked at
    every 2 m ahead.

    Examples
    --------
    >>> anticipated_speed(np.array([10.0] * 40 + [2.0] * 10), 0.5, 1.0).round(1)[[0, 20, 39]].tolist()
    [6.6, 4.9, 2.8]
    """
    every = max(int(round(2.0 / step)), 1)
    offsets = np.arange(0, int(horizon_m / step), every)
    idx = np.minimum(np.arange(len(v_cap))[:, None] + offsets[None, :], len(v_cap) - 1)
    anticipated: FloatArray = np.sqrt(v_cap[idx] ** 2 + 2.0 * decel * step * offsets[None, :]).min(axis=1)
    return anticipated


def curve_speed_cap(path: FloatArray, speed_limit: FloatArray, lat_accel: float) -> FloatArray:
    """(P,) speed cap along a path: ``speed_limit`` (P,) and ``sqrt(lat_accel / |curvature|)``."""
    kappa = np.abs(polyline.curvature(path))
    kappa = np.convolve(kappa, np.ones(5) / 5.0, mode="same")  # a 2 m window against noise
    cap: FloatArray = np.minimum(speed_limit, np.sqrt(lat_accel / np.maximum(kappa, 1e-6)))
    return cap


def route_path(network: RoadNetwork, route: Sequence[str]) -> tuple[FloatArray, FloatArray, dict[str, float]]:
    """The centreline path of a route: ``(P, 2)`` points, ``(P,)`` speed limit and lane start offsets.

    Returns the points resampled at ``polyline.STEP_M``, the speed limit of the lane under
    each point, and each lane's starting arc length along the path.
    """
    pieces, limits, starts = [], [], {}
    at = 0.0
    for i, lane_id in enumerate(route):
        lane = network.lanes[lane_id]
        pts = lane.centerline if i == 0 else lane.centerline[1:]
        starts[lane_id] = at
        at += lane.length_m
        pieces.append(pts)
        limits.append(np.full(len(pts), lane.speed_limit_mps))
    raw = np.concatenate(pieces)
    path = polyline.resample(raw)
    raw_s = polyline.arc_length(raw)
    nearest = np.minimum(np.searchsorted(raw_s, polyline.arc_length(path)), len(raw) - 1)
    return path, np.concatenate(limits)[nearest], starts


# --------------------------------------------------------------------------------------
# the simulation
# --------------------------------------------------------------------------------------


class Traffic:
    """The non-ego road users of a scene, stepped together at ``SIM_DT_S``.

    Parameters
    ----------
    network
        The road network.
    signals
        The junction's light program.
    vehicles, pedestrians, statics
        The road users; actor order is vehicles, pedestrians, statics.
    ego_lane_offsets
        Starting arc length along the ego's path of every lane the ego drives (for gap
        acceptance at crossings).
    ego_path
        (P, 2) the ego's path (to measure scripted cut-in gaps).

    Examples
    --------
    >>> from cmmi_bench.synth.roads import Topology, build_road_network
    >>> net = build_road_network("m", Topology.straight, np.random.default_rng(0), min_arm_length_m=80.0)
    >>> lane = next(iter(net.lanes))
    >>> car = Vehicle("car-0", Category.car, (4.5, 1.9, 1.6), (lane,), 10.0, 8.0, 10.0)
    >>> traffic = Traffic(net, SignalPlan(0), [car], [], [], {}, np.zeros((2, 2)))
    >>> far = EgoState2D(np.full((4, 2), 1e4), 0.0, 0.0, 0.0)
    >>> for _ in range(10):
    ...     traffic.step(0.0, far)
    >>> round(float(traffic.snapshot().velocity[0] @ traffic.snapshot().velocity[0]) ** 0.5, 1) > 8.0
    True
    """

    def __init__(
        self,
        network: RoadNetwork,
        signals: SignalPlan,
        vehicles: Sequence[Vehicle],
        pedestrians: Sequence[Pedestrian],
        statics: Sequence[StaticObject],
        ego_lane_offsets: dict[str, float],
        ego_path: FloatArray,
    ) -> None:
        self.network = network
        self.signals = signals
        self.vehicles = tuple(vehicles)
        self.pedestrians = tuple(pedestrians)
        self.statics = tuple(statics)
        actors: tuple[Vehicle | Pedestrian | StaticObject, ...] = (*self.vehicles, *self.pedestrians, *self.statics)
        self.track_ids = tuple(a.track_id for a in actors)
        self.categories = tuple(
            [v.category for v in self.vehicles]
            + [Category.pedestrian] * len(self.pedestrians)
            + [s.category for s in self.statics]
        )
        self.sizes = np.array([a.size for a in actors], dtype=np.float64).reshape(-1, 3)
        self._lane_ids = list(network.lanes)
        self._lane_index = {lane_id: i for i, lane_id in enumerate(self._lane_ids)}
        lanes = list(network.lanes.values())
        self._lane_lines = np.array([shapely.LineString(lane.centerline) for lane in lanes], dtype=object)
        self._pose_cache: FloatArray | None = None
        self._steps = 0
        self._build_pieces(
            lanes, shapely.simplify(shapely.LineString(ego_path), 0.2) if len(ego_path) > 1 else shapely.Point(0.0, 0.0)
        )
        self._lane_len = np.array([lane.length_m for lane in lanes])
        self._lane_is_connector = np.array([lane.is_connector for lane in lanes], dtype=bool)
        self._near_road = network.road_surface.buffer(1.0)
        shapely.prepare(self._near_road)
        self._ego_path = np.asarray(ego_path, dtype=np.float64)
        self._ego_offsets = self._offset_row(ego_lane_offsets)
        self._init_vehicles()
        self._init_pedestrians()
        self._crossing_lanes = {c.crossing_id: self._lanes_through(c) for c in network.crossings}
        self._crossing_length = {c.crossing_id: float(np.hypot(*(c.ends[1] - c.ends[0]))) for c in network.crossings}
        self._static_pose = np.array([s.pose for s in self.statics], dtype=np.float64).reshape(-1, 3)
        first = len(self.vehicles) + len(self.pedestrians)
        if self.statics:
            static_corners = box_corners_2d(
                self._static_pose[:, :2], self.sizes[first:, 0], self.sizes[first:, 1], self._static_pose[:, 2]
            )
            found = self._occupancy(
                static_corners, self._static_pose[:, :2], self._static_pose[:, 2], 0.5 * self.sizes[first:, :2]
            )
            self._static_occupancy = (first + found[0], found[1], found[2])
        else:
            self._static_occupancy = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))

    # ---- construction ------------------------------------------------------------

    def _offset_row(self, offsets: dict[str, float]) -> FloatArray:
        row = np.full(len(self._lane_ids), np.nan)
        for lane_id, s in offsets.items():
            row[self._lane_index[lane_id]] = s
        return row

    def _route_arrays(
        self, route: Sequence[str], speed_factor: float
    ) -> tuple[FloatArray, FloatArray, FloatArray, float | None, int]:
        """Path, speed cap, lane-offset row, stop-line arc length and signal group of a route.

        The cap is each lane's speed limit times ``speed_factor`` (how fast this driver
        drives relative to the limit), and the curve speed.
        """
        path, limit, starts = route_path(self.network, route)
        limit = limit * speed_factor
        stop_s, group = None, -1
        for lane_id in route:
            lane = self.network.lanes[lane_id]
            if lane.stop_line_s is not None:
                nxt = [self.network.lanes[x] for x in route[route.index(lane_id) + 1 : route.index(lane_id) + 2]]
                if nxt and nxt[0].signal_group is not None:
                    stop_s, group = starts[lane_id] + lane.stop_line_s, int(nxt[0].signal_group)
        return path, curve_speed_cap(path, limit, CURVE_LAT_ACCEL_MPS2), self._offset_row(starts), stop_s, group

    def _init_vehicles(self) -> None:
        n = len(self.vehicles)
        factors = [v.desired_speed / self.network.lanes[v.route[0]].speed_limit_mps for v in self.vehicles]
        routes = [self._route_arrays(v.route, f) for v, f in zip(self.vehicles, factors)]
        cut_routes = [
            self._route_arrays(v.cut_in.route, f) if v.cut_in else None for v, f in zip(self.vehicles, factors)
        ]
        width = max([len(r[0]) for r in routes] + [len(r[0]) for r in cut_routes if r] + [2])
        self._v_path = np.zeros((n, width, 2))
        self._v_free = np.zeros((n, width))  # anticipated free-road speed along the path
        self._v_len = np.zeros(n)
        self._v_step = np.ones(n)
        self._v_offsets = np.full((n, len(self._lane_ids)), np.nan)
        self._v_stop = np.full(n, np.nan)
        self._v_group = np.full(n, -1, dtype=np.int64)
        self._v_lateral = np.zeros((n, width))
        for i, arrays in enumerate(routes):
            self._set_route(i, arrays)
            self._v_lateral[i] = self.vehicles[i].lateral_offset_m
        self._cut_routes = cut_routes
        self._v_shifted = np.array(
            [v.lateral_offset_m != 0.0 or v.cut_in is not None for v in self.vehicles], dtype=bool
        )
        self._v_s = np.array([v.start_s for v in self.vehicles], dtype=np.float64)
        self._v_speed = np.array([v.speed for v in self.vehicles], dtype=np.float64)
        self._v_desired = np.array([v.desired_speed for v in self.vehicles], dtype=np.float64)
        self._v_active = np.ones(n, dtype=bool)
        self._v_decision = np.zeros(n, dtype=np.int8)  # at yellow: 0 undecided, 1 go, 2 stop
        heavy = np.array([v.category in (Category.truck, Category.bus) for v in self.vehicles], dtype=bool)
        cyclist = np.array([v.category is Category.bicycle for v in self.vehicles], dtype=bool)
        self._v_amax = np.where(heavy | cyclist, 1.0, 1.5)
        self._v_headway = np.where(heavy, 1.6, 1.3)
        self._v_cutting = np.zeros(n, dtype=bool)
        self._v_accel = np.zeros(n)
        self._v_halt = np.zeros(n, dtype=np.int64)  # index of the next scripted halt
        self._v_halt_until = np.full(n, np.inf)  # when the current halt ends (inf until standing)

    def _set_route(self, i: int, arrays: tuple[FloatArray, FloatArray, FloatArray, float | None, int]) -> None:
        path, cap, offsets, stop_s, group = arrays
        m = len(path)
        self._v_path[i, :m] = path
        self._v_path[i, m:] = path[-1]
        self._v_len[i] = polyline.arc_length(path)[-1]
        self._v_step[i] = self._v_len[i] / max(m - 1, 1)
        free = anticipated_speed(cap, self._v_step[i], COMFORT_DECEL_MPS2)
        self._v_free[i, :m] = free
        self._v_free[i, m:] = free[-1]
        self._v_offsets[i] = offsets
        self._v_stop[i] = np.nan if stop_s is None else stop_s
        self._v_group[i] = group

    def _init_pedestrians(self) -> None:
        n = len(self.pedestrians)
        walks = [polyline.resample(p.walk) for p in self.pedestrians]
        width = max([len(w) for w in walks] + [2])
        self._p_path = np.zeros((n, width, 2))
        self._p_len = np.zeros(n)
        self._p_step = np.ones(n)
        for i, walk in enumerate(walks):
            self._p_path[i, : len(walk)] = walk
            self._p_path[i, len(walk) :] = walk[-1]
            self._p_len[i] = polyline.arc_length(walk)[-1]
            self._p_step[i] = self._p_len[i] / max(len(walk) - 1, 1)
        self._p_s = np.zeros(n)
        self._p_speed = np.array([p.speed for p in self.pedestrians], dtype=np.float64)
        self._p_hold = np.array([np.nan if p.hold_s is None else p.hold_s for p in self.pedestrians], dtype=np.float64)
        self._p_released = np.isnan(self._p_hold)
        self._p_heading = self._along(self._p_path, self._p_step, self._p_s, np.arange(n))[1]

    def _lanes_through(self, crossing: Crossing) -> list[tuple[int, float]]:
        """(lane index, arc length where the lane enters the crossing) of every lane crossing it."""
        out = []
        for i, line in enumerate(self._lane_lines):
            inside = shapely.intersection(line, crossing.polygon)
            if not inside.is_empty and inside.length > 0.1:
                first = shapely.get_coordinates(inside)[0]
                s = float(shapely.line_locate_point(line, shapely.Point(first)))
                out.append((i, s))
        return out

    # ---- state -------------------------------------------------------------------

    @staticmethod
    def _along(
        paths: FloatArray, step: FloatArray, s: FloatArray, rows: NDArray[np.int64]
    ) -> tuple[FloatArray, FloatArray]:
        """Points (K, 2) and headings (K,) at arc lengths ``s`` (K,) of the paths ``rows`` (K,)."""
        pos = np.minimum(np.maximum(s / step[rows], 0.0), paths.shape[1] - 2.000001)
        i = pos.astype(np.int64)
        f = (pos - i)[:, None]
        a, b = paths[rows, i], paths[rows, i + 1]
        d = b - a
        return a * (1.0 - f) + b * f, np.arctan2(d[:, 1], d[:, 0])

    def _vehicle_pose(self, s: FloatArray, rows: NDArray[np.int64]) -> FloatArray:
        """(K, 3) box centre and yaw of vehicles ``rows`` at arc lengths ``s`` (lateral offsets applied)."""
        centre, heading = self._along(self._v_path, self._v_step, s, rows)
        shifted = np.flatnonzero(self._v_shifted[rows])  # most vehicles drive on their lane's centre
        if len(shifted):
            r, q = rows[shifted], s[shifted]
            k = np.minimum(np.maximum((q / self._v_step[r]).astype(np.int64), 0), self._v_lateral.shape[1] - 2)
            lateral = self._v_lateral[r, k]
            slope = (self._v_lateral[r, k + 1] - lateral) / self._v_step[r]
            h = heading[shifted]
            centre[shifted] += np.column_stack([-np.sin(h), np.cos(h)]) * lateral[:, None]
            heading[shifted] = h + np.arctan(slope)
        return np.column_stack([centre, heading])

    def _poses(self, v_s: FloatArray, p_s: FloatArray, p_heading: FloatArray, copies: int = 1) -> FloatArray:
        """(copies * N, 3) poses of all actors for ``copies`` stacked sets of arc lengths."""
        nv, npd = len(self.vehicles), len(self.pedestrians)
        v_pose = self._vehicle_pose(v_s, np.tile(np.arange(nv), copies))
        p_xy, _ = self._along(self._p_path, self._p_step, p_s, np.tile(np.arange(npd), copies))
        p_pose = np.column_stack([p_xy, np.tile(p_heading, copies)])
        parts = [
            v_pose.reshape(copies, nv, 3),
            p_pose.reshape(copies, npd, 3),
            np.broadcast_to(self._static_pose, (copies, len(self.statics), 3)),
        ]
        return np.concatenate(parts, axis=1).reshape(-1, 3)

    def _active(self) -> NDArray[np.bool_]:
        return np.concatenate([self._v_active, np.ones(len(self.pedestrians) + len(self.statics), dtype=bool)])

    def near_path(self, path: FloatArray, distance_m: float) -> NDArray[np.bool_]:
        """(N,) which actors ever come within ``distance_m`` of ``path`` ((P, 2), global): the
        route of a vehicle (either route, for a scripted lane change), the walk of a
        pedestrian, the place of a static object (box extents included)."""
        tree = cKDTree(path[:: max(int(1.0 / polyline.STEP_M), 1)])  # about a metre apart
        reach = distance_m + 1.0 + 0.5 * np.hypot(self.sizes[:, 0], self.sizes[:, 1])
        tracks = [self._v_path[i][: int(self._v_len[i] / self._v_step[i]) + 1 : 4] for i in range(len(self.vehicles))]
        tracks += [
            self._p_path[i][: int(self._p_len[i] / self._p_step[i]) + 1 : 2] for i in range(len(self.pedestrians))
        ]
        tracks += [pose[None, :2] for pose in self._static_pose]
        near = np.array(
            [bool(np.isfinite(tree.query(t, distance_upper_bound=r)[0]).any()) for t, r in zip(tracks, reach)],
            dtype=bool,
        )
        involved: NDArray[np.bool_] = near | np.array(
            [v.cut_in is not None for v in self.vehicles] + [False] * (len(self.pedestrians) + len(self.statics)),
            dtype=bool,
        )
        return involved

    def _current_pose(self) -> FloatArray:
        """(N, 3) poses now (computed once per step)."""
        if self._pose_cache is None:
            self._pose_cache = self._poses(self._v_s, self._p_s, self._p_heading)
        return self._pose_cache

    def snapshot(self) -> Snapshot:
        """The current state of every actor."""
        pose = self._current_pose()
        moving = np.concatenate(
            [
                self._v_speed * self._v_active,
                np.where(self._p_moving(), self._p_speed, 0.0),
                np.zeros(len(self.statics)),
            ]
        )
        velocity = moving[:, None] * np.column_stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])])
        return Snapshot(pose, velocity, self._active())

    def _p_moving(self) -> NDArray[np.bool_]:
        holding = ~self._p_released & (self._p_s >= self._p_hold - 1e-6)
        return ~holding & (self._p_s < self._p_len - 1e-6)

    def corners_of(self, actors: NDArray[np.int64], pose: FloatArray) -> FloatArray:
        """(K, 4, 2) footprints of ``actors`` (K,) at ``pose`` (K, 3)."""
        return box_corners_2d(pose[:, :2], self.sizes[actors, 0], self.sizes[actors, 1], pose[:, 2]).reshape(
            len(actors), 4, 2
        )

    def predict(self, horizons_s: FloatArray, actors: NDArray[np.int64]) -> FloatArray:
        """Box centres and yaw of ``actors`` (K,) ``horizons_s`` (T,) seconds ahead, ``(K, T, 3)``.

        Vehicles keep their speed along their route but stop at a stop line they are
        stopping for; pedestrians keep walking unless they are waiting; statics stay.
        """
        tau = np.asarray(horizons_s, dtype=np.float64)[:, None]
        nv, npd = len(self.vehicles), len(self.pedestrians)
        out = np.empty((len(actors), len(tau), 3))
        v = actors[actors < nv]
        if len(v):
            front = self._v_s[v] + 0.5 * self.sizes[v, 0]
            limit = np.maximum(
                np.where(self._v_decision[v] == 2, self._v_stop[v] - front + self._v_s[v], self._v_len[v]), self._v_s[v]
            )
            v_s = np.minimum(self._v_s[v] + self._v_speed[v] * tau, limit)
            out[actors < nv] = (
                self._vehicle_pose(v_s.reshape(-1), np.tile(v, len(tau)))
                .reshape(len(tau), len(v), 3)
                .transpose(1, 0, 2)
            )
        is_p = (actors >= nv) & (actors < nv + npd)
        p = actors[is_p] - nv
        if len(p):
            p_limit = np.maximum(
                np.where(self._p_released[p], self._p_len[p], np.minimum(self._p_hold[p], self._p_len[p])), self._p_s[p]
            )
            p_s = np.where(
                self._p_moving()[p], np.minimum(self._p_s[p] + self._p_speed[p] * tau, p_limit), self._p_s[p]
            )
            xy, _ = self._along(self._p_path, self._p_step, p_s.reshape(-1), np.tile(p, len(tau)))
            out[is_p, :, :2] = xy.reshape(len(tau), len(p), 2).transpose(1, 0, 2)
            out[is_p, :, 2] = self._p_heading[p][:, None]
        static = actors >= nv + npd
        out[static] = self._static_pose[actors[static] - nv - npd][:, None, :]
        return out

    def _occupancy(
        self, corners: FloatArray, centres: FloatArray, headings: FloatArray, half_extent: FloatArray
    ) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]:
        """(actor, lane, arc length of the actor's rear-most point along the lane) for every overlap."""
        actor, piece = self._piece_tree.query(shapely.polygons(corners), predicate="intersects")
        if not len(actor):
            return actor, piece, np.zeros(0)
        pts = self._piece_points[piece]  # (K, Q, 2)
        nearest = np.argmin(((pts - centres[actor][:, None, :]) ** 2).sum(axis=2), axis=1)
        rows = np.arange(len(piece))
        origin = pts[rows, nearest]
        tangent = pts[rows, np.minimum(nearest + 1, pts.shape[1] - 1)] - pts[rows, np.maximum(nearest - 1, 0)]
        tangent /= np.maximum(np.hypot(tangent[:, 0], tangent[:, 1]), 1e-9)[:, None]
        s = (
            self._piece_s0[piece]
            + nearest * self._piece_step[piece]
            + ((centres[actor] - origin) * tangent).sum(axis=1)
        )
        rel = np.abs(np.cos(headings[actor] - np.arctan2(tangent[:, 1], tangent[:, 0])))
        extent = half_extent[actor, 0] * rel + half_extent[actor, 1] * np.sqrt(np.maximum(1.0 - rel**2, 0.0))
        return actor, self._piece_lane[piece], s - extent

    def _build_pieces(self, lanes: Sequence[Lane], near: shapely.Geometry) -> None:
        """Cut the lanes within reach of ``near`` into pieces of ``_PIECE_POINTS`` centreline
        points (about 10 m) for fast overlap tests; lanes farther away are never tested."""
        rings, lane_of, s0, step, points = [], [], [], [], []
        lines = shapely.simplify(self._lane_lines, 0.2)
        reachable = shapely.dwithin(lines, near, _PIECE_REACH_M)
        q = _PIECE_POINTS
        for index in np.flatnonzero(reachable):
            lane = lanes[int(index)]
            line = lane.centerline
            spacing = lane.length_m / max(len(line) - 1, 1)
            half = 0.5 * lane.width_m - LANE_OCCUPANCY_MARGIN_M
            starts = np.arange(0, len(line) - 1, q - 1)
            # (K, Q) point indices of every piece, the last one padded with its end point
            idx = np.minimum(starts[:, None] + np.arange(q)[None, :], len(line) - 1)
            left, right = polyline.offset(line, half)[idx], polyline.offset(line, -half)[idx]
            rings.append(np.concatenate([left, right[:, ::-1], left[:, :1]], axis=1))
            points.append(line[idx])
            lane_of.append(np.full(len(starts), index))
            s0.append(starts * spacing)
            step.append(np.full(len(starts), spacing))
        if rings:
            self._piece_tree = shapely.STRtree(shapely.polygons(np.concatenate(rings)))
            self._piece_points = np.concatenate(points)
            self._piece_lane = np.concatenate(lane_of).astype(np.int64)
            self._piece_s0 = np.concatenate(s0).astype(np.float64)
            self._piece_step = np.concatenate(step)
        else:
            self._piece_tree = shapely.STRtree([])
            self._piece_points = np.zeros((0, q, 2))
            self._piece_lane = np.zeros(0, np.int64)
            self._piece_s0 = self._piece_step = np.zeros(0)

    def _route_occupancy(self, rows: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]:
        """(vehicle, lane, rear arc length on the lane) from the vehicles' own routes: the lanes
        their box spans along the route."""
        half = 0.5 * self.sizes[rows, 0]
        rear, front = self._v_s[rows] - half, self._v_s[rows] + half
        starts = self._v_offsets[rows]
        with np.errstate(invalid="ignore"):
            spans = (starts < front[:, None]) & (starts + self._lane_len[None, :] > rear[:, None])
        r, lane = np.nonzero(spans)
        return rows[r], lane, np.maximum(rear[r] - starts[r, lane], 0.0)

    def step(self, t: float, ego: EgoState2D) -> None:
        """Advance every actor from ``t`` to ``t + SIM_DT_S``, given the ego at ``t``.

        Drivers decide (lights, leaders, scripted lane changes) every ``DECIDE_EVERY`` steps
        (0.2 s, a reaction time) and hold their acceleration in between; everybody moves at
        every step.
        """
        nv, npd = len(self.vehicles), len(self.pedestrians)
        pose = self._current_pose()
        self._pose_cache = None
        if nv and self._steps % DECIDE_EVERY == 0:
            self._v_accel = self._decide(t, pose, ego)
            self._trigger_cut_ins(ego, pose[:nv])
        self._steps += 1
        if nv:
            self._move_vehicles()
        if npd:
            self._step_pedestrians(t, ego)

    def _decide(self, t: float, pose: FloatArray, ego: EgoState2D) -> FloatArray:
        """(V,) the vehicles' accelerations for the next steps, m/s^2."""
        nv, npd = len(self.vehicles), len(self.pedestrians)
        headings = np.concatenate([pose[:, 2], [ego.heading]])
        speeds = np.concatenate(
            [self._v_speed, np.where(self._p_moving(), self._p_speed, 0.0), np.zeros(len(self.statics)), [ego.speed]]
        )
        # vehicles on plain lanes occupy the lanes of their route; whoever may stand across
        # lanes (in the junction, changing lane, a pedestrian near the road, the ego) is
        # tested against the lane pieces
        rows = np.flatnonzero(self._v_active)
        actor, lane, rear_s = self._route_occupancy(rows)
        across = self._v_cutting.copy()
        across[actor[self._lane_is_connector[lane]]] = True
        plain = ~across[actor]
        geometric = np.concatenate(
            [
                np.flatnonzero(across & self._v_active),
                nv
                + np.flatnonzero(shapely.contains_xy(self._near_road, pose[nv : nv + npd, 0], pose[nv : nv + npd, 1])),
                [len(pose)],
            ]
        ).astype(np.int64)
        sub = geometric[:-1]
        corners = np.concatenate([self.corners_of(sub, pose[sub]), ego.corners[None]])
        centres = np.concatenate([pose[sub, :2], ego.corners.mean(axis=0)[None]])
        half = np.concatenate([0.5 * self.sizes[sub, :2], [[0.5 * _EGO_LENGTH_M, 0.5 * _EGO_WIDTH_M]]])
        g_actor, g_lane, g_rear = self._occupancy(corners, centres, headings[geometric], half)
        actor = np.concatenate([actor[plain], geometric[g_actor], self._static_occupancy[0]])
        lane = np.concatenate([lane[plain], g_lane, self._static_occupancy[1]])
        rear_s = np.concatenate([rear_s[plain], g_rear, self._static_occupancy[2]])
        return self._vehicle_accelerations(t, pose[:nv], actor, lane, rear_s, headings, speeds)

    def _vehicle_accelerations(
        self,
        t: float,
        v_pose: FloatArray,
        actor: NDArray[np.int64],
        lane: NDArray[np.int64],
        rear_s: FloatArray,
        headings: FloatArray,
        speeds: FloatArray,
    ) -> FloatArray:
        """Car following behind whatever occupies a lane of each route, and stops at red lights."""
        nv = len(self.vehicles)
        length = self.sizes[:nv, 0]
        front = self._v_s + 0.5 * length
        # leaders: anything occupying a lane of my route ahead of my front bumper
        gap = self._v_offsets[:, lane] + rear_s[None, :] - front[:, None]  # (V, pairs)
        mine = actor[None, :] == np.arange(nv)[:, None]
        ahead = np.isfinite(gap) & ~mine & (gap > -1.0) & (gap < LOOKAHEAD_M)
        gap = np.where(ahead, np.maximum(gap, 0.1), np.inf)
        lead_speed = np.maximum(speeds[actor][None, :] * np.cos(headings[actor][None, :] - v_pose[:, 2:3]), 0.0)
        nearest = np.argmin(gap, axis=1) if gap.shape[1] else np.zeros(nv, dtype=np.int64)
        lead_gap = gap[np.arange(nv), nearest] if gap.shape[1] else np.full(nv, np.inf)
        lead_v = lead_speed[np.arange(nv), nearest] if gap.shape[1] else np.zeros(nv)
        # red and yellow lights
        codes = self.signals.codes(t)
        light = np.where(self._v_group >= 0, codes[np.maximum(self._v_group, 0)] if len(codes) else _GREEN, _GREEN)
        to_stop = self._v_stop - front
        before = np.isfinite(to_stop) & (to_stop > -0.5)
        can_stop = to_stop > self._v_speed**2 / (2.0 * 3.0) + 0.3 * self._v_speed
        undecided = self._v_decision == 0
        self._v_decision = np.where(light == _GREEN, 0, self._v_decision)
        self._v_decision = np.where((light == _YELLOW) & undecided & before, np.where(can_stop, 2, 1), self._v_decision)
        self._v_decision = np.where((light == _RED) & before & (self._v_decision != 1), 2, self._v_decision)
        stopping = before & (self._v_decision == 2)
        stop_gap = np.where(stopping, np.maximum(to_stop, 0.1), np.inf)
        at = np.minimum((self._v_s / self._v_step).astype(np.int64), self._v_free.shape[1] - 1)
        desired = np.minimum(self._v_desired, self._v_free[np.arange(nv), at])
        both = acc_acceleration(  # the leader and the stop line at once, stacked
            np.tile(self._v_speed, 2),
            np.tile(desired, 2),
            np.concatenate([lead_gap, stop_gap]),
            np.concatenate([lead_v, np.zeros(nv)]),
            a_max=np.tile(self._v_amax, 2),
            b=COMFORT_DECEL_MPS2,
            headway_s=np.tile(self._v_headway, 2),
            s0=np.repeat([2.0, 0.5], nv),
        )
        accel = np.minimum(np.minimum(both[:nv], both[nv:]), self._halt_accelerations(t, front))
        return np.clip(accel, -MAX_DECEL_MPS2, self._v_amax)

    def _halt_accelerations(self, t: float, front: FloatArray) -> FloatArray:
        """(V,) the acceleration (m/s^2) of each vehicle's next scripted halt; ``inf`` for none.

        A halt is a constant-deceleration stop (a driver who pulls up, not one who eases into
        a queue): it begins once stopping at the halt needs ``HALT_DECEL_MPS2``, and holds the
        vehicle until ``wait_s`` after it has come to a stand there; then the next one counts.
        """
        out = np.full(len(self.vehicles), np.inf)
        for i, vehicle in enumerate(self.vehicles):
            if self._v_halt[i] >= len(vehicle.halts):
                continue
            halt = vehicle.halts[self._v_halt[i]]
            room = halt.at_s - front[i]
            if np.isinf(self._v_halt_until[i]) and self._v_speed[i] < 0.05 and room < 1.0:
                self._v_halt_until[i] = t + halt.wait_s
            if t >= self._v_halt_until[i]:
                self._v_halt[i] += 1
                self._v_halt_until[i] = np.inf
                continue
            speed = self._v_speed[i]
            if room <= 0.1:
                out[i] = -MAX_DECEL_MPS2 if speed > 0.0 else 0.0
            elif speed**2 / (2.0 * room) >= HALT_DECEL_MPS2:
                out[i] = -(speed**2) / (2.0 * room)
        return out

    def _move_vehicles(self) -> None:
        new_speed = np.maximum(self._v_speed + self._v_accel * SIM_DT_S, 0.0)
        self._v_s = self._v_s + 0.5 * (self._v_speed + new_speed) * SIM_DT_S * self._v_active
        self._v_speed = np.where(self._v_active, new_speed, 0.0)
        self._v_active &= self._v_s + 0.5 * self.sizes[: len(self.vehicles), 0] < self._v_len

    def _step_pedestrians(self, t: float, ego: EgoState2D) -> None:
        waiting = ~self._p_released & (self._p_s >= self._p_hold - 1e-6)
        walk_left = self.signals.walk_time_left(t)
        clear: dict[str | None, bool] = {}  # gap acceptance per crossing, judged once a step
        for i in np.flatnonzero(waiting):
            spec = self.pedestrians[i]
            if spec.release is Release.ego:
                go = ego.s_front >= spec.release_ego_s
            else:
                if spec.release is Release.signal:
                    assert spec.crossing_id is not None  # a signal-released pedestrian waits at a crossing
                    crossing_time = self._crossing_length[spec.crossing_id] / max(spec.speed, 0.1)
                    go = walk_left > 0.0 and crossing_time <= walk_left + self.signals.walk_clearance_s
                else:
                    go = True
                # on a walk signal too: nobody steps in front of a vehicle that cannot stop
                if go and spec.crossing_id not in clear:
                    clear[spec.crossing_id] = self._gap_clear(spec.crossing_id, ego)
                go = go and clear[spec.crossing_id]
            self._p_released[i] = go
        moving = self._p_moving()
        limit = np.where(self._p_released, self._p_len, np.minimum(self._p_hold, self._p_len))
        self._p_s = np.where(
            moving, np.minimum(self._p_s + self._p_speed * SIM_DT_S, np.maximum(limit, self._p_s)), self._p_s
        )
        heading = self._along(self._p_path, self._p_step, self._p_s, np.arange(len(self.pedestrians)))[1]
        self._p_heading = np.where(self._p_s < self._p_len - 1e-6, heading, self._p_heading)

    def _gap_clear(self, crossing_id: str | None, ego: EgoState2D) -> bool:
        """Whether every vehicle (and the ego) about to pass the crossing can stop comfortably before it."""
        lanes = self._crossing_lanes.get(crossing_id or "", [])
        if not lanes:
            return True
        idx = np.array([i for i, _ in lanes])
        entry = np.array([s for _, s in lanes])
        nv = len(self.vehicles)
        fronts = np.concatenate([self._v_s + 0.5 * self.sizes[:nv, 0], [ego.s_front]])
        speeds = np.concatenate([self._v_speed, [ego.speed]])
        offsets = np.concatenate([self._v_offsets, self._ego_offsets[None]])[:, idx]
        lengths = np.concatenate([self.sizes[:nv, 0], [_EGO_LENGTH_M]])
        active = np.concatenate([self._v_active, [True]])
        distance = offsets + entry[None, :] - fronts[:, None]  # (V + 1, lanes)
        stop_distance = speeds**2 / (2.0 * COMFORT_DECEL_MPS2) + 1.5 * speeds + 5.0
        on_or_near = (
            np.isfinite(distance) & (distance > -(lengths[:, None] + 6.0)) & (distance < stop_distance[:, None])
        )
        return not bool((on_or_near & active[:, None]).any())

    def _trigger_cut_ins(self, ego: EgoState2D, v_pose: FloatArray) -> None:
        """Start scripted lane changes whose vehicle is far enough ahead of the ego."""
        for i, vehicle in enumerate(self.vehicles):
            if vehicle.cut_in is None or self._v_cutting[i] or not self._v_active[i]:
                continue
            rear = v_pose[i, :2] - 0.5 * vehicle.size[0] * np.array([np.cos(v_pose[i, 2]), np.sin(v_pose[i, 2])])
            s_rear, _ = polyline.project(self._ego_path, rear[None])
            gap = s_rear[0] - ego.s_front
            if (gap > vehicle.cut_in.gap_m) if vehicle.cut_in.closing else (gap < vehicle.cut_in.gap_m):
                continue
            arrays = self._cut_routes[i]
            assert arrays is not None
            path = arrays[0]
            s_new, lateral = polyline.project(path, v_pose[i, :2][None])
            self._set_route(i, arrays)
            sigma = np.arange(self._v_lateral.shape[1]) * self._v_step[i]
            u = np.clip((sigma - s_new[0]) / vehicle.cut_in.length_m, 0.0, 1.0)
            self._v_lateral[i] = lateral[0] * (1.0 - (10 * u**3 - 15 * u**4 + 6 * u**5))
            self._v_s[i] = s_new[0]
            self._v_cutting[i] = True
            self._v_decision[i] = 0


# --------------------------------------------------------------------------------------
# populating a scene
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class TrafficDensity:
    """How busy a scene is: road users per 100 m of lane or sidewalk, near the ego's path.

    ``parked_share`` is the share of car park bays that hold a car; ``crossers`` the mean
    number of pedestrians heading for each crossing.
    """

    vehicles_per_100m: float = 1.6
    cyclists_per_100m: float = 0.15
    pedestrians_per_100m: float = 2.0
    crossers: float = 1.0
    parked_share: float = 0.6


#: Vehicle kinds of the background traffic: (category, share, length, width, height ranges in metres).
_VEHICLE_KINDS = (
    (Category.car, 0.82, (4.2, 5.0), (1.75, 2.0), (1.45, 1.75)),
    (Category.truck, 0.11, (6.5, 9.5), (2.3, 2.5), (2.8, 3.5)),
    (Category.bus, 0.07, (10.5, 12.5), (2.5, 2.55), (3.1, 3.3)),
)


def _uniform(rng: np.random.Generator, bounds: tuple[float, float]) -> float:
    return float(rng.uniform(*bounds))


def random_route(
    network: RoadNetwork, start: str, length_m: float, rng: np.random.Generator, *, straight: bool = False
) -> tuple[str, ...]:
    """Lanes from ``start`` picking random successors until ``length_m`` is covered or the map ends.

    With ``straight`` the route goes straight through junctions where it can (long vehicles:
    a bus turning the junction's tight corners would sweep across the next lane).
    """
    route = [start]
    total = network.lanes[start].length_m
    while total < length_m:
        successors = network.lanes[route[-1]].successors
        if straight:
            successors = tuple(x for x in successors if network.lanes[x].turn in (None, Turn.straight)) or successors
        if not successors:
            break
        route.append(successors[int(rng.integers(len(successors)))])
        total += network.lanes[route[-1]].length_m
    return tuple(route)


def populate_traffic(
    network: RoadNetwork,
    rng: np.random.Generator,
    density: TrafficDensity,
    *,
    region: shapely.Geometry,
    keep_clear: Sequence[tuple[str, float, float]],
    signals: SignalPlan,
    t0: float,
    reach_m: float,
) -> tuple[list[Vehicle], list[Pedestrian], list[StaticObject]]:
    """Background traffic: vehicles and cyclists on lanes, pedestrians on sidewalks and
    crossings, parked cars in car parks and a few cones and barriers on sidewalks.

    Parameters
    ----------
    network
        The road network.
    rng
        All placement randomness.
    density
        How many of each.
    region
        Only road users starting inside this area (global frame) are placed: the part of
        the map the ego can see during the scene.
    keep_clear
        ``(lane_id, s_from, s_to)`` stretches where no vehicle may start (around the ego
        and its event).
    signals, t0
        The light program and the start time (seconds): vehicles starting before a red
        light start slow enough to stop at it.
    reach_m
        Route length (metres) a vehicle needs to stay on the map for the whole scene.

    Examples
    --------
    >>> from cmmi_bench.synth.roads import Topology, build_road_network
    >>> net = build_road_network("m", Topology.four_way, np.random.default_rng(0), min_arm_length_m=150.0)
    >>> vehicles, pedestrians, statics = populate_traffic(
    ...     net, np.random.default_rng(0), TrafficDensity(), region=shapely.box(-150, -150, 150, 150), keep_clear=[],
    ...     signals=SignalPlan(4), t0=0.0, reach_m=200.0)
    >>> len(vehicles) > 5 and len(pedestrians) > 5
    True
    """
    clear: dict[str, list[tuple[float, float]]] = {}
    for lane_id, lo, hi in keep_clear:
        clear.setdefault(lane_id, []).append((lo, hi))
    serial = itertools.count(1)

    def next_id(category: Category) -> str:
        return f"{category.value}-{next(serial):03d}"

    vehicles = _place_vehicles(network, rng, density, region, clear, signals, t0, reach_m, next_id)
    pedestrians = _place_pedestrians(network, rng, density, region, reach_m, next_id)
    statics = _place_statics(network, rng, density, region, next_id)
    return vehicles, pedestrians, statics


def _place_vehicles(
    network: RoadNetwork,
    rng: np.random.Generator,
    density: TrafficDensity,
    region: shapely.Geometry,
    clear: dict[str, list[tuple[float, float]]],
    signals: SignalPlan,
    t0: float,
    reach_m: float,
    next_id: Callable[[Category], str],
) -> list[Vehicle]:
    """Vehicles and cyclists spread along the lanes inside ``region``, with routes and safe start speeds."""
    shares = np.array([k[1] for k in _VEHICLE_KINDS])
    placed: list[tuple[str, float, float, Category, tuple[float, float, float], float]] = []  # lane, s, lateral, ...
    codes = signals.codes(t0)
    for lane_id, lane in network.lanes.items():
        if lane.is_connector:
            continue
        for cyclists in (False, True):
            per_100m = density.cyclists_per_100m if cyclists else density.vehicles_per_100m
            if per_100m <= 0.0 or (cyclists and not lane.kerbside):
                continue
            s = float(rng.exponential(100.0 / per_100m))
            while s < lane.length_m - 3.0:
                if cyclists:
                    category, size, lateral = Category.bicycle, (1.8, 0.65, 1.7), -(0.5 * lane.width_m - 0.9)
                else:
                    kind = _VEHICLE_KINDS[int(rng.choice(len(_VEHICLE_KINDS), p=shares))]
                    category = kind[0]
                    size = (_uniform(rng, kind[2]), _uniform(rng, kind[3]), _uniform(rng, kind[4]))
                    lateral = 0.0
                half = 0.5 * size[0]
                centre = polyline.interpolate(lane.centerline, s)
                free = all(not (lo - half - 8.0 < s < hi + half + 8.0) for lo, hi in clear.get(lane_id, []))
                # nobody starts past a stop line: it would enter the junction whatever the light
                end = lane.length_m if lane.stop_line_s is None else lane.stop_line_s - 0.5
                if free and half < s < end - half and shapely.contains_xy(region, *centre):
                    placed.append((lane_id, s, lateral, category, size, 0.0))
                s += 2.0 * half + 6.0 + float(rng.exponential(100.0 / per_100m))
    # no two on one lane closer than their lengths plus 4 m (cyclists and cars share lanes)
    by_lane: dict[str, list[int]] = {}
    for i, entry in enumerate(placed):
        by_lane.setdefault(entry[0], []).append(i)
    keep = set(range(len(placed)))
    for members in by_lane.values():
        members.sort(key=lambda i: placed[i][1])
        last = None
        for i in members:
            if last is not None and placed[i][1] - placed[last][1] < 0.5 * (placed[i][4][0] + placed[last][4][0]) + 4.0:
                keep.discard(i)
                continue
            last = i
    vehicles = []
    for members in by_lane.values():
        kept = [i for i in members if i in keep]
        for rank, i in enumerate(kept):
            lane_id, s, lateral, category, size, _ = placed[i]
            lane = network.lanes[lane_id]
            if rank + 1 < len(kept):
                ahead = placed[kept[rank + 1]]
                gap = ahead[1] - 0.5 * ahead[4][0] - s - 0.5 * size[0]
            else:
                gap = lane.length_m - s - 0.5 * size[0] + 20.0
                if lane.stop_line_s is not None:
                    gap = (
                        lane.stop_line_s - s - 0.5 * size[0] if codes.size and _red_ahead(network, lane, codes) else gap
                    )
            if category is Category.bicycle:
                desired = _uniform(rng, (3.5, 6.0))
            elif category is Category.car:
                desired = lane.speed_limit_mps * _uniform(rng, (0.85, 1.05))
            else:
                desired = lane.speed_limit_mps * _uniform(rng, (0.7, 0.9))
            speed = min(
                desired * _uniform(rng, (0.6, 1.0)), float(np.sqrt(2.0 * COMFORT_DECEL_MPS2 * max(gap - 3.0, 0.0)))
            )
            route = random_route(
                network, lane_id, s + reach_m, rng, straight=category in (Category.truck, Category.bus)
            )
            vehicles.append(Vehicle(next_id(category), category, size, route, s, speed, desired, lateral))
    return vehicles


def _red_ahead(network: RoadNetwork, lane: Lane, codes: NDArray[np.int8]) -> bool:
    """Whether any connector out of ``lane`` shows red or yellow."""
    groups = {network.lanes[c].signal_group for c in lane.successors}
    return any(g is not None and codes[g] != _GREEN for g in groups)


def _place_pedestrians(
    network: RoadNetwork,
    rng: np.random.Generator,
    density: TrafficDensity,
    region: shapely.Geometry,
    reach_m: float,
    next_id: Callable[[Category], str],
) -> list[Pedestrian]:
    """Walkers along the sidewalks inside ``region`` and crossers heading for its crossings."""
    out: list[Pedestrian] = []
    walk_time_m = 1.6 * reach_m / 12.0 + 5.0  # a pedestrian walks about as long as the scene lasts
    for line in network.sidewalks:
        cum = polyline.arc_length(line)
        inside = shapely.contains_xy(region, line[:, 0], line[:, 1])
        if not inside.any():
            continue
        span = cum[inside]
        count = int(rng.poisson(density.pedestrians_per_100m * (span[-1] - span[0]) / 100.0))
        for _ in range(count):
            s = float(rng.uniform(span[0], span[-1]))
            standing = rng.random() < 0.15
            forward = rng.random() < 0.5
            end = min(s + walk_time_m, cum[-1]) if forward else max(s - walk_time_m, 0.0)
            lo, hi = sorted((s, end if not standing else (s + 0.6 if forward else s - 0.6)))
            if hi - lo < 0.5:
                continue
            walk = polyline.slice_by_length(line, lo, hi)
            walk = walk if forward else walk[::-1]
            speed = 0.0 if standing else _uniform(rng, (1.0, 1.6))
            out.append(Pedestrian(next_id(Category.pedestrian), _person(rng), walk, speed))
    for crossing in network.crossings:
        if not shapely.intersects(region, crossing.polygon):
            continue
        for _ in range(min(int(rng.poisson(density.crossers)), 3)):
            crossing_path, hold = _crossing_walk(network, crossing.ends, rng)
            if crossing_path is None:
                continue
            release = Release.signal if crossing.signalised else Release.gap
            out.append(
                Pedestrian(
                    next_id(Category.pedestrian),
                    _person(rng),
                    crossing_path,
                    _uniform(rng, (1.1, 1.5)),
                    hold,
                    release,
                    crossing.crossing_id,
                )
            )
    return out


def _person(rng: np.random.Generator) -> tuple[float, float, float]:
    return (_uniform(rng, (0.5, 0.8)), _uniform(rng, (0.5, 0.7)), _uniform(rng, (1.55, 1.9)))


def _crossing_walk(network: RoadNetwork, ends: FloatArray, rng: np.random.Generator) -> tuple[FloatArray | None, float]:
    """A walk along a sidewalk to one end of a crossing, across it and on along the far sidewalk.

    Returns the walk ((Q, 2), global) and the arc length of the kerb where it waits.
    """
    if rng.random() < 0.5:
        ends = ends[::-1]
    legs = []
    for k, end in enumerate(ends):
        dist = [float(shapely.distance(shapely.LineString(line), shapely.Point(end))) for line in network.sidewalks]
        line = network.sidewalks[int(np.argmin(dist))]
        if min(dist) > 0.5:
            return None, 0.0
        s_end, _ = polyline.project(line, end[None])
        cum_len = polyline.arc_length(line)[-1]
        d = _uniform(rng, (2.0, 12.0)) if k == 0 else _uniform(rng, (6.0, 15.0))
        options = [x for x in (s_end[0] - d, s_end[0] + d) if 0.0 <= x <= cum_len]
        if not options:
            return None, 0.0
        other = options[int(rng.integers(len(options)))]
        lo, hi = sorted((float(s_end[0]), other))
        leg = polyline.slice_by_length(line, lo, hi)
        # the first leg walks towards the crossing, the second away from it
        towards = (k == 0) == (other < s_end[0])
        legs.append(leg if towards else leg[::-1])
    walk = np.concatenate([legs[0], legs[1]])
    return walk, float(polyline.arc_length(legs[0])[-1])


def _place_statics(
    network: RoadNetwork,
    rng: np.random.Generator,
    density: TrafficDensity,
    region: shapely.Geometry,
    next_id: Callable[[Category], str],
) -> list[StaticObject]:
    """Parked cars in the car parks and a few road works (cones, barriers) at sidewalk edges."""
    out: list[StaticObject] = []
    for carpark in network.carparks:
        if not shapely.intersects(region, carpark):
            continue
        corners = shapely.get_coordinates(carpark.minimum_rotated_rectangle)[:4]
        edges = [corners[1] - corners[0], corners[2] - corners[1]]
        long_edge, short_edge = sorted(edges, key=lambda e: -float(np.hypot(*e)))
        u = long_edge / np.hypot(*long_edge)
        depth = float(np.hypot(*short_edge))
        n = short_edge / depth
        origin = corners[0] if np.allclose(edges[0], long_edge) else corners[1]
        bays = int(np.hypot(*long_edge) // 2.8)
        for row in (2.8, depth - 2.8):
            for b in range(bays):
                if rng.random() > density.parked_share:
                    continue
                centre = origin + (1.4 + 2.8 * b) * u + row * n
                if not carpark.contains(shapely.Point(centre)):
                    continue
                size = (_uniform(rng, (4.2, 4.9)), _uniform(rng, (1.75, 1.95)), _uniform(rng, (1.45, 1.7)))
                yaw = float(np.arctan2(n[1], n[0])) + (np.pi if rng.random() < 0.5 else 0.0)
                out.append(
                    StaticObject(
                        next_id(Category.car),
                        Category.car,
                        size,
                        (float(centre[0]), float(centre[1]), yaw),
                        "vehicle.parked",
                    )
                )
    for line in network.sidewalks:
        if rng.random() > 0.3:
            continue
        cum = polyline.arc_length(line)
        inside = shapely.contains_xy(region, line[:, 0], line[:, 1])
        if not inside.any():
            continue
        s = float(rng.uniform(cum[inside][0], cum[inside][-1]))
        # road works at the sidewalk's outer edge, clear of the walking line
        h = polyline.headings(line)
        for k in range(int(rng.integers(2, 5))):
            at = min(s + 1.5 * k, cum[-1])
            i = int(np.clip(np.searchsorted(cum, at), 0, len(line) - 1))
            sides = [polyline.offset(line[max(i - 1, 0) : i + 2], side)[min(i, 1)] for side in (1.1, -1.1)]
            outer = max(sides, key=lambda p: float(shapely.distance(network.road_surface, shapely.Point(p))))
            category = Category.traffic_cone if k % 2 == 0 else Category.barrier
            size = (0.4, 0.4, 0.75) if category is Category.traffic_cone else (1.2, 0.35, 1.0)
            out.append(StaticObject(next_id(category), category, size, (float(outer[0]), float(outer[1]), float(h[i]))))
    return out
