"""NAVSIM's PDM scorer: every sub-metric of PDMS (v1.1) and EPDMS (v2), batched over scenes.

A vectorised re-implementation of ``PDMScorer.score_proposals``
(``navsim/planning/simulation/planner/pdm_planner/scoring/pdm_scorer.py``, tag v1.1 and HEAD).
Inputs are simulated states (B scenes, P proposals, 41 states); proposals of one scene are
scored together because ego progress is normalised by the best proposal of the scene.

Sub-metrics (official CSV column names)
    * ``no_at_fault_collisions`` (NC): for t = 0..40, ego box vs object boxes of frame t
      (shapely ``intersects``). Each (proposal, object) pair is decided by its *first*
      collision: at fault (ACTIVE_FRONT, STOPPED_TRACK, or ACTIVE_LATERAL while the ego is in
      multiple lanes or off the drivable area) sets NC to min(NC, 0 for agents / 0.5 for
      static objects); otherwise the object joins the proposal's ignore list. Collision type
      in order (``pdm_scorer_utils.get_collision_type``): ego speed <= 0.05 m/s STOPPED_EGO;
      object not an agent or first-seen speed <= 5e-3 m/s STOPPED_TRACK; object centre more
      than 150 deg off the ego heading ACTIVE_REAR; the ego's front edge (FL -> FR) meets the
      object ACTIVE_FRONT; else ACTIVE_LATERAL.
    * ``drivable_area_compliance`` (DAC): 0 if any state is off the drivable area.
    * ``driving_direction_compliance`` (DDC): centre displacement summed over 1 s windows
      while not over an on-route lane (v2: nor inside an intersection); max < 2 m -> 1,
      < 6 m -> 0.5, else 0. Weight 0 in v1.1, a multiplier in v2.
    * ``traffic_light_compliance`` (TLC, v2): 0 if the ego box meets a red on-route lane
      connector at any t.
    * ``ego_progress`` (EP): progress of the box centre along the scene's centreline
      (shapely ``project``), clipped at 0; normalised by the best multiplier-masked progress
      of the scene's proposals when that exceeds 5 m (see :func:`ego_progress`).
    * ``time_to_collision_within_bound`` (TTC): the ego box at t projected 0, 0.3, 0.6, 0.9 s
      ahead at constant velocity vs frame t + 0/3/6/9 (t = 0..40 in v1.1, 0..31 in v2);
      skipped while the ego is slower than 5e-3 m/s; each (proposal, object) decided by its
      first event in (t, offset) order: a violation if the object is within 30 deg of the
      ego heading, or the ego is in multiple lanes / off-road / with its rear axle inside an
      intersection and the object is not more than 150 deg off; else ignored afterwards.
    * ``comfort`` (C, v1.1), ``history_comfort`` (HC, v2), ``two_frame_extended_comfort``
      (EC, v2): :mod:`cmmi_bench.metrics.navsim.comfort`.
    * ``lane_keeping`` (LK, v2): 0 once the centre is more than 0.5 m from the centreline for
      20 consecutive steps; steps inside an intersection are skipped without resetting the count.

The per-proposal score is :func:`cmmi_bench.metrics.navsim_scores.recompute_scores` (product of
multipliers times the weighted mean, EC's weight dropped where EC is NaN).

Examples
--------
>>> import numpy as np, shapely
>>> from cmmi_bench.metrics.navsim.drivable import DrivableMap, DrivableLayer
>>> from cmmi_bench.metrics.navsim.observation import Observation
>>> states = np.zeros((1, 1, 41, 11)); states[..., 0] = np.arange(41) * 0.5; states[..., 3] = 5.0
>>> road = shapely.box(-20, -5, 100, 5)
>>> scenes = SceneBatch(
...     observation=Observation(np.zeros((1, 51, 0, 5)), np.zeros((1, 51, 0), bool), np.zeros((1, 0), bool),
...                             np.zeros((1, 0)), np.zeros((1, 0))),
...     drivable=DrivableMap.from_polygons([road, road], ["roadblock", "lane"], [0, 0], [False, True]),
...     centerlines=np.array([shapely.LineString([(-20, 0), (100, 0)])]))
>>> result = score_proposals(states, scenes, NavsimVersion.V1)
>>> {k: float(v[0, 0]) for k, v in result.sub_scores.items() if k != "driving_direction_compliance"}
{'no_at_fault_collisions': 1.0, 'drivable_area_compliance': 1.0, 'ego_progress': 1.0,
 'time_to_collision_within_bound': 1.0, 'comfort': 1.0}
>>> float(result.score[0, 0])
1.0
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.metrics.navsim.comfort import ComfortRules, comfortable, extended_comfort
from cmmi_bench.metrics.navsim.drivable import DrivableLayer, DrivableMap, EgoAreas, ego_areas
from cmmi_bench.metrics.navsim.footprint import PACIFICA, Corner, VehicleParameters, box_corners, ego_corners
from cmmi_bench.metrics.navsim.geometry import convex_intersects, farther_than, rectangles_intersect, relative_angle
from cmmi_bench.metrics.navsim.observation import Observation, overlapping_at_start
from cmmi_bench.metrics.navsim.scene_index import SceneIndex
from cmmi_bench.metrics.navsim.state import NUM_STATES, STEP_S, StateIndex
from cmmi_bench.metrics.navsim_scores import FORMULAS, recompute_scores
from cmmi_bench.metrics.protocols import NavsimVersion

NC = "no_at_fault_collisions"
DAC = "drivable_area_compliance"
DDC = "driving_direction_compliance"
TLC = "traffic_light_compliance"
EP = "ego_progress"
TTC = "time_to_collision_within_bound"
COMFORT = "comfort"
LK = "lane_keeping"
HC = "history_comfort"
EC = "two_frame_extended_comfort"

#: Sub-score columns per version, in the official CSV order.
SUB_SCORES: Mapping[NavsimVersion, tuple[str, ...]] = {
    NavsimVersion.V1: (NC, DAC, DDC, EP, TTC, COMFORT),
    NavsimVersion.V2: (NC, DAC, DDC, TLC, EP, TTC, LK, HC, EC),
}
#: v2 human filter (``navsim/evaluate/pdm_score.py``): where the logged human scores exactly 0.
HUMAN_FILTERED: tuple[str, ...] = (NC, DAC, DDC, TLC, EP, TTC, LK, HC)

STOPPED_EGO_SPEED = 5e-2  # m/s, get_collision_type's default
STOPPED_TRACK_SPEED = 5e-3  # m/s, nuPlan is_track_stopped
TTC_STOPPED_SPEED = 5e-3  # m/s, PDMScorerConfig.stopped_speed_threshold
AHEAD_ANGLE = np.deg2rad(30.0)  # nuPlan idm/utils.py is_agent_ahead default (nuplan-devkit v1.2)
BEHIND_ANGLE = np.deg2rad(150.0)  # nuPlan idm/utils.py is_agent_behind default
TTC_OFFSETS = np.arange(0, 10, 3)  # steps of 0.1 s: 0, 0.3, 0.6, 0.9 s
DDC_WINDOW = int(1.0 / STEP_S)  # driving_direction_horizon 1 s
DDC_COMPLIANCE_M = 2.0
DDC_VIOLATION_M = 6.0
PROGRESS_THRESHOLD_M = 5.0  # progress_distance_threshold (v1.1 and v2)
LK_DEVIATION_M = 0.5
LK_STEPS = int(np.ceil(2.0 / STEP_S))
_CANDIDATES_PER_TEST = 50_000  # box pairs per vectorised separating-axis test (memory bound)
_NEAR_MARGIN_M = 1.0  # slack of the pre-test that picks the (scene, proposal, object) triples worth testing


@dataclass(frozen=True, slots=True)
class RedLights:
    """Red-light polygons (v2 TLC): on-route lane connectors and their status per frame.

    Attributes
    ----------
    polygons : (K,) shapely polygons of the lane connectors, global frame.
    scene : (K,) scene index of each.
    red : (K, 41) whether the connector's light is red at t = 0.1 s * index (zero-order hold
        of the 2 Hz statuses, ``_interpolate_traffic_light_status``).
    """

    polygons: NDArray[np.object_]
    scene: NDArray[np.int64]
    red: NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class SceneBatch:
    """What the scorer needs to know about B scenes besides the ego states.

    Attributes
    ----------
    observation : object boxes at 10 Hz (51 frames for v1.1, at least 41 for v2).
    drivable : drivable-area polygons with on-route flags.
    centerlines : (B,) shapely LineStrings, the route centreline, global frame.
    red_lights : v2 only; ``None`` means no red lights (TLC = 1).
    history : (B, H, 11) logged ego states before t0 at 0.1 s steps (v2 HC), right-aligned,
        NaN rows padding shorter histories; ``None`` scores HC = 1, as the official scorer
        does without a past trajectory.
    """

    observation: Observation
    drivable: DrivableMap
    centerlines: NDArray[np.object_]
    red_lights: RedLights | None = None
    history: NDArray[np.float64] | None = None


@dataclass(frozen=True, slots=True)
class ProposalScores:
    """Scores of every proposal: ``sub_scores[column]`` and ``score``, each (B, P) fractions.

    ``contender`` (B, P): the proposals scored to the end (all, unless :func:`score_proposals`
    was asked for contenders only; the others have NaN scores).
    """

    version: NavsimVersion
    sub_scores: Mapping[str, NDArray[np.float64]]
    score: NDArray[np.float64]
    contender: NDArray[np.bool_]

    def best(self) -> NDArray[np.int64]:
        """(B,) each scene's best proposal: the first of the highest scores (``np.argmax``), among
        the proposals scored to the end (all but those :func:`score_proposals` left out as no contenders)."""
        best: NDArray[np.int64] = np.argmax(np.where(self.contender, self.score, -np.inf), axis=1)
        return best

    def proposal(self, index: int) -> dict[str, NDArray[np.float64]]:
        """(B,) arrays of one proposal, the sub-scores plus ``score``."""
        return {name: values[:, index] for name, values in self.sub_scores.items()} | {"score": self.score[:, index]}


@dataclass(frozen=True, slots=True)
class _Events:
    """Ego-box / object-box contacts as index arrays (K,).

    ``step`` is the ego state's index, ``frame`` the observation frame it was tested
    against, ``order`` the position of the test in the official loop order.
    """

    scene: NDArray[np.int64]
    proposal: NDArray[np.int64]
    obj: NDArray[np.int64]
    step: NDArray[np.int64]
    frame: NDArray[np.int64]
    order: NDArray[np.int64]


def _contacts(
    ego_x: NDArray[np.float64],
    ego_y: NDArray[np.float64],
    ego_heading: NDArray[np.float64],
    frames: NDArray[np.int64],
    steps: NDArray[np.int64],
    observation: Observation,
    vehicle: VehicleParameters = PACIFICA,
    proposals: NDArray[np.bool_] | None = None,
) -> _Events:
    """All (scene, proposal, object) contacts of ego boxes of ``vehicle``'s size centred at
    ``ego_x``, ``ego_y`` (tests, B, P): test i against ``frames[i]`` (tests,) for the ego state
    ``steps[i]``, whose heading is ``ego_heading[steps[i]]`` (states, B, P); of the proposals
    flagged in ``proposals`` (B, P) only, if given.

    A bounding-circle test picks the candidates; the exact rectangle test decides them in
    batches (shapely ``intersects``: touching counts). Only the (scene, proposal, object)
    triples that come near at all are tested: those whose ego centres (over every test) and
    object centres (over the frames tested) have bounding boxes within the largest reach of
    each other, and a metre more against rounding.
    """
    tests, b, p = ego_x.shape
    ego_x, ego_y = np.ascontiguousarray(ego_x), np.ascontiguousarray(ego_y)  # read a test at a time
    ego_half_diagonal = np.hypot(vehicle.length, vehicle.width) / 2
    bi, pi, ni = _near_triples(ego_x, ego_y, ego_half_diagonal, observation, proposals)
    found: list[tuple[NDArray[np.int64], ...]] = [tuple(np.zeros(0, dtype=np.int64) for _ in range(5))]
    pending: list[tuple[NDArray[np.int64], ...]] = []
    pending_boxes: list[NDArray[np.float64]] = []

    def decide() -> None:
        if not pending:
            return
        index = [np.concatenate(column) for column in zip(*pending)]
        hit = rectangles_intersect(np.concatenate(pending_boxes), observation.boxes[index[0], index[3], index[2]])
        found.append(tuple(column[hit] for column in index))
        pending.clear()
        pending_boxes.clear()

    # the triples' flat rows: ego centres and headings of a test (flat columns, one gather each
    # per test), objects at frame 0
    num_frames, n = observation.boxes.shape[1:3]
    ego_row = bi * p + pi
    object_row = bi * (num_frames * n) + ni
    ego_x, ego_y = ego_x.reshape(tests, -1), ego_y.reshape(tests, -1)
    ego_heading = np.ascontiguousarray(ego_heading).reshape(len(ego_heading), -1)
    object_x, object_y = observation.boxes[..., 0].reshape(-1), observation.boxes[..., 1].reshape(-1)
    object_half_diagonal, object_present = observation.half_diagonal().reshape(-1), observation.present.reshape(-1)
    waiting = 0
    for order, (frame, step) in enumerate(zip(frames.tolist(), steps.tolist())):
        row = object_row + frame * n
        ego_at = ego_x[order][ego_row], ego_y[order][ego_row]
        reach = ego_half_diagonal + object_half_diagonal[row] + 1e-6
        gap2 = (ego_at[0] - object_x[row]) ** 2 + (ego_at[1] - object_y[row]) ** 2
        hit = np.flatnonzero((gap2 <= reach**2) & object_present[row])
        pending.append((bi[hit], pi[hit], ni[hit], np.full(len(hit), frame), np.full(len(hit), order)))
        size = np.broadcast_to([vehicle.length, vehicle.width], (len(hit), 2))
        pending_boxes.append(np.column_stack([ego_at[0][hit], ego_at[1][hit], ego_heading[step][ego_row[hit]], size]))
        waiting += len(hit)
        if waiting >= _CANDIDATES_PER_TEST:
            decide()
            waiting = 0
    decide()
    scene, proposal, obj, frame_of, order_of = (np.concatenate(column) for column in zip(*found))
    return _Events(scene, proposal, obj, np.asarray(steps, dtype=np.int64)[order_of], frame_of, order_of)


def _near_triples(
    ego_x: NDArray[np.float64],
    ego_y: NDArray[np.float64],
    ego_half_diagonal: float,
    observation: Observation,
    proposals: NDArray[np.bool_] | None,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """(scene, proposal, object) index arrays of the triples whose bounding-circle test can pass at
    some test of ego boxes with centres ``ego_x``, ``ego_y`` (tests, B, P) and half diagonal
    ``ego_half_diagonal`` (m), of the proposals flagged in ``proposals`` (B, P) only if given."""
    n = observation.boxes.shape[2]
    if len(ego_x) == 0 or n == 0:
        return tuple(np.zeros(0, dtype=np.int64) for _ in range(3))  # type: ignore[return-value]
    # NaN coordinates are skipped (fmin, fmax)
    ego_lo = np.stack([np.fmin.reduce(c, axis=0, initial=np.inf) for c in (ego_x, ego_y)], axis=-1)
    ego_hi = np.stack([np.fmax.reduce(c, axis=0, initial=-np.inf) for c in (ego_x, ego_y)], axis=-1)
    object_lo, object_hi, object_reach = observation.extent()  # over all frames: a superset of those tested
    gap = np.maximum(
        np.maximum(object_lo[:, None] - ego_hi[:, :, None], ego_lo[:, :, None] - object_hi[:, None]), 0.0
    )  # (B, P, N, 2); NaN where the object is never present or an ego coordinate is NaN
    limit = ego_half_diagonal + object_reach[:, None, :] + _NEAR_MARGIN_M  # (B, 1, N)
    ever_present = ~(object_hi[..., 0] < object_lo[..., 0])  # (B, N); a NaN centre counts, as its gap is NaN
    with np.errstate(invalid="ignore"):
        near = ~((gap[..., 0] ** 2 + gap[..., 1] ** 2) > limit**2) & ever_present[:, None, :]
    if proposals is not None:
        near &= proposals[:, :, None]
    bi, pi, ni = np.nonzero(near)
    return bi, pi, ni


def _ego_boxes(
    centres: NDArray[np.float64], headings: NDArray[np.float64], vehicle: VehicleParameters
) -> NDArray[np.float64]:
    """(..., 5) rectangles of the ego: box centre (..., 2), heading (...), Pacifica length and width."""
    size = np.broadcast_to([vehicle.length, vehicle.width], headings.shape + (2,))
    return np.concatenate([centres, headings[..., None], size], axis=-1)


def _first_per_pair(events: _Events, mask: NDArray[np.bool_], shape: tuple[int, int, int]) -> NDArray[np.int64]:
    """Indices of the earliest event (by ``order``) of each (scene, proposal, object) among ``mask``.

    The official loops skip an object once it is on the proposal's ignore list, and an
    at-fault event / violation already fixes the score, so only each pair's first event counts.
    """
    candidates = np.flatnonzero(mask)
    pair = np.ravel_multi_index((events.scene[candidates], events.proposal[candidates], events.obj[candidates]), shape)
    ranked = np.lexsort((events.order[candidates], pair))
    first = np.ones(len(ranked), dtype=bool)
    first[1:] = pair[ranked][1:] != pair[ranked][:-1]
    return candidates[ranked[first]]


def no_at_fault_collision(
    states: NDArray[np.float64],
    corners: NDArray[np.float64],
    areas: EgoAreas,
    observation: Observation,
    vehicle: VehicleParameters = PACIFICA,
) -> NDArray[np.float64]:
    """NC (B, P) in {0, 0.5, 1}; ``states`` (B, P, 41, 11), ``corners`` (B, P, 41, 5, 2) ego corners."""
    b, p, t = states.shape[:3]
    steps = np.arange(t)
    centre_x, centre_y, heading = (
        np.moveaxis(a, 2, 0)
        for a in (corners[..., Corner.CENTER, 0], corners[..., Corner.CENTER, 1], states[..., StateIndex.HEADING])
    )
    events = _contacts(centre_x, centre_y, heading, steps, steps, observation, vehicle)
    first = _first_per_pair(events, np.ones(len(events.scene), dtype=bool), (b, p, observation.boxes.shape[2]))
    scene, proposal, obj, step = events.scene[first], events.proposal[first], events.obj[first], events.step[first]
    ego = corners[scene, proposal, step]

    speed = np.hypot(
        states[scene, proposal, step, StateIndex.VELOCITY_X], states[scene, proposal, step, StateIndex.VELOCITY_Y]
    )
    object_box = observation.boxes[scene, step, obj]
    behind = relative_angle(states[scene, proposal, step, :3], object_box[:, :2]) > BEHIND_ANGLE
    front = convex_intersects(ego[:, [Corner.FRONT_LEFT, Corner.FRONT_RIGHT]], box_corners(object_box))
    stopped_track = ~observation.is_agent[scene, obj] | (observation.first_speed[scene, obj] <= STOPPED_TRACK_SPEED)
    lateral_at_fault = areas.multiple_lanes[scene, proposal, step] | areas.non_drivable[scene, proposal, step]
    # get_collision_type order: stopped ego, stopped track, rear, front, lateral
    at_fault = (speed > STOPPED_EGO_SPEED) & (stopped_track | (~behind & (front | lateral_at_fault)))

    score = np.ones((b, p))
    value = np.where(observation.is_agent[scene, obj], 0.0, 0.5)
    np.minimum.at(score, (scene[at_fault], proposal[at_fault]), value[at_fault])
    return score


def drivable_area_compliance(areas: EgoAreas) -> NDArray[np.float64]:
    """DAC (B, P): 0 if any state is off the drivable area."""
    return np.where(areas.non_drivable.any(axis=-1), 0.0, 1.0)


def driving_direction_compliance(centres: NDArray[np.float64], counted: NDArray[np.bool_]) -> NDArray[np.float64]:
    """DDC (B, P) from box centres (B, P, 41, 2) and the steps whose displacement counts (B, P, 41)."""
    displacement = np.zeros(centres.shape[:-1])
    displacement[..., 1:] = np.linalg.norm(centres[..., 1:, :] - centres[..., :-1, :], axis=-1)
    displacement[~counted] = 0.0
    padded = np.concatenate([np.zeros(displacement.shape[:-1] + (DDC_WINDOW,)), displacement], axis=-1)
    windows = np.lib.stride_tricks.sliding_window_view(padded, DDC_WINDOW + 1, axis=-1).sum(axis=-1)
    worst = windows.max(axis=-1)
    return np.where(worst < DDC_COMPLIANCE_M, 1.0, np.where(worst < DDC_VIOLATION_M, 0.5, 0.0))


def raw_progress(centres: NDArray[np.float64], centerlines: NDArray[np.object_]) -> NDArray[np.float64]:
    """Progress (m, >= 0) of the centre from t = 0 to t = 4 s along each scene's centreline; (B, P)."""
    lines = centerlines[:, None]
    start = shapely.line_locate_point(lines, shapely.points(centres[:, :, 0]))
    end = shapely.line_locate_point(lines, shapely.points(centres[:, :, -1]))
    progress: NDArray[np.float64] = np.clip(end - start, 0.0, None)
    return progress


