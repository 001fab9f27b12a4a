"""PDM-Closed, NAVSIM's reference planner for EP, batched over scenes and proposals.

A vectorised re-implementation of ``PDMClosedPlanner`` as NAVSIM's metric cache runs it
(``navsim/planning/simulation/planner/pdm_planner/``: ``abstract_pdm_closed_planner.py``,
``proposal/pdm_generator.py``, ``proposal/batch_idm_policy.py``,
``observation/pdm_observation.py``, ``observation/pdm_object_manager.py``,
``utils/pdm_path.py``, ``utils/pdm_geometry_utils.py``), one planning iteration per scene:

1. **Paths**: the route centreline and its parallels at -1 m and +1 m (left positive), in
   that order; each vertex is shifted along its own heading + pi/2 and keeps the heading
   (``parallel_discrete_path``). Poses along a path are linear in progress on x, y and the
   unwrapped vertex heading, the distance clipped to [1e-5, length] (``PDMPath.interpolate``).
2. **Observation** (``PDMObservation.update``): the objects annotated at t0 within 100 m of
   the ego centre; agents move at constant velocity, ``|v|`` along their heading (reversed
   when the velocity points backwards, ``PDMObjectManager.add_object``), other objects stay
   put; forecasts are made every 0.2 s and frame t shows the one at ``(t // 2) * 0.2 s``.
   Red on-route lane connectors (status at t0) are static obstacles. Objects whose box
   meets the ego box at t0, and red lights whose polygon holds the whole ego box, are
   ignored everywhere (``collided_track_ids``).
3. **Proposals** (``PDMGenerator.generate_proposals``): 3 paths x 5 IDM policies
   (target speed = fraction x the starting lane's speed limit, 15 m/s where unknown),
   proposal index = path index * 5 + policy index. Every 2nd step (t even) the leader of
   each proposal is re-searched: among the objects of frame t meeting the path's corridor
   (the path from the ego's initial progress over ``max target speed * 5 s``, buffered by
   half the ego width, square caps) whose centre projects ahead of the ego's progress, the
   one nearest (polygon distance) to the ego box on the path at t - 1; its progress is the
   ego's plus that distance, its speed its t0 speed projected on the ego heading (0 for
   static objects). Odd steps keep the previous leader; at t = 1 that is the all-zero
   initial row, so the first step brakes (leader at progress 0) -- as in the original.
   Without a leader the path's end is the leader, ``ego length / 2`` behind it.
4. **IDM** (:func:`idm_step`), explicit Euler, exponent 10, acceleration clipped to
   [-decel_max, accel_max], speed not clipped.
5. The 15 proposals are simulated and scored with the same scorer and version as the
   agent (:func:`~cmmi_bench.metrics.navsim.scorer.score_proposals`) against the forecast
   observation; the first best-scored proposal is the reference (``np.argmax``). Proposals
   that cannot be it (bounded by their score with TTC and LK at 1) are not scored to the end.

Known differences from the official planner
    * The corridor starts and ends exactly at the ego's progress and ``+ reach``
      (``shapely.ops.substring``); ``PDMPath.substring`` first tries the path's vertices
      inside that range, which agrees on nuPlan's dense baseline paths only.
    * Vertex headings are the directions of the centreline's segments, not the map's
      baseline-path headings; the centreline itself is :mod:`.dataset`'s route chain.
    * No per-type caps on the observation (``PDMObjectManager`` keeps the 50 / 25 / 10
      nearest vehicles / pedestrians / bicycles and 50 static objects).
    * Leaders at exactly equal distance: the first in query order here, in STRtree order there.
    * v2: the proposals are scored with the scene's logged history (HC) and without EC.

Examples
--------
>>> import numpy as np, shapely
>>> from cmmi_bench.metrics.navsim.drivable import DrivableMap
>>> from cmmi_bench.metrics.navsim.observation import Observation
>>> from cmmi_bench.metrics.navsim.state import initial_state_array
>>> init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
>>> road = [shapely.box(-20, -6, 150, 6)] * 2
>>> scenes = SceneBatch(
...     Observation(np.zeros((1, 51, 0, 5)), np.zeros((1, 51, 0), bool), np.zeros((1, 0), bool),
...                 np.zeros((1, 0)), np.zeros((1, 0))),
...     DrivableMap.from_polygons(road, ["roadblock", "lane"], [0, 0], [False, True]),
...     np.array([shapely.LineString([(-20, 0), (150, 0)])]))
>>> plan = plan_pdm_closed(PlannerInputs(init, scenes, np.zeros((1, 0, 2)), np.array([np.nan])), NavsimVersion.V1)
>>> plan.poses.shape, int(plan.best[0])  # the centreline at the highest target speed
((1, 41, 3), 4)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
import shapely.ops
from numpy.typing import NDArray

from cmmi_bench.core.arrays import unique_integers
from cmmi_bench.metrics.navsim.footprint import PACIFICA, VehicleParameters, box_corners
from cmmi_bench.metrics.navsim.geometry import rectangles_intersect
from cmmi_bench.metrics.navsim.observation import Observation
from cmmi_bench.metrics.navsim.scene_index import SceneIndex
from cmmi_bench.metrics.navsim.scorer import RedLights, SceneBatch, score_proposals
from cmmi_bench.metrics.navsim.simulation import normalize_angle, simulate
from cmmi_bench.metrics.navsim.state import NUM_STATES, NUM_STEPS, STEP_S, StateIndex
from cmmi_bench.metrics.protocols import NavsimVersion

#: Observation frames the planner's scorer gets: 0 ... 5 s (``PDMObservation``: proposal
#: horizon + 1 s, or the 50-pose trajectory horizon if longer).
OBSERVATION_FRAMES = 51
#: A path vertex this close to a corridor's end (relative to the largest distance along the
#: paths) may fall on either side of it as substring sums the distances: substring decides.
_SUBSTRING_UNSURE_PER_M = 1e-9


@dataclass(frozen=True, slots=True)
class IDMParameters:
    """``BatchIDMPolicy`` settings of NAVSIM's metric-cache PDM-Closed (m, s, m/s, m/s^2)."""

    fallback_target_velocity: float = 15.0
    min_gap_to_lead_agent: float = 1.0
    headway_time: float = 1.5
    accel_max: float = 1.5
    decel_max: float = 3.0
    acceleration_exponent: float = 10.0  # hard-coded in BatchIDMPolicy.propagate


