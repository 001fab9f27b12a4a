"""Road networks of the synthetic world: lanes, connectors, junctions and everything beside the road.

A network is one of four :class:`Topology` kinds: a straight road, a winding road (a chain of
curves, alternately left and right, each a circular arc entered and left along clothoid
transitions so that curvature is continuous), a four-way junction or a T junction. A
junction's arms run straight out of the junction for 50-80 m and then bend gently (the same
curves, wider), so that a road ahead of the ego is rarely straight for long: a planner that
holds its heading leaves the road within seconds almost anywhere but on the straight road.
Roads carry 1-3 lanes per direction, 3.5 m wide, with a 0.6 m shoulder to the kerb,
right-hand traffic, split into sections so that the lane graph has real predecessor/successor links. A junction's
arms meet at a signalised intersection with lane connectors for every left, straight and
right movement (quintic curves with zero curvature at both ends), a stop line 5 m before
the junction mouth and a zebra crossing between the stop line and the mouth. Sidewalks run
along every road, a car park sits behind one of them, straight and curved roads get a
mid-block crossing.

Everything is in the **global frame** of the scene's map (metres, radians) and comes out
twice: as :class:`MapElement` records for the dataset (every :class:`MapLayer`), and as
dense :class:`Lane` centrelines, crossings and walking lines for the simulation.

Examples
--------
>>> import numpy as np
>>> net = build_road_network("map-0", Topology.four_way, np.random.default_rng(0), min_arm_length_m=120.0)
>>> sorted({e.layer.value for e in net.elements}) == sorted(layer.value for layer in MapLayer)
True
>>> conn = next(lane for lane in net.lanes.values() if lane.is_connector)
>>> conn.turn in tuple(Turn), conn.signal_group is not None
(True, True)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.geometry import wrap_angle
from cmmi_bench.core.schema import MapElement, MapLayer
from cmmi_bench.synth import polyline
from cmmi_bench.synth.polyline import STEP_M

FloatArray = NDArray[np.float64]

LANE_WIDTH_M = 3.5
#: Paved strip between the kerbside lane and the kerb, metres: part of the carriageway (and of
#: its roadblock, which NAVSIM counts as drivable) but of no lane. Why: NAVSIM's LQR tracker,
#: replaying a logged trajectory that curves from a zero initial steering angle, swings up to
#: 0.4 m per m/s^2 of lateral acceleration wide of it before it settles; without the strip the
#: Pacifica's corner would cross the kerb of an outer lane in most curves.
SHOULDER_M = 0.6
SIDEWALK_WIDTH_M = 3.0
#: Zebra crossings at a junction span this arm interval, metres from the junction mouth.
CROSSING_FROM_MOUTH_M = (1.0, 4.0)
#: Stop lines lie this far before the junction mouth (front bumper stops here), metres.
STOP_LINE_FROM_MOUTH_M = 5.0
STOP_LINE_DEPTH_M = 0.4
#: Urban speed limits to draw from: 30, 40 and 50 km/h, m/s.
SPEED_LIMITS_MPS = (30 / 3.6, 40 / 3.6, 50 / 3.6)
#: Extra radius of the junction beyond what keeps adjacent arms apart, metres: sets how
#: tight the right turns are (about 10 m radius for the outer lane).
_JUNCTION_CORNER_M = 8.0
#: How much wider than a lane connector (each side, metres) the junction's surface reaches.
_SWEPT_MARGIN_M = 0.6
#: Radius of the kerb fillets at the junction corners, metres.
_KERB_FILLET_M = 3.0
#: Tangent length of the connector curves, as a multiple of their chord.
_CONNECTOR_TANGENT = 1.0
#: The curves of a winding road and of the junction arms beyond their first straight
#: (:func:`_winding_curvature`): radius and turning angle ranges, and how far the heading
#: may stray from the road's start. Tight enough that the expert slows for them (a 35 m
#: radius at 2 m/s^2 is 30 km/h), gentle enough for a 50 km/h arm.
_WINDING_ROAD: dict[str, Any] = {"radius_m": (40.0, 100.0), "angle_deg": (30.0, 90.0), "max_heading_deg": 60.0}
_WINDING_ARM: dict[str, Any] = {"radius_m": (60.0, 200.0), "angle_deg": (10.0, 25.0), "max_heading_deg": 25.0}
#: Length of the clothoid into and out of a curve, metres: long enough that NAVSIM's LQR
#: tracker, replaying the expert, lags the change of curvature by centimetres only.
_CLOTHOID_M = 30.0
#: Junction arms run straight this far out of the junction before they bend, metres.
_ARM_STRAIGHT_M = (50.0, 80.0)
#: Geometry simplification tolerance for the map elements, metres (drops collinear vertices).
_SIMPLIFY_M = 0.01


class Topology(str, Enum):
    """The layout of a scene's map."""

    straight = "straight"
    curve = "curve"
    four_way = "four_way"
    t_junction = "t_junction"


