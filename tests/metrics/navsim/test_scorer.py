"""Sub-metrics and aggregates on hand-built scenes; expected values follow from NAVSIM's rules.

The road: a roadblock |y| < 6 m along x, three lanes (the route lane |y| < 2 and two lanes
beside it that are not on the route), the centreline y = 0. States are written directly
(rear axle, global frame), so every expected value can be worked out by hand.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely

from cmmi_bench.metrics.navsim.drivable import DrivableLayer as L
from cmmi_bench.metrics.navsim.drivable import DrivableMap
from cmmi_bench.metrics.navsim.footprint import PACIFICA
from cmmi_bench.metrics.navsim.observation import Observation
from cmmi_bench.metrics.navsim.scorer import (
    COMFORT,
    DAC,
    DDC,
    EC,
    EP,
    HC,
    LK,
    NC,
    TLC,
    TTC,
    RedLights,
    SceneBatch,
    aggregate,
    apply_human_filter,
    history_comfort,
    score_proposals,
)
from cmmi_bench.metrics.protocols import NavsimVersion

V1, V2 = NavsimVersion.V1, NavsimVersion.V2
T = np.arange(41) * 0.1


def states(x, y=0.0, heading=0.0, speed=0.0, ax=0.0, ay=0.0) -> np.ndarray:
    """(41, 11) states from per-step (or constant) values."""
    out = np.zeros((41, 11))
    for column, value in ((0, x), (1, y), (2, heading), (3, speed), (5, ax), (6, ay)):
        out[:, column] = value
    return out


def driving(speed: float, y: float = 0.0) -> np.ndarray:
    return states(speed * T, y=y, speed=speed)


def obstacle(x, y=0.0, heading=0.0, vx=0.0, vy=0.0, length=4.5, width=2.0, agent=True) -> dict:
    return dict(x=x, y=y, heading=heading, vx=vx, vy=vy, length=length, width=width, agent=agent)


def scene(objects=(), frames=51, extra_polygons=(), red_lights=None) -> SceneBatch:
    n = len(objects)
    boxes = np.zeros((1, frames, n, 5))
    t = np.arange(frames) * 0.1
    for i, o in enumerate(objects):
        boxes[0, :, i] = np.column_stack(
            [
                o["x"] + o["vx"] * t,
                o["y"] + o["vy"] * t,
                np.full(frames, o["heading"]),
                np.full(frames, o["length"]),
                np.full(frames, o["width"]),
            ]
        )
    observation = Observation(
        boxes,
        np.ones((1, frames, n), bool),
        np.array([[o["agent"] for o in objects]], bool).reshape(1, n),
        np.array([[o["heading"] for o in objects]], float).reshape(1, n),
        np.array([[np.hypot(o["vx"], o["vy"]) for o in objects]], float).reshape(1, n),
    )
    polygons = [
        shapely.box(-100, -6, 300, 6),
        shapely.box(-100, -2, 300, 2),
        shapely.box(-100, 2, 300, 6),
        shapely.box(-100, -6, 300, -2),
    ]
    layers = [L.roadblock, L.lane, L.lane, L.lane]
    route = [False, True, False, False]
    for polygon, layer in extra_polygons:
        polygons.append(polygon), layers.append(layer), route.append(False)
    drivable = DrivableMap.from_polygons(polygons, layers, [0] * len(polygons), route)
    return SceneBatch(observation, drivable, np.array([shapely.LineString([(-100, 0), (300, 0)])]), red_lights)


def score(proposals, batch, version=V1):
    result = score_proposals(np.stack(proposals)[None], batch, version)
    return {name: values[0] for name, values in result.sub_scores.items()} | {"score": result.score[0]}


# ---------------------------------------------------------------- no at-fault collision


def test_free_road_scores_one():
    r = score([driving(5.0)], scene())
    assert [r[k][0] for k in (NC, DAC, DDC, EP, TTC, COMFORT, "score")] == [1.0] * 7


def test_head_on_collision_is_at_fault():
    # ego front 4.049 + 5t meets the oncoming car's front 40 - 2.25 - 5t at t = 3.37 s: ACTIVE_FRONT
    r = score([driving(5.0)], scene([obstacle(40.0, heading=np.pi, vx=-5.0)]))
    assert r[NC][0] == 0.0 and r["score"][0] == 0.0


def test_into_a_stopped_vehicle_is_at_fault():
    r = score([driving(10.0)], scene([obstacle(30.0)]))  # STOPPED_TRACK, a vehicle: 0
    assert r[NC][0] == 0.0


def test_rear_ended_while_stationary_is_not_at_fault():
    # the car from behind reaches the ego's rear at t = 2.08 s; ego speed 0 -> STOPPED_EGO
    r = score([states(0.0)], scene([obstacle(-20.0, vx=8.0)]))
    assert r[NC][0] == 1.0
    assert r[TTC][0] == 1.0  # a stationary ego is never checked for TTC
    assert r["score"][0] == 1.0  # progress 0 < 5 m -> EP 1


def test_static_object_collision_scores_half():
    # a traffic cone is not an Agent: STOPPED_TRACK, at fault, 0.5 as it is not in AGENT_TYPES
    r = score([driving(10.0)], scene([obstacle(25.0, length=0.5, width=0.5, agent=False)]))
    assert r[NC][0] == 0.5
    assert r[TTC][0] == 0.0  # the cone is ahead
    # EP: masked progress 0.5 * 40 m is the maximum itself -> 1; C = 1
    assert r["score"][0] == pytest.approx(0.5 * (5 * 1 + 5 * 0 + 2 * 1) / 12, abs=1e-15)


def _side_impact(ego_y: float) -> dict:
    # a car crossing at 3 m/s towards +y reaches the ego's right side first at step 20 (t = 2 s),
    # 66 deg to the right of the ego heading (not behind) and clear of the front edge: ACTIVE_LATERAL
    return score([driving(5.0, y=ego_y)], scene([obstacle(11.461, y=ego_y - 9.3, heading=np.pi / 2, vy=3.0)]))


def test_lateral_collision_in_one_lane_is_not_at_fault():
    assert _side_impact(0.0)[NC][0] == 1.0


def test_lateral_collision_across_two_lanes_is_at_fault():
    assert _side_impact(2.0)[NC][0] == 0.0  # corners in the route lane and in the lane y > 2


# ---------------------------------------------------------------- drivable area, direction


def test_leaving_the_drivable_area():
    # driving towards +y at 3 m/s crosses the road edge y = 6 (onto the "sidewalk")
    r = score([states(0.0, y=3.0 * T, heading=np.pi / 2, speed=3.0)], scene())
    assert r[DAC][0] == 0.0 and r["score"][0] == 0.0


@pytest.mark.parametrize(("speed", "expected"), [(1.5, 1.0), (5.0, 0.5), (6.0, 0.0)])
def test_driving_direction_window_is_eleven_steps(speed, expected):
    # in the lane 2 < y < 6, not on the route: every step's displacement 0.1 * speed counts;
    # the window [t-10, t] holds 11 displacements: 1.65 m / 5.5 m / 6.6 m against 2 m and 6 m
    r = score([driving(speed, y=4.0)], scene())
    assert r[DDC][0] == expected
    assert r["score"][0] == 1.0  # DDC has weight 0 in v1.1


# ---------------------------------------------------------------- time to collision


def test_ttc_violation_behind_a_slower_lead_vehicle():
    # lead car at 5 m/s, 22 m ahead of the ego's front (10 m/s): the gap shrinks to 2 m at 4 s (no
    # collision), and the ego box projected 0.9 s ahead meets the lead in frame t + 9 once the
    # gap is <= 0.9 * (10 - 5) = 4.5 m, at t = 3.5 s
    r = score([driving(10.0)], scene([obstacle(4.049 + 22.0 + 2.25, vx=5.0)]))
    assert r[NC][0] == 1.0 and r[TTC][0] == 0.0
    assert r["score"][0] == pytest.approx((5 * 1 + 5 * 0 + 2 * 1) / 12, abs=1e-15)


def test_no_ttc_violation_behind_a_lead_at_the_same_speed():
    # each projection is compared with the lead's box in the future frame: the 5 m gap stays
    r = score([driving(10.0)], scene([obstacle(4.049 + 5.0 + 2.25, vx=10.0)]))
    assert r[TTC][0] == 1.0


def test_ttc_horizon_v2_stops_at_step_31():
    # a parked car with its rear at x = 50: the projected box first reaches it at t = 3.7 s
    parked = obstacle(50.0 + 2.25)
    assert score([driving(10.0)], scene([parked]), V1)[TTC][0] == 0.0
    assert score([driving(10.0)], scene([parked], frames=41), V2)[TTC][0] == 1.0


# ---------------------------------------------------------------- comfort


@pytest.mark.parametrize(
    ("ax", "ay", "yaw_rate", "expected"),
    [
        (-4.0, 0.0, 0.0, 1.0),
        (-5.0, 0.0, 0.0, 0.0),  # lon acc below -4.05
        (2.39, 0.0, 0.0, 1.0),
        (2.40, 0.0, 0.0, 0.0),  # the bound is strict
        (0.0, 5.0, 0.0, 0.0),  # |lat acc| >= 4.89
        (0.0, 0.0, 0.9, 1.0),
        (0.0, 0.0, 1.0, 0.0),  # |yaw rate| >= 0.95
    ],
)
def test_comfort_thresholds(ax, ay, yaw_rate, expected):
    # constant signals: savgol keeps them (a polynomial of degree <= 2), the jerks are 0
    s = states(np.maximum(20.0 * T + 0.5 * ax * T**2, 0.0), heading=yaw_rate * T, speed=20.0, ax=ax, ay=ay)
    assert score([s], scene())[COMFORT][0] == expected


def test_harsh_brake_is_uncomfortable():
    v = np.clip(20.0 - 8.0 * T, 0.0, None)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    ax = np.where(v > 0, -8.0, 0.0)
    r = score([states(x, speed=v, ax=ax)], scene())
    assert r[COMFORT][0] == 0.0
    assert r["score"][0] == pytest.approx((5 + 5 + 0) / 12, abs=1e-15)


# ---------------------------------------------------------------- ego progress


def test_progress_is_normalised_by_the_best_proposal():
    r = score([driving(5.0), driving(2.5)], scene())  # 20 m and 10 m
    assert r[EP].tolist() == pytest.approx([1.0, 0.5], abs=1e-12)


def test_standing_still_while_the_reference_drives():
    r = score([driving(5.0), states(0.0)], scene())
    assert r[EP][1] == 0.0


def test_progress_below_five_metres_counts_as_full():
    r = score([driving(1.0), driving(0.5)], scene())  # 4 m and 2 m: max <= 5 m
    assert r[EP].tolist() == [1.0, 1.0]


def test_progress_of_a_failing_proposal():
    # off-road (DAC 0) and only 4 m: v1.1 gives EP 0 where the multiplier is 0, v2 gives 1
    offroad = driving(1.0, y=5.5)
    assert score([offroad], scene(), V1)[EP][0] == 0.0
    assert score([offroad], scene(frames=41), V2)[EP][0] == 1.0


def test_progress_masking_v1_and_unmasked_numerator_v2():
    # the reference (20 m) hits a parked car at x = 22 (NC 0), the agent stops short at 10 m
    parked = obstacle(20.0 + 2.25)
    v1 = score([driving(5.0), driving(2.5)], scene([parked]), V1)
    assert v1[NC].tolist() == [0.0, 1.0]
    assert v1[EP].tolist() == [0.0, 1.0]  # max masked progress = the agent's 10 m
    v2 = score([driving(5.0), driving(2.5)], scene([parked], frames=41), V2)
    assert v2[EP].tolist() == [1.0, 1.0]  # clip(20 / 10) for the reference


# ---------------------------------------------------------------- v2 metrics


def test_red_light_violation():
    red = RedLights(np.array([shapely.box(20, -2, 25, 2)]), np.array([0]), np.ones((1, 41), bool))
    r = score([driving(10.0)], scene(frames=41, red_lights=red), V2)
    assert r[TLC][0] == 0.0 and r["score"][0] == 0.0


def test_red_light_after_the_ego_has_passed():
    # the ego's rear leaves x = 25 at t = 2.6 s; the light turns red at 3.0 s
    status = np.zeros((1, 41), bool)
    status[0, 30:] = True
    red = RedLights(np.array([shapely.box(20, -2, 25, 2)]), np.array([0]), status)
    assert score([driving(10.0)], scene(frames=41, red_lights=red), V2)[TLC][0] == 1.0


@pytest.mark.parametrize(("y", "expected"), [(0.4, 1.0), (1.0, 0.0)])
def test_lane_keeping_deviation(y, expected):
    assert score([driving(10.0, y=y)], scene(frames=41), V2)[LK][0] == expected


@pytest.mark.parametrize(("x_min", "expected"), [(3.4, 0.0), (2.4, 1.0)])
def test_lane_keeping_intersection_steps_do_not_reset_the_count(x_min, expected):
    # 2 m/s at y = 1: centre x = 1.461 + 0.2 k. Intersection up to x = 7.3 covers steps 10..29
    # (x_min 3.4) -> 10 + 11 counted steps = 21 >= 20; or steps 5..29 (x_min 2.4) -> 5 + 11 = 16
    intersection = (shapely.box(x_min, -6, 7.3, 6), L.intersection)
    r = score([driving(2.0, y=1.0)], scene(frames=41, extra_polygons=[intersection]), V2)
    assert r[LK][0] == expected


def test_v2_drops_agents_overlapping_the_ego_at_start():
    parked_on_ego = obstacle(1.0)  # overlaps the ego box at t = 0
    assert score([driving(5.0)], scene([parked_on_ego]), V1)[NC][0] == 0.0
    assert score([driving(5.0)], scene([parked_on_ego], frames=41), V2)[NC][0] == 1.0


def test_v2_scores_without_history_and_previous_frame():
    r = score([driving(5.0)], scene(frames=41), V2)
    assert r[HC][0] == 1.0 and np.isnan(r[EC][0])
    assert r["score"][0] == 1.0  # 14 / 14


def test_v2_history_comfort_uses_the_history():
    history = np.zeros((1, 14, 11))
    history[0, :, 5] = -6.0  # the logged ego braked hard before t0
    batch = scene(frames=41)
    batch = SceneBatch(batch.observation, batch.drivable, batch.centerlines, history=history)
    assert score([driving(5.0)], batch, V2)[HC][0] == 0.0


# ---------------------------------------------------------------- aggregates


def test_v1_aggregate_formula():
    subs = {
        NC: np.array([0.5]),
        DAC: np.array([1.0]),
        DDC: np.array([0.0]),
        EP: np.array([0.8]),
        TTC: np.array([1.0]),
        COMFORT: np.array([0.0]),
    }
    assert aggregate(subs, V1)[0] == pytest.approx(0.5 * (5 * 0.8 + 5 * 1 + 2 * 0) / 12, abs=1e-15)


def test_v2_aggregate_formula_and_extended_comfort_weight_drop():
    subs = {NC: 1.0, DAC: 1.0, DDC: 0.5, TLC: 1.0, EP: 0.6, TTC: 1.0, LK: 0.0, HC: 1.0}
    subs = {k: np.array([v, v]) for k, v in subs.items()} | {EC: np.array([np.nan, 1.0])}
    got = aggregate(subs, V2)
    assert got[0] == pytest.approx(0.5 * (5 * 0.6 + 5 + 2 * 0 + 2 * 1) / 14, abs=1e-15)
    assert got[1] == pytest.approx(0.5 * (5 * 0.6 + 5 + 2 * 0 + 2 * 1 + 2 * 1) / 16, abs=1e-15)


def test_human_filter_sets_ones_where_the_human_scores_zero():
    agent = {name: np.array([0.0, 0.5]) for name in (NC, DAC, DDC, TLC, EP, TTC, LK, HC)} | {EC: np.array([0.0, 0.0])}
    human = {name: np.array([0.0, 0.5]) for name in (NC, DAC, DDC, TLC, EP, TTC, LK, HC)} | {EC: np.array([0.0, 0.0])}
    out = apply_human_filter(agent, human)
    assert out[NC].tolist() == [1.0, 0.5]  # 0.5 is not filtered
    assert out[EC].tolist() == [0.0, 0.0]  # EC is not filtered


def test_first_contact_decides_each_object():
    # a cone touches the stationary ego's front (STOPPED_EGO, not at fault: ignored from then
    # on); when the ego later drives through it, the cone is no longer considered
    x = np.where(T < 1.0, 0.0, 3.0 * (T - 1.0))
    s = states(x, speed=np.where(T < 1.0, 0.0, 3.0))
    cone = obstacle(4.2, length=0.5, width=0.5, agent=False)  # spans x 3.95 .. 4.45, the front is at 4.049
    assert score([s], scene([cone]))[NC][0] == 1.0
    # the same cone met first while moving is at fault
    assert score([driving(3.0)], scene([obstacle(8.0, length=0.5, width=0.5, agent=False)]))[NC][0] == 0.5


def test_history_comfort_with_histories_of_different_lengths():
    sim = np.stack([driving(5.0), driving(5.0)])[:, None]  # (2 scenes, 1 proposal, 41, 11)
    history = np.zeros((2, 15, 11))
    history[0, 0] = np.nan  # scene 0 has 14 history states, scene 1 has 15
    history[1, :, 5] = -6.0  # scene 1's logged ego braked hard
    assert history_comfort(sim, history).tolist() == [[1.0], [0.0]]


def test_contacts_are_every_box_pair_that_meets():
    # egos drifting a few metres among objects scattered over 60 m, 3 scenes: every
    # (scene, proposal, object, test) combination checked with the exact rectangle test
    from cmmi_bench.metrics.navsim.geometry import rectangles_intersect
    from cmmi_bench.metrics.navsim.scorer import _contacts

    rng = np.random.default_rng(5)
    b, p, n, frames, orders = 3, 4, 40, 12, 30
    centres = rng.uniform(-30, 30, (b, 1, n, 2)) + rng.normal(0, 0.3, (b, frames, n, 2))
    sizes = np.broadcast_to(rng.uniform(0.5, 6, (b, 1, n, 2)), (b, frames, n, 2))
    boxes = np.concatenate([centres, rng.uniform(-3, 3, (b, frames, n, 1)), sizes], axis=-1)
    boxes[0, :, 0, :2] = np.nan  # an object without a position
    boxes[1, 3, :, 1] = np.nan  # objects without a position in one frame only
    present = rng.uniform(size=(b, frames, n)) < 0.8
    observation = Observation(boxes, present, np.ones((b, n), bool), np.zeros((b, n)), np.zeros((b, n)))
    start, drift = rng.uniform(-25, 25, (b, p, 2)), rng.uniform(-0.2, 0.2, (b, p, 2))
    tests = [(int(rng.integers(0, frames)), order // 2) for order in range(orders)]
    heading = rng.uniform(-3, 3, (orders // 2, b, p))  # per ego state; two tests per state
    ego = [
        np.concatenate([start + order * drift, heading[step, ..., None], np.full((b, p, 2), [5.0, 2.0])], axis=-1)
        for order, (_, step) in enumerate(tests)
    ]
    ego[3][1, 2, :2] = np.nan
    vehicle = dataclasses.replace(PACIFICA, front_length=4.0, rear_length=1.0, width=2.0)  # a 5 m x 2 m box
    centres = np.stack(ego)[..., :2]
    frames_of, steps_of = np.array([f for f, _ in tests]), np.array([s for _, s in tests])
    events = _contacts(centres[..., 0], centres[..., 1], heading, frames_of, steps_of, observation, vehicle)
    found = set(zip(events.scene.tolist(), events.proposal.tolist(), events.obj.tolist(), events.order.tolist()))
    expected = set()
    for order, (frame, _) in enumerate(tests):
        for i in range(b):
            for j in range(p):
                for k in range(n):
                    meets = rectangles_intersect(ego[order][i, j][None], boxes[i, frame, k][None])[0]
                    finite = np.isfinite(ego[order][i, j, :2]).all() and np.isfinite(boxes[i, frame, k, :2]).all()
                    if present[i, frame, k] and meets and finite:  # positions unknown meet nothing
                        expected.add((i, j, k, order))
    assert found == expected and len(expected) > 10