def ego_progress(
    raw: NDArray[np.float64], multiplier: NDArray[np.float64], version: NavsimVersion
) -> NDArray[np.float64]:
    """EP (B, P): progress normalised by the scene's best multiplier-masked progress.

    ``masked = raw * multiplier`` and ``M = max(masked)`` over the scene's proposals. If
    ``M > 5 m``: v1.1 ``masked / M`` (so 0 where the multiplier is 0), v2 ``clip(raw / M, 0, 1)``.
    Otherwise v1.1 gives 1 (0 where the multiplier is 0) and v2 gives 1.
    """
    masked = raw * multiplier
    best = masked.max(axis=-1, keepdims=True)
    large = best > PROGRESS_THRESHOLD_M
    with np.errstate(invalid="ignore", divide="ignore"):
        if version is NavsimVersion.V1:
            return np.where(large, masked / best, np.where(multiplier == 0.0, 0.0, 1.0))
        return np.where(large, np.clip(raw / best, 0.0, 1.0), 1.0)


def time_to_collision(
    states: NDArray[np.float64],
    corners: NDArray[np.float64],
    areas: EgoAreas,
    rear_axle_in_intersection: NDArray[np.bool_],
    observation: Observation,
    last_step: int,
    vehicle: VehicleParameters = PACIFICA,
    proposals: NDArray[np.bool_] | None = None,
) -> NDArray[np.float64]:
    """TTC (B, P) in {0, 1}, evaluated for t = 0 .. ``last_step``; arguments as :func:`no_at_fault_collision`.

    ``proposals`` (B, P): evaluate these only (the others are NaN).
    """
    b, p = states.shape[:2]
    speed = np.hypot(states[..., StateIndex.VELOCITY_X], states[..., StateIndex.VELOCITY_Y])
    heading = states[..., StateIndex.HEADING]

    # the tests in the official order, step after step and offset after offset: centres (T, offsets, B, P);
    # the whole polygon moves by speed * (cos, sin) * dt, so its centre does
    def by_step(values: NDArray[np.float64]) -> NDArray[np.float64]:
        """(B, P, T) -> (T', 1, B, P) of the steps tested, contiguous."""
        return np.ascontiguousarray(np.moveaxis(values[:, :, : last_step + 1], 2, 0))[:, None]

    dt = (TTC_OFFSETS * STEP_S)[None, :, None, None]
    shifted = [
        by_step(corners[..., Corner.CENTER, axis]) + by_step(unit(heading) * speed) * dt
        for axis, unit in ((0, np.cos), (1, np.sin))
    ]
    steps = np.repeat(np.arange(last_step + 1), len(TTC_OFFSETS))
    frames = steps + np.tile(TTC_OFFSETS, last_step + 1)
    shifted_x, shifted_y = (c.reshape(-1, b, p) for c in shifted)
    events = _contacts(shifted_x, shifted_y, by_step(heading)[:, 0], frames, steps, observation, vehicle, proposals)
    moving = (
        speed[events.scene, events.proposal, events.step] >= TTC_STOPPED_SPEED
    )  # slow steps are skipped, not ignored
    first = _first_per_pair(events, moving, (b, p, observation.boxes.shape[2]))
    scene, proposal, step = events.scene[first], events.proposal[first], events.step[first]
    frame = events.frame[first]
    angle = relative_angle(states[scene, proposal, step, :3], observation.boxes[scene, frame, events.obj[first], :2])
    risky = (
        areas.multiple_lanes[scene, proposal, step]
        | areas.non_drivable[scene, proposal, step]
        | rear_axle_in_intersection[scene, proposal, step]
    )
    violation = (angle < AHEAD_ANGLE) | (risky & ~(angle > BEHIND_ANGLE))
    score = np.ones((b, p))
    score[scene[violation], proposal[violation]] = 0.0
    if proposals is not None:
        score[~proposals] = np.nan
    return score