class Turn(str, Enum):
    """The movement a lane connector makes through a junction."""

    left = "left"
    straight = "straight"
    right = "right"


@dataclass(frozen=True, slots=True, eq=False)
class Lane:
    """A lane or lane connector of the lane graph, global frame.

    Attributes
    ----------
    lane_id : the element id of its :class:`MapElement`.
    centerline : (P, 2) points in driving direction, uniformly spaced at about ``STEP_M``.
    polygon : the lane's area, the centreline widened to ``width_m``.
    width_m, speed_limit_mps : lane width (metres) and legal speed (m/s).
    predecessors, successors : lane ids it comes from / leads to.
    roadblock_id : the roadblock (or roadblock connector) it belongs to.
    kerbside : the lane next to the kerb (the outermost of its direction).
    left_id, right_id : the neighbouring lanes of the same direction (lane changes), if any.
    turn : the movement of a lane connector; ``None`` for lanes.
    signal_group : index of the signal group whose light governs a connector at a
        signalised junction; ``None`` elsewhere.
    stop_line_s : arc length (metres) of the stop line along a lane that ends at one.
    """

    lane_id: str
    centerline: NDArray[np.float64]
    polygon: shapely.Polygon
    width_m: float
    speed_limit_mps: float
    predecessors: tuple[str, ...]
    successors: tuple[str, ...]
    roadblock_id: str
    kerbside: bool = False
    left_id: str | None = None
    right_id: str | None = None
    turn: Turn | None = None
    signal_group: int | None = None
    stop_line_s: float | None = None

    @property
    def is_connector(self) -> bool:
        return self.turn is not None

    @property
    def length_m(self) -> float:
        return float(polyline.arc_length(self.centerline)[-1])


@dataclass(frozen=True, slots=True, eq=False)
class Crossing:
    """A pedestrian crossing: its area and the walking line across it.

    ``ends`` (2, 2) are the two kerb-side ends of the walking line, each on a sidewalk
    walking line (global frame, metres). ``signalised`` crossings (at a junction) are
    walked only in the pedestrian phase; the others are crossed on gap acceptance.
    """

    crossing_id: str
    polygon: shapely.Polygon
    ends: NDArray[np.float64]
    signalised: bool


@dataclass(frozen=True, slots=True, eq=False)
class RoadNetwork:
    """A scene's map: the dataset's map elements plus what the simulation drives and walks on.

    Attributes
    ----------
    map_id : the map's id (``Sample.map_id`` of the scene's samples).
    topology : the layout.
    lanes : lane id -> :class:`Lane`, lanes and lane connectors, in a fixed order.
    elements : every map element (global frame), in a fixed order.
    drivable_area : union of roads, junction, connectors and car parks.
    road_surface : the drivable area without the car parks (where traffic drives).
    crossings : pedestrian crossings.
    sidewalks : (P, 2) walking lines along the middle of the sidewalks.
    carparks : car park areas.
    signal_groups : number of signal groups (one per junction arm); 0 without a junction.
    """

    map_id: str
    topology: Topology
    lanes: Mapping[str, Lane]
    elements: tuple[MapElement, ...]
    drivable_area: shapely.Geometry
    road_surface: shapely.Geometry
    crossings: tuple[Crossing, ...]
    sidewalks: tuple[NDArray[np.float64], ...]
    carparks: tuple[shapely.Polygon, ...]
    signal_groups: int


@dataclass(frozen=True, slots=True, eq=False)
class _Road:
    """A road before it is cut into lanes: a reference line with lanes on both sides.

    Forward lanes (along the reference) lie to its right, backward lanes to its left
    (right-hand traffic); lane ``k`` of a direction is ``k`` lanes out from the reference.
    ``breaks`` are the arc lengths where one section (roadblock) ends and the next begins.
    """

    name: str
    reference: NDArray[np.float64]
    lanes_forward: int
    lanes_backward: int
    speed_limit_mps: float
    breaks: tuple[float, ...]
    #: open ends lead off the map (sidewalks and kerbs stop there)
    open_start: bool
    open_end: bool
    #: junction arms: index of the arm, its reference starts at the junction mouth
    arm: int | None = None

    @property
    def half_widths(self) -> tuple[float, float]:
        """(left, right) extent of the carriageway (lanes and shoulders) from the reference, metres."""
        return self.lanes_backward * LANE_WIDTH_M + SHOULDER_M, self.lanes_forward * LANE_WIDTH_M + SHOULDER_M

    @property
    def length_m(self) -> float:
        return float(polyline.arc_length(self.reference)[-1])

    @property
    def sections(self) -> list[tuple[float, float]]:
        edges = [0.0, *self.breaks, self.length_m]
        return list(zip(edges[:-1], edges[1:]))


