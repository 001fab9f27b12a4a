"""Bench2Drive: a tiny clip written here in the exact on-disk format of Bench2Drive's
``tools/data_collect.py`` (gzip JSON annotations, JPEG images, a LAZ sweep written with laspy),
with every expected value worked out on the CARLA side by hand; and the real leaderboard
result files turned into routes tables, checked against the raw JSON read independently."""

from __future__ import annotations

import doctest
import gzip
import json
from pathlib import Path

import cv2
import laspy
import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.adapters import bench2drive as b2d
from cmmi_bench.adapters.bench2drive import CAMERA_FOLDERS, Bench2DriveAdapter
from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.validate import validate_dataset
from cmmi_bench.sensors.point_cloud import decode_point_cloud

CLIP = "AccidentTwoWays_Town12_Route1444_Weather3"
FRAMES = 12
EGO_SPEED = 5.0  # m/s along CARLA -y (the ego's CARLA yaw is -90 degrees)
WIDTH, HEIGHT, FOV = 160, 90, 70.0
CAMERAS = {"CAM_FRONT": ((0.80, 0.0, 1.60), 0.0), "CAM_BACK": ((-2.0, 0.0, 1.60), 180.0)}


def carla_matrix(location, rotation) -> np.ndarray:
    """CARLA's ``Transform.get_matrix()``: rotation ``[pitch, roll, yaw]`` degrees, left-handed frames."""
    pitch, roll, yaw = np.radians(rotation)
    cy, sy, cr, sr, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    return np.array(
        [
            [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, location[0]],
            [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, location[1]],
            [sp, -cp * sr, cp * cr, location[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def intrinsics() -> np.ndarray:
    f = WIDTH / (2.0 * np.tan(np.radians(FOV) / 2.0))
    return np.array([[f, 0.0, WIDTH / 2.0], [0.0, f, HEIGHT / 2.0], [0.0, 0.0, 1.0]])


def ego_location(frame: int) -> list[float]:
    return [10.0, -EGO_SPEED * frame / 10.0, 0.0]


def actor(kind: str, actor_id: str, type_id: str, center, yaw_deg: float, extent, **extra) -> dict:
    world2actor = np.linalg.inv(carla_matrix(center, [0.0, 0.0, yaw_deg])).tolist()
    key = {"vehicle": "world2vehicle", "walker": "world2ped", "traffic_sign": "world2sign"}.get(kind)
    entry = {
        "class": kind,
        "id": actor_id,
        "type_id": type_id,
        "location": list(center),
        "rotation": [0.0, 0.0, yaw_deg],
        "center": list(center),
        "extent": list(extent),
        "distance": 10.0,
        **extra,
    }
    if key:
        entry[key] = world2actor
    return entry


def frame_annotation(f: int) -> dict:
    ego_rot = [0.0, 0.0, -90.0]
    ego_m = carla_matrix(ego_location(f), ego_rot)
    actors = [
        actor(
            "vehicle",
            "101",
            "vehicle.tesla.model3",
            [20.0 + 0.3 * f, -3.0, 0.8],
            0.0,
            [2.4, 1.0, 0.8],
            base_type="car",
            speed=3.0,
            state="dynamic",
            num_points=50,
        ),
        actor(
            "vehicle",
            "107",
            "vehicle.lincoln.mkz_2020",
            [11.0, -30.0, 0.9],
            -90.0,
            [2.4, 1.0, 0.8],
            base_type="car",
            speed=0.0,
            state="dynamic",
            num_points=12,
        ),
        actor(
            "walker",
            "202",
            "walker.pedestrian.0001",
            [12.0, -4.0 - 0.1 * f, 0.9],
            -90.0,
            [0.3, 0.3, 0.9],
            speed=0.0,
            num_points=7,
        ),
        actor(
            "vehicle",
            "303",
            "/Game/Carla/Static/Car/4Wheeled/ParkedVehicles/Truck/SM_Truck.SM_Truck",
            [5.0, -8.0, 1.0],
            45.0,
            [3.0, 1.2, 1.4],
            speed=0.0,
            state="static",
            num_points=3,
        ),
        actor(
            "traffic_light",
            "404",
            "traffic.traffic_light",
            [15.0, -10.0, 3.0],
            90.0,
            [0.3, 0.3, 1.5],
            state=0,
            affects_ego=True,
        ),
        actor("traffic_sign", "505", "traffic.stop", [8.0, -12.0, 1.0], 180.0, [0.1, 0.4, 1.0], affects_ego=False),
    ]
    if f == 5:
        actors.append(
            actor("walker", "606", "walker.pedestrian.0002", [30.0, -5.0, 0.9], 0.0, [0.3, 0.3, 0.9], speed=0.0)
        )
    sensors = {}
    for name, (location, yaw) in CAMERAS.items():
        cam2ego = carla_matrix(location, [0.0, 0.0, yaw])
        sensors[name] = {
            "location": (ego_m @ [*location, 1.0])[:3].tolist(),
            "rotation": [0.0, 0.0, yaw - 90.0],
            "intrinsic": intrinsics().tolist(),
            "world2cam": np.linalg.inv(ego_m @ cam2ego).tolist(),
            "cam2ego": cam2ego.tolist(),
            "fov": FOV,
            "image_size_x": WIDTH,
            "image_size_y": HEIGHT,
        }
    sensors["LIDAR_TOP"] = {
        "lidar2ego": carla_matrix([-0.39, 0.0, 1.84], [0, 0, 0]).tolist(),
        "world2lidar": np.linalg.inv(ego_m @ carla_matrix([-0.39, 0.0, 1.84], [0, 0, 0])).tolist(),
    }
    ego = {
        "class": "ego_vehicle",
        "id": "1",
        "type_id": "vehicle.lincoln.mkz_2020",
        "base_type": "car",
        "location": ego_location(f),
        "rotation": ego_rot,
        "center": ego_location(f),
        "extent": [2.45, 1.05, 0.75],
        "speed": EGO_SPEED,
        "world2ego": np.linalg.inv(ego_m).tolist(),
    }
    return {
        "x": ego_location(f)[0],
        "y": ego_location(f)[1],
        "theta": 0.0,
        "speed": EGO_SPEED,
        "command_near": 1 if f < 6 else 4,
        "command_far": 4,
        "acceleration": [0.2, 0.1, 9.81],
        "angular_velocity": [0.0, 0.0, 0.05],
        "bounding_boxes": [ego, *actors],
        "sensors": sensors,
    }


LIDAR_POINTS = np.array([[5.0, 2.0, -1.5], [-3.0, -4.0, 0.2], [12.5, 0.25, 1.0]])  # CARLA ego frame (y right)


def write_clip(root: Path) -> Path:
    clip = root / CLIP
    (clip / "anno").mkdir(parents=True)
    for f in range(FRAMES):
        with gzip.open(clip / "anno" / f"{f:05d}.json.gz", "wt", encoding="utf-8") as fh:
            json.dump(frame_annotation(f), fh)
    ok, jpeg = cv2.imencode(".jpg", np.full((HEIGHT, WIDTH, 3), 128, np.uint8))
    assert ok
    (clip / "camera" / "rgb_front").mkdir(parents=True)
    for f in range(FRAMES):
        (clip / "camera" / "rgb_front" / f"{f:05d}.jpg").write_bytes(jpeg.tobytes())
    (clip / "lidar").mkdir()
    for f in (0, 5):  # frame 10 has no sweep
        header = laspy.LasHeader(point_format=0)
        header.offsets = LIDAR_POINTS.min(axis=0)
        header.scales = np.array([0.001, 0.001, 0.001])
        with laspy.open(clip / "lidar" / f"{f:05d}.laz", mode="w", header=header) as writer:
            record = laspy.ScaleAwarePointRecord.zeros(len(LIDAR_POINTS), header=header)
            record.x, record.y, record.z = LIDAR_POINTS.T
            writer.write_points(record)
    return clip


_CLIP_DATASET: list[Dataset] = []


@pytest.fixture
def clip_dataset(tmp_path_factory) -> Dataset:
    """The tiny clip written and converted through the CLI once for the module."""
    if not _CLIP_DATASET:
        root = tmp_path_factory.mktemp("b2d")
        write_clip(root / "src")
        result = CliRunner().invoke(app, ["convert", "bench2drive", str(root / "src"), str(root / "out")])
        assert result.exit_code == 0, result.output
        assert "3 samples" in result.stdout
        _CLIP_DATASET.append(Dataset(root / "out"))
    return _CLIP_DATASET[0]


def _box(sample, track):
    return next(b for b in sample.boxes if b.track_id == track)


# --- clips -----------------------------------------------------------------------------------


def test_clip_converts_and_validates(clip_dataset):
    assert validate_dataset(clip_dataset.root).problems == []
    samples = list(clip_dataset.iter_samples())
    assert [s.timestamp_us for s in samples] == [0, 500_000, 1_000_000]  # stride 5 of 10 Hz frames
    assert {s.map_location for s in samples} == {"Town12"} and samples[0].dataset.value == "bench2drive"
    assert [s.command.value for s in samples] == ["left", "left", "straight"]  # command_near 1, 1, 4


def test_ego_state_is_mirrored_into_the_right_handed_frame(clip_dataset):
    for f, s in zip((0, 5, 10), clip_dataset.iter_samples()):
        # CARLA (10, -0.5 f, 0), yaw -90 deg (clockwise) -> ours (10, +0.5 f, 0), yaw +90 deg
        np.testing.assert_allclose(s.ego.pose.translation, [10.0, EGO_SPEED * f / 10.0, 0.0], atol=1e-12)
        assert s.ego.pose.yaw == pytest.approx(np.pi / 2, abs=1e-12)
        np.testing.assert_allclose(s.ego.velocity, [EGO_SPEED, 0.0])
        np.testing.assert_allclose(s.ego.acceleration, [0.2, -0.1])
        assert s.ego.yaw_rate == pytest.approx(-0.05)
    first = next(clip_dataset.iter_samples())
    # straight ahead 2.5 m per 0.5 s; frames 15+ do not exist
    np.testing.assert_allclose(first.ego_future.poses[:2], [[2.5, 0.0, 0.0], [5.0, 0.0, 0.0]], atol=1e-12)
    assert first.ego_future.valid.tolist() == [True, True] + [False] * 6 and not first.ego_past.valid.any()


def test_boxes_are_in_the_ego_frame_with_carla_worked_values(clip_dataset):
    first, middle, _ = clip_dataset.iter_samples()
    car = _box(first, "101")
    # CARLA centre (20, -3) -> ours (20, 3); ego at (10, 0) facing +y: 3 m ahead, 10 m to the right
    np.testing.assert_allclose(car.center, [3.0, -10.0, 0.8], atol=1e-12)
    np.testing.assert_allclose(car.size, [4.8, 2.0, 1.6])
    assert car.yaw == pytest.approx(-np.pi / 2)  # CARLA yaw 0 (east), ego faces north
    np.testing.assert_allclose(car.velocity, [0.0, -3.0], atol=1e-12)  # 3 m/s east = to the ego's right
    assert (car.category.value, car.source_label, car.num_lidar_points, car.attribute) == (
        "car",
        "vehicle.tesla.model3",
        50,
        "dynamic",
    )
    # its future in frame 0's ego frame: frame 5 (21.5, 3) and frame 10 (23, 3)
    np.testing.assert_allclose(car.future.poses[:2], [[3.0, -11.5, -np.pi / 2], [3.0, -13.0, -np.pi / 2]], atol=1e-12)
    assert car.future.valid.tolist() == [True, True] + [False] * 6
    walker = _box(middle, "202")
    # CARLA reports speed 0 for walkers; its centre moves 0.1 m per frame along CARLA -y = north = ego forward
    np.testing.assert_allclose(walker.velocity, [1.0, 0.0], atol=1e-9)
    assert walker.category.value == "pedestrian"
    assert np.isnan(_box(middle, "606").velocity).all()  # seen in one frame only
    truck = _box(first, "303")
    assert (truck.category.value, truck.attribute) == ("truck", "static")
    assert truck.yaw == pytest.approx(-np.pi / 4 - np.pi / 2)  # CARLA yaw +45 deg -> -45 deg, minus the ego's 90
    light = _box(first, "404")
    assert (light.category.value, light.attribute) == ("sign", "red") and np.allclose(light.velocity, 0.0)
    assert [(t.lane_connector_id, t.state.value) for t in first.traffic_lights] == [("404", "red")]
    assert _box(first, "505").category.value == "sign"


def test_camera_ref_projects_like_carla_does(clip_dataset, tmp_path):
    sample = next(clip_dataset.iter_samples())
    cam = next(r for r in sample.sensors if r.channel == "CAM_FRONT")
    assert (cam.width, cam.height) == (WIDTH, HEIGHT) and cam.path == f"{CLIP}/camera/rgb_front/00000.jpg"
    assert not any(r.channel == "CAM_BACK" for r in sample.sensors)  # no CAM_BACK image on disk
    anno = frame_annotation(0)
    target = next(a for a in anno["bounding_boxes"] if a["id"] == "107")
    # CARLA side: world -> UE4 camera axes with world2cam, then (y, -z, x) into the pinhole
    p = np.array(anno["sensors"]["CAM_FRONT"]["world2cam"]) @ [*target["center"], 1.0]
    uvw = intrinsics() @ [p[1], -p[2], p[0]]
    expected = uvw[:2] / uvw[2]
    # our side: the ego-frame box centre through sensor_to_ego and the stored intrinsics
    box = _box(sample, "107")
    in_cam = cam.sensor_to_ego.matrix[:3, :3].T @ (box.center - cam.sensor_to_ego.translation)
    got = cam.intrinsics @ in_cam
    assert in_cam[2] > 0
    np.testing.assert_allclose(got[:2] / got[2], expected, atol=1e-9)


def test_lidar_refs_and_points_in_the_right_handed_ego_frame(clip_dataset):
    samples = list(clip_dataset.iter_samples())
    lidar = [[r for r in s.sensors if r.modality.value == "lidar"] for s in samples]
    assert [len(x) for x in lidar] == [1, 1, 0]
    ref = lidar[0][0]
    assert ref.format == b2d.LIDAR_FORMAT and ref.path == f"{CLIP}/lidar/00000.laz"
    points = decode_point_cloud(clip_dataset.sensor_root / ref.path, ref.format)[:, :3]
    np.testing.assert_allclose(points, LIDAR_POINTS * [1.0, -1.0, 1.0], atol=5e-4)  # 1 mm LAS quantisation


def test_require_sensors_names_the_missing_file(tmp_path):
    write_clip(tmp_path)
    with pytest.raises(InputError) as err:
        Bench2DriveAdapter(tmp_path, require_sensors=True).convert_scene(CLIP)
    assert err.value.path.endswith("rgb_front_left/00000.jpg") and err.value.record == f"{CLIP}_00000"


def test_absent_sensors_are_counted_per_channel(clip_dataset):
    """The clip has only CAM_FRONT images and sweeps at frames 0 and 5: the rest is counted, not lost."""
    absent = {a["channel"]: a["keyframes"] for a in clip_dataset.manifest.absent_sensors}
    assert absent == {**{c: 3 for c in CAMERA_FOLDERS if c != "CAM_FRONT"}, "LIDAR_TOP": 1}
    assert clip_dataset.manifest.counts["samples"] == 3 and clip_dataset.manifest.counts["absent_sensors"] == 5 * 3 + 1


def test_truncated_image_is_an_error(tmp_path):
    clip = write_clip(tmp_path)
    image = clip / "camera" / "rgb_front" / "00005.jpg"
    image.write_bytes(image.read_bytes()[:100])
    with pytest.raises(InputError, match="JPEG") as err:
        Bench2DriveAdapter(tmp_path).convert_scene(CLIP)
    assert err.value.path == str(image) and err.value.record == f"{CLIP}_00005"


def test_truncated_annotation_and_missing_ego_name_the_file(tmp_path):
    clip = write_clip(tmp_path)
    bad = clip / "anno" / "00003.json.gz"
    bad.write_bytes(bad.read_bytes()[:40])
    with pytest.raises(InputError) as err:
        Bench2DriveAdapter(tmp_path).convert_scene(CLIP)
    assert err.value.path == str(bad)
    data = frame_annotation(3)
    data["bounding_boxes"] = data["bounding_boxes"][1:]
    with gzip.open(bad, "wt") as fh:
        json.dump(data, fh)
    with pytest.raises(InputError, match="ego_vehicle"):
        Bench2DriveAdapter(tmp_path).convert_scene(CLIP)


# --- leaderboard results ------------------------------------------------------------------


def _raw_records(path: Path) -> list[dict]:
    files = [path] if path.is_file() else sorted(path.rglob("*.json"))
    return [r for f in files for r in json.loads(f.read_text())["_checkpoint"]["records"]]


@pytest.mark.parametrize("source", ["merged/UniAD-Base.json", "merged/VAD.json", "lead_tfv6/per_route"])
def test_results_become_a_routes_table_with_every_record(real_data, tmp_path, source):
    path = real_data / "bench2drive" / source
    result = CliRunner().invoke(app, ["convert", "bench2drive", str(path), str(tmp_path)])
    assert result.exit_code == 0, result.output
    table = pl.read_parquet(tmp_path / b2d.ROUTES_FILE)
    raw = _raw_records(path)
    assert (
        table.height
        == len(raw)
        == {"merged/UniAD-Base.json": 218, "merged/VAD.json": 213, "lead_tfv6/per_route": 211}[source]
    )
    rows = {r["route_id"]: r for r in table.iter_rows(named=True)}
    assert len(rows) == len(raw)
    for record in raw:
        row = rows[record["route_id"]]
        assert (row["status"], row["town"], row["scenario_name"], row["weather_id"]) == (
            record["status"],
            record.get("town_name"),
            record.get("scenario_name"),
            record.get("weather_id"),
        )
        assert row["scenario_type"] == record["scenario_name"].rsplit("_", 1)[0]
        for kind, messages in record["infractions"].items():
            assert row[kind] == messages
        assert (row["score_route"], row["score_penalty"], row["score_composed"]) == tuple(
            float(record["scores"][k]) for k in ("score_route", "score_penalty", "score_composed")
        )
        assert (row["route_length_m"], row["duration_game_s"], row["duration_system_s"]) == tuple(
            float(record["meta"][k]) for k in ("route_length", "duration_game", "duration_system")
        )
    summary = json.loads((tmp_path / b2d.ROUTES_SUMMARY_FILE).read_text())
    assert summary["records"] == len(raw)
    if source == "lead_tfv6/per_route":
        assert summary["files_read"] == 220 and len(summary["files_without_records"]) == 9
    else:  # what merge_route_json.py wrote into the file (VAD's says "eval num" 214 for its 213 records)
        stated = {k: v for k, v in json.loads(path.read_text()).items() if k != "_checkpoint"}
        assert summary["stated_by_file"] == stated


def test_bad_result_file_is_an_input_error_and_writes_nothing(tmp_path):
    bad = tmp_path / "merged.json"
    bad.write_text('{"_checkpoint": {"records": [{"route_id": "nope"}]}}')
    result = CliRunner().invoke(app, ["convert", "bench2drive", str(bad), str(tmp_path / "out")])
    # the console entry point turns an InputError into exit code 2 (tests/test_cli.py)
    assert isinstance(result.exception, InputError) and result.exception.field == "route_id"
    assert not (tmp_path / "out" / b2d.ROUTES_FILE).exists()


def test_docstring_examples_run():
    assert doctest.testmod(b2d, raise_on_error=False).failed == 0
