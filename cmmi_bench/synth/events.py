"""Long-tail events: the situations trajectory refinement exists for.

Each event but ``red_light`` is staged on the ego's own road, ahead of it, before any
junction, so that it happens early in the scene and the expert can handle it within the
comfort bounds. Most are made so that holding the current speed and heading (the
constant-velocity planner) runs into something within NAVSIM's 4 s horizon:

* ``cut_in``: a vehicle in the neighbouring lane changes into the ego's lane a short gap
  ahead of it: mostly a slower one that the ego has caught up with and must brake for,
  sometimes a faster one that has just overtaken it.
* ``pedestrian_step_out``: a pedestrian waiting on the sidewalk steps onto the road away
  from any crossing when the ego is close enough that it must brake firmly, and crosses.
* ``stopped_vehicle``: a broken-down vehicle stands in the ego's lane; the ego changes into
  the neighbouring lane well before it.
* ``cone_closure``: a taper of cones and a barrier close the ego's lane; the ego changes lane.
* ``lead_stops``: the vehicle ahead in the ego's lane stops twice (a delivery looking for its
  address) and drives on after a few seconds each time; the ego stops behind it.
* ``red_light``: the ego's light at the junction ahead is red until 9-13 s into the scene:
  the ego must stop at the line while cross traffic, on green, passes in front of it.

Planning an event returns what the scene needs: the actors, the ego's lane change, and the
stretches of lane that the background traffic must leave free (so that the manoeuvre is
not blocked and no other road user runs into the event).

Examples
--------
>>> EventKind("cut_in").needs_second_lane, EventKind.pedestrian_step_out.needs_second_lane
(True, False)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np
import shapely

from cmmi_bench.core.schema import PAST_STEPS, TRAJECTORY_HZ
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.synth import polyline
from cmmi_bench.synth.expert import EGO_FRONT_M, LaneChange
from cmmi_bench.synth.roads import LANE_WIDTH_M, SHOULDER_M, SIDEWALK_WIDTH_M, RoadNetwork, Turn
from cmmi_bench.synth.traffic import CutIn, Halt, Pedestrian, Release, StaticObject, Vehicle, route_path


class EventKind(str, Enum):
    """The long-tail event of a scene (``none`` for ordinary traffic)."""

    none = "none"
    cut_in = "cut_in"
    pedestrian_step_out = "pedestrian_step_out"
    stopped_vehicle = "stopped_vehicle"
    cone_closure = "cone_closure"
    lead_stops = "lead_stops"
    red_light = "red_light"

    @property
    def needs_second_lane(self) -> bool:
        """Whether the ego's road needs a second lane in its direction for this event."""
        return self in (EventKind.cut_in, EventKind.stopped_vehicle, EventKind.cone_closure)

    @property
    def needs_junction(self) -> bool:
        """Whether the event happens at a signalised junction (the map must have one)."""
        return self is EventKind.red_light

    @property
    def start_before_stop_line_m(self) -> tuple[float, float]:
        """How far before the stop line (metres, front bumper) the ego starts on a map with a junction.

        Events staged on the ego's road need :data:`EVENT_REACH_M` clear of the junction; at a
        red light the ego starts close enough to meet it.
        """
        if self is EventKind.none:
            return 15.0, 100.0
        if self is EventKind.red_light:
            return 35.0, 80.0
        return EVENT_REACH_M + 30.0, EVENT_REACH_M + 70.0


#: The events a scene can draw, in a fixed order.
EVENTS = (
    EventKind.cut_in,
    EventKind.pedestrian_step_out,
    EventKind.stopped_vehicle,
    EventKind.cone_closure,
    EventKind.lead_stops,
    EventKind.red_light,
)
#: Distance (metres, along the ego's path from its front bumper at the scene start) over
#: which an event is staged; a junction's stop line must be farther than this.
EVENT_REACH_M = 110.0
#: Share of cut-ins by a slower vehicle the ego has caught up with (the others overtake first).
_SLOWER_CUT_IN_SHARE = 2.0 / 3.0
#: The ego's braking (m/s^2) that a pedestrian stepping out asks for at most: firm, inside the
#: expert's 3.5 m/s^2.
_STEP_OUT_DECEL_MPS2 = 2.5
#: The simulation starts this long before the scene clock's zero (the first keyframe's history), seconds.
_SIMULATION_START_S = -PAST_STEPS / TRAJECTORY_HZ