@dataclass(frozen=True, slots=True)
class PDMClosedParameters:
    """Proposal grid and planner settings.

    ``lateral_offsets`` lists the paths in proposal order, centreline first (the planner
    prepends it to the configured ``[-1.0, 1.0]``); ``trajectory_steps`` (50 x 0.1 s) sets
    the corridor length; leaders are re-searched and forecasts made every
    ``update_steps`` steps (``leading_agent_update_rate``, ``observation_sample_res``).
    """

    speed_limit_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets: tuple[float, ...] = (0.0, -1.0, 1.0)
    idm: IDMParameters = field(default_factory=IDMParameters)
    map_radius: float = 100.0
    trajectory_steps: int = 50
    update_steps: int = 2


@dataclass(frozen=True, slots=True)
class PlannerInputs:
    """What PDM-Closed sees of B scenes at t0.

    Attributes
    ----------
    initial_states : (B, 11) ego states at t0 (rear axle, global frame).
    scenes : drivable map and route centreline, and the observation, of which only frame 0
        (``boxes[:, 0]``, ``present[:, 0]``, ``is_agent``) is used.
    object_velocity : (B, N, 2) vx, vy (m/s, global frame) of the observation's objects at t0.
    speed_limit_mps : (B,) the starting lane's speed limit, NaN where unknown.
    red_lights : red on-route lane connectors; only their status at t0 (``red[:, 0]``) is used.
    """

    initial_states: NDArray[np.float64]
    scenes: SceneBatch
    object_velocity: NDArray[np.float64]
    speed_limit_mps: NDArray[np.float64]
    red_lights: RedLights | None = None


@dataclass(frozen=True, slots=True)
class PDMClosedPlan:
    """PDM-Closed's output for B scenes.

    Attributes
    ----------
    poses : (B, 41, 3) the chosen proposal's x, y, heading at 0.0 ... 4.0 s, global frame
        (rear axle), the ``reference`` of :func:`~cmmi_bench.metrics.navsim.pipeline.score_trajectories`.
    proposals : (B, P, 41, 3) every proposal, same frame.
    scores : (B, P) the proposals' scores; NaN for those that cannot be the best, which are not
        scored to the end (``score_proposals(..., contenders_only=True)``).
    best : (B,) index of the chosen proposal.
    """

    poses: NDArray[np.float64]
    proposals: NDArray[np.float64]
    scores: NDArray[np.float64]
    best: NDArray[np.int64]


