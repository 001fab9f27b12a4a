"""End-to-end scoring of 8-pose trajectories, properties, and the accumulator."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from cmmi_bench.metrics.navsim import (
    DrivableMap,
    NavsimAccumulator,
    SceneBatch,
    initial_state_array,
    interpolate_keyframes,
    reference_poses,
    score_trajectories,
)
from cmmi_bench.metrics.navsim.scorer import SUB_SCORES
from cmmi_bench.metrics.protocols import NavsimVersion

V1, V2 = NavsimVersion.V1, NavsimVersion.V2


def random_scenes(n: int, agents: int = 8, seed: int = 0):
    """n random scenes along rotated straight roads, with random agents and trajectories."""
    rng = np.random.default_rng(seed)
    origin = np.column_stack([rng.uniform(-500, 500, n), rng.uniform(-500, 500, n), rng.uniform(-np.pi, np.pi, n)])
    speed = rng.uniform(0, 12, n)
    init = initial_state_array(origin, np.column_stack([speed, np.zeros(n)]), rng.normal(0, 0.3, (n, 2)))
    t = np.arange(1, 9) * 0.5
    trajectories = np.zeros((n, 2, 8, 3))
    trajectories[..., 0] = rng.uniform(0, 14, (n, 2, 1)) * t
    trajectories[..., 1] = rng.normal(0, 0.08, (n, 2, 1)) * t**2
    trajectories[..., 2] = np.arctan2(2 * trajectories[..., 1], np.maximum(trajectories[..., 0], 1e-3))
    c, s = np.cos(origin[:, 2]), np.sin(origin[:, 2])

    def to_global(x, y):
        return origin[:, None, 0] + c[:, None] * x - s[:, None] * y, origin[:, None, 1] + s[:, None] * x + c[
            :, None
        ] * y

    lx, ly, v = (
        rng.uniform(8, 90, (n, agents)),
        rng.choice([-3.5, 0.0, 3.5], (n, agents)),
        rng.uniform(-3, 10, (n, agents)),
    )
    boxes = np.zeros((n, 11, agents, 5))
    for k in range(11):
        boxes[:, k, :, 0], boxes[:, k, :, 1] = to_global(lx + v * 0.5 * k, ly)
    boxes[..., 2] = origin[:, None, None, 2]
    boxes[..., 3], boxes[..., 4] = 4.5, 1.9
    velocity = np.stack([v * c[:, None], v * s[:, None]], axis=-1)[:, None].repeat(11, axis=1)
    observation = interpolate_keyframes(
        boxes, velocity, rng.uniform(size=(n, 11, agents)) > 0.2, rng.uniform(size=(n, agents)) > 0.2, 5.0
    )
    polygons, layers, scenes, route = [], [], [], []
    for b in range(n):
        for (x0, y0, x1, y1), layer, on_route in (
            ((-50, -5.25, 120, 5.25), "roadblock", False),
            ((-50, -1.75, 120, 1.75), "lane", True),
            ((-50, 1.75, 120, 5.25), "lane", False),
            ((40, -12, 55, 12), "intersection", False),
        ):
            corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
            gx, gy = to_global(corners[None, :, 0], corners[None, :, 1])
            (
                polygons.append(shapely.Polygon(np.column_stack([gx[b], gy[b]]))),
                layers.append(layer),
                scenes.append(b),
                route.append(on_route),
            )
    gx, gy = to_global(np.array([-50.0, 120.0])[None].repeat(n, 0), np.zeros((n, 2)))
    lines = np.array([shapely.LineString(np.column_stack([gx[b], gy[b]])) for b in range(n)])
    batch = SceneBatch(observation, DrivableMap.from_polygons(polygons, layers, scenes, route), lines)
    return init, trajectories, batch


def _subset(batch: SceneBatch, order: np.ndarray) -> SceneBatch:
    o = batch.observation
    observation = type(o)(
        o.boxes[order], o.present[order], o.is_agent[order], o.first_heading[order], o.first_speed[order]
    )
    rank = np.argsort(order)  # old scene index -> new
    d = batch.drivable
    drivable = DrivableMap(d.polygons, d.layer, rank[d.scene], d.on_route)
    return SceneBatch(observation, drivable, batch.centerlines[order])


def test_logged_expert_on_an_empty_road():
    init = initial_state_array(np.array([[100.0, 50.0, 0.3]]), np.array([[8.0, 0.0]]), np.zeros((1, 2)))
    expert = np.stack([8.0 * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=-1)[None]
    c, s = np.cos(0.3), np.sin(0.3)
    road = shapely.affinity.affine_transform(shapely.box(-50, -5, 150, 5), [c, -s, s, c, 100.0, 50.0])
    line = shapely.affinity.affine_transform(shapely.LineString([(-50, 0), (150, 0)]), [c, -s, s, c, 100.0, 50.0])
    empty = interpolate_keyframes(
        np.zeros((1, 11, 0, 5)), np.zeros((1, 11, 0, 2)), np.zeros((1, 11, 0), bool), np.zeros((1, 0), bool), 5.0
    )
    batch = SceneBatch(
        empty, DrivableMap.from_polygons([road, road], ["roadblock", "lane"], [0, 0], [False, True]), np.array([line])
    )
    reference = reference_poses(init[:, :3], expert[:, None], np.array([1_630_000_000_700_000]))[:, 0]
    out = score_trajectories(init, np.array([1_630_000_000_700_000]), expert, reference, batch, V1)
    assert out.sub_scores["no_at_fault_collisions"][0] == 1.0
    assert out.sub_scores["drivable_area_compliance"][0] == 1.0
    assert out.score[0] == 1.0


@pytest.mark.parametrize("version", [V1, V2])
def test_scores_are_fractions_and_permutation_invariant(version):
    init, trajectories, batch = random_scenes(24)
    if version is V2:
        o = batch.observation
        batch = SceneBatch(
            type(o)(o.boxes[:, :41], o.present[:, :41], o.is_agent, o.first_heading, o.first_speed),
            batch.drivable,
            batch.centerlines,
        )
    t0 = np.full(24, 1_630_000_000_700_000)
    reference = reference_poses(init[:, :3], trajectories[:, :1], t0)[:, 0]
    out = score_trajectories(
        init, t0, trajectories[:, 1], reference, batch, version, human_trajectories=trajectories[:, 0]
    )
    for name in SUB_SCORES[version]:
        values = out.sub_scores[name]
        assert np.all((values >= 0) & (values <= 1) | np.isnan(values)), name
    assert np.all((out.score >= 0) & (out.score <= 1))
    assert len(np.unique(out.score)) > 3  # the random scenes are not all trivial

    order = np.random.default_rng(1).permutation(24)
    shuffled = score_trajectories(
        init[order],
        t0[order],
        trajectories[order, 1],
        reference[order],
        _subset(batch, order),
        version,
        human_trajectories=trajectories[order, 0],
    )
    np.testing.assert_array_equal(shuffled.score, out.score[order])
    for name in SUB_SCORES[version]:
        np.testing.assert_array_equal(shuffled.sub_scores[name], out.sub_scores[name][order])


def test_accumulator_means_are_per_scene():
    init, trajectories, batch = random_scenes(6)
    t0 = np.zeros(6, dtype=np.int64)
    reference = reference_poses(init[:, :3], trajectories[:, :1], t0)[:, 0]
    out = score_trajectories(init, t0, trajectories[:, 1], reference, batch, V1)
    acc = NavsimAccumulator(V1)
    acc.update([f"t{i}" for i in range(6)], out)
    summary = acc.summary()
    assert summary["scenes"] == 6
    assert summary["pdms"] == pytest.approx(100 * out.score.mean())
    assert summary["ep"] == pytest.approx(100 * out.sub_scores["ego_progress"].mean())
    table = acc.per_scene()
    assert table.columns == ["token", *SUB_SCORES[V1], "score"]


def test_v2_human_filter_through_the_pipeline():
    # a 6 m wide road: the logged human and the agent both leave it -> DAC 0 for the human,
    # so the agent's DAC is set to 1 (and the score recomputed from the filtered columns)
    init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
    t = np.arange(1, 9) * 0.5
    offroad = np.stack([5.0 * t, 0.5 * t**2, np.arctan(t)], axis=-1)[None]
    empty = interpolate_keyframes(
        np.zeros((1, 9, 0, 5)), np.zeros((1, 9, 0, 2)), np.zeros((1, 9, 0), bool), np.zeros((1, 0), bool), 4.0
    )
    road = shapely.box(-50, -3, 150, 3)
    batch = SceneBatch(
        empty,
        DrivableMap.from_polygons([road, road], ["roadblock", "lane"], [0, 0], [False, True]),
        np.array([shapely.LineString([(-50, 0), (150, 0)])]),
    )
    reference = reference_poses(init[:, :3], offroad[:, None], np.array([0]))[:, 0]
    plain = score_trajectories(init, np.array([0]), offroad, reference, batch, V2)
    filtered = score_trajectories(init, np.array([0]), offroad, reference, batch, V2, human_trajectories=offroad)
    assert plain.sub_scores["drivable_area_compliance"][0] == 0.0 and plain.score[0] == 0.0
    assert filtered.sub_scores["drivable_area_compliance"][0] == 1.0 and filtered.score[0] > 0.0