@dataclass(frozen=True, slots=True)
class KeepClear:
    """A stretch ``[s_from, s_to]`` (lane arc length, metres) of ``lane_id`` where no background traffic starts."""

    lane_id: str
    s_from: float
    s_to: float


@dataclass(frozen=True, slots=True, eq=False)
class EventPlan:
    """What an event adds to a scene.

    ``route`` is the ego's route (the lanes it ends up in) and ``lane_change`` how it gets
    there from its start lanes, if it changes lane; ``green_at_s`` is when (scene clock,
    seconds) the ego's light must turn green, if the event says; ``actor_ids`` are the track
    ids of the road users that make the event.
    """

    kind: EventKind
    route: tuple[str, ...]
    lane_change: LaneChange | None = None
    green_at_s: float | None = None
    vehicles: tuple[Vehicle, ...] = ()
    pedestrians: tuple[Pedestrian, ...] = ()
    statics: tuple[StaticObject, ...] = ()
    keep_clear: tuple[KeepClear, ...] = ()
    actor_ids: tuple[str, ...] = ()


def plan_event(
    kind: EventKind,
    network: RoadNetwork,
    route: Sequence[str],
    start_s: float,
    speed: float,
    rng: np.random.Generator,
    *,
    id_prefix: str = "event",
) -> EventPlan:
    """Stage ``kind`` ahead of an ego starting at rear-axle arc length ``start_s`` of ``route`` at ``speed``.

    For lane-change events the ego is moved to the neighbouring lane of its route's first
    lanes, so that the blocked lane is the one it starts in and the route stays what it was.

    Parameters
    ----------
    kind
        The event.
    network
        The road network.
    route
        The ego's route lanes (from its start lane to the map edge).
    start_s
        Arc length (metres) of the ego's rear axle along the route's centreline path.
    speed
        The ego's initial speed, m/s.
    rng
        Randomness for the event's placement and actors.
    id_prefix
        Prefix of the event actors' track ids.

    Examples
    --------
    >>> from cmmi_bench.synth.roads import Topology, build_road_network
    >>> net = build_road_network("m", Topology.straight, np.random.default_rng(0), min_arm_length_m=300.0)
    >>> lane = next(l for l in net.lanes.values() if l.left_id and not l.predecessors)
    >>> route = [lane.lane_id]
    >>> while net.lanes[route[-1]].successors:
    ...     route.append(net.lanes[route[-1]].successors[0])
    >>> plan = plan_event(EventKind.cone_closure, net, route, 20.0, 10.0, np.random.default_rng(0))
    >>> plan.lane_change is not None, len(plan.statics) > 5
    (True, True)
    """
    route = tuple(route)
    if kind is EventKind.none:
        return EventPlan(kind, route)
    if kind is EventKind.cut_in:
        return _cut_in(network, route, start_s, speed, rng, id_prefix)
    if kind is EventKind.pedestrian_step_out:
        return _step_out(network, route, start_s, speed, rng, id_prefix)
    if kind is EventKind.lead_stops:
        return _lead_stops(network, route, start_s, speed, rng, id_prefix)
    if kind is EventKind.red_light:
        return _red_light(network, route, start_s, rng, id_prefix)
    return _blocked_lane(kind, network, route, start_s, speed, rng, id_prefix)


def _neighbours(network: RoadNetwork, route: Sequence[str], side: str, until_s: float) -> list[str]:
    """The lanes beside the route's lanes on ``side`` ("left"/"right"), while they exist and start before
    ``until_s``."""
    out = []
    _, _, starts = route_path(network, route)
    for lane_id in route:
        lane = network.lanes[lane_id]
        beside = lane.left_id if side == "left" else lane.right_id
        if beside is None or starts[lane_id] > until_s:
            break
        out.append(beside)
    return out


def _side_with_neighbour(network: RoadNetwork, lane_id: str, rng: np.random.Generator) -> str:
    lane = network.lanes[lane_id]
    sides = [side for side, other in (("left", lane.left_id), ("right", lane.right_id)) if other is not None]
    if not sides:
        raise ValueError(f"lane {lane_id} has no neighbour in its direction")
    return str(sides[int(rng.integers(len(sides)))])