def traffic_light_compliance(corners: NDArray[np.float64], red_lights: RedLights | None) -> NDArray[np.float64]:
    """TLC (B, P): 0 if the ego box meets a red light's polygon while it is red."""
    b, p, t = corners.shape[:3]
    score = np.ones((b, p))
    if red_lights is None or len(red_lights.polygons) == 0:
        return score
    rings = corners[..., [0, 1, 2, 3, 0], :].reshape(-1, 5, 2)  # (B * P * T, 5, 2)
    bounds = np.concatenate([rings.min(axis=1), rings.max(axis=1)], axis=1)
    ego_scene = np.repeat(np.arange(b), p * t)
    query_idx, light_idx = SceneIndex.build(shapely.bounds(red_lights.polygons), red_lights.scene).query(
        bounds, ego_scene
    )
    scene, proposal, step = np.unravel_index(query_idx, (b, p, t))
    hit = red_lights.red[light_idx, step]
    query_idx, light_idx, scene, proposal = query_idx[hit], light_idx[hit], scene[hit], proposal[hit]
    # ego polygons only for the boxes that may meet a red light
    hit = shapely.intersects(shapely.polygons(rings[query_idx]), red_lights.polygons[light_idx])
    score[scene[hit], proposal[hit]] = 0.0
    return score