@dataclass(slots=True)
class _Builder:
    """Accumulates lanes and map elements while a network is being built."""

    map_id: str
    lanes: dict[str, dict[str, Any]] = field(default_factory=dict)
    elements: list[MapElement] = field(default_factory=list)

    def element(
        self, element_id: str, layer: MapLayer, geometry: shapely.Geometry, *, simplify: bool = True, **links: object
    ) -> None:
        """Add a map element; its geometry freed of collinear vertices unless ``simplify`` is off (built from simplified
        lines)."""
        if simplify:
            geometry = _simple(geometry)
        self.elements.append(MapElement(self.map_id, element_id, layer, geometry, **links))  # type: ignore[arg-type]

    def lane(
        self,
        lane_id: str,
        centerline: NDArray[np.float64],
        speed_limit: float,
        roadblock: str,
        polygon: shapely.Polygon | None = None,
        **extra: object,
    ) -> None:
        """Add a lane; its area is ``polygon`` as given, or the centreline widened to a lane's width."""
        half = 0.5 * LANE_WIDTH_M
        self.lanes[lane_id] = {
            "lane_id": lane_id,
            "centerline": centerline,
            "polygon": polygon
            if polygon is not None
            else _simple(shapely.Polygon(polyline.ribbon(centerline, half, -half))),
            "width_m": LANE_WIDTH_M,
            "speed_limit_mps": speed_limit,
            "roadblock_id": roadblock,
            "predecessors": [],
            "successors": [],
            **extra,
        }

    def link(self, before: str, after: str) -> None:
        self.lanes[before]["successors"].append(after)
        self.lanes[after]["predecessors"].append(before)


def build_road_network(
    map_id: str, topology: Topology, rng: np.random.Generator, *, min_arm_length_m: float
) -> RoadNetwork:
    """Build a random road network of the given topology.

    Parameters
    ----------
    map_id
        Id of the map (stored in every element).
    topology
        The layout.
    rng
        All randomness (lane counts, angles, curvature, speed limits, car park) comes from it.
    min_arm_length_m
        Length of road every way out of the map centre must offer at least (metres): the
        distance the ego and the traffic can drive during a scene.

    Returns
    -------
    The network, global frame centred near the origin.

    Examples
    --------
    >>> net = build_road_network("m", Topology.straight, np.random.default_rng(1), min_arm_length_m=100.0)
    >>> net.signal_groups, len(net.crossings), all(not lane.is_connector for lane in net.lanes.values())
    (0, 1, True)
    """
    builder = _Builder(map_id)
    if topology in (Topology.straight, Topology.curve):
        roads = [_through_road(topology, rng, min_arm_length_m)]
        junction = None
    else:
        roads, junction = _junction_arms(topology, rng, min_arm_length_m)
    for road in roads:
        _road_lanes(builder, road)
    if junction is not None:
        _connectors(builder, roads)
    lanes = {
        lane_id: Lane(**{**spec, "predecessors": tuple(spec["predecessors"]), "successors": tuple(spec["successors"])})
        for lane_id, spec in builder.lanes.items()
    }

    # simplified first: the dense straight edges would make every union and buffer slow
    strips = [
        _simple(shapely.Polygon(polyline.ribbon(r.reference, r.half_widths[0], -r.half_widths[1]))) for r in roads
    ]
    # a turning car sweeps wider than its lane: the junction's surface covers the connectors widened
    connector_polygons = [
        lane.polygon.buffer(_SWEPT_MARGIN_M, quad_segs=2) for lane in lanes.values() if lane.is_connector
    ]
    # the junction is grown by 5 cm so that it overlaps the arms instead of sharing an edge
    # with them (shared edges leave slivers, and the slivers leave stray kerbs)
    overlap = [] if junction is None else [junction.buffer(0.05, join_style="mitre")]
    road_surface = shapely.union_all([*strips, *connector_polygons, *overlap])
    if junction is not None:
        # kerb fillets: round the concave corners where the arms meet the junction
        road_surface = road_surface.buffer(_KERB_FILLET_M, quad_segs=4).buffer(-_KERB_FILLET_M, quad_segs=4)
    ends = _end_caps(roads)
    walkway = shapely.difference(shapely.difference(road_surface.buffer(SIDEWALK_WIDTH_M), road_surface), ends)
    carparks = _carparks(roads, road_surface, rng)
    drivable = shapely.union_all([road_surface, *carparks])
    crossings = _crossings(roads, junction is not None, rng)
    sidewalks = _sidewalk_lines(roads, junction is not None)

    for lane in lanes.values():
        builder.element(
            lane.lane_id,
            MapLayer.lane_connector if lane.is_connector else MapLayer.lane,
            lane.polygon,
            simplify=False,  # simplified when built
            centerline=_simple(shapely.LineString(lane.centerline)),
            predecessors=lane.predecessors,
            successors=lane.successors,
            parent_id=lane.roadblock_id,
            speed_limit_mps=lane.speed_limit_mps,
        )
    _roadblocks(builder, roads, lanes)
    if junction is not None:
        builder.element("junction-0", MapLayer.intersection, junction)
        _stop_lines(builder, roads)
    for crossing in crossings:
        builder.element(crossing.crossing_id, MapLayer.ped_crossing, crossing.polygon)
    for i, part in enumerate(_polygon_parts(walkway)):
        builder.element(f"walkway-{i}", MapLayer.walkway, part)
    for i, carpark in enumerate(carparks):
        builder.element(f"carpark-{i}", MapLayer.carpark, carpark)
    for i, part in enumerate(_polygon_parts(drivable)):
        builder.element(f"drivable-{i}", MapLayer.drivable_area, part)
    _painted_lines(builder, roads, road_surface, ends)
    return RoadNetwork(
        map_id=map_id,
        topology=topology,
        lanes=lanes,
        elements=tuple(builder.elements),
        drivable_area=drivable,
        road_surface=road_surface,
        crossings=tuple(crossings),
        sidewalks=tuple(sidewalks),
        carparks=tuple(carparks),
        signal_groups=0 if junction is None else len(roads),
    )


