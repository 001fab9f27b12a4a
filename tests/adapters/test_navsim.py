"""NAVSIM / OpenScene adapter on small logs written in the official pickle format.

The logs are built here the way OpenScene's ``create_openscene_metadata.py`` builds them from
a known world (an ego and three agents on the road of ``test_nuplan_map.road_tables``, rotated
into UTM): boxes as the inverse ego rotation of the global offset, headings minus the ego yaw,
velocities rotated into the ego frame. Every expected value comes from that world in closed
form, never from the adapter.
"""

from __future__ import annotations

import json
import math
import pickle
import sys
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.adapters.navsim import (
    NAVTEST,
    NavsimAdapter,
    RoadblockGraph,
    SceneFilter,
    convert_navsim,
    correct_route,
    scene_windows,
)
from cmmi_bench.adapters.nuplan_map import load_nuplan_map, resolve_map
from cmmi_bench.cli.convert import app as convert_app
from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.validate import validate_dataset
from cmmi_bench.metrics.navsim.dataset import evaluate, load_inputs
from cmmi_bench.metrics.protocols import NavsimVersion

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_nuplan_map import LOCATION, THETA, build_test_map, road_tables, to_map  # noqa: E402

LOG = "2021.06.03.12.02.06_veh-35_01100_01227"
FRAMES = 30
T0_US = 1_622_722_000_000_000
EGO_SPEED = 8.0
CHANNELS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")


def ego_local(t: float) -> tuple[float, float]:
    """The ego's rear axle in road coordinates: lane 11's centre at 8 m/s."""
    return 10.0 + EGO_SPEED * t, -1.75


#: agents: name, label, size (l, w, h), z, local position and heading at time t, local velocity, frames present
AGENTS: dict[str, dict[str, Any]] = {
    "trk-veh": {
        "label": "vehicle",
        "size": (4.5, 2.0, 1.6),
        "z": 0.8,
        "pos": lambda t: (30.0 + 9.0 * t, 1.75),
        "yaw": 0.0,
        "vel": (9.0, 0.0),
        "frames": set(range(FRAMES)) - {12},
    },
    "trk-ped": {
        "label": "pedestrian",
        "size": (0.6, 0.6, 1.8),
        "z": 0.9,
        "pos": lambda t: (60.0, 5.0),
        "yaw": math.pi / 2,
        "vel": (0.0, 0.0),
        "frames": set(range(FRAMES)),
    },
    "trk-cone": {
        "label": "traffic_cone",
        "size": (0.4, 0.4, 0.7),
        "z": 0.35,
        "pos": lambda t: (40.0, -5.0),
        "yaw": 0.0,
        "vel": (0.0, 0.0),
        "frames": set(range(11)),
    },
}