def lane_keeping(
    centres: NDArray[np.float64],
    centerlines: NDArray[np.object_],
    in_intersection: NDArray[np.bool_],
    proposals: NDArray[np.bool_] | None = None,
) -> NDArray[np.float64]:
    """LK (B, P) from centres (B, P, 41, 2) and whether each centre is inside an intersection.

    ``proposals`` (B, P): evaluate these only (the others are NaN).
    """
    if proposals is None:
        exceeds = farther_than(centerlines, centres, LK_DEVIATION_M)
    else:
        scene, proposal = np.nonzero(proposals)
        exceeds = np.zeros(centres.shape[:3], dtype=bool)
        exceeds[scene, proposal] = farther_than(centerlines[scene], centres[scene, proposal], LK_DEVIATION_M)
    count = np.zeros(centres.shape[:2], dtype=np.int64)
    failed = np.zeros(centres.shape[:2], dtype=bool)
    for step in range(centres.shape[2]):
        counted = ~in_intersection[..., step]
        count = np.where(counted, np.where(exceeds[..., step], count + 1, 0), count)
        failed |= count >= LK_STEPS
    return np.where(failed, 0.0, 1.0) if proposals is None else np.where(proposals, np.where(failed, 0.0, 1.0), np.nan)


def history_comfort(
    states: NDArray[np.float64], history: NDArray[np.float64] | None, vehicle: VehicleParameters = PACIFICA
) -> NDArray[np.float64]:
    """HC (B, P): v2 comfort over the logged history followed by the simulated states.

    ``history`` (B, H, 11): each scene's history states at 0.1 s steps, right-aligned; rows
    of NaN pad scenes with fewer (the official count depends on the log's µs timestamps).
    """
    b, p = states.shape[:2]
    result = np.ones((b, p))
    if history is None:
        return result
    lengths = np.isfinite(history).all(axis=-1).sum(axis=-1)
    for length in np.unique(lengths):
        rows = np.flatnonzero(lengths == length)
        past = history[rows, history.shape[1] - length :]
        padded = np.concatenate([np.broadcast_to(past[:, None], (len(rows), p) + past.shape[1:]), states[rows]], axis=2)
        result[rows] = comfortable(padded.reshape(len(rows) * p, *padded.shape[2:]), ComfortRules.v2, vehicle).reshape(
            len(rows), p
        )
    return result