def lane_stretches(network: RoadNetwork, lanes: Sequence[str], s_from: float, s_to: float) -> list[KeepClear]:
    """``[s_from, s_to]`` (metres along the centreline path of the connected ``lanes``) as per-lane stretches."""
    _, _, starts = route_path(network, lanes)
    out = []
    for lane_id in lanes:
        lo, hi = s_from - starts[lane_id], s_to - starts[lane_id]
        length = network.lanes[lane_id].length_m
        if hi > 0.0 and lo < length:
            out.append(KeepClear(lane_id, max(lo, 0.0), min(hi, length)))
    return out


def _blocked_lane(
    kind: EventKind,
    network: RoadNetwork,
    route: tuple[str, ...],
    start_s: float,
    speed: float,
    rng: np.random.Generator,
    prefix: str,
) -> EventPlan:
    """A stopped vehicle or a cone taper in the ego's start lane; the ego changes onto ``route``."""
    front = start_s + EGO_FRONT_M
    obstacle_s = front + float(rng.uniform(55.0, 75.0)) + 1.5 * speed  # rear end of the obstruction
    change_length = max(30.0, 3.2 * speed)
    change_start = max(obstacle_s - 12.0 - change_length, start_s + 5.0)
    side = _side_with_neighbour(network, route[0], rng)
    start_lanes = _neighbours(network, route, side, obstacle_s + 40.0)
    offset = LANE_WIDTH_M if side == "left" else -LANE_WIDTH_M
    path, _, _ = route_path(network, start_lanes)
    heading = polyline.headings(path)
    cum = polyline.arc_length(path)

    def place(s: float, lateral: float) -> tuple[float, float, float]:
        """Pose at arc length ``s`` of the blocked lane, ``lateral`` metres towards the route lane."""
        i = int(np.clip(np.searchsorted(cum, s), 0, len(path) - 1))
        toward_route = -np.sign(offset) * np.array([-np.sin(heading[i]), np.cos(heading[i])])
        xy = polyline.interpolate(path, s) + lateral * toward_route
        return float(xy[0]), float(xy[1]), float(heading[i])

    statics: list[StaticObject] = []
    if kind is EventKind.stopped_vehicle:
        category = Category.car if rng.random() < 0.7 else Category.truck
        size = (
            (float(rng.uniform(4.3, 5.0)), float(rng.uniform(1.8, 2.0)), 1.6)
            if category is Category.car
            else (float(rng.uniform(7.0, 9.0)), 2.45, 3.2)
        )
        statics.append(
            StaticObject(
                f"{prefix}-{category.value}",
                category,
                size,
                place(obstacle_s + 0.5 * size[0], float(rng.uniform(-0.3, 0.3))),
                "vehicle.stopped",
            )
        )
        end_s = obstacle_s + size[0]
    else:
        taper = np.linspace(-1.3, 1.3, 5)
        for i, lateral in enumerate(taper):
            statics.append(
                StaticObject(
                    f"{prefix}-cone-{i}",
                    Category.traffic_cone,
                    (0.4, 0.4, 0.75),
                    place(obstacle_s + 3.0 * i, float(lateral)),
                )
            )
        x, y, h = place(obstacle_s + 3.0, -0.2)
        statics.append(StaticObject(f"{prefix}-barrier", Category.barrier, (2.0, 0.4, 1.0), (x, y, h + 0.5 * np.pi)))
        for j in range(6):
            statics.append(
                StaticObject(
                    f"{prefix}-cone-{len(taper) + j}",
                    Category.traffic_cone,
                    (0.4, 0.4, 0.75),
                    place(obstacle_s + 16.0 + 4.0 * j, 1.3),
                )
            )
        end_s = obstacle_s + 36.0
    lane_change = LaneChange(tuple(start_lanes), offset, change_start, change_length)
    keep = [
        *lane_stretches(network, route, start_s - 120.0, end_s + 40.0),  # the lane the ego changes into
        *lane_stretches(network, start_lanes, front + 5.0, end_s + 10.0),  # between the ego and the obstruction
    ]
    return EventPlan(
        kind,
        route,
        lane_change,
        statics=tuple(statics),
        keep_clear=tuple(keep),
        actor_ids=tuple(s.track_id for s in statics),
    )


