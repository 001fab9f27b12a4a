"""Scorer inputs from a converted dataset, and `cmmi-bench eval navsim` on it."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
import shapely
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_from_yaw
from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
from cmmi_bench.core.schema import Box3D, EgoState, MapElement, Pose, Sample, TrafficLight, Trajectory
from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.metrics.navsim import reference_poses, score_trajectories
from cmmi_bench.metrics.navsim.dataset import load_inputs
from cmmi_bench.metrics.protocols import NavsimVersion

SPEED = 5.0


def _road(map_id: str = "m") -> list[MapElement]:
    lanes = []
    for i, (x0, x1) in enumerate([(-100, 0), (0, 100), (100, 200)]):
        lanes.append(
            MapElement(
                map_id,
                f"lane-{i}",
                "lane",
                shapely.box(x0, -2, x1, 2),
                centerline=shapely.LineString([(x0, 0), (x1, 0)]),
                successors=(f"lane-{i + 1}",) if i < 2 else (),
                parent_id="rb",
            )
        )
    lanes.append(
        MapElement(
            map_id, "left", "lane", shapely.box(-100, 2, 200, 6), centerline=shapely.LineString([(-100, 4), (200, 4)])
        )
    )
    connector = MapElement(
        map_id, "conn", "lane_connector", shapely.box(30, -2, 35, 2), centerline=shapely.LineString([(30, 0), (35, 0)])
    )
    far = MapElement(map_id, "far", "roadblock", shapely.box(900, 0, 950, 10))
    return [MapElement(map_id, "rb", "roadblock", shapely.box(-100, -6, 200, 6)), *lanes, connector, far]


def _scene(n: int = 14, car_at: float | None = None, red: bool = False) -> list[Sample]:
    tokens = [f"s{i}" for i in range(n)]
    samples = []
    for i, token in enumerate(tokens):
        x = SPEED * 0.5 * i
        future = np.stack([SPEED * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=-1)
        boxes = ()
        if car_at is not None:  # a parked car, in the ego frame of each sample
            boxes = (
                Box3D(
                    f"{token}-car", "car-1", "car", "vehicle", [car_at - x, 0.0, 0.8], [4.5, 2.0, 1.6], 0.0, [0.0, 0.0]
                ),
            )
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
                ego=EgoState(Pose([x, 0.0, 0.0], quaternion_from_yaw(0.0)), [SPEED, 0.0], [0.0, 0.0], 0.0),
                prev_token=tokens[i - 1] if i else None,
                next_token=tokens[i + 1] if i + 1 < n else None,
                map_id="m",
                ego_future=Trajectory(future, np.ones(8, bool)),
                route_lane_ids=("lane-0", "lane-1", "lane-2", "conn"),
                boxes=boxes,
                traffic_lights=(TrafficLight("conn", "red" if red else "green"),),
            )
        )
    return samples


def _dataset(tmp_path, **kwargs) -> Dataset:
    with DatasetWriter(tmp_path / "ds", SourceInfo("synthetic", "navsim-test")) as writer:
        writer.write_map("m", _road())
        scene = _scene(**kwargs)
        writer.write_scene("scene", scene)
    return Dataset(tmp_path / "ds")


def test_inputs_from_the_store(tmp_path):
    inputs = load_inputs(_dataset(tmp_path, car_at=60.0), ["s2"], NavsimVersion.V1)
    assert inputs.initial_states[0, :4].tolist() == [5.0, 0.0, 0.0, 5.0]
    obs = inputs.scenes.observation
    assert obs.boxes.shape == (1, 51, 1, 5)  # 0-5 s from the next 10 samples
    np.testing.assert_allclose(obs.boxes[0, :, 0, 0], 60.0, atol=1e-9)  # parked, global frame
    assert obs.present[0].all() and obs.is_agent[0, 0]
    assert inputs.scenes.drivable.scene.tolist() == [0] * 6  # the far roadblock is beyond 100 m
    assert inputs.scenes.drivable.on_route.sum() == 4
    # from the route lane under the ego (x = 5: lane-1) along its successors
    assert shapely.get_coordinates(inputs.scenes.centerlines[0]).tolist() == [[0, 0], [100, 0], [200, 0]]


def test_expert_scores_on_the_store(tmp_path):
    inputs = load_inputs(_dataset(tmp_path, car_at=60.0), ["s0", "s2"], NavsimVersion.V1)
    reference = reference_poses(inputs.initial_states[:, :3], inputs.expert[:, None], inputs.timestamp_us)[:, 0]
    out = score_trajectories(
        inputs.initial_states, inputs.timestamp_us, inputs.expert, reference, inputs.scenes, NavsimVersion.V1
    )
    # s0: the car's rear (57.75 m) stays ahead of the front at 4 s (24.05 m): all 1
    assert out.score[0] == 1.0
    # s2 starts at x = 5: the front reaches 29.05 m, no collision; TTC stays clear (gap > 9 m * ...)
    assert out.sub_scores["no_at_fault_collisions"].tolist() == [1.0, 1.0]
    assert out.sub_scores["drivable_area_compliance"].tolist() == [1.0, 1.0]


def test_unknown_tokens_and_missing_history_are_refused(tmp_path):
    ds = _dataset(tmp_path)
    with pytest.raises(InputError, match="nope"):
        load_inputs(ds, ["nope"], NavsimVersion.V1)
    with pytest.raises(InputError, match="history"):
        load_inputs(ds, ["s2"], NavsimVersion.V2)  # only 1 s of history before s2


def test_v2_inputs_history_and_red_lights(tmp_path):
    inputs = load_inputs(_dataset(tmp_path, red=True), ["s4"], NavsimVersion.V2)
    history = inputs.scenes.history[0]
    # samples 0.5 s apart: arange(t0 - 1.5 s, t0, 0.1 s)[:-1] -> 14 states, -1.5 ... -0.2 s
    assert history.shape == (14, 11)
    np.testing.assert_allclose(history[:, 0], 10.0 - SPEED * (1.5 - 0.1 * np.arange(14)), atol=1e-6)
    np.testing.assert_allclose(history[:, 3], SPEED)
    red = inputs.scenes.red_lights
    assert red.scene.tolist() == [0] and red.red.shape == (1, 41) and red.red.all()
    assert inputs.scenes.observation.boxes.shape[1] == 41
    assert inputs.previous_tokens == ("s3",)
    reference = reference_poses(inputs.initial_states[:, :3], inputs.expert[:, None], inputs.timestamp_us)[:, 0]
    out = score_trajectories(
        inputs.initial_states, inputs.timestamp_us, inputs.expert, reference, inputs.scenes, NavsimVersion.V2
    )
    # the ego's front reaches the red connector at x = 30 after 3.2 s; the human does too, but the
    # human filter is not applied here
    assert out.sub_scores["traffic_light_compliance"][0] == 0.0
    assert out.sub_scores["history_comfort"][0] == 1.0


def test_cli_eval_navsim(tmp_path):
    ds = _dataset(tmp_path, car_at=60.0)
    stop = Prediction("s2", np.zeros((8, 3)))  # standing still
    write_run(tmp_path / "run", RunInfo(model="stop"), [stop])
    reference = Prediction("s2", np.stack([SPEED * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=-1))
    write_run(tmp_path / "ref", RunInfo(model="pdm-closed"), [reference])
    runner = CliRunner()
    args = [
        "eval",
        "navsim",
        "--data",
        str(ds.root),
        "--pred",
        str(tmp_path / "run"),
        "--version",
        "v1",
        "--out",
        str(tmp_path / "out"),
    ]
    planned = runner.invoke(app, args)
    # without --reference, EP is normalised by the PDM-Closed planner run on the same data
    assert planned.exit_code == 0, planned.output
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["inputs"]["reference"] == "pdm-closed"
    done = runner.invoke(app, [*args, "--reference", str(tmp_path / "ref")])
    assert done.exit_code == 0, done.output
    report = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert report["protocol"] == "navsim" and report["protocol_version"] == "v1.1"
    rules = report["extra"]["official_rules"]
    assert (
        rules["navsim"].startswith("v1.1")
        and "not NAVSIM's PDM-Closed" in rules["ep_reference"]
        and "ec_pairing" not in rules
    )
    # told to stand still at 5 m/s, the tracked ego brakes over a few metres; the reference drives 20 m
    assert 0.0 < report["summary"]["ep"] < 40.0
    assert report["summary"]["nc"] == 100.0
    table = pl.read_parquet(tmp_path / "out" / "per_sample.parquet")
    assert table["token"].to_list() == ["s2"] and "score" in table.columns
    # the splits of the scored scenes, read from the store here, not those of the whole dataset
    assert report["inputs"]["splits"] == ds.scan("samples").filter(pl.col("token") == "s2").collect()["split"].to_list()
    expert = runner.invoke(app, [*args[:4], "--pred", "expert", *args[6:], "--reference", str(tmp_path / "ref")])
    assert expert.exit_code == 0, expert.output
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["summary"]["pdms"] == 100.0


def test_cli_eval_navsim_v2_with_extended_comfort(tmp_path):
    ds = _dataset(tmp_path)
    straight = np.stack([SPEED * np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], axis=-1)
    write_run(tmp_path / "run", RunInfo(model="cv"), [Prediction(t, straight) for t in ("s3", "s4", "s5")])
    write_run(tmp_path / "ref", RunInfo(model="pdm-closed"), [Prediction(t, straight) for t in ("s3", "s4", "s5")])
    args = [
        "eval",
        "navsim",
        "--data",
        str(ds.root),
        "--pred",
        str(tmp_path / "run"),
        "--reference",
        str(tmp_path / "ref"),
        "--version",
        "v2",
        "--out",
        str(tmp_path / "out"),
    ]
    done = CliRunner().invoke(app, args)
    assert done.exit_code == 0, done.output
    report = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert report["protocol_version"] == "v2" and report["summary"]["epdms"] == 100.0
    rules = report["extra"]["official_rules"]
    assert (
        rules["navsim"].startswith("v2")
        and "LogReplayTrafficAgents" in rules["traffic"]
        and "prev_token" in rules["ec_pairing"]
    )
    table = pl.read_parquet(tmp_path / "out" / "per_sample.parquet")
    # s3's predecessor s2 has no prediction: EC NaN and its weight dropped; s4, s5 compare with s3, s4
    assert table["two_frame_extended_comfort"].to_list()[1:] == [1.0, 1.0]
    assert np.isnan(table["two_frame_extended_comfort"][0])


def test_navtest_tokens_need_three_previous_samples_and_a_full_future(tmp_path, scene_factory):
    import dataclasses

    from cmmi_bench.core.scenes import navtest_tokens
    from cmmi_bench.core.schema import FUTURE_STEPS, Trajectory
    from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo

    scene = scene_factory("scene-n", n=7)
    # frame 5 lacks its last future pose; frames 0-2 lack history
    scene[5] = dataclasses.replace(
        scene[5], ego_future=Trajectory(scene[5].ego_future.poses, np.arange(FUTURE_STEPS) < 7)
    )
    with DatasetWriter(tmp_path, SourceInfo("synthetic", "t")) as w:
        w.write_scene("scene-n", scene)
    assert navtest_tokens(Dataset(tmp_path)) == ["scene-n-t3", "scene-n-t4", "scene-n-t6"]


def test_keyframes_after_the_last_sample_come_from_its_box_futures(tmp_path):
    """The last samples of a dataset have logged futures but no later samples: their objects'
    box futures stand in for the missing keyframes. Left empty, the lead car below would be
    seen in one keyframe only and NAVSIM's single-keyframe rule would freeze it 15 m ahead of
    the ego for 5 s: the logged expert, following it, would score NC 0 and TTC 0."""
    import dataclasses

    gap, k = 15.0, np.arange(1, 9) * 0.5
    samples = []
    for sample in _scene(n=4):
        future = Trajectory(np.stack([gap + SPEED * k, np.zeros(8), np.zeros(8)], axis=-1), np.ones(8, bool))
        car = Box3D(
            f"{sample.token}-lead",
            "lead",
            "car",
            "vehicle",
            [gap, 0.0, 0.8],
            [4.5, 2.0, 1.6],
            0.0,
            [SPEED, 0.0],
            future=future,
        )
        samples.append(dataclasses.replace(sample, boxes=(car,)))
    root = tmp_path / "ds"
    with DatasetWriter(root, SourceInfo("synthetic", "navsim-test")) as writer:
        writer.write_map("m", _road())
        writer.write_scene("scene", samples)

    last = samples[-1]
    observation = load_inputs(Dataset(root), [last.token], NavsimVersion.V1).scenes.observation
    ego_x = last.ego.pose.translation[0]
    frames = np.arange(observation.num_frames)
    np.testing.assert_array_equal(observation.present[0, :, 0], frames <= 40)  # logged for 4 s, not seen after
    np.testing.assert_allclose(observation.boxes[0, :41, 0, 0], ego_x + gap + SPEED * 0.1 * frames[:41], atol=1e-5)

    from cmmi_bench.metrics.navsim.dataset import evaluate

    row = (
        evaluate(Dataset(root), None, {last.token: last.ego_future.poses}, NavsimVersion.V1)
        .per_scene()
        .row(0, named=True)
    )
    assert row["no_at_fault_collisions"] == 1.0 and row["time_to_collision_within_bound"] == 1.0


def test_scores_and_their_order_do_not_depend_on_chunks_or_executor_order():
    """Chunks are formed by map, log and time, finish in any order, and come back in token order."""
    from pathlib import Path

    from cmmi_bench.core.executors import LocalExecutor
    from cmmi_bench.metrics.navsim.dataset import evaluate

    data = Path(__file__).resolve().parents[3] / "data_samples" / "synthetic"
    whole = evaluate(data, None, None, NavsimVersion.V2, progress=False).per_scene()
    tokens = whole["token"].to_list()
    assert tokens == sorted(tokens)
    small = evaluate(
        data, None, None, NavsimVersion.V2, chunk_scenes=7, executor=LocalExecutor(workers=2), progress=False
    ).per_scene()
    assert small.equals(whole)


@pytest.mark.parametrize(
    ("a", "b"),
    [
        ((1.0, 2.0), (1.0, 2.0)),
        ((1e5 + 0.5, 2.0), (1e5, 2.0)),  # within 1e-5 relative
        ((1e5 + 2.0, 2.0), (1e5, 2.0)),
        ((1e-9, 0.0), (0.0, 0.0)),  # within 1e-8 absolute
        ((1e-7, 0.0), (0.0, 0.0)),
        ((np.inf, 0.0), (np.inf, 0.0)),
        ((1e300, 0.0), (-np.inf, 0.0)),
        ((np.nan, 0.0), (np.nan, 0.0)),
        ((3.0, 4.0, 5.0), (3.0, 4.0, 5.0 + 1e-4)),
    ],
)
def test_chained_lanes_join_where_numpy_calls_the_points_close(a, b):
    from cmmi_bench.metrics.navsim.dataset import _allclose

    assert _allclose(np.array(a), np.array(b)) == bool(np.allclose(a, b))