def _quat_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _rot(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_frame(i: int, *, roadblocks: list[str] | None = None) -> dict[str, Any]:
    """Frame ``i`` (t = 0.5 i s) as OpenScene writes it."""
    t = 0.5 * i
    token = f"{i:04x}" + "a1b2c3d4e5f6"
    ego_xy = to_map([ego_local(t)])[0]
    ego_t = np.array([ego_xy[0], ego_xy[1], 0.0])
    ego_r = _rot(THETA)
    can_bus = np.zeros(18)
    can_bus[:3], can_bus[3:7] = ego_t, _quat_yaw(THETA)
    locs, dims, rots, vels, names, tracks = [], [], [], [], [], []
    for track, agent in AGENTS.items():
        if i not in agent["frames"]:
            continue
        xy = to_map([agent["pos"](t)])[0]
        locs.append(ego_r.T @ (np.array([xy[0], xy[1], agent["z"]]) - ego_t))  # inv ego rotation of the global offset
        dims.append(agent["size"])
        rots.append((agent["yaw"] + THETA) - THETA)  # global box yaw minus ego yaw
        v_global = _rot(THETA) @ np.array([*agent["vel"], 0.0])
        vels.append(v_global @ np.linalg.inv(ego_r).T)  # lidar2ego rotation is identity here
        names.append(agent["label"])
        tracks.append(track)
    lidar_path = f"{LOG}/MergedPointCloud/{token}.pcd"
    cams = {
        ch: {
            "data_path": f"{LOG}/{ch}/{token}.jpg",
            "sensor2lidar_rotation": _rot(k * math.pi / 4)
            @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]),
            "sensor2lidar_translation": np.array(
                [0.5 * math.cos(k * math.pi / 4), 0.5 * math.sin(k * math.pi / 4), -0.3]
            ),
            "cam_intrinsic": np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]]),
            "distortion": np.array([-0.35, 0.11, 0.0, 0.0, -0.01]),
        }
        for k, ch in enumerate(CHANNELS)
    }
    return {
        "token": token,
        "frame_idx": i,
        "timestamp": T0_US + i * 500_000,
        "log_name": LOG,
        "log_token": "feedc0de" * 2,
        "scene_name": f"log-0001-scene-{i // 20:04d}",
        "scene_token": f"scene{i // 20:011d}",
        "map_location": "las_vegas",
        "roadblock_ids": ["100", "200", "400"] if roadblocks is None else roadblocks,
        "vehicle_name": "veh-35",
        "can_bus": can_bus,
        "lidar_path": lidar_path,
        "lidar2ego_translation": np.array([1.5, 0.0, 1.8]),
        "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
        "ego2global_translation": can_bus[:3],
        "ego2global_rotation": can_bus[3:7],
        "ego_dynamic_state": [EGO_SPEED, 0.0, 0.0, 0.0],
        "traffic_lights": [(21, i < 10), (22, False)],
        "driving_command": np.array([0, 1, 0, 0]),
        "cams": cams,
        "sample_prev": None,
        "sample_next": None,
        "anns": {
            "gt_boxes": np.concatenate([np.array(locs), np.array(dims), np.array(rots)[:, None]], axis=1),
            "gt_names": np.array(names),
            "gt_velocity_3d": np.array(vels),
            "instance_tokens": [f"{token}-{tr}" for tr in tracks],
            "track_tokens": tracks,
        },
    }