def _cut_in(
    network: RoadNetwork, route: tuple[str, ...], start_s: float, speed: float, rng: np.random.Generator, prefix: str
) -> EventPlan:
    """A car in the neighbouring lane that changes into the ego's lane a short gap ahead of it.

    Two times in three it is slower than the ego and starts 25-45 m ahead: it changes lane
    once the ego has closed to 8-12 m plus 0.6 s of its travel, and the ego must brake to
    its speed. Otherwise it starts beside the ego, faster, and cuts in once it has overtaken.
    """
    side = _side_with_neighbour(network, route[0], rng)
    front = start_s + EGO_FRONT_M
    beside = _neighbours(network, route, side, front + EVENT_REACH_M)
    own_route = list(beside)
    while network.lanes[own_route[-1]].successors:
        own_route.append(network.lanes[own_route[-1]].successors[0])
    limit = network.lanes[route[0]].speed_limit_mps
    size = (float(rng.uniform(4.4, 4.9)), float(rng.uniform(1.8, 1.95)), float(rng.uniform(1.45, 1.65)))
    length = float(rng.uniform(25.0, 35.0))
    if rng.random() < _SLOWER_CUT_IN_SHARE:
        v_ref = max(speed, 0.7 * limit)  # the ego drives at least this fast by the time it closes in
        slow = max(v_ref - float(rng.uniform(3.0, 5.0)), 0.4 * limit)
        start = front + float(rng.uniform(25.0, 45.0)) + 0.5 * size[0]
        cut_in = CutIn(route, gap_m=float(rng.uniform(8.0, 12.0)) + 0.6 * v_ref, length_m=length, closing=True)
        car = Vehicle(f"{prefix}-car", Category.car, size, tuple(own_route), start, slow, slow, cut_in=cut_in)
    else:
        car = Vehicle(
            track_id=f"{prefix}-car",
            category=Category.car,
            size=size,
            route=tuple(own_route),
            start_s=front + float(rng.uniform(1.0, 4.0)),  # its centre just ahead of the ego's front bumper
            speed=speed + float(rng.uniform(2.5, 3.5)),
            desired_speed=max(speed, limit) + 2.0,
            cut_in=CutIn(route, gap_m=max(6.0, 0.6 * speed) + float(rng.uniform(0.0, 3.0)), length_m=length),
        )
    keep = [
        *lane_stretches(network, route, start_s - 30.0, front + EVENT_REACH_M + 40.0),
        *lane_stretches(network, own_route, start_s - 120.0, front + EVENT_REACH_M + 40.0),
    ]
    return EventPlan(EventKind.cut_in, route, vehicles=(car,), keep_clear=tuple(keep), actor_ids=(car.track_id,))