def score_proposals(
    states: NDArray[np.float64],
    scenes: SceneBatch,
    version: NavsimVersion,
    previous_states: NDArray[np.float64] | None = None,
    vehicle: VehicleParameters = PACIFICA,
    *,
    contenders_only: bool = False,
) -> ProposalScores:
    """Score simulated proposals.

    Parameters
    ----------
    states : (B, P, 41, 11) simulated states (:func:`~cmmi_bench.metrics.navsim.simulation.simulate`),
        rear axle, global frame, SI units; index 0 is the initial state, identical across proposals.
    scenes : the B scenes' observation, map, centrelines (and v2 extras).
    version : v1 (NAVSIM v1.1 PDMS) or v2 (EPDMS).
    previous_states : (B, P, 41, 11) the same proposals' simulated states of the frame 0.5 s
        earlier (v2 EC), NaN rows where a scene has none; ``None``: EC is NaN everywhere and
        its weight is dropped.
    contenders_only : score to the end only the proposals that may be their scene's best
        (:meth:`ProposalScores.best`), for a planner that needs no more. The multipliers, EP
        and the comfort terms are scored for all; TTC and LK (the costly rest) first for the
        proposal whose score would be highest with TTC = LK = 1, then for the proposals whose
        score, so bounded, still reaches that proposal's (before it, or above it). The others
        cannot be the best: their TTC, LK and score are NaN and ``contender`` is False.

    Returns
    -------
    ProposalScores with the version's sub-score columns and per-proposal scores.
    """
    version = NavsimVersion(version)
    b, p, t = states.shape[:3]
    if t != NUM_STATES:
        raise ValueError(f"expected {NUM_STATES} states per proposal, got {t}")
    # v1.1 checks TTC for every state against a 5 s observation; v2's observation is 4 s,
    # so TTC stops at num_poses - max(offsets) (pdm_scorer.py)
    ttc_last = t - 1 if version is NavsimVersion.V1 else t - 1 - int(TTC_OFFSETS.max())
    frames_needed = ttc_last + int(TTC_OFFSETS.max()) + 1
    if scenes.observation.num_frames < frames_needed:
        raise ValueError(
            f"{version.value} needs an observation of {frames_needed} frames, got {scenes.observation.num_frames}"
        )
    corners = ego_corners(states, vehicle)
    centres = corners[..., Corner.CENTER, :]
    areas = ego_areas(corners, scenes.drivable)
    observation = scenes.observation
    if version is NavsimVersion.V2:
        start = _ego_boxes(corners[:, 0, 0, Corner.CENTER], states[:, 0, 0, StateIndex.HEADING], vehicle)
        observation = observation.without(overlapping_at_start(observation, start))
    intersection = (DrivableLayer.intersection,)
    rear_in_intersection = scenes.drivable.contains(states[..., :2], intersection)

    subs: dict[str, NDArray[np.float64]] = {
        NC: no_at_fault_collision(states, corners, areas, observation, vehicle),
        DAC: drivable_area_compliance(areas),
    }
    if version is NavsimVersion.V1:
        subs[DDC] = driving_direction_compliance(centres, areas.oncoming)
        multiplier = subs[NC] * subs[DAC]
    else:
        centre_in_intersection = scenes.drivable.contains(centres, intersection)
        subs[DDC] = driving_direction_compliance(centres, areas.oncoming & ~centre_in_intersection)
        subs[TLC] = traffic_light_compliance(corners, scenes.red_lights)
        multiplier = subs[NC] * subs[DAC] * subs[DDC] * subs[TLC]
    subs[EP] = ego_progress(raw_progress(centres, scenes.centerlines), multiplier, version)
    if version is NavsimVersion.V1:
        subs[COMFORT] = (
            comfortable(states.reshape(b * p, t, -1), ComfortRules.v1, vehicle).reshape(b, p).astype(np.float64)
        )
    else:
        subs[HC] = history_comfort(states, scenes.history, vehicle)
        subs[EC] = two_frame_extended_comfort(states, previous_states)

    def costly(proposals: NDArray[np.bool_] | None) -> dict[str, NDArray[np.float64]]:
        terms = {
            TTC: time_to_collision(
                states, corners, areas, rear_in_intersection, observation, ttc_last, vehicle, proposals
            )
        }
        if version is NavsimVersion.V2:
            terms[LK] = lane_keeping(centres, scenes.centerlines, centre_in_intersection, proposals)
        return terms

    if not contenders_only:
        subs |= costly(None)
        return ProposalScores(version, _in_column_order(subs, version), aggregate(subs, version), np.ones((b, p), bool))
    # the score is non-decreasing in TTC and LK (products and sums of non-negative terms, rounded
    # monotonically), so the score with both at 1 bounds it from above
    bound = aggregate(
        subs | dict.fromkeys((TTC, LK) if version is NavsimVersion.V2 else (TTC,), np.ones((b, p))), version
    )
    lead = np.argmax(bound, axis=1)  # a NaN bound comes first, as it would for the score
    first = np.zeros((b, p), dtype=bool)
    first[np.arange(b), lead] = True
    subs |= costly(first)
    lead_score = aggregate(subs, version)[np.arange(b), lead][:, None]
    index = np.arange(p)[None, :]
    contender = (bound > lead_score) | ((bound == lead_score) & (index < lead[:, None])) | first
    contender |= np.isnan(bound).any(axis=1, keepdims=True) | np.isnan(lead_score)
    rest = costly(contender & ~first)
    for name, values in rest.items():
        subs[name] = np.where(first, subs[name], values)
    return ProposalScores(version, _in_column_order(subs, version), aggregate(subs, version), contender)