# --------------------------------------------------------------------------------------
# layouts
# --------------------------------------------------------------------------------------


def _lane_count(rng: np.random.Generator, choices: Sequence[int], weights: Sequence[float]) -> int:
    return int(rng.choice(np.asarray(choices), p=np.asarray(weights) / np.sum(weights)))


def _breaks(rng: np.random.Generator, length: float, first: float) -> tuple[float, ...]:
    """Section boundaries: the first after ``first`` metres, then every 80-160 m."""
    out = []
    s = first
    while s < length - 40.0:
        out.append(round(s, 1))
        s += float(rng.uniform(80.0, 160.0))
    return tuple(out)


def _winding_curvature(
    rng: np.random.Generator,
    n: int,
    *,
    straight_m: float,
    radius_m: tuple[float, float],
    angle_deg: tuple[float, float],
    max_heading_deg: float,
) -> FloatArray:
    """(n,) curvature (1/m) every ``STEP_M`` of a road that runs straight for ``straight_m`` metres, then winds.

    Curves follow each other with 10-60 m of straight between them: each a circular arc of a
    radius drawn from ``radius_m`` (metres), entered and left along clothoids (``_CLOTHOID_M``,
    shorter for a slight curve), turning through an angle drawn from ``angle_deg`` in all. A curve turns the way that
    keeps the road's heading within ``max_heading_deg`` of its start (alternating when both ways do), so that the road
    never winds back on itself and a junction's arms never bend into each other.

    Examples
    --------
    >>> kappa = _winding_curvature(
    ...     np.random.default_rng(0), 2000, straight_m=60.0, radius_m=(40.0, 120.0), angle_deg=(30.0, 60.0),
    ...     max_heading_deg=70.0)
    >>> bool(np.all(kappa[: int(60.0 / STEP_M)] == 0.0)), bool(np.abs(kappa).max() <= 1 / 40.0 + 1e-12)
    (True, True)
    >>> heading = np.degrees(np.cumsum(kappa) * STEP_M)
    >>> bool(np.abs(heading).max() <= 70.0 + 1e-6)
    True
    """
    s = (np.arange(n) + 0.5) * STEP_M
    kappa = np.zeros(n)
    at, heading, sign = straight_m, 0.0, float(rng.choice([-1.0, 1.0]))
    limit = np.radians(max_heading_deg)
    while at < s[-1]:
        radius = float(rng.uniform(*radius_m))
        angle = float(rng.uniform(*np.radians(angle_deg)))
        if abs(heading + sign * angle) > limit:
            sign = -sign
        angle = min(angle, limit - sign * heading)  # no further than the limit this way
        # the two clothoids turn through transition / radius together, the arc through the rest
        transition = min(_CLOTHOID_M, radius * angle)
        arc = radius * angle - transition
        if transition > 0.0:
            ramp_up = np.clip((s - at) / transition, 0.0, 1.0)
            ramp_down = np.clip((at + 2 * transition + arc - s) / transition, 0.0, 1.0)
            kappa += sign / radius * np.minimum(ramp_up, ramp_down)
        heading += sign * angle
        at += 2 * transition + arc + float(rng.uniform(10.0, 60.0))
        sign = -sign
    return kappa