def _step_out(
    network: RoadNetwork, route: tuple[str, ...], start_s: float, speed: float, rng: np.random.Generator, prefix: str
) -> EventPlan:
    """A pedestrian stepping off the kerb on the ego's right, away from any crossing, and crossing the road.

    The walker steps out when the ego, at its speed or the limit, would reach its path a second
    after the walker has entered the ego's lane, but no later than the ego can still stop
    braking at ``_STEP_OUT_DECEL_MPS2``.
    """
    path, _, _ = route_path(network, route)
    front = start_s + EGO_FRONT_M
    limit = network.lanes[route[0]].speed_limit_mps
    v_ref = max(speed, limit)
    lanes_to_kerb = 0
    lane = network.lanes[route[0]]
    while lane.right_id is not None:
        lanes_to_kerb += 1
        lane = network.lanes[lane.right_id]
    walker_speed = float(rng.uniform(1.3, 1.6))
    # seconds until the walker, from the middle of the sidewalk, enters the ego's corridor
    # (0.4 m beside its body): the ego, held at v_ref, would meet it a second later; it must
    # still be able to stop braking at _STEP_OUT_DECEL_MPS2, once its 3 s prediction sees the walker coming
    enters_s = (
        0.5 * SIDEWALK_WIDTH_M + SHOULDER_M + lanes_to_kerb * LANE_WIDTH_M + 0.5 * LANE_WIDTH_M - 1.55
    ) / walker_speed
    stop_m = v_ref * max(enters_s - 3.0, 0.0) + v_ref**2 / (2.0 * _STEP_OUT_DECEL_MPS2) + 0.6 * v_ref + 4.0
    trigger = max(v_ref * (enters_s + 1.0), stop_m)
    for _ in range(8):
        at = front + float(rng.uniform(max(60.0, trigger + 5.0), max(60.0, trigger + 5.0) + 25.0))
        p = polyline.interpolate(path, at)
        if all(shapely.distance(shapely.Point(p), c.polygon) > 15.0 for c in network.crossings):
            break
    i = int(np.clip(round(at / polyline.STEP_M), 0, len(path) - 1))
    heading = polyline.headings(path)[i]
    left = np.array([-np.sin(heading), np.cos(heading)])
    kerb = (lanes_to_kerb + 0.5) * LANE_WIDTH_M + SHOULDER_M
    start = p - (kerb + 0.5 * SIDEWALK_WIDTH_M) * left
    across = shapely.LineString([start, start + 60.0 * left])
    # the carriageway is the first stretch of road surface the walk line meets
    pieces = [
        part for part in shapely.get_parts(shapely.intersection(across, network.road_surface)) if part.length > 1.0
    ]
    spans = sorted(
        tuple(
            sorted(float(across.line_locate_point(shapely.Point(xy))) for xy in shapely.get_coordinates(part)[[0, -1]])
        )
        for part in pieces
    )
    far = spans[0][1] if spans else kerb + 2.0 * LANE_WIDTH_M
    walk = np.stack([start, start + (far + 0.5 * SIDEWALK_WIDTH_M) * left])
    walker = Pedestrian(
        track_id=f"{prefix}-pedestrian",
        size=(float(rng.uniform(0.55, 0.75)), float(rng.uniform(0.55, 0.7)), float(rng.uniform(1.6, 1.85))),
        walk=walk,
        speed=walker_speed,
        hold_s=0.0,
        release=Release.ego,
        release_ego_s=at - trigger,
    )
    keep = []
    for lane_id, lane in network.lanes.items():
        if lane.is_connector:
            continue
        s, d = polyline.project(lane.centerline, p[None])
        if abs(d[0]) < 20.0 and -5.0 < s[0] < lane.length_m + 5.0:
            keep.append(KeepClear(lane_id, max(float(s[0]) - 110.0, 0.0), min(float(s[0]) + 30.0, lane.length_m)))
    keep += lane_stretches(network, route, front, at + 30.0)
    return EventPlan(
        EventKind.pedestrian_step_out,
        route,
        pedestrians=(walker,),
        keep_clear=tuple(keep),
        actor_ids=(walker.track_id,),
    )


def _lead_stops(
    network: RoadNetwork, route: tuple[str, ...], start_s: float, speed: float, rng: np.random.Generator, prefix: str
) -> EventPlan:
    """A vehicle ahead in the ego's lane, at the ego's speed, that stops twice and drives on each time.

    Its first stop is 30-50 m ahead of where its front starts, its second 45-70 m further but
    within :data:`EVENT_REACH_M` (and 20 m) of the ego's start, so before any junction; it
    waits 2-5 s at each. No background vehicle starts between the ego and the end of the event.
    """
    front = start_s + EGO_FRONT_M
    limit = network.lanes[route[0]].speed_limit_mps
    van = rng.random() < 0.4
    category = Category.truck if van else Category.car
    size = (
        (float(rng.uniform(5.5, 7.0)), 2.2, 2.6)
        if van
        else (float(rng.uniform(4.3, 4.9)), float(rng.uniform(1.75, 1.95)), 1.55)
    )
    rear = front + float(rng.uniform(12.0, 20.0)) + 1.2 * speed
    lead_front = rear + size[0]
    first = lead_front + float(rng.uniform(30.0, 50.0))
    second = min(first + float(rng.uniform(45.0, 70.0)), front + EVENT_REACH_M + 20.0)
    halts = (Halt(first, float(rng.uniform(2.0, 5.0))), Halt(second, float(rng.uniform(2.0, 5.0))))
    lead = Vehicle(
        f"{prefix}-{category.value}",
        category,
        size,
        route,
        rear + 0.5 * size[0],
        speed,
        limit * float(rng.uniform(0.8, 0.95)),
        halts=halts,
    )
    keep = lane_stretches(network, route, start_s - 30.0, front + EVENT_REACH_M + 40.0)
    return EventPlan(EventKind.lead_stops, route, vehicles=(lead,), keep_clear=tuple(keep), actor_ids=(lead.track_id,))