def write_log(folder: Path, frames: list[dict[str, Any]], name: str = LOG) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f"{name}.pkl", "wb") as fh:
        pickle.dump(frames, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return folder


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("navsim")
    maps = build_test_map(root / "maps")
    logs = write_log(root / "navsim_logs" / "navtest", [make_frame(i) for i in range(FRAMES)])
    full = root / "full"
    convert_navsim(logs, maps, full, progress=False)
    return {"root": root, "maps": maps, "logs": logs, "full": full}


def _samples(path: Path) -> dict[int, Any]:
    return {s.frame_index: s for s in Dataset(path).iter_samples()}


def test_scene_windows_match_navsim_filter() -> None:
    frames = [make_frame(i) for i in range(FRAMES)]
    # 30 frames, windows of 14: navtest starts every frame (0..16); the default interval is 14 (starts 0, 14; 28 is
    # short)
    assert [w.start for w in scene_windows(frames, NAVTEST)] == list(range(17))
    assert [(w.start, w.stop) for w in scene_windows(frames, SceneFilter())] == [(0, 14), (14, 28)]
    frames[3]["roadblock_ids"] = []  # the current frame of window 0 has no route
    assert [w.start for w in scene_windows(frames, NAVTEST)] == list(range(1, 17))
    assert len(scene_windows(frames, SceneFilter(has_route=False, frame_interval=1))) == 17
    picked = SceneFilter(frame_interval=1, tokens={frames[5]["token"], frames[9]["token"], "unknown"})
    assert [w.start for w in scene_windows(frames, picked)] == [2, 6]


def test_scene_filter_conversion_counts(world: dict[str, Path], tmp_path: Path) -> None:
    frames = [make_frame(i) for i in range(FRAMES)]
    frames[3]["roadblock_ids"] = []
    logs = write_log(tmp_path / "logs" / "navtest", frames)
    convert_navsim(logs, world["maps"], tmp_path / "navtest", scene_filter=NAVTEST, progress=False)
    samples = _samples(tmp_path / "navtest")
    # windows 1..16 cover frames 1..29; their current frames are 4..19
    assert sorted(samples) == list(range(1, 30))
    assert sorted(i for i, s in samples.items() if s.split == "navtest") == list(range(4, 20))
    assert {s.split for i, s in samples.items() if not 4 <= i < 20} == {"navtest-context"}
    assert (
        samples[1].prev_token is None and samples[2].prev_token == frames[1]["token"] and samples[29].next_token is None
    )
    picked = SceneFilter(frame_interval=1, tokens={frames[5]["token"], frames[9]["token"]})
    convert_navsim(logs, world["maps"], tmp_path / "picked", split="mini", scene_filter=picked, progress=False)
    samples = _samples(tmp_path / "picked")
    assert sorted(samples) == list(range(2, 20))  # windows 2..15 and 6..19
    assert sorted(i for i, s in samples.items() if s.split == "mini") == [5, 9]
    other = SceneFilter(log_names={"some-other-log"})
    assert NavsimAdapter(logs, world["maps"], scene_filter=other).scenes() == []


def test_cli_token_list(world: dict[str, Path], tmp_path: Path) -> None:
    runner = CliRunner()
    tokens = tmp_path / "tokens.txt"
    tokens.write_text(f"{make_frame(7)['token']}\n\n{make_frame(12)['token']}\n")
    base = ["navsim", str(world["logs"]), str(tmp_path / "ds"), "--maps", str(world["maps"])]
    result = runner.invoke(
        convert_app, [*base, "--scene-filter", "navtest", "--tokens", str(tokens), "--split", "navtest"]
    )
    assert result.exit_code == 0, result.output
    samples = _samples(tmp_path / "ds")
    assert sorted(samples) == list(range(4, 23)) and sorted(i for i, s in samples.items() if s.split == "navtest") == [
        7,
        12,
    ]
    assert (
        runner.invoke(convert_app, [*base, "--tokens", str(tokens)]).exit_code == 2
    )  # a token list needs a scene filter
    assert runner.invoke(convert_app, [*base, "--scene-filter", "navhard"]).exit_code == 2


def test_ego_state_and_trajectories(world: dict[str, Path]) -> None:
    samples = _samples(world["full"])
    assert sorted(samples) == list(range(FRAMES))
    for i, s in samples.items():
        t = 0.5 * i
        np.testing.assert_allclose(s.ego.pose.translation[:2], to_map([ego_local(t)])[0], atol=1e-6)
        assert s.ego.pose.yaw == pytest.approx(THETA, abs=1e-12)
        np.testing.assert_allclose(s.ego.velocity, [EGO_SPEED, 0.0])
        assert s.ego.yaw_rate == pytest.approx(0.0, abs=1e-9)
        assert s.timestamp_us == T0_US + i * 500_000 and s.command.value == "straight" and s.map_location == LOCATION
        # straight at 8 m/s along the ego's heading: the k-th future pose is (4 k, 0, 0) in the ego frame
        future_valid = np.array([i + k < FRAMES for k in range(1, 9)])
        np.testing.assert_array_equal(s.ego_future.valid, future_valid)
        np.testing.assert_allclose(
            s.ego_future.poses[future_valid],
            np.reshape([[4.0 * k, 0, 0] for k in range(1, 9) if i + k < FRAMES], (-1, 3)),
            atol=1e-6,
        )
        past_valid = np.array([i + k >= 0 for k in range(-4, 0)])
        np.testing.assert_array_equal(s.ego_past.valid, past_valid)
        np.testing.assert_allclose(
            s.ego_past.poses[past_valid],
            np.reshape([[4.0 * k, 0, 0] for k in range(-4, 0) if i + k >= 0], (-1, 3)),
            atol=1e-6,
        )
        assert s.prev_token == (None if i == 0 else samples[i - 1].token)
        assert s.next_token == (None if i == FRAMES - 1 else samples[i + 1].token)


def test_boxes_in_ego_frame(world: dict[str, Path]) -> None:
    samples = _samples(world["full"])
    for i in (0, 5, 11, 20):
        t = 0.5 * i
        boxes = {b.track_id: b for b in samples[i].boxes}
        assert set(boxes) == {tr for tr, a in AGENTS.items() if i in a["frames"]}
        ex, ey = ego_local(t)
        for track, box in boxes.items():
            agent = AGENTS[track]
            ax, ay = agent["pos"](t)
            # the road frame is the ego frame rotated by 0 (the ego drives along the road)
            np.testing.assert_allclose(box.center, [ax - ex, ay - ey, agent["z"]], atol=1e-6)
            np.testing.assert_allclose(box.size, agent["size"])
            assert box.yaw == pytest.approx(agent["yaw"], abs=1e-9)
            np.testing.assert_allclose(box.velocity, agent["vel"], atol=1e-9)
            assert box.source_label == agent["label"]
            assert box.token == f"{samples[i].token}-{track}"
        assert (boxes["trk-veh"].category.value, boxes["trk-ped"].category.value) == ("car", "pedestrian")
        if "trk-cone" in boxes:
            assert boxes["trk-cone"].category.value == "traffic_cone"
        # the vehicle's future, frame i + k, in frame i's ego frame; missing at frame 12 and past the log
        veh = boxes["trk-veh"].future
        for k in range(1, 9):
            present = i + k < FRAMES and (i + k) in AGENTS["trk-veh"]["frames"]
            assert veh.valid[k - 1] == present
            if present:
                fx, fy = AGENTS["trk-veh"]["pos"](t + 0.5 * k)
                np.testing.assert_allclose(veh.poses[k - 1], [fx - ex, fy - ey, 0.0], atol=1e-6)


def test_route_lights_map_and_validation(world: dict[str, Path]) -> None:
    ds = Dataset(world["full"])
    samples = _samples(world["full"])
    # roadblock 100 -> lanes 11, 12; roadblock connector 200 -> lane connectors 21, 22; roadblock 400 -> lanes 31, 32
    assert all(s.route_lane_ids == ("11", "12", "21", "22", "31", "32") for s in samples.values())
    assert {(t.lane_connector_id, t.state.value) for t in samples[0].traffic_lights} == {("21", "red"), ("22", "green")}
    assert {(t.lane_connector_id, t.state.value) for t in samples[15].traffic_lights} == {
        ("21", "green"),
        ("22", "green"),
    }
    assert {s.map_id for s in samples.values()} == {f"{LOCATION}/9.15.1915"}
    layers = ds.scan("map").group_by("layer").len().collect()
    assert dict(zip(layers["layer"], layers["len"])) == {
        "lane": 4,
        "lane_connector": 2,
        "roadblock": 2,
        "drivable_area": 1,
        "intersection": 1,
        "carpark": 1,
        "ped_crossing": 1,
        "walkway": 1,
        "stop_line": 1,
    }
    report = validate_dataset(world["full"])
    assert report.ok, report.to_json()
    assert ds.manifest.counts["sensors"] == 0  # no --sensor-blobs: no sensor references


def test_route_correction(world: dict[str, Path]) -> None:
    graph = RoadblockGraph.from_elements(load_nuplan_map(str(resolve_map(world["maps"], LOCATION)[0]), "m"))
    pose = np.array([*to_map([ego_local(2.0)])[0], THETA])  # on lane 11 of roadblock 100
    assert correct_route(graph, pose, ["100", "200", "400"]) == ["100", "200", "400"]
    # Fix 2: consecutive roadblocks 100 and 400 are not linked; the connector 200 between them is inserted
    assert correct_route(graph, pose, ["100", "400", "100"]) == ["100", "200", "400"]
    # Fix 1: the ego (in 100) is not on the route [400]; a backward search from 400 reaches it via 200
    assert correct_route(graph, pose, ["400"]) == ["100", "200", "400"]
    # heading against the lanes: no candidate within 45 degrees, the closest block (100) is still the start
    assert correct_route(graph, pose + np.array([0.0, 0.0, math.pi]), ["400"]) == ["100", "200", "400"]
    # an ego in 400 already on the route: nothing to fix
    inside = np.array([*to_map([ego_local(20.0)])[0], THETA])
    assert correct_route(graph, inside, ["400"]) == ["400"]


def _sensor_blobs(blobs: Path, frames: list[dict]) -> Path:
    """A sensor_blobs folder holding a (placeholder) file for every LiDAR and camera path of ``frames``."""
    for frame in frames:
        for rel in [frame["lidar_path"], *(cam["data_path"] for cam in frame["cams"].values())]:
            (blobs / rel).parent.mkdir(parents=True, exist_ok=True)
            (blobs / rel).write_bytes(b"\xff\xd8\xff\xd9")
    return blobs


def test_a_missing_sensor_file_is_counted_and_the_frame_kept_unless_required(
    world: dict[str, Path], tmp_path: Path
) -> None:
    frames = [make_frame(i) for i in range(3)]
    logs = write_log(tmp_path / "logs", frames)
    blobs = _sensor_blobs(tmp_path / "sensor_blobs", frames)
    gone = frames[1]["cams"]["CAM_F0"]["data_path"]
    (blobs / gone).unlink()
    manifest = convert_navsim(logs, world["maps"], tmp_path / "ds", sensor_blobs=blobs, progress=False)
    samples = _samples(tmp_path / "ds")
    assert len(samples) == 3 and manifest.counts["absent_sensors"] == 1
    assert {s.channel for s in samples[1].sensors} == {*CHANNELS, "LIDAR_PC"} - {"CAM_F0"}
    assert {s.channel for s in samples[0].sensors} == {*CHANNELS, "LIDAR_PC"}
    assert [(a["channel"], a["keyframes"], a["example"]) for a in manifest.absent_sensors] == [("CAM_F0", 1, gone)]
    required = convert_navsim(
        logs, world["maps"], tmp_path / "req", sensor_blobs=blobs, progress=False, require_sensors=True
    )
    assert required.counts["samples"] == 0 and required.counts["skipped"] == 1 and gone in required.skipped[0]["reason"]


def test_sensor_poses(world: dict[str, Path], tmp_path: Path) -> None:
    frames = [make_frame(i) for i in range(3)]
    lidar_yaw = 0.3
    for f in frames:
        f["lidar2ego_rotation"] = _quat_yaw(lidar_yaw)
    logs = write_log(tmp_path / "logs", frames)
    blobs = _sensor_blobs(tmp_path / "sensor_blobs", frames)
    convert_navsim(logs, world["maps"], tmp_path / "ds", sensor_blobs=blobs, progress=False)
    sample = _samples(tmp_path / "ds")[1]
    sensors = {s.channel: s for s in sample.sensors}
    assert set(sensors) == {*CHANNELS, "LIDAR_PC"}
    assert sensors["LIDAR_PC"].path == frames[1]["lidar_path"] and sensors["LIDAR_PC"].format == "pcd"
    point = np.array([0.3, -0.2, 7.0, 1.0])  # a point in each camera's frame
    for ch in CHANNELS:
        cam, raw = sensors[ch], frames[1]["cams"][ch]
        expected = _rot(lidar_yaw) @ (
            raw["sensor2lidar_rotation"] @ point[:3] + raw["sensor2lidar_translation"]
        ) + np.array([1.5, 0.0, 1.8])
        np.testing.assert_allclose((cam.sensor_to_ego.matrix @ point)[:3], expected, atol=1e-9)
        np.testing.assert_allclose(cam.intrinsics, raw["cam_intrinsic"])
        assert (cam.path, cam.width, cam.height, cam.format) == (raw["data_path"], 1920, 1080, "jpg")
    assert Dataset(tmp_path / "ds").sensor_root == blobs.resolve()


class _NotData:
    """Anything but containers and arrays: load_pickle must refuse to import it."""


def test_bad_logs_are_named(world: dict[str, Path], tmp_path: Path) -> None:
    good = [make_frame(i) for i in range(4)]
    cases = {
        "object": [*good[:2], {"token": "x", "payload": _NotData()}],
        "missing": [{k: v for k, v in good[0].items() if k != "ego_dynamic_state"}],
        "route": [make_frame(0, roadblocks=["100", "999"])],
        "label": [
            dict(good[0], anns=dict(good[0]["anns"], gt_names=np.array(["vehicle", "spaceship", "traffic_cone"])))
        ],
    }
    logs = tmp_path / "logs"
    for name, frames in cases.items():
        write_log(logs, frames, name)
    adapter = NavsimAdapter(logs, world["maps"])
    messages = {}
    for name in cases:
        with pytest.raises(InputError) as err:
            adapter.convert_scene(name)
        messages[name] = str(err.value)
    assert "refused without importing" in messages["object"] and "object.pkl" in messages["object"]
    assert "ego_dynamic_state" in messages["missing"] and good[0]["token"] in messages["missing"]
    assert "roadblock_ids" in messages["route"] and "999" in messages["route"]
    assert "spaceship" in messages["label"]
    manifest = convert_navsim(logs, world["maps"], tmp_path / "ds", progress=False)
    assert manifest.counts["skipped"] == 4 and manifest.counts["samples"] == 0
    with pytest.raises(InputError):
        convert_navsim(logs, world["maps"], tmp_path / "strict", strict=True, progress=False)


def test_expert_scores_on_converted_navtest(world: dict[str, Path], tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "navtest"
    result = runner.invoke(
        convert_app, ["navsim", str(world["logs"]), str(out), "--maps", str(world["maps"]), "--scene-filter", "navtest"]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        eval_app, ["navsim", "--data", str(out), "--pred", "expert", "--version", "v1", "--out", str(tmp_path / "v1")]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "v1" / "metrics.json").read_text())["summary"]
    per_scene = pl.read_parquet(tmp_path / "v1" / "per_sample.parquet")
    print("v1 expert vs PDM-Closed:", summary)
    # the scene filter's current frames are scored, never the context frames around them
    scene_tokens = sorted(s.token for s in Dataset(out).iter_samples() if s.split == "navtest")
    assert summary["scenes"] == len(scene_tokens) and per_scene["token"].to_list() == scene_tokens
    # the expert keeps its lane: on-road, no collision, no TTC or comfort violation (map, boxes and ego share one frame)
    for column in ("no_at_fault_collisions", "drivable_area_compliance", "time_to_collision_within_bound", "comfort"):
        assert per_scene[column].min() == 1.0, column
    # PDM-Closed (IDM towards the 15 m/s limit) drives farther than the 8 m/s expert: EP < 1 once it has had time to
    # speed up
    assert 0.0 < per_scene["ego_progress"].min() < 1.0

    ds = Dataset(out)
    tokens = sorted(s.token for s in ds.iter_samples() if s.split == "navtest")
    expert = {t: ds.sample(t).ego_future.poses for t in tokens}
    # red lights as the scorer reads them: connector 21 is red in frames 0..9, so from frame 3 the 2 Hz hold gives 35
    # red steps
    lights = load_inputs(ds, [make_frame(3)["token"]], NavsimVersion.V2).red_lights
    connector_21 = road_tables()["gen_lane_connectors_scaled_width_polygons"][0]["geometry"]
    row = next(k for k, polygon in enumerate(lights.polygons) if polygon.equals(connector_21))
    np.testing.assert_array_equal(lights.red[row], np.arange(41) < 35)
    # v2 inputs (history from prev_token, lights) score, against the expert itself as reference
    v2 = evaluate(ds, None, expert, NavsimVersion.V2).per_scene()
    assert v2.height == 17
    for column in (
        "traffic_light_compliance",
        "history_comfort",
        "lane_keeping",
        "driving_direction_compliance",
        "drivable_area_compliance",
    ):
        assert v2[column].min() == 1.0, column
    # negative control: the same trajectories 8 m to the left leave the road (walkway beyond y = 3.5)
    shifted = {t: poses + np.array([0.0, 8.0, 0.0]) for t, poses in expert.items()}
    rows = evaluate(ds, shifted, expert, NavsimVersion.V1).per_scene()
    assert rows.height == len(tokens) == 17 and rows["drivable_area_compliance"].max() == 0.0