def _through_road(topology: Topology, rng: np.random.Generator, half_length: float) -> _Road:
    """A straight or winding road through the map centre, ``half_length`` each way."""
    lanes = _lane_count(rng, (1, 2, 3), (0.35, 0.45, 0.2))
    total = 2.0 * half_length + 40.0
    n = int(np.ceil(total / STEP_M))
    if topology is Topology.straight:
        kappa = np.zeros(n)
    else:
        kappa = _winding_curvature(rng, n, straight_m=float(rng.uniform(0.0, 40.0)), **_WINDING_ROAD)
    heading = float(rng.uniform(-np.pi, np.pi))
    start_xy = -0.5 * total * np.array([np.cos(heading), np.sin(heading)])
    reference = polyline.from_curvature(start_xy, heading, kappa)
    reference -= reference[len(reference) // 2]  # map centre at the origin
    return _Road(
        name="r0",
        reference=polyline.resample(reference),
        lanes_forward=lanes,
        lanes_backward=lanes,
        speed_limit_mps=float(rng.choice(SPEED_LIMITS_MPS)),
        breaks=_breaks(rng, total, float(rng.uniform(60.0, 140.0))),
        open_start=True,
        open_end=True,
    )


def _junction_arms(
    topology: Topology, rng: np.random.Generator, arm_length: float
) -> tuple[list[_Road], shapely.Polygon]:
    """The arms of a four-way or T junction and the junction area (hull of the arm mouths).

    Arms 0 and 2 form the main road; arm 1 (and 3 at a four-way) the side road. The
    junction radius keeps adjacent arms' carriageways apart at their mouths. Each arm runs
    straight for ``_ARM_STRAIGHT_M`` (stop line, crossing and the queue before them), then
    bends (``_WINDING_ARM``); its heading stays within 25 deg of the arm's direction, and
    adjacent arms leave the junction at least 74 deg apart, so arms never meet.
    """
    nominal = [0.0, 90.0, 180.0, 270.0] if topology is Topology.four_way else [0.0, 90.0, 180.0]
    base = float(rng.uniform(-np.pi, np.pi))
    angles = base + np.radians(np.asarray(nominal) + rng.uniform(-8.0, 8.0, len(nominal)))
    main = _lane_count(rng, (1, 2, 3), (0.3, 0.5, 0.2))
    side = _lane_count(rng, (1, 2), (0.55, 0.45))
    lanes = [main if i % 2 == 0 else side for i in range(len(angles))]
    limits = {0: float(rng.choice(SPEED_LIMITS_MPS)), 1: float(rng.choice(SPEED_LIMITS_MPS[:2]))}
    ordered = np.sort(wrap_angle(angles))
    gaps = np.diff(np.concatenate([ordered, ordered[:1] + 2 * np.pi]))
    half_width = max(lanes) * LANE_WIDTH_M + SHOULDER_M
    radius = half_width / np.tan(0.5 * min(gaps.min(), np.radians(120.0))) + _JUNCTION_CORNER_M
    length = arm_length + 20.0
    roads = []
    mouths = []
    for i, (angle, n) in enumerate(zip(angles, lanes)):
        u = np.array([np.cos(angle), np.sin(angle)])
        kappa = _winding_curvature(
            rng, int(np.ceil(length / STEP_M)), straight_m=float(rng.uniform(*_ARM_STRAIGHT_M)), **_WINDING_ARM
        )
        reference = polyline.resample(polyline.from_curvature(radius * u, float(angle), kappa))
        roads.append(
            _Road(
                name=f"a{i}",
                reference=reference,
                lanes_forward=n,
                lanes_backward=n,
                speed_limit_mps=limits[i % 2],
                breaks=_breaks(rng, length, float(rng.uniform(40.0, 90.0))),
                open_start=False,
                open_end=True,
                arm=i,
            )
        )
        left = np.array([-u[1], u[0]])
        w = n * LANE_WIDTH_M + SHOULDER_M
        mouths += [radius * u + w * left, radius * u - w * left]
    return roads, shapely.convex_hull(shapely.MultiPoint(mouths))


def _section(road: _Road, s0: float, s1: float) -> NDArray[np.float64]:
    return polyline.slice_by_length(road.reference, s0, s1)


def _side_line(road: _Road, distance: float, s0: float, s1: float) -> FloatArray:
    """The line ``distance`` metres left of ``road``'s reference (negative: right), from its arc
    length ``s0`` to ``s1``: the points of the whole reference's offset between them, the ends
    interpolated.

    Cut from the offset of the whole reference, not offset from a cut of it: the end normals of
    a cut come from one-sided differences, so on a curve two sections' lanes and roadblocks
    would meet at slightly different angles, with a sliver between them that NAVSIM counts as
    off the drivable area (see also :func:`_simple_line`).

    Examples
    --------
    >>> road = _Road("r", polyline.from_curvature([0.0, 0.0], 0.0, np.full(400, 0.02)), 1, 1, 10.0, (), True, True)
    >>> a, b = _side_line(road, -5.0, 0.0, 90.0), _side_line(road, -5.0, 90.0, 200.0)
    >>> bool(np.array_equal(a[-1], b[0]))
    True
    """
    line = polyline.offset(road.reference, distance)
    cum = polyline.arc_length(road.reference)
    s = np.concatenate([[s0], cum[(cum > s0) & (cum < s1)], [s1]])
    return np.column_stack([np.interp(s, cum, line[:, 0]), np.interp(s, cum, line[:, 1])])


# --------------------------------------------------------------------------------------
# lanes and the lane graph
# --------------------------------------------------------------------------------------


def _lane_id(road: str, section: int, forward: bool, k: int) -> str:
    return f"lane-{road}-{section}-{'f' if forward else 'b'}{k}"


def _roadblock_id(road: str, section: int, forward: bool) -> str:
    return f"block-{road}-{section}-{'f' if forward else 'b'}"


def _road_lanes(builder: _Builder, road: _Road) -> None:
    """The lanes of every section of ``road``, linked section to section."""
    sections = road.sections
    for i, (s0, s1) in enumerate(sections):
        for forward, count in ((True, road.lanes_forward), (False, road.lanes_backward)):
            side = -1.0 if forward else 1.0
            for k in range(count):
                edges = [_simple_line(_side_line(road, side * d * LANE_WIDTH_M, s0, s1)) for d in (k, k + 1)]
                centre = _side_line(road, side * (k + 0.5) * LANE_WIDTH_M, s0, s1)
                polygon = shapely.Polygon(np.concatenate([edges[0], edges[1][::-1]]))
                if not forward:
                    centre = centre[::-1]
                # lane k - 1 is nearer the road's middle: to the left in the direction of travel
                extra: dict[str, object] = {
                    "kerbside": k == count - 1,
                    "left_id": _lane_id(road.name, i, forward, k - 1) if k > 0 else None,
                    "right_id": _lane_id(road.name, i, forward, k + 1) if k < count - 1 else None,
                }
                if road.arm is not None and not forward and i == 0:
                    length = float(polyline.arc_length(centre)[-1])
                    extra["stop_line_s"] = length - STOP_LINE_FROM_MOUTH_M
                builder.lane(
                    _lane_id(road.name, i, forward, k),
                    polyline.resample(centre),
                    road.speed_limit_mps,
                    _roadblock_id(road.name, i, forward),
                    polygon=polygon,
                    **extra,
                )
    for i in range(len(sections) - 1):
        for k in range(road.lanes_forward):
            builder.link(_lane_id(road.name, i, True, k), _lane_id(road.name, i + 1, True, k))
        for k in range(road.lanes_backward):
            builder.link(_lane_id(road.name, i + 1, False, k), _lane_id(road.name, i, False, k))


def _connectors(builder: _Builder, arms: Sequence[_Road]) -> None:
    """Lane connectors for every movement from every arm: the innermost lane turns left,
    the outermost turns right, and every lane goes straight to the lane of the same rank."""
    for a in arms:
        heading_in = float(np.arctan2(*(a.reference[0] - a.reference[1])[::-1]))
        for b in arms:
            if b is a:
                continue
            heading_out = float(np.arctan2(*(b.reference[1] - b.reference[0])[::-1]))
            delta = float(wrap_angle(heading_out - heading_in))
            if abs(delta) > np.radians(150.0):
                continue  # no U-turns
            turn = Turn.straight if abs(delta) < np.radians(35.0) else Turn.left if delta > 0 else Turn.right
            n_in, n_out = a.lanes_backward, b.lanes_forward
            if turn is Turn.straight:
                pairs = [(k, min(k, n_out - 1)) for k in range(n_in)]
            elif turn is Turn.left:
                pairs = [(0, 0)]
            else:
                pairs = [(n_in - 1, n_out - 1)]
            block = f"block-conn-{a.name}-{b.name}"
            for k_in, k_out in pairs:
                lane_in = _lane_id(a.name, 0, False, k_in)
                lane_out = _lane_id(b.name, 0, True, k_out)
                start = builder.lanes[lane_in]["centerline"][-1]
                end = builder.lanes[lane_out]["centerline"][0]
                curve = polyline.quintic_hermite(start, heading_in, end, heading_out, _CONNECTOR_TANGENT)
                conn_id = f"conn-{a.name}.{k_in}-{b.name}.{k_out}"
                builder.lane(
                    conn_id, curve, min(a.speed_limit_mps, b.speed_limit_mps), block, turn=turn, signal_group=a.arm
                )
                builder.link(lane_in, conn_id)
                builder.link(conn_id, lane_out)


def _roadblocks(builder: _Builder, roads: Sequence[_Road], lanes: Mapping[str, Lane]) -> None:
    """One roadblock per road section and direction, one per group of connectors between two arms."""
    for road in roads:
        left, right = road.half_widths
        for i, (s0, s1) in enumerate(road.sections):
            middle = _simple_line(_side_line(road, 0.0, s0, s1))
            if road.lanes_forward:
                edge = _simple_line(_side_line(road, -right, s0, s1))
                builder.element(
                    _roadblock_id(road.name, i, True),
                    MapLayer.roadblock,
                    shapely.Polygon(np.concatenate([middle, edge[::-1]])),
                    simplify=False,
                )
            if road.lanes_backward:
                edge = _simple_line(_side_line(road, left, s0, s1))
                builder.element(
                    _roadblock_id(road.name, i, False),
                    MapLayer.roadblock,
                    shapely.Polygon(np.concatenate([edge, middle[::-1]])),
                    simplify=False,
                )
    groups: dict[str, list[shapely.Polygon]] = {}
    for lane in lanes.values():
        if lane.is_connector:
            groups.setdefault(lane.roadblock_id, []).append(lane.polygon)
    for block, polygons in groups.items():
        builder.element(block, MapLayer.roadblock, shapely.union_all(polygons))


# --------------------------------------------------------------------------------------
# beside the road
# --------------------------------------------------------------------------------------


def _end_caps(roads: Sequence[_Road]) -> shapely.Geometry:
    """Rectangles beyond every open road end: sidewalks and kerbs stop at the map edge."""
    caps = []
    for road in roads:
        width = 2.0 * (max(road.half_widths) + SIDEWALK_WIDTH_M) + 20.0
        for is_open, tip, before in (
            (road.open_start, road.reference[0], road.reference[1]),
            (road.open_end, road.reference[-1], road.reference[-2]),
        ):
            if not is_open:
                continue
            u = (tip - before) / np.hypot(*(tip - before))
            n = np.array([-u[1], u[0]])
            near, far = tip - 0.01 * u, tip + 40.0 * u
            caps.append(
                shapely.Polygon(
                    [near + 0.5 * width * n, far + 0.5 * width * n, far - 0.5 * width * n, near - 0.5 * width * n]
                )
            )
    return shapely.union_all(caps)


def _carparks(
    roads: Sequence[_Road], road_surface: shapely.Geometry, rng: np.random.Generator
) -> list[shapely.Polygon]:
    """Zero or one car park behind a sidewalk, clear of every road and sidewalk."""
    if rng.random() < 0.25:
        return []
    for _ in range(10):
        road = roads[int(rng.integers(len(roads)))]
        length, depth = float(rng.uniform(25.0, 40.0)), float(rng.uniform(14.0, 22.0))
        s0 = float(rng.uniform(25.0, max(road.length_m * 0.5 - length, 30.0)))
        side = float(rng.choice([-1.0, 1.0]))
        near = (road.half_widths[0] if side > 0 else road.half_widths[1]) + SIDEWALK_WIDTH_M + 1.0
        ref = _section(road, s0, s0 + length)
        lo, hi = (near, near + depth) if side > 0 else (-near - depth, -near)
        carpark = shapely.Polygon(polyline.ribbon(ref, hi, lo))
        if not shapely.dwithin(carpark, road_surface, SIDEWALK_WIDTH_M + 0.5):  # clear of every road and sidewalk
            return [carpark]
    return []


def _crossings(roads: Sequence[_Road], at_junction: bool, rng: np.random.Generator) -> list[Crossing]:
    """Zebra crossings: one across every junction arm, or one mid-block on a through road."""
    out = []
    for road in roads:
        if at_junction:
            s0, s1 = CROSSING_FROM_MOUTH_M
        else:
            centre = float(rng.uniform(0.35, 0.65)) * road.length_m
            s0, s1 = centre - 1.5, centre + 1.5
        ref = _section(road, s0, s1)
        left, right = road.half_widths
        polygon = shapely.Polygon(polyline.ribbon(ref, left, -right))
        mid = polyline.interpolate(road.reference, 0.5 * (s0 + s1))
        u = polyline.interpolate(road.reference, 0.5 * (s0 + s1) + 0.5) - mid
        n = np.array([-u[1], u[0]]) / np.hypot(*u)
        ends = np.stack([mid - (right + 0.5 * SIDEWALK_WIDTH_M) * n, mid + (left + 0.5 * SIDEWALK_WIDTH_M) * n])
        out.append(Crossing(f"crossing-{road.name}", polygon, ends, signalised=at_junction))
    return out


def _sidewalk_lines(roads: Sequence[_Road], at_junction: bool) -> list[NDArray[np.float64]]:
    """Walking lines along both sidewalks of every road; junction arms' start at their crossing."""
    out = []
    for road in roads:
        start = 0.5 * sum(CROSSING_FROM_MOUTH_M) if at_junction else 0.0
        ref = _section(road, start, road.length_m)
        left, right = road.half_widths
        out.append(polyline.resample(polyline.offset(ref, left + 0.5 * SIDEWALK_WIDTH_M)))
        out.append(polyline.resample(polyline.offset(ref, -right - 0.5 * SIDEWALK_WIDTH_M)))
    return out


def _stop_lines(builder: _Builder, arms: Sequence[_Road]) -> None:
    """A stop line across the incoming lanes of every arm, ``STOP_LINE_FROM_MOUTH_M`` before the mouth."""
    for arm in arms:
        ref = _section(
            arm, STOP_LINE_FROM_MOUTH_M - 0.5 * STOP_LINE_DEPTH_M, STOP_LINE_FROM_MOUTH_M + 0.5 * STOP_LINE_DEPTH_M
        )
        builder.element(
            f"stop-{arm.name}", MapLayer.stop_line, shapely.Polygon(polyline.ribbon(ref, arm.half_widths[0], 0.0))
        )


def _painted_lines(
    builder: _Builder, roads: Sequence[_Road], road_surface: shapely.Geometry, ends: shapely.Geometry
) -> None:
    """Lane dividers between same-direction lanes, road dividers between the directions, kerbs."""
    for road in roads:
        for forward, count in ((True, road.lanes_forward), (False, road.lanes_backward)):
            for k in range(1, count):
                line = polyline.offset(road.reference, -k * LANE_WIDTH_M if forward else k * LANE_WIDTH_M)
                builder.element(
                    f"lane-divider-{road.name}-{'f' if forward else 'b'}{k}",
                    MapLayer.lane_divider,
                    shapely.LineString(line),
                )
        if road.lanes_forward and road.lanes_backward:
            builder.element(f"road-divider-{road.name}", MapLayer.road_divider, shapely.LineString(road.reference))
    kerbs = shapely.difference(shapely.boundary(road_surface), ends.buffer(0.05))
    for i, part in enumerate(p for p in shapely.get_parts(shapely.line_merge(kerbs)) if p.length > 0.5):
        builder.element(f"boundary-{i}", MapLayer.road_boundary, part)


def _simple_line(points: FloatArray) -> FloatArray:
    """(K, 2) the vertices of the (P, 2) line that its simplification keeps (ends included, none moved).

    Polygons that share an edge are built from the same simplified line, so that they share it
    exactly: simplifying each polygon instead could keep different vertices of it, and GEOS
    repairs a simplified polygon by re-noding it, which moves vertices by a few 1e-14 m.
    """
    kept: FloatArray = shapely.get_coordinates(
        shapely.simplify(shapely.LineString(points), _SIMPLIFY_M, preserve_topology=False)
    )
    return kept


def _simple(geometry: shapely.Geometry) -> shapely.Geometry:
    """``geometry`` without the collinear vertices of dense sampling."""
    return shapely.simplify(geometry, _SIMPLIFY_M, preserve_topology=False)


def _polygon_parts(geometry: shapely.Geometry) -> list[shapely.Polygon]:
    """The polygons of a (multi)polygon with any area, in a fixed order."""
    return [p for p in shapely.get_parts(geometry) if isinstance(p, shapely.Polygon) and p.area > 0.01]