def _in_column_order(subs: Mapping[str, NDArray[np.float64]], version: NavsimVersion) -> dict[str, NDArray[np.float64]]:
    """The sub-scores in the official CSV order (:data:`SUB_SCORES`)."""
    return {name: subs[name] for name in SUB_SCORES[version]}


def two_frame_extended_comfort(
    states: NDArray[np.float64], previous_states: NDArray[np.float64] | None
) -> NDArray[np.float64]:
    """EC (B, P): 1/0 per proposal, NaN where there is no previous frame (NaN rows or ``None``)."""
    b, p, t, d = states.shape
    if previous_states is None:
        return np.full((b, p), np.nan)
    available = np.isfinite(previous_states).all(axis=(-1, -2))
    result = np.full((b, p), np.nan)
    if available.any():
        ok = extended_comfort(states[available], previous_states[available])
        result[available] = ok.astype(np.float64)
    return result


def aggregate(sub_scores: Mapping[str, NDArray[np.float64]], version: NavsimVersion) -> NDArray[np.float64]:
    """Per-proposal score (same shape as the sub-scores) with the version's formula.

    v1.1: ``NC * DAC * (5 EP + 5 TTC + 2 C) / 12``; v2: ``NC * DAC * DDC * TLC *
    (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16`` with EC's weight dropped (divisor 14) where EC is NaN.
    """
    formula = FORMULAS[NavsimVersion(version)]
    shape = next(iter(sub_scores.values())).shape
    flat = {name: np.asarray(values, dtype=np.float64).reshape(-1) for name, values in sub_scores.items()}
    return recompute_scores(flat, formula).reshape(shape)


def apply_human_filter(
    agent: Mapping[str, NDArray[np.float64]], human: Mapping[str, NDArray[np.float64]]
) -> dict[str, NDArray[np.float64]]:
    """v2 human false-positive filter: agent sub-scores set to 1 where the human's are exactly 0.

    ``navsim/evaluate/pdm_score.py`` (``human_penalty_filter``, since commit 359c7f7 the final
    score is recomputed from the filtered columns, as :func:`aggregate` then does). Values of
    0.5 are not filtered; EC is not filtered.
    """
    out = dict(agent)
    for name in HUMAN_FILTERED:
        out[name] = np.where(np.asarray(human[name]) == 0.0, 1.0, agent[name])
    return out