def idm_step(
    progress: NDArray[np.float64],
    velocity: NDArray[np.float64],
    lead_progress: NDArray[np.float64],
    lead_velocity: NDArray[np.float64],
    lead_rear_length: NDArray[np.float64],
    target_velocity: NDArray[np.float64],
    idm: IDMParameters = IDMParameters(),
    dt: float = STEP_S,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One explicit-Euler IDM step along a path (``BatchIDMPolicy.propagate``), broadcasting.

    The gap ``lead_progress - progress - lead_rear_length`` is clamped below at the minimum
    gap; the acceleration is clipped to [-decel_max, accel_max] and the speed is not clipped.

    Returns
    -------
    progress (m) and velocity (m/s) after ``dt``.

    Examples
    --------
    >>> p, v = idm_step(np.array(0.0), np.array(0.0), np.array(1e9), np.array(0.0), np.array(0.0), np.array(10.0))
    >>> float(p), round(float(v), 12)  # free road from rest: accel_max
    (0.0, 0.15)
    """
    desired_gap = (
        idm.min_gap_to_lead_agent
        + velocity * idm.headway_time
        + velocity * (velocity - lead_velocity) / (2.0 * np.sqrt(idm.accel_max * idm.decel_max))
    )
    gap = np.maximum(lead_progress - progress - lead_rear_length, idm.min_gap_to_lead_agent)
    acceleration = idm.accel_max * (
        1.0 - (velocity / target_velocity) ** idm.acceleration_exponent - (desired_gap / gap) ** 2
    )
    acceleration = np.clip(acceleration, -idm.decel_max, idm.accel_max)
    return progress + dt * velocity, velocity + dt * acceleration


@dataclass(frozen=True, slots=True)
class ProposalPaths:
    """The proposal paths of B scenes, L per scene, padded to V vertices.

    Attributes
    ----------
    vertices : (B, L, V, 3) x, y, unwrapped heading; rows past ``count`` repeat the last vertex.
    progress : (B, L, V) distance along the path at each vertex (m).
    count : (B,) vertices per scene (the same for its L paths).
    lines : (B, L) shapely LineStrings of the paths, for projections.
    """

    vertices: NDArray[np.float64]
    progress: NDArray[np.float64]
    count: NDArray[np.int64]
    lines: NDArray[np.object_]

    @property
    def length(self) -> NDArray[np.float64]:
        """(B, L) path lengths (m)."""
        return np.take_along_axis(self.progress, (self.count - 1)[:, None, None], axis=-1)[..., 0]

    def interpolate(self, distance: NDArray[np.float64]) -> NDArray[np.float64]:
        """(B, L, K) distances -> (B, L, K, 3) poses; heading wrapped to [-pi, pi] (``PDMPath.interpolate``)."""
        b, num_paths, v = self.progress.shape
        distance = np.clip(distance, 1e-5, self.length[..., None])
        segment = _count_at_most(self.progress, distance) - 1
        segment = np.clip(segment, 0, np.maximum(self.count - 2, 0)[:, None, None])
        # flat rows of the segments' first vertices
        row = segment + (np.arange(b * num_paths) * v).reshape(b, num_paths, 1)
        progress, vertices = self.progress.reshape(-1), self.vertices.reshape(-1, 3)
        start, end = progress[row], progress[row + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            fraction = (distance - start) / (end - start)
        lo, hi = vertices[row], vertices[row + 1]
        poses = lo + fraction[..., None] * (hi - lo)
        poses[..., 2] = normalize_angle(poses[..., 2])
        filled: NDArray[np.float64] = np.nan_to_num(poses, nan=0.0)
        return filled


def _count_at_most(rows: NDArray[np.float64], values: NDArray[np.float64]) -> NDArray[np.int64]:
    """(..., K) how many entries of each row (..., V), non-decreasing, are <= each of its values (..., K).

    A binary search, all values at once: the count of ``rows[..., None, :] <= values[..., None]``
    without comparing every entry (none for NaN values).
    """
    v = rows.shape[-1]
    flat = rows.reshape(-1)
    base = (np.arange(flat.size // max(v, 1)) * v).reshape(rows.shape[:-1] + (1,))
    count = np.zeros(values.shape, dtype=np.int64)
    step = 1 << (v.bit_length() - 1) if v else 0  # the largest power of two <= V
    while step:
        probe = count + step
        count = np.where((probe <= v) & (flat[base + np.minimum(probe, v) - 1] <= values), probe, count)
        step >>= 1
    return count


def proposal_paths(centerlines: NDArray[np.object_], lateral_offsets: tuple[float, ...]) -> ProposalPaths:
    """The centreline and its parallels of each scene.

    Parameters
    ----------
    centerlines : (B,) shapely LineStrings, global frame.
    lateral_offsets : offsets (m, left of the heading positive), one path each.

    Vertex headings point to the next vertex (the last keeps the previous one); zero-length
    segments are dropped first.
    """
    b = len(centerlines)
    coords = [np.asarray(shapely.get_coordinates(line)) for line in centerlines]
    coords = [c[np.concatenate([[True], np.hypot(*np.diff(c, axis=0).T) > 0])] for c in coords]
    count = np.array([len(c) for c in coords], dtype=np.int64)
    v = int(count.max()) if b else 1
    base = np.empty((b, v, 3))
    for row, c in enumerate(coords):
        delta = np.diff(c, axis=0)
        heading = np.arctan2(delta[:, 1], delta[:, 0])
        heading = np.unwrap(np.concatenate([heading, heading[-1:]]))
        base[row, : len(c)] = np.column_stack([c, heading])
        base[row, len(c) :] = base[row, len(c) - 1]
    offsets = np.asarray(lateral_offsets, dtype=np.float64)[None, :, None]
    vertices = np.repeat(base[:, None], len(lateral_offsets), axis=1)
    vertices[..., 0] += np.cos(base[:, None, :, 2] + np.pi / 2) * offsets
    vertices[..., 1] += np.sin(base[:, None, :, 2] + np.pi / 2) * offsets
    step = np.hypot(*np.moveaxis(np.diff(vertices[..., :2], axis=2), -1, 0))
    progress = np.concatenate([np.zeros(vertices.shape[:2] + (1,)), np.cumsum(step, axis=-1)], axis=-1)
    flat = vertices.reshape(-1, v, 3)
    path_count = np.repeat(count, len(lateral_offsets))
    lines = shapely.linestrings(
        np.concatenate([flat[i, : path_count[i], :2] for i in range(len(flat))]) if b else np.zeros((0, 2)),
        indices=np.repeat(np.arange(len(flat)), path_count),
    )
    return ProposalPaths(vertices, progress, count, np.asarray(lines, dtype=object).reshape(b, len(lateral_offsets)))


def _ego_boxes(poses: NDArray[np.float64], vehicle: VehicleParameters) -> NDArray[np.float64]:
    """(..., 5) ego boxes (centre, heading, length, width) from rear-axle poses (..., 3)."""
    centre = poses[..., :2] + vehicle.rear_axle_to_center * np.stack(
        [np.cos(poses[..., 2]), np.sin(poses[..., 2])], axis=-1
    )
    size = np.broadcast_to([vehicle.length, vehicle.width], poses.shape[:-1] + (2,))
    return np.concatenate([centre, poses[..., 2:3], size], axis=-1)


def _polygons(boxes: NDArray[np.float64]) -> NDArray[np.object_]:
    polygons: NDArray[np.object_] = shapely.polygons(box_corners(boxes))
    return polygons


def _points_to_segments(points: NDArray[np.float64], rings: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K,) smallest distance from points (K, 4, 2) to the edges of closed rings (K, 4, 2).

    x and y are kept apart, (K, point, edge) each: the products and sums are those of the
    2-vectors' dot products and norms, in the same order.
    """
    start_x, start_y = rings[:, None, :, 0], rings[:, None, :, 1]  # (K, 1, edge)
    edge_x, edge_y = np.roll(start_x, -1, axis=-1) - start_x, np.roll(start_y, -1, axis=-1) - start_y
    offset_x, offset_y = points[:, :, None, 0] - start_x, points[:, :, None, 1] - start_y  # (K, point, edge)
    along = np.clip((offset_x * edge_x + offset_y * edge_y) / (edge_x * edge_x + edge_y * edge_y), 0.0, 1.0)
    gap_x, gap_y = offset_x - along * edge_x, offset_y - along * edge_y
    distance: NDArray[np.float64] = np.sqrt(gap_x * gap_x + gap_y * gap_y).min(axis=(1, 2))
    return distance


def _corner_extreme(extreme: np.ufunc, corners: NDArray[np.float64]) -> NDArray[np.float64]:
    """(K, 2) ``extreme`` (``np.minimum`` or ``np.maximum``: NaN wins) of the 4 corners (K, 4, 2) of each box."""
    pairs = extreme(corners[:, :2], corners[:, 2:])
    result: NDArray[np.float64] = extreme(pairs[:, 0], pairs[:, 1])
    return result


def box_distance(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Pairwise distance (m) between oriented boxes (K, 5), 0 where they meet (shapely ``distance``).

    Examples
    --------
    >>> box_distance(np.array([[0.0, 0, 0, 2, 2]]), np.array([[5.0, 0, np.pi / 4, 2, 2]])).round(6).tolist()
    [2.585786]
    """
    ca, cb = box_corners(a), box_corners(b)
    apart = np.minimum(_points_to_segments(ca, cb), _points_to_segments(cb, ca))
    return np.where(rectangles_intersect(a, b), 0.0, apart)


def forecast_observation(
    inputs: PlannerInputs, params: PDMClosedParameters = PDMClosedParameters(), vehicle: VehicleParameters = PACIFICA
) -> Observation:
    """The planner's observation: t0 objects forecast at constant velocity, 51 frames at 10 Hz.

    Frame t holds the forecast at ``(t // update_steps) * update_steps * 0.1 s``. Objects
    beyond ``map_radius`` of the ego centre, not present at t0, or meeting the ego box at t0
    are absent from every frame.
    """
    observation = inputs.scenes.observation
    boxes0 = observation.boxes[:, 0]  # (B, N, 5)
    velocity = np.asarray(inputs.object_velocity, dtype=np.float64)
    speed = np.hypot(velocity[..., 0], velocity[..., 1])
    # PDMObjectManager.add_object: agents move along the heading, reversed if driving backwards
    backwards = np.abs(normalize_angle(boxes0[..., 2] - np.arctan2(velocity[..., 1], velocity[..., 0]))) >= np.pi / 2
    direction = np.where(backwards, boxes0[..., 2] + np.pi, boxes0[..., 2])
    dxy = np.where(
        observation.is_agent[..., None],
        speed[..., None] * np.stack([np.cos(direction), np.sin(direction)], axis=-1),
        0.0,
    )
    frames = np.arange(OBSERVATION_FRAMES)
    times = (frames // params.update_steps) * params.update_steps * STEP_S
    boxes = np.repeat(boxes0[:, None], OBSERVATION_FRAMES, axis=1)
    boxes[..., :2] += times[None, :, None, None] * dxy[:, None]

    ego = _ego_boxes(inputs.initial_states[:, :3], vehicle)  # (B, 5)
    b, n = boxes0.shape[:2]
    near = np.hypot(boxes0[..., 0] - ego[:, None, 0], boxes0[..., 1] - ego[:, None, 1]) <= params.map_radius
    collided = rectangles_intersect(np.repeat(ego, n, axis=0), boxes0.reshape(-1, 5)).reshape(b, n)
    keep = observation.present[:, 0] & near & ~collided
    present = np.repeat(keep[:, None], OBSERVATION_FRAMES, axis=1)
    first_speed = np.where(observation.is_agent, speed, 0.0)
    return Observation(boxes, present, observation.is_agent, boxes0[..., 2].copy(), first_speed)


def _red_light_obstacles(
    inputs: PlannerInputs, vehicle: VehicleParameters
) -> tuple[NDArray[np.object_], NDArray[np.int64]]:
    """Red lights at t0 as static obstacles: (K,) polygons and scenes, less those holding the whole ego box."""
    lights = inputs.red_lights
    if lights is None or len(lights.polygons) == 0:
        return np.zeros(0, dtype=object), np.zeros(0, dtype=np.int64)
    red = lights.red[:, 0]
    polygons, scene = lights.polygons[red], lights.scene[red]
    ego = _polygons(_ego_boxes(inputs.initial_states[scene, :3], vehicle))
    # PDMObservation.update: a red light is "collided" only if the ego lies within it
    keep = ~shapely.within(ego, polygons)
    return polygons[keep], scene[keep]


def _corridors(
    paths: ProposalPaths, start: NDArray[np.float64], reach: NDArray[np.float64], vehicle: VehicleParameters
) -> NDArray[np.object_]:
    """(B, L) driving corridors: each path from ``start`` (B, L) over ``reach`` (B,) m, buffered by half the ego width,
    square caps."""
    length = paths.length
    lo = np.clip(start, 0.0, length)
    hi = np.clip(start + reach[:, None], 0.0, length)
    buffered: NDArray[np.object_] = shapely.buffer(_substrings(paths, lo, hi), vehicle.width / 2, cap_style="square")
    return buffered


def _substrings(paths: ProposalPaths, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.object_]:
    """(B, L) ``shapely.ops.substring(line, lo, hi)`` of the paths' lines, for distances (B, L) in [0, length].

    Where ``0 <= lo < hi`` and ``lo`` is short of the line's end, the substring is the point at
    ``lo``, the vertices whose distance along the line lies strictly between ``lo`` and ``hi``
    (the first and last vertex never), and the point at ``hi``; those are built here at once.
    The distances are summed as substring sums them, up to rounding of the square root: where a
    vertex lies within rounding of ``lo`` or ``hi``, and for the other cases (points), substring answers.
    """
    b, num_paths, v = paths.vertices.shape[:3]
    lines = paths.lines.reshape(-1)
    lo, hi = lo.reshape(-1), hi.reshape(-1)
    xy = paths.vertices[..., :2].reshape(-1, v, 2)
    delta = np.diff(xy, axis=1)
    along = np.zeros((len(xy), v))
    np.cumsum(np.sqrt(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1]), axis=-1, out=along[:, 1:])
    index = np.arange(v)
    interior = (index >= 1) & (index < np.repeat(paths.count, num_paths)[:, None] - 1)  # (B * L, V)
    margin = _SUBSTRING_UNSURE_PER_M * max(1.0, float(np.abs(along).max(initial=0.0)))
    unsure = interior & ((np.abs(along - lo[:, None]) <= margin) | (np.abs(along - hi[:, None]) <= margin))
    built = np.flatnonzero((lo < hi) & (lo < shapely.length(lines)) & ~unsure.any(axis=1))
    # per built line: the point at lo, the vertices between, the point at hi
    keep = np.ones((len(built), v + 2), dtype=bool)
    keep[:, 1:-1] = interior[built] & (along[built] > lo[built, None]) & (along[built] < hi[built, None])
    coords = np.empty((len(built), v + 2, 2))
    coords[:, 0] = shapely.get_coordinates(shapely.line_interpolate_point(lines[built], lo[built]))
    coords[:, 1:-1] = xy[built]
    coords[:, -1] = shapely.get_coordinates(shapely.line_interpolate_point(lines[built], hi[built]))
    out = np.empty(len(lines), dtype=object)
    if len(built):
        out[built] = shapely.linestrings(coords[keep], indices=np.repeat(np.arange(len(built)), keep.sum(axis=1)))
    for row in np.setdiff1d(np.arange(len(lines)), built):
        out[row] = shapely.ops.substring(lines[row], lo[row], hi[row])
    return out.reshape(b, num_paths)


def generate_proposals(
    inputs: PlannerInputs,
    observation: Observation,
    params: PDMClosedParameters = PDMClosedParameters(),
    vehicle: VehicleParameters = PACIFICA,
) -> NDArray[np.float64]:
    """Unroll the IDM policies along the proposal paths.

    Parameters
    ----------
    inputs : the scenes at t0.
    observation : :func:`forecast_observation` of them.

    Returns
    -------
    (B, P, 41, 3) proposal poses (rear axle x, y, heading, global frame) at 0.0 ... 4.0 s;
    P = paths x policies, path-major.
    """
    idm = params.idm
    b = len(inputs.initial_states)
    num_paths, num_policies = len(params.lateral_offsets), len(params.speed_limit_fractions)
    paths = proposal_paths(inputs.scenes.centerlines, params.lateral_offsets)
    limit = np.where(np.isfinite(inputs.speed_limit_mps), inputs.speed_limit_mps, idm.fallback_target_velocity)
    target = limit[:, None, None] * np.asarray(params.speed_limit_fractions)[None, None, :]  # (B, 1, K)

    rear_axle = shapely.points(inputs.initial_states[:, :2])
    start = shapely.line_locate_point(paths.lines, rear_axle[:, None])  # (B, L)
    progress = np.repeat(start[..., None], num_policies, axis=-1)  # (B, L, K)
    velocity = np.broadcast_to(inputs.initial_states[:, None, None, StateIndex.VELOCITY_X], progress.shape).copy()
    poses = np.empty((b, num_paths, num_policies, NUM_STATES, 3))
    poses[..., 0, :] = paths.interpolate(progress)

    # obstacles: (B * N) object slots per frame plus the static red lights, flattened
    n = observation.boxes.shape[2]
    light_polygons, light_scene = _red_light_obstacles(inputs, vehicle)
    obstacle_scene = np.concatenate([np.repeat(np.arange(b), n), light_scene])
    obstacle_speed = np.concatenate([observation.first_speed.reshape(-1), np.zeros(len(light_scene))])
    obstacle_heading = np.concatenate([observation.first_heading.reshape(-1), np.zeros(len(light_scene))])
    is_light = np.concatenate([np.zeros(b * n, dtype=bool), np.ones(len(light_scene), dtype=bool)])
    corridors = _corridors(paths, start, np.abs(target.max(axis=-1)[:, 0]) * params.trajectory_steps * STEP_S, vehicle)
    corridors = corridors.reshape(-1)
    shapely.prepare(corridors)
    corridor_index = SceneIndex.build(shapely.bounds(corridors), np.repeat(np.arange(b), num_paths))
    path_length = paths.length

    lead = np.zeros((b, num_paths, num_policies, 3))  # progress, velocity, rear length; zeros at t0
    for step in range(1, NUM_STEPS + 1):
        if step % params.update_steps == 0:
            lead = _leaders(
                step,
                progress,
                poses[..., step - 1, :],
                observation,
                light_polygons,
                obstacle_scene,
                obstacle_speed,
                obstacle_heading,
                is_light,
                paths,
                corridors,
                corridor_index,
                path_length,
                vehicle,
            )
        progress, velocity = idm_step(progress, velocity, lead[..., 0], lead[..., 1], lead[..., 2], target, idm)
        poses[..., step, :] = paths.interpolate(progress)
    return poses.reshape(b, num_paths * num_policies, NUM_STATES, 3)


def _leaders(
    step: int,
    ego_progress: NDArray[np.float64],
    ego_poses: NDArray[np.float64],
    observation: Observation,
    light_polygons: NDArray[np.object_],
    obstacle_scene: NDArray[np.int64],
    obstacle_speed: NDArray[np.float64],
    obstacle_heading: NDArray[np.float64],
    is_light: NDArray[np.bool_],
    paths: ProposalPaths,
    corridors: NDArray[np.object_],
    corridor_index: SceneIndex,
    path_length: NDArray[np.float64],
    vehicle: VehicleParameters,
) -> NDArray[np.float64]:
    """(B, L, K, 3) leader progress, velocity and rear length of every proposal at ``step``.

    ``ego_progress`` (B, L, K) and ``ego_poses`` (B, L, K, 3) are the proposals' state at step - 1.
    """
    b, num_paths, num_policies = ego_progress.shape
    object_boxes = observation.boxes[:, step].reshape(-1, 5)
    present = np.flatnonzero(observation.present[:, step].reshape(-1))
    # the objects' bounds from their corners (a box polygon's bounds are its corners' extremes;
    # GEOS's where a corner is not finite), polygons only for those some corridor's bounds meet
    corners = box_corners(object_boxes[present])
    object_bounds = np.concatenate([_corner_extreme(np.minimum, corners), _corner_extreme(np.maximum, corners)], axis=1)
    odd = ~np.isfinite(corners).all(axis=(1, 2))
    object_bounds[odd] = shapely.bounds(_polygons(object_boxes[present[odd]]))
    valid = np.concatenate([present, len(object_boxes) + np.arange(len(light_polygons))])
    bounds = np.concatenate([object_bounds, shapely.bounds(light_polygons).reshape(-1, 4)])
    hit_obstacle, hit_corridor = corridor_index.query(bounds, obstacle_scene[valid])
    hit_obstacle = valid[hit_obstacle]
    obstacles = np.concatenate([np.full(len(object_boxes), None, dtype=object), light_polygons])
    wanted = unique_integers(hit_obstacle[hit_obstacle < len(object_boxes)])
    obstacles[wanted] = _polygons(object_boxes[wanted])
    meets = shapely.intersects(corridors[hit_corridor], obstacles[hit_obstacle])
    hit_obstacle, hit_corridor = hit_obstacle[meets], hit_corridor[meets]
    scene, path = np.divmod(hit_corridor, num_paths)
    along = shapely.line_locate_point(paths.lines[scene, path], shapely.centroid(obstacles[hit_obstacle]))

    # every (obstacle, proposal) pair whose obstacle centre is ahead of the proposal's progress
    pair_obstacle = np.repeat(hit_obstacle, num_policies)
    pair_scene, pair_path = np.repeat(scene, num_policies), np.repeat(path, num_policies)
    pair_policy = np.tile(np.arange(num_policies), len(hit_obstacle))
    ahead = np.repeat(along, num_policies) > ego_progress[pair_scene, pair_path, pair_policy]
    pair_obstacle, pair_scene, pair_path, pair_policy = (
        a[ahead] for a in (pair_obstacle, pair_scene, pair_path, pair_policy)
    )
    ego = _ego_boxes(ego_poses[pair_scene, pair_path, pair_policy], vehicle)
    light = pair_obstacle >= len(object_boxes)
    distance = np.empty(len(pair_obstacle))
    distance[~light] = box_distance(ego[~light], object_boxes[pair_obstacle[~light]])
    distance[light] = shapely.distance(_polygons(ego[light]), obstacles[pair_obstacle[light]])

    proposal = np.ravel_multi_index((pair_scene, pair_path, pair_policy), (b, num_paths, num_policies))
    order = np.lexsort((distance, proposal))
    first = np.ones(len(order), dtype=bool)
    first[1:] = proposal[order][1:] != proposal[order][:-1]
    nearest = order[first]
    has_leader = np.zeros(b * num_paths * num_policies, dtype=bool)
    has_leader[proposal[nearest]] = True
    lead_progress = np.zeros(b * num_paths * num_policies)
    lead_progress[proposal[nearest]] = ego_progress.reshape(-1)[proposal[nearest]] + distance[nearest]
    lead_velocity = np.zeros(b * num_paths * num_policies)
    chosen = pair_obstacle[nearest]
    relative = normalize_angle(obstacle_heading[chosen] - ego_poses.reshape(-1, 3)[proposal[nearest], 2])
    lead_velocity[proposal[nearest]] = obstacle_speed[chosen] * np.cos(relative)
    leader_is_light = np.zeros(b * num_paths * num_policies, dtype=bool)
    leader_is_light[proposal[nearest]] = is_light[chosen]
    shape = (b, num_paths, num_policies)
    has_leader, lead_progress, lead_velocity, leader_is_light = (
        a.reshape(shape) for a in (has_leader, lead_progress, lead_velocity, leader_is_light)
    )

    # _update_leading_agents fills one row vector per path, policy after policy, and only sets
    # the fields of the case at hand: a red-light leader keeps the previous policy's velocity,
    # a leader keeps the previous policy's free-road rear length
    out = np.zeros(shape + (3,))
    carried = np.zeros((b, num_paths, 3))
    for policy in range(num_policies):
        leader = has_leader[..., policy]
        carried[..., 0] = np.where(leader, lead_progress[..., policy], path_length)
        carried[..., 1] = np.where(leader & ~leader_is_light[..., policy], lead_velocity[..., policy], carried[..., 1])
        carried[..., 2] = np.where(leader, carried[..., 2], vehicle.length / 2)
        out[..., policy, :] = carried
    return out


def plan_pdm_closed(
    inputs: PlannerInputs,
    version: NavsimVersion,
    params: PDMClosedParameters = PDMClosedParameters(),
    vehicle: VehicleParameters = PACIFICA,
) -> PDMClosedPlan:
    """PDM-Closed's reference trajectory of each scene.

    The proposals are simulated (LQR + bicycle) and scored with ``version``'s scorer
    against the forecast observation, the scene's drivable map and centreline; in v2 the
    red lights hold their t0 status and the logged history is used for HC (EC is NaN).

    Parameters
    ----------
    inputs : B scenes at t0 (:class:`PlannerInputs`).
    version : v1 (PDMS) or v2 (EPDMS), as the agent is scored.

    Returns
    -------
    :class:`PDMClosedPlan`; ``poses`` is the reference for EP.
    """
    version = NavsimVersion(version)
    observation = forecast_observation(inputs, params, vehicle)
    proposals = generate_proposals(inputs, observation, params, vehicle)
    scenes = inputs.scenes
    red_lights = None
    if version is NavsimVersion.V2 and inputs.red_lights is not None:
        held = np.repeat(inputs.red_lights.red[:, :1], NUM_STATES, axis=1)
        red_lights = RedLights(inputs.red_lights.polygons, inputs.red_lights.scene, held)
    planner_scenes = SceneBatch(
        observation,
        scenes.drivable,
        scenes.centerlines,
        red_lights,
        scenes.history if version is NavsimVersion.V2 else None,
    )
    scored = score_proposals(simulate(inputs.initial_states, proposals), planner_scenes, version, contenders_only=True)
    scores, best = scored.score, scored.best()
    poses = np.take_along_axis(proposals, best[:, None, None, None], axis=1)[:, 0]
    return PDMClosedPlan(poses, proposals, scores, best)
