"""The ego expert: a route through the lane graph, driven comfortably, safely and lawfully.

The ego's path is fixed before the scene starts: the centreline of its route lanes, with any
lane change baked in as a smooth lateral blend, resampled at ``polyline.STEP_M``. The rear
axle (the ego frame's origin) follows the path exactly, heading along its tangent, so the
only thing the expert decides at each 10 Hz step is its longitudinal acceleration:

* a free-road speed from the speed limit and caps on lateral acceleration, yaw rate and yaw
  acceleration along the path ahead (braking into them at ``_CURVE_DECEL_MPS2``);
* the ACC car-following model (the intelligent driver model with the constant-acceleration
  heuristic) against (a) the nearest road user whose footprint overlaps the ego's corridor
  (the path widened to the ego's width plus ``CORRIDOR_MARGIN_M``) ahead and (b) the nearest
  road user *predicted* to enter that corridor within 3 s;
* a constant-deceleration stop at the stop line while the ego's light is red (or yellow,
  when a gentle stop still makes it);
* the result limited to the nuPlan comfort bounds (acceleration, jerk) with margin, and
  eased off near standstill so that stopping does not jerk.

The ego is the NAVSIM Pacifica: 5.176 m long, 2.297 m wide, rear axle 1.461 m behind the
box centre. Everything is in the map's global frame (metres, radians, m/s) unless noted.

The keyframe's navigation prompt is built from :func:`navigation_instruction` by
:func:`cmmi_bench.core.prompt.navigation_prompt`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.schema import DrivingCommand
from cmmi_bench.core.vehicle import PACIFICA
from cmmi_bench.synth import polyline
from cmmi_bench.synth.roads import RoadNetwork, Turn
from cmmi_bench.synth.traffic import SIM_DT_S, EgoState2D, SignalPlan, acc_acceleration, anticipated_speed, route_path

FloatArray = NDArray[np.float64]

#: NAVSIM's ego vehicle (Chrysler Pacifica) dimensions, metres.
EGO_LENGTH_M = PACIFICA.length
EGO_WIDTH_M = PACIFICA.width
EGO_REAR_AXLE_TO_CENTER_M = PACIFICA.rear_axle_to_center
#: Rear axle to front bumper, metres.
EGO_FRONT_M = EGO_REAR_AXLE_TO_CENTER_M + 0.5 * EGO_LENGTH_M
#: Clearance (metres) on each side of the ego's body within which a road user blocks its way.
CORRIDOR_MARGIN_M = 0.4
#: Longitudinal limits, well inside nuPlan's comfort bounds (-4.05 < ax < 2.40 m/s^2,
#: |lon jerk| < 4.13 m/s^3).
MAX_ACCEL_MPS2 = 1.6
MAX_DECEL_MPS2 = 3.5
MAX_JERK_MPS3 = 2.5
#: Emergency braking, beyond the comfort bounds, for what the comfortable limits cannot avoid.
_EMERGENCY_DECEL_MPS2 = 6.0
_EMERGENCY_JERK_MPS3 = 8.0
#: Path caps, inside nuPlan's |lat acc| < 4.89 m/s^2, |yaw rate| < 0.95 rad/s, |yaw acc| < 1.93 rad/s^2.
_LAT_ACCEL_CAP_MPS2 = 2.0
#: Lateral acceleration cap through a junction (m/s^2): a turn is taken slower than a bend of the
#: road, as drivers do, and NAVSIM's tracker, replaying it from a zero steering angle, swings
#: wide of a tight connector by about 0.4 m per m/s^2.
_TURN_LAT_ACCEL_CAP_MPS2 = 1.3
_YAW_RATE_CAP_RPS = 0.5
_YAW_ACCEL_CAP_RPS2 = 0.9
_CURVE_DECEL_MPS2 = 1.0
#: Near standstill deceleration is limited to this many m/s^2 per m/s of speed plus a floor:
#: stops fade out. At 1/s the limit rises no faster than 3.5 m/s^3 while braking at 3.5 m/s^2.
_STOP_FADE_PER_S = 1.0
_STOP_FADE_FLOOR_MPS2 = 0.3
#: Horizons (seconds) at which road users are predicted to enter the ego's corridor.
PREDICTION_S: NDArray[np.float64] = np.arange(1, 7, dtype=np.float64) * 0.5
#: How far ahead of the front bumper (metres) the corridor is watched.
_WATCH_M = 70.0
#: A connector starting within this many metres of the front bumper sets the command.
COMMAND_RANGE_M = 60.0
#: Car-following parameters of the expert.
_CAR_FOLLOWING = {"a_max": 1.4, "b": 1.8, "headway_s": 1.5}
_GAP_TO_ROAD_USERS_M = 3.0
_GAP_TO_STOP_LINE_M = 2.0
#: A stop at a line begins once it needs this constant deceleration (m/s^2): firm and late, as
#: drivers stop at a red light, not a crawl from afar.
_STOP_START_DECEL_MPS2 = 1.5
#: At a yellow light the expert stops if it can with this constant deceleration (m/s^2); the
#: yellow lasts ``_YELLOW_S`` seconds (the signal program's).
_YELLOW_STOP_DECEL_MPS2 = 1.8
_YELLOW_S = SignalPlan(groups=0).yellow_s
#: Deceleration (m/s^2) the expert still accepts to stop when the light turns red before it.
_RED_STOP_DECEL_MPS2 = 3.0


@dataclass(frozen=True, slots=True, eq=False)
class LaneChange:
    """Starting in lanes parallel to the route and changing onto it.

    ``from_lanes`` are the lanes the ego starts in, each the neighbour of the route lane
    of the same section; ``offset_m`` is their lateral offset from the route lanes (left
    positive); the change starts ``start_s`` metres along the route path and takes
    ``length_m``.
    """

    from_lanes: tuple[str, ...]
    offset_m: float
    start_s: float
    length_m: float


@dataclass(frozen=True, slots=True, eq=False)
class EgoRoute:
    """The ego's route and path.

    Attributes
    ----------
    lanes : the lanes the ego drives, in order (a lane change's start lanes first).
    enter_s : (len(lanes),) arc length of the rear axle along the path where each lane is entered.
    lane_offsets : starting arc length along the path of every lane in ``lanes``.
    path : (P, 2) rear-axle path, global frame, uniformly spaced every ``step`` metres.
    curvature : (P,) signed curvature, 1/m.
    speed_cap : (P,) highest comfortable speed at each point, m/s.
    stop_s : arc length of the stop line of the junction the route crosses (``None`` without).
    signal_group : the signal group governing the route's connector (``None`` without).
    signal_exit_s : arc length where that connector ends (``None`` without).
    turns : (start, end, turn) arc-length spans of the connectors on the route.
    base_s, path_s : matching arc lengths along the route's centreline path and along
        ``path`` (they differ where a lane change shifts the path sideways on a curve).
    """

    lanes: tuple[str, ...]
    enter_s: tuple[float, ...]
    lane_offsets: Mapping[str, float]
    path: FloatArray
    step: float
    curvature: FloatArray
    speed_cap: FloatArray
    stop_s: float | None
    signal_group: int | None
    signal_exit_s: float | None
    turns: tuple[tuple[float, float, Turn], ...]
    base_s: FloatArray
    path_s: FloatArray

    def to_path_s(self, base_s: float) -> float:
        """Arc length along ``path`` of the point at ``base_s`` along the route's centreline path."""
        return float(np.interp(base_s, self.base_s, self.path_s))

    @property
    def length_m(self) -> float:
        return self.step * (len(self.path) - 1)

    def pose(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) of the rear axle at arc length ``s``."""
        pos = float(np.clip(s / self.step, 0.0, len(self.path) - 1.000001))
        i = int(pos)
        f = pos - i
        xy = self.path[i] * (1 - f) + self.path[i + 1] * f
        d = self.path[min(i + 1, len(self.path) - 1)] - self.path[i]
        return float(xy[0]), float(xy[1]), float(np.arctan2(d[1], d[0]))

    def curvature_at(self, s: float) -> float:
        return float(np.interp(s, np.arange(len(self.path)) * self.step, self.curvature))

    def lanes_from(self, s: float) -> tuple[str, ...]:
        """The route's lanes from the one the rear axle is on at ``s`` to the end."""
        current = int(np.searchsorted(np.asarray(self.enter_s), s, side="right")) - 1
        return self.lanes[max(current, 0) :]


def build_ego_route(network: RoadNetwork, lanes: Sequence[str], lane_change: LaneChange | None = None) -> EgoRoute:
    """The ego route along ``lanes`` (connected lane ids), starting with an optional lane change.

    Examples
    --------
    >>> from cmmi_bench.synth.roads import Topology, build_road_network
    >>> net = build_road_network("m", Topology.straight, np.random.default_rng(0), min_arm_length_m=80.0)
    >>> first = next(iter(net.lanes))
    >>> route = build_ego_route(net, [first])
    >>> route.stop_s is None and round(route.length_m) == round(net.lanes[first].length_m)
    True
    """
    base, limit, starts = route_path(network, lanes)
    sigma = polyline.arc_length(base)
    if lane_change is None:
        lateral = np.zeros(len(base))
    else:
        u = np.clip((sigma - lane_change.start_s) / lane_change.length_m, 0.0, 1.0)
        lateral = lane_change.offset_m * (1.0 - (10 * u**3 - 15 * u**4 + 6 * u**5))
    raw = polyline.offset(base, lateral)
    raw_s = polyline.arc_length(raw)
    path = polyline.resample(raw)
    step = float(raw_s[-1] / (len(path) - 1))
    to_path = dict(zip(starts, np.interp(list(starts.values()), sigma, raw_s)))  # base -> path arc length

    driven: list[str] = []
    enter: list[float] = []
    if lane_change is not None:
        change_mid = float(np.interp(lane_change.start_s + 0.5 * lane_change.length_m, sigma, raw_s))
        for lane_id, parallel in zip(lane_change.from_lanes, lanes):
            to_path[lane_id] = to_path[parallel]
            if to_path[parallel] < change_mid:
                driven.append(lane_id)
                enter.append(to_path[parallel])
    for lane_id in lanes:
        start: float = to_path[lane_id]
        if lane_change is not None and start < change_mid:
            # the route lane of the section where the change happens is entered mid-change
            nxt = lanes[lanes.index(lane_id) + 1] if lanes.index(lane_id) + 1 < len(lanes) else None
            if nxt is not None and to_path[nxt] <= change_mid:
                continue
            start = change_mid
        driven.append(lane_id)
        enter.append(start)

    kappa = np.convolve(polyline.curvature(path), np.ones(5) / 5.0, mode="same")
    dkappa = np.abs(np.gradient(kappa, step))
    nearest = np.minimum(np.searchsorted(raw_s, np.arange(len(path)) * step), len(raw) - 1)
    along = np.arange(len(path)) * step
    turning = np.zeros(len(path), dtype=bool)
    for lane_id in lanes:
        if network.lanes[lane_id].is_connector:
            turning |= (along >= to_path[lane_id]) & (along <= to_path[lane_id] + network.lanes[lane_id].length_m)
    lat_cap = np.where(turning, _TURN_LAT_ACCEL_CAP_MPS2, _LAT_ACCEL_CAP_MPS2)
    with np.errstate(divide="ignore"):
        cap = np.minimum.reduce(
            [
                limit[np.minimum(nearest, len(limit) - 1)],
                np.sqrt(lat_cap / np.maximum(np.abs(kappa), 1e-9)),
                _YAW_RATE_CAP_RPS / np.maximum(np.abs(kappa), 1e-9),
                np.sqrt(_YAW_ACCEL_CAP_RPS2 / np.maximum(dkappa, 1e-9)),
            ]
        )
    stop_s, group, exit_s = None, None, None
    turns = []
    for i, lane_id in enumerate(lanes):
        lane = network.lanes[lane_id]
        if lane.is_connector:
            assert lane.turn is not None
            turns.append((to_path[lane_id], to_path[lane_id] + lane.length_m, lane.turn))
            if lane.signal_group is not None and i > 0:
                before = network.lanes[lanes[i - 1]]
                if before.stop_line_s is not None:
                    stop_s, group = to_path[lanes[i - 1]] + before.stop_line_s, lane.signal_group
                    exit_s = to_path[lane_id] + lane.length_m
    return EgoRoute(
        lanes=tuple(driven),
        enter_s=tuple(enter),
        lane_offsets=to_path,
        path=path,
        step=step,
        curvature=kappa,
        speed_cap=cap,
        stop_s=stop_s,
        signal_group=group,
        signal_exit_s=exit_s,
        turns=tuple(turns),
        base_s=sigma,
        path_s=raw_s,
    )


@dataclass(frozen=True, slots=True)
class EgoStep:
    """The ego at one simulation instant (global frame, rear axle).

    ``pose`` (x, y, heading); ``speed`` and ``accel`` along the path (m/s, m/s^2);
    ``yaw_rate`` rad/s; ``lat_accel`` m/s^2 (``speed^2 * curvature``); ``s`` arc length.
    """

    pose: tuple[float, float, float]
    speed: float
    accel: float
    yaw_rate: float
    lat_accel: float
    s: float


class EgoExpert:
    """The ego's longitudinal controller on a fixed :class:`EgoRoute`.

    Parameters
    ----------
    route
        The route and path.
    start_s
        Rear-axle arc length at the first step, metres.
    speed
        Initial speed, m/s.

    Examples
    --------
    >>> from cmmi_bench.synth.roads import Topology, build_road_network
    >>> net = build_road_network("m", Topology.straight, np.random.default_rng(0), min_arm_length_m=80.0)
    >>> expert = EgoExpert(build_ego_route(net, [next(iter(net.lanes))]), 5.0, 0.0)
    >>> no_agents = (np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 6, 3)), np.zeros((0, 2)), np.zeros((0, 2)))
    >>> for _ in range(20):
    ...     expert.advance(expert.control(*no_agents))
    >>> round(expert.state().speed, 1), expert.state().accel <= MAX_ACCEL_MPS2  # jerk-limited start from standstill
    (2.5, True)
    """

    def __init__(self, route: EgoRoute, start_s: float, speed: float) -> None:
        self.route = route
        self.s = float(start_s)
        self.speed = float(speed)
        self.accel = 0.0
        self._yellow_go: bool | None = None
        self._corridor_half_width = 0.5 * EGO_WIDTH_M + CORRIDOR_MARGIN_M
        d = np.gradient(route.path, axis=0)
        self._tangents = d / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
        self._sq_norm = (route.path**2).sum(axis=1)
        self._free_speed = anticipated_speed(route.speed_cap, route.step, _CURVE_DECEL_MPS2)

    # ---- state -------------------------------------------------------------------

    @property
    def s_front(self) -> float:
        return self.s + EGO_FRONT_M

    def state(self) -> EgoStep:
        kappa = self.route.curvature_at(self.s)
        return EgoStep(
            self.route.pose(self.s), self.speed, self.accel, self.speed * kappa, self.speed**2 * kappa, self.s
        )

    def footprint(self) -> FloatArray:
        """(4, 2) global corners of the ego's box (front-left, rear-left, rear-right, front-right)."""
        x, y, h = self.route.pose(self.s)
        c, s = np.cos(h), np.sin(h)
        forward = np.array([c, s])
        left = np.array([-s, c])
        centre = np.array([x, y]) + EGO_REAR_AXLE_TO_CENTER_M * forward
        half_l, half_w = 0.5 * EGO_LENGTH_M * forward, 0.5 * EGO_WIDTH_M * left
        return np.stack(
            [centre + half_l + half_w, centre - half_l + half_w, centre - half_l - half_w, centre + half_l - half_w]
        )

    def as_road_user(self) -> EgoState2D:
        return EgoState2D(self.footprint(), self.s_front, self.speed, self.route.pose(self.s)[2])

    # ---- control -----------------------------------------------------------------

    def control(
        self,
        signal_codes: NDArray[np.int8],
        current: FloatArray,
        predicted: FloatArray,
        sizes: FloatArray,
        velocity: FloatArray,
    ) -> float:
        """The acceleration (m/s^2) to apply for the next step.

        Parameters
        ----------
        signal_codes
            (G,) light of every signal group now: 0 green, 1 yellow, 2 red.
        current
            (N, 3) box centres and yaw now (global frame) of the road users to watch (those
            on the map that can come near the ego's path).
        predicted
            (N, T, 3) the same at ``PREDICTION_S`` (T horizons).
        sizes
            (N, 2) their box lengths and widths, metres.
        velocity
            (N, 2) their velocities, m/s.
        """
        free = float(self._free_speed[min(int(self.s / self.route.step), len(self._free_speed) - 1)])
        leader, intruder = self._corridor_obstacles(current, predicted, sizes, velocity)
        # road users: car following (free road, leader, intruder)
        gap = np.array([np.inf, leader[0], intruder[0]])
        lead = np.array([0.0, leader[1], intruder[1]])
        free_road, behind_leader, before_intruder = acc_acceleration(
            np.full(3, self.speed), np.full(3, free), gap, lead, s0=_GAP_TO_ROAD_USERS_M, **_CAR_FOLLOWING
        )
        # a prediction alone never justifies braking beyond comfort; what is in the way now may
        wanted = float(min(free_road, behind_leader, max(before_intruder, -MAX_DECEL_MPS2)))
        # places to stop at (a red light, the end of the route): a constant-deceleration stop
        for line in (self._stop_line_gap(signal_codes), self.route.length_m - self.s_front - 5.0):
            wanted = min(wanted, self._stop_at(line))
        return self._comfortable(wanted)

    def _stop_at(self, gap: float) -> float:
        """Acceleration that stops ``_GAP_TO_STOP_LINE_M`` short of a line ``gap`` metres ahead
        at constant deceleration, once that deceleration reaches ``_STOP_START_DECEL_MPS2``."""
        room = gap - _GAP_TO_STOP_LINE_M
        if not np.isfinite(room):
            return np.inf
        if room <= 0.1:
            return -MAX_DECEL_MPS2 if self.speed > 0.0 else 0.0
        needed = self.speed**2 / (2.0 * room)
        return -needed if needed >= _STOP_START_DECEL_MPS2 else np.inf

    def _comfortable(self, wanted: float) -> float:
        """Limit acceleration, jerk and the deceleration near standstill.

        Only when the comfortable limits cannot avoid a collision (the wanted deceleration
        exceeds ``MAX_DECEL_MPS2``) does the expert brake harder and faster.
        """
        if wanted < -MAX_DECEL_MPS2:
            lo = max(self.accel - _EMERGENCY_JERK_MPS3 * SIM_DT_S, -_EMERGENCY_DECEL_MPS2)
        else:
            lo = max(self.accel - MAX_JERK_MPS3 * SIM_DT_S, -MAX_DECEL_MPS2)
        hi = min(self.accel + MAX_JERK_MPS3 * SIM_DT_S, MAX_ACCEL_MPS2)
        accel = min(max(wanted, lo), hi)
        return max(accel, -(_STOP_FADE_PER_S * self.speed + _STOP_FADE_FLOOR_MPS2))

    def _stop_line_gap(self, codes: NDArray[np.int8]) -> float:
        route = self.route
        if route.stop_s is None or route.signal_group is None:
            return np.inf
        to_line = route.stop_s - self.s_front
        light = int(codes[route.signal_group])
        if light == 0 or to_line < -0.5:
            self._yellow_go = None
            return np.inf
        if light == 1 and self._yellow_go is None:
            # Go on only if a gentle stop (after the jerk-limited brake ramp) cannot make it and
            # the whole ego is past the connector before red (NAVSIM's TLC fails a box that
            # touches a connector while its light is red, wherever it entered); otherwise stop,
            # harder if need be.
            ramp = 0.6 * self.speed
            gentle = to_line - _GAP_TO_STOP_LINE_M - ramp >= self.speed**2 / (2.0 * _YELLOW_STOP_DECEL_MPS2)
            # time to the line, slowing for the turn beyond it (as the free-road speed does),
            # then through the connector at that speed until the rear bumper leaves it
            i, j = int(self.s_front / route.step), int((route.stop_s + 10.0) / route.step) + 1
            cap = float(route.speed_cap[i:j].min()) if j > i else self.speed
            at_line = min(
                self.speed, max(cap, float(np.sqrt(max(self.speed**2 - 2.0 * _CURVE_DECEL_MPS2 * to_line, 0.0))))
            )
            reach_s = to_line / max(0.5 * (self.speed + at_line), 0.1)
            assert route.signal_exit_s is not None  # set with stop_s
            beyond = route.signal_exit_s - route.stop_s + EGO_LENGTH_M
            clear_s = reach_s + beyond / max(at_line, 0.1)
            self._yellow_go = not gentle and clear_s < _YELLOW_S - 0.3
        if (
            light == 2
            and self._yellow_go
            and to_line - _GAP_TO_STOP_LINE_M > self.speed**2 / (2.0 * _RED_STOP_DECEL_MPS2)
        ):
            self._yellow_go = False  # held up on the way and the light turned red: stop after all
        if self._yellow_go:
            return np.inf
        return max(to_line, 0.1)

    def _corridor_obstacles(
        self, current: FloatArray, predicted: FloatArray, sizes: FloatArray, velocity: FloatArray
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        """(gap, speed along the path) of the nearest road user in the corridor ahead, and of
        the nearest one predicted to enter it; ``(inf, 0)`` when there is none.

        Each box is projected onto the path by its centre; its extent across and along the
        path follows from its size and its yaw relative to the path's tangent there.
        """
        none = (np.inf, 0.0)
        if not len(current):
            return none, none
        poses = np.concatenate([current[:, None], predicted], axis=1)  # (M, 1 + T, 3)
        along, lateral, tangent = self._frenet(poses[..., :2].reshape(-1, 2))
        shape = poses.shape[:2]
        along, lateral = along.reshape(shape), lateral.reshape(shape)
        relative_yaw = poses[..., 2] - np.arctan2(tangent[:, 1], tangent[:, 0]).reshape(shape)
        c, s = np.abs(np.cos(relative_yaw)), np.abs(np.sin(relative_yaw))
        half_l, half_w = 0.5 * sizes[:, 0, None], 0.5 * sizes[:, 1, None]
        across = half_l * s + half_w * c
        lengthwise = half_l * c + half_w * s
        gap = along - lengthwise - self.s_front  # (M, 1 + T)
        inside = (np.abs(lateral) - across < self._corridor_half_width) & (gap < _WATCH_M) & (np.abs(lateral) < 20.0)
        lead_speed = np.maximum((velocity * tangent.reshape(shape + (2,))[:, 0]).sum(axis=1), 0.0)
        now = inside[:, 0]
        leader = none
        ahead = now & (gap[:, 0] > -0.5)
        if ahead.any():
            k = np.flatnonzero(ahead)[np.argmin(gap[ahead, 0])]
            leader = (max(float(gap[k, 0]), 0.1), float(lead_speed[k]))
        intruder = none
        later = inside[:, 1:] & ~now[:, None] & (gap[:, 1:] > 0.0)
        if later.any():
            m, t = np.nonzero(later)
            k = np.argmin(gap[:, 1:][m, t])
            intruder = (float(gap[:, 1:][m[k], t[k]]), float(lead_speed[m[k]]))
        return leader, intruder

    def _frenet(self, points: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Arc length, lateral offset (left positive) and path tangent at ``(K, 2)`` points.

        Points are projected onto the path between its rear bumper and ``_WATCH_M`` beyond
        its front, sampled every metre.
        """
        route = self.route
        every = max(int(round(1.0 / route.step)), 1)  # about a metre apart
        lo = max(int((self.s - 2.0) / route.step), 0)
        hi = min(int((self.s_front + _WATCH_M) / route.step) + 2, len(route.path))
        pts = route.path[lo:hi:every]
        s = (lo + every * np.arange(len(pts))) * route.step
        tangents = self._tangents[lo:hi:every]
        nearest = np.argmin(self._sq_norm[lo:hi:every][None, :] - 2.0 * points @ pts.T, axis=1)  # |p - q|^2 less |p|^2
        rel = points - pts[nearest]
        t = tangents[nearest]
        return s[nearest] + (rel * t).sum(axis=1), t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0], t

    def advance(self, accel: float) -> None:
        """Move along the path for one step with ``accel`` (speed never goes below zero)."""
        new_speed = max(self.speed + accel * SIM_DT_S, 0.0)
        self.s = min(self.s + 0.5 * (self.speed + new_speed) * SIM_DT_S, self.route.length_m - EGO_FRONT_M)
        self.accel = (new_speed - self.speed) / SIM_DT_S  # what was applied, less where it would reverse
        self.speed = new_speed


# --------------------------------------------------------------------------------------
# command and prompt
# --------------------------------------------------------------------------------------


def upcoming_turn(route: EgoRoute, s: float) -> Turn | None:
    """The turn of the connector the ego is on, or of the next one starting within
    ``COMMAND_RANGE_M`` of the front bumper; ``None`` when there is none."""
    front = s + EGO_FRONT_M
    for start, end, turn in route.turns:
        if end > s and start < front + COMMAND_RANGE_M:
            return turn
    return None


def driving_command(route: EgoRoute, s: float) -> DrivingCommand:
    """Left, straight or right: the upcoming turn (straight when there is none).

    Examples
    --------
    >>> from cmmi_bench.synth.roads import Topology, build_road_network
    >>> net = build_road_network("m", Topology.straight, np.random.default_rng(0), min_arm_length_m=80.0)
    >>> driving_command(build_ego_route(net, [next(iter(net.lanes))]), 0.0).value
    'straight'
    """
    turn = upcoming_turn(route, s)
    if turn is Turn.left:
        return DrivingCommand.left
    if turn is Turn.right:
        return DrivingCommand.right
    return DrivingCommand.straight


def navigation_instruction(route: EgoRoute, s: float) -> str:
    """The route as a driver would be told it: "turn left at the next intersection" etc."""
    turn = upcoming_turn(route, s)
    if turn is None:
        return "follow the road"
    if turn is Turn.straight:
        return "go straight at the next intersection"
    return f"turn {turn.value} at the next intersection"
