"""PDM-Closed: IDM closed forms, proposal geometry, argmax, and `eval navsim` without --reference.

Expected values are worked by hand from the official rules (``batch_idm_policy.py``,
``pdm_generator.py``, ``pdm_geometry_utils.parallel_discrete_path``, ``pdm_scorer.py``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.ops
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.geometry import quaternion_from_yaw
from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
from cmmi_bench.core.scenes import navtest_tokens
from cmmi_bench.core.schema import EgoState, MapElement, Pose, Sample, TrafficLight, Trajectory
from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.metrics.navsim import (
    DrivableMap,
    Observation,
    RedLights,
    SceneBatch,
    initial_state_array,
    score_proposals,
    simulate,
)
from cmmi_bench.metrics.navsim.dataset import load_inputs
from cmmi_bench.metrics.navsim.footprint import PACIFICA
from cmmi_bench.metrics.navsim.pdm_closed import (
    IDMParameters,
    PlannerInputs,
    forecast_observation,
    generate_proposals,
    idm_step,
    plan_pdm_closed,
    proposal_paths,
)
from cmmi_bench.metrics.protocols import NavsimVersion

IDM = IDMParameters()
FAR = 1e9


def _run_idm(progress, velocity, lead_progress, lead_velocity, target, steps):
    p, v = np.array(progress, float), np.array(velocity, float)
    trace = [(p, v)]
    for _ in range(steps):
        p, v = idm_step(p, v, np.array(lead_progress), np.array(lead_velocity), np.array(0.0), np.array(target))
        trace.append((p, v))
    return trace


def test_free_road_accelerates_at_the_limit_then_settles_at_the_target():
    trace = _run_idm(0.0, 0.0, FAR, 0.0, 10.0, 3000)
    # while (v / 10)^10 is negligible the acceleration is accel_max: v_k = 0.15 k, p_k = 0.015 k (k - 1) / 2
    p20, v20 = trace[20]
    assert abs(v20 - 3.0) < 1e-4 and abs(p20 - 0.015 * 190) < 1e-4
    speeds = np.array([v for _, v in trace])
    assert np.all(np.diff(speeds) <= IDM.accel_max * 0.1 + 1e-12)
    # equilibrium: 1 - (v / v0)^10 = 0 -> v = v0, approached from below
    assert abs(speeds[-1] - 10.0) < 1e-3 and speeds.max() <= 10.0 + 1e-9


def test_stopped_leader_stop_at_the_minimum_gap():
    trace = _run_idm(0.0, 10.0, 30.0, 0.0, 15.0, 600)
    p, v = trace[-1]
    # at rest the acceleration is 1.5 (1 - (1 / gap)^2): zero only at gap = min gap = 1 m
    assert abs(p - (30.0 - IDM.min_gap_to_lead_agent)) < 0.05 and abs(v) < 0.05
    # braking from 10 m/s never exceeds decel_max
    speeds = np.array([v for _, v in trace])
    assert np.diff(speeds).min() >= -IDM.decel_max * 0.1 - 1e-12


def _straight_scene(n_objects: int = 0, road=(-20.0, -6.0, 150.0, 6.0), yaw: float = 0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    x0, y0, x1, y1 = road
    polygon = shapely.affinity.affine_transform(shapely.box(x0, y0, x1, y1), [c, -s, s, c, 0.0, 0.0])
    line = shapely.affinity.affine_transform(shapely.LineString([(-20.0, 0.0), (150.0, 0.0)]), [c, -s, s, c, 0.0, 0.0])
    observation = Observation(
        np.zeros((1, 51, n_objects, 5)),
        np.zeros((1, 51, n_objects), bool),
        np.zeros((1, n_objects), bool),
        np.zeros((1, n_objects)),
        np.zeros((1, n_objects)),
    )
    return SceneBatch(
        observation,
        DrivableMap.from_polygons([polygon, polygon], ["roadblock", "lane"], [0, 0], [False, True]),
        np.array([line]),
    )


def test_lateral_offsets_are_one_metre_off_the_centreline():
    yaw = np.deg2rad(30.0)
    scenes = _straight_scene(yaw=yaw)
    paths = proposal_paths(scenes.centerlines, (0.0, -1.0, 1.0))
    base = paths.vertices[0, 0, :2, :2]
    # -1 m: to the right of the heading, (sin, -cos); +1 m: to the left, (-sin, cos)
    np.testing.assert_allclose(paths.vertices[0, 1, :2, :2], base + [np.sin(yaw), -np.cos(yaw)], atol=1e-12)
    np.testing.assert_allclose(paths.vertices[0, 2, :2, :2], base + [-np.sin(yaw), np.cos(yaw)], atol=1e-12)
    np.testing.assert_allclose(paths.vertices[0, :, :2, 2], yaw, atol=1e-12)
    # every proposal pose lies on its path: 1 m from the centreline, on its side
    init = initial_state_array(np.array([[0.0, 0.0, yaw]]), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
    inputs = PlannerInputs(init, scenes, np.zeros((1, 0, 2)), np.array([np.nan]))
    proposals = generate_proposals(inputs, forecast_observation(inputs))[0]
    lateral = -proposals[..., 0] * np.sin(yaw) + proposals[..., 1] * np.cos(yaw)
    np.testing.assert_allclose(lateral[:5], 0.0, atol=1e-9)
    np.testing.assert_allclose(lateral[5:10], -1.0, atol=1e-9)
    np.testing.assert_allclose(lateral[10:], 1.0, atol=1e-9)


def test_corridor_pieces_are_shapely_substrings():
    """The corridors' centre lines, built at once, are ``shapely.ops.substring``'s: pieces between
    vertices, ends on a vertex (within rounding), empty and past-the-end ranges (points)."""
    from cmmi_bench.metrics.navsim.pdm_closed import _substrings

    rng = np.random.default_rng(3)
    bends = np.cumsum(rng.normal(0.0, 0.3, (6, 12)), axis=1)
    steps = rng.uniform(0.5, 8.0, (6, 12))
    xy = np.cumsum(np.stack([steps * np.cos(bends), steps * np.sin(bends)], axis=-1), axis=1) + [4.0e5, 3.0e6]
    lines = np.array([shapely.LineString(c[: 6 + row]) for row, c in enumerate(xy)])
    paths = proposal_paths(lines, (0.0, -1.0, 1.0))
    length = paths.length
    vertex = paths.progress[:, :, 3]  # a vertex's own distance: substring's sum, within rounding
    lo = np.stack([0.3 * length[:, 0], vertex[:, 1], length[:, 2]], axis=1)
    hi = np.stack([0.8 * length[:, 0], length[:, 1], length[:, 2]], axis=1)
    lo[0, 0] = hi[0, 0]  # an empty range
    hi[1, 2] = lo[1, 2] = 0.0
    got = _substrings(paths, lo, hi)
    want = [[shapely.ops.substring(paths.lines[b, k], lo[b, k], hi[b, k]) for k in range(3)] for b in range(6)]
    assert shapely.to_wkb(got).tolist() == shapely.to_wkb(np.array(want, dtype=object)).tolist()


@pytest.mark.parametrize("v", [1, 2, 7, 8, 9, 124])
def test_count_at_most_counts_what_a_comparison_with_every_entry_counts(v):
    from cmmi_bench.metrics.navsim.pdm_closed import _count_at_most

    rng = np.random.default_rng(v)
    rows = np.sort(rng.integers(0, 6, (4, 3, v)).astype(float), axis=-1)  # ties, and rows of equal entries
    values = np.concatenate([rng.integers(-1, 7, (4, 3, 5)).astype(float), rng.uniform(-1, 7, (4, 3, 5))], axis=-1)
    values[0, 0, 0] = np.nan
    want = (rows[..., None, :] <= values[..., None]).sum(axis=-1)
    assert _count_at_most(rows, values).tolist() == want.tolist()


def test_first_step_brakes_against_the_zero_leader_row():
    # pdm_generator: at t = 1 the leader row is the all-zero t0 row (updates on even steps),
    # so the gap clamps to 1 m and the acceleration to -decel_max; at t = 2 the road is free
    init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
    inputs = PlannerInputs(init, _straight_scene(), np.zeros((1, 0, 2)), np.array([np.nan]))
    x = generate_proposals(inputs, forecast_observation(inputs))[0, 4, :4, 0]  # centreline, target 15 m/s
    v1 = 5.0 - 0.3
    gap = 170.0 - 20.5 - PACIFICA.length / 2  # path end minus ego progress minus ego length / 2
    desired = 1.0 + v1 * 1.5 + v1 * v1 / (2 * np.sqrt(4.5))
    v2 = v1 + 0.1 * 1.5 * (1 - (v1 / 15.0) ** 10 - (desired / gap) ** 2)
    np.testing.assert_allclose(np.diff(x), [0.5, 0.1 * v1, 0.1 * v2], atol=1e-9)


def _red_light_inputs(red: bool) -> PlannerInputs:
    init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
    connector = shapely.box(30.0, -2.0, 35.0, 2.0)
    lights = RedLights(np.array([connector], dtype=object), np.array([0]), np.full((1, 41), red))
    return PlannerInputs(init, _straight_scene(), np.zeros((1, 0, 2)), np.array([np.nan]), lights)


def test_a_red_light_stops_every_proposal_before_the_stop_line():
    inputs = _red_light_inputs(True)
    proposals = generate_proposals(inputs, forecast_observation(inputs))[0]
    front = proposals[..., 0] + PACIFICA.front_length * np.cos(proposals[..., 2])
    assert front.max() < 30.0
    # green: the same proposals at 15 m/s cross it (front at 4 s > 4 m + 4 s * 4.7 m/s)
    free = generate_proposals(_red_light_inputs(False), forecast_observation(_red_light_inputs(False)))[0]
    assert free[4, -1, 0] + PACIFICA.front_length > 30.0


def test_argmax_picks_the_only_proposals_on_the_road():
    # ego at y = 1 on a road y in [-0.2, 2.2]: the centreline (y = 0) and right (y = -1) paths put the
    # box (half width 1.15 m) off the road (DAC = 0, score 0); on the left path the fastest policy has
    # the most progress, so EP, and the score, are highest for proposal 2 * 5 + 4 = 14
    init = initial_state_array(np.array([[0.0, 1.0, 0.0]]), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
    inputs = PlannerInputs(
        init, _straight_scene(road=(-20.0, -0.2, 150.0, 2.2)), np.zeros((1, 0, 2)), np.array([np.nan])
    )
    plan = plan_pdm_closed(inputs, NavsimVersion.V1)
    scenes = SceneBatch(forecast_observation(inputs), inputs.scenes.drivable, inputs.scenes.centerlines)
    every = score_proposals(simulate(init, plan.proposals), scenes, NavsimVersion.V1).score  # all 15 to the end
    assert np.all(every[0, :10] == 0.0) and np.all(every[0, 10:] > 0.0)
    assert int(plan.best[0]) == 14 and every[0, 14] == every[0].max()
    # the planner scored only the proposals that could be the best: here the best alone
    assert plan.scores.shape == (1, 15) and plan.scores[0, 14] == every[0, 14] and np.isnan(plan.scores[0, :14]).all()
    np.testing.assert_array_equal(plan.poses[0], plan.proposals[0, 14])


def _dataset(root):
    elements = [MapElement("m", "rb", "roadblock", shapely.box(-100, -6, 200, 6))]
    for i, (x0, x1) in enumerate([(-100, 0), (0, 100), (100, 200)]):
        elements.append(
            MapElement(
                "m",
                f"lane-{i}",
                "lane",
                shapely.box(x0, -2, x1, 2),
                centerline=shapely.LineString([(x0, 0), (x1, 0)]),
                successors=(f"lane-{i + 1}",) if i < 2 else (),
                parent_id="rb",
            )
        )
    tokens = [f"s{i}" for i in range(14)]
    samples = []
    for i, token in enumerate(tokens):
        future = np.stack([5.0 * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=-1)
        samples.append(
            Sample(
                token=token,
                dataset="synthetic",
                split="test",
                scene_token="scene",
                log_name="log",
                map_location="town",
                timestamp_us=1_630_000_000_700_000 + 500_000 * i,
                frame_index=i,
                ego=EgoState(Pose([2.5 * i, 0.0, 0.0], quaternion_from_yaw(0.0)), [5.0, 0.0], [0.0, 0.0], 0.0),
                prev_token=tokens[i - 1] if i else None,
                next_token=tokens[i + 1] if i + 1 < len(tokens) else None,
                map_id="m",
                ego_future=Trajectory(future, np.ones(8, bool)),
                route_lane_ids=("lane-0", "lane-1", "lane-2"),
                traffic_lights=(TrafficLight("lane-1", "green"),),
            )
        )
    with DatasetWriter(root, SourceInfo("synthetic", "pdm-closed-test")) as writer:
        writer.write_map("m", elements)
        writer.write_scene("scene", samples)
    return root


def test_cli_eval_navsim_plans_pdm_closed_without_reference(tmp_path):
    root = _dataset(tmp_path / "ds")
    stop = np.zeros((8, 3))
    write_run(tmp_path / "run", RunInfo(model="stop"), [Prediction("s4", stop), Prediction("s6", stop)])
    args = [
        "eval",
        "navsim",
        "--data",
        str(root),
        "--pred",
        str(tmp_path / "run"),
        "--version",
        "v1",
        "--out",
        str(tmp_path / "out"),
    ]
    done = CliRunner().invoke(app, args)
    assert done.exit_code == 0, done.output
    report = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert report["inputs"]["reference"] == "pdm-closed"
    # told to stand still at 5 m/s, the ego brakes over a few metres; PDM-Closed drives on (> 5 m)
    assert np.isfinite(report["summary"]["ep"]) and 0.0 < report["summary"]["ep"] < 50.0
    # v2 plans with the v2 scorer (red lights at t0, history); the expert without a reference
    # scores the navtest scenes: a full logged future and 3 previous samples (14 - the first 3)
    v2 = CliRunner().invoke(app, [*args[:6], "--version", "v2", "--out", str(tmp_path / "v2")])
    assert v2.exit_code == 0, v2.output
    assert np.isfinite(json.loads((tmp_path / "v2" / "metrics.json").read_text())["summary"]["epdms"])
    expert = CliRunner().invoke(app, [*args[:4], "--pred", "expert", *args[6:]])
    assert expert.exit_code == 0, expert.output
    summary = json.loads((tmp_path / "out" / "metrics.json").read_text())["summary"]
    assert summary["scenes"] == 11 and np.isfinite(summary["pdms"])


@pytest.mark.parametrize("version", [NavsimVersion.V1, NavsimVersion.V2])
def test_scoring_contenders_only_picks_the_best_of_all(version):
    # the embedded synthetic dataset's NAVSIM scenes: PDM-Closed's 15 proposals scored to the end
    # and scored as the planner does, contenders only
    dataset = Dataset(Path(__file__).resolve().parents[3] / "data_samples" / "synthetic")
    tokens = navtest_tokens(dataset)
    data = load_inputs(dataset, tokens, version)
    inputs = PlannerInputs(
        data.initial_states, data.scenes, data.object_velocity, data.speed_limit_mps, data.red_lights
    )
    observation = forecast_observation(inputs)
    history = data.scenes.history if version is NavsimVersion.V2 else None
    scenes = SceneBatch(observation, data.scenes.drivable, data.scenes.centerlines, None, history)
    states = simulate(inputs.initial_states, generate_proposals(inputs, observation))
    every = score_proposals(states, scenes, version)
    some = score_proposals(states, scenes, version, contenders_only=True)
    np.testing.assert_array_equal(some.best(), np.argmax(every.score, axis=1))
    np.testing.assert_array_equal(some.score[some.contender], every.score[some.contender])
    assert np.isnan(some.score[~some.contender]).all() and (~some.contender).any()
    best = every.score[np.arange(len(tokens)), some.best()]
    assert (every.score[~some.contender] <= np.repeat(best[:, None], 15, axis=1)[~some.contender]).all()
    for name in every.sub_scores:  # the terms scored for all are those of the full scoring
        np.testing.assert_array_equal(some.sub_scores[name][some.contender], every.sub_scores[name][some.contender])


def test_equal_proposals_leave_the_first_as_the_only_contender():
    init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
    inputs = PlannerInputs(init, _straight_scene(), np.zeros((1, 0, 2)), np.array([np.nan]))
    observation = forecast_observation(inputs)
    one = generate_proposals(inputs, observation)[:, 4:5]
    states = simulate(init, np.repeat(one, 15, axis=1))
    scenes = SceneBatch(observation, inputs.scenes.drivable, inputs.scenes.centerlines)
    some = score_proposals(states, scenes, NavsimVersion.V1, contenders_only=True)
    assert some.contender[0].tolist() == [True] + [False] * 14 and int(some.best()[0]) == 0