def _red_light(
    network: RoadNetwork, route: tuple[str, ...], start_s: float, rng: np.random.Generator, prefix: str
) -> EventPlan:
    """The ego's light turns green 9-13 s into the scene; until then, cross traffic passes in front of it.

    The cross traffic is 2-4 cars of the signal group served just before the ego's (green
    until 6 s before the ego's), on the movements that cross the lane ahead of the ego's stop
    line (all of that group's movements where none does): each reaches its stop line at its
    free speed between 0.5 s into the scene and 7 s before the ego's green, at least 2.5 s after
    the one before it on its lane, so that it crosses in front of an ego that would not stop.

    Raises ``ValueError`` on a route through no signalised junction, or through the group
    served first (whose predecessor is the pedestrian phase).
    """
    path, _, starts = route_path(network, route)
    connector = next((network.lanes[x] for x in route if network.lanes[x].signal_group is not None), None)
    if connector is None or not connector.signal_group:
        raise ValueError("a red light needs a route through a signalised junction's arm served after another")
    green_at = float(rng.uniform(9.0, 13.0))
    approach = network.lanes[connector.predecessors[0]]
    assert approach.stop_line_s is not None  # every lane into a signalised junction ends at a stop line
    stop = polyline.interpolate(path, starts[approach.lane_id] + approach.stop_line_s)
    heading = polyline.headings(approach.centerline)[-1]
    ahead = shapely.LineString([stop, stop + 45.0 * np.array([np.cos(heading), np.sin(heading)])]).buffer(1.5)
    group = connector.signal_group - 1
    movements = [c for c in network.lanes.values() if c.signal_group == group and c.turn is not None]
    crossing = [c for c in movements if shapely.intersects(c.polygon, ahead) and c.turn is not Turn.right] or movements
    cars: list[Vehicle] = []
    keep: list[KeepClear] = []
    for k in range(int(rng.integers(2, 5))):
        movement = crossing[int(rng.integers(len(crossing)))]
        lanes = [movement.predecessors[0]]
        while network.lanes[lanes[-1]].predecessors:
            lanes.append(network.lanes[lanes[-1]].predecessors[0])
        own = [*reversed(lanes), movement.lane_id]
        while network.lanes[own[-1]].successors:
            own.append(network.lanes[own[-1]].successors[0])
        _, _, own_starts = route_path(network, own)
        before = network.lanes[movement.predecessors[0]]
        assert before.stop_line_s is not None
        line_s = own_starts[before.lane_id] + before.stop_line_s
        size = (float(rng.uniform(4.3, 4.9)), float(rng.uniform(1.75, 1.95)), float(rng.uniform(1.45, 1.65)))
        free = before.speed_limit_mps * float(rng.uniform(0.8, 0.95))
        arrive = float(rng.uniform(0.5, green_at - 7.0))
        on_lane = [c for c in cars if c.route[0] == own[0]]
        if on_lane:  # after the car before it on this lane, by its headway
            arrive = max(
                arrive,
                max(_SIMULATION_START_S + (line_s - c.start_s - 0.5 * c.size[0]) / c.speed for c in on_lane) + 2.5,
            )
        centre = line_s - 0.5 * size[0] - free * (arrive - _SIMULATION_START_S)
        if centre < 0.5 * size[0] + 1.0 or arrive > green_at - 6.5:
            continue  # it would have to start off the map, or after its green
        cars.append(Vehicle(f"{prefix}-cross-{k}", Category.car, size, tuple(own), centre, free, free))
        keep += lane_stretches(network, own, 0.0, line_s + 10.0)
    return EventPlan(
        EventKind.red_light,
        route,
        green_at_s=green_at,
        vehicles=tuple(cars),
        keep_clear=tuple(keep),
        actor_ids=tuple(c.track_id for c in cars),
    )
