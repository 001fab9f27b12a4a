"""The nuScenes-tables adapter: the real Lyft tables against their JSON read independently,
hand-built tables for the devkit's velocity rule, trajectories and errors, a tiny map expansion."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import shapely
from typer.testing import CliRunner

from cmmi_bench.adapters.nuscenes import NuScenesAdapter, iter_json_list, load_tables
from cmmi_bench.adapters.nuscenes_map import arcline_points, load_expansion
from cmmi_bench.cli.app import app
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.validate import validate_dataset

LYFT = Path("lyft_nuscenes_schema") / "v1.01-train"


def _rotation(q: list[float]) -> np.ndarray:
    """(3, 3) rotation of a (w, x, y, z) quaternion, written out here so the test does not use the package's."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# --------------------------------------------------------------------------------------
# the real Lyft Level 5 tables
# --------------------------------------------------------------------------------------


def test_lyft_tables_convert_and_match_the_json(real_data: Path, tmp_path: Path) -> None:
    root = real_data / LYFT
    manifest = convert(NuScenesAdapter(root, flavour="lyft", check_files=False), tmp_path / "ds", progress=False)
    ds = Dataset(tmp_path / "ds")
    assert validate_dataset(ds.root).ok

    folder = root / "v1.01-train"
    table = {
        name: json.loads((folder / f"{name}.json").read_text())
        for name in (
            "sample",
            "sample_annotation",
            "sample_data",
            "ego_pose",
            "instance",
            "category",
            "calibrated_sensor",
            "sensor",
        )
    }
    by_token = {name: {r["token"]: r for r in rows} for name, rows in table.items()}
    assert manifest.counts["samples"] == len(table["sample"]) == 1
    assert manifest.counts["boxes"] == len(table["sample_annotation"]) == 4
    assert manifest.counts["sensors"] == sum(r["is_key_frame"] for r in table["sample_data"]) == 10

    sample = ds.sample(table["sample"][0]["token"])
    # ego pose: the ego_pose of the sample's LIDAR_TOP keyframe
    channel = {
        d["token"]: by_token["sensor"][by_token["calibrated_sensor"][d["calibrated_sensor_token"]]["sensor_token"]][
            "channel"
        ]
        for d in table["sample_data"]
    }
    lidar = next(
        d for d in table["sample_data"] if d["sample_token"] == sample.token and channel[d["token"]] == "LIDAR_TOP"
    )
    ego = by_token["ego_pose"][lidar["ego_pose_token"]]
    np.testing.assert_allclose(sample.ego.pose.translation, ego["translation"], atol=0)
    np.testing.assert_allclose(sample.ego.pose.rotation, ego["rotation"], atol=0)
    assert sample.timestamp_us == round(table["sample"][0]["timestamp"])

    # categories and box geometry, annotation by annotation, in the ego frame
    names = Counter(
        by_token["category"][by_token["instance"][a["instance_token"]]["category_token"]]["name"]
        for a in table["sample_annotation"]
    )
    assert Counter(b.source_label for b in sample.boxes) == names
    r_ego = _rotation(ego["rotation"])
    boxes = {b.token: b for b in sample.boxes}
    for ann in table["sample_annotation"]:
        box = boxes[ann["token"]]
        centre = r_ego.T @ (np.array(ann["translation"]) - np.array(ego["translation"]))
        np.testing.assert_allclose(box.center, centre, atol=1e-9)
        np.testing.assert_allclose(box.size, [ann["size"][1], ann["size"][0], ann["size"][2]])  # (w, l, h) -> (l, w, h)
        heading = r_ego.T @ _rotation(ann["rotation"]) @ [1.0, 0.0, 0.0]
        assert abs(np.angle(np.exp(1j * (box.yaw - np.arctan2(heading[1], heading[0]))))) < 1e-3
        assert box.track_id == ann["instance_token"]
        assert box.num_lidar_points == ann["num_lidar_pts"] and box.num_radar_points == ann["num_radar_pts"]
        assert np.isnan(box.velocity).all()  # the neighbours named by prev/next are cut out of these tables
    cameras = [s for s in sample.sensors if s.modality.value == "camera"]
    assert len(cameras) == 7 and all(s.width == 1920 and s.height == 1080 and s.intrinsics is not None for s in cameras)


def test_lyft_sensor_poses_use_each_sample_datas_own_ego_pose(real_data: Path) -> None:
    """sensor_to_ego = inv(keyframe ego) @ own ego @ calibrated_sensor, from the raw JSON, for all 10 sensors."""
    root = real_data / LYFT
    (sample,) = (
        NuScenesAdapter(root, flavour="lyft", check_files=False)
        .convert_scene(json.loads((root / "v1.01-train" / "scene.json").read_text())[0]["token"])
        .samples
    )
    by_token = {
        n: {r["token"]: r for r in json.loads((root / "v1.01-train" / f"{n}.json").read_text())}
        for n in ("sample_data", "ego_pose", "calibrated_sensor", "sensor")
    }

    def matrix(record: dict) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = _rotation(record["rotation"]), record["translation"]
        return m

    data = {d["filename"]: d for d in by_token["sample_data"].values()}
    channel = {
        f: by_token["sensor"][by_token["calibrated_sensor"][d["calibrated_sensor_token"]]["sensor_token"]]["channel"]
        for f, d in data.items()
    }
    keyframe_ego = matrix(
        by_token["ego_pose"][next(d for f, d in data.items() if channel[f] == "LIDAR_TOP")["ego_pose_token"]]
    )
    moved = 0
    assert len(sample.sensors) == len(data) == 10
    for ref in sample.sensors:
        raw = data[ref.path]
        assert ref.channel == channel[ref.path]
        rig = matrix(by_token["calibrated_sensor"][raw["calibrated_sensor_token"]])
        expected = np.linalg.inv(keyframe_ego) @ matrix(by_token["ego_pose"][raw["ego_pose_token"]]) @ rig
        np.testing.assert_allclose(ref.sensor_to_ego.matrix, expected, atol=1e-9)
        moved += np.linalg.norm(expected[:3, 3] - rig[:3, 3]) > 0.1
    assert (
        moved == 7
    )  # the seven cameras fired while the ego drove up to 1.3 m; the three lidars share the keyframe's pose


def test_lyft_tables_without_their_sensor_files_keep_the_keyframe_and_count_the_absent_files(
    real_data: Path, tmp_path: Path
) -> None:
    root = real_data / LYFT
    records = json.loads((root / "v1.01-train" / "sample_data.json").read_text())
    keyframe_files = [r["filename"] for r in records if r["is_key_frame"]]
    absent = [f for f in keyframe_files if not (root / f).is_file()]
    assert absent  # the real sample's images (and LiDAR cuts, kept elsewhere) are not under its table root
    manifest = convert(NuScenesAdapter(root, flavour="lyft"), tmp_path / "ds", progress=False)
    counts = manifest.counts
    assert (counts["samples"], counts["skipped"], counts["absent_sensors"]) == (1, 0, len(absent))
    assert counts["sensors"] == len(keyframe_files) - len(absent)
    assert {a["example"] for a in manifest.absent_sensors} <= set(absent)
    # --require-sensors: the same keyframe is bad input, skipped and counted, or the end of a strict run
    required = convert(NuScenesAdapter(root, flavour="lyft", require_sensors=True), tmp_path / "req", progress=False)
    assert required.counts["samples"] == 0 and required.counts["skipped"] == 1
    assert "images/host-a101_cam" in required.skipped[0]["reason"] and "no such file" in required.skipped[0]["reason"]
    with pytest.raises(InputError, match="sensor file"):
        convert(
            NuScenesAdapter(root, flavour="lyft", require_sensors=True),
            tmp_path / "strict",
            strict=True,
            progress=False,
        )


def test_cli_converts_the_lyft_tables(real_data: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(
        app,
        ["convert", "nuscenes", str(real_data / LYFT), str(tmp_path / "ds"), "--flavour", "lyft", "--no-check-files"],
    )
    assert result.exit_code == 0, result.output
    assert "1 samples, 4 boxes, 10 sensor refs" in result.output
    bad = CliRunner().invoke(app, ["convert", "nuscenes", str(tmp_path), str(tmp_path / "ds2")])
    assert isinstance(bad.exception, InputError) and bad.exception.exit_code == 2  # main() turns it into exit code 2


# --------------------------------------------------------------------------------------
# hand-built tables: 5 keyframes at 2 Hz, LiDAR sweeps at 20 Hz, the ego driving north at 4 m/s
# --------------------------------------------------------------------------------------

T0_US = 1_600_000_000_000_000
EGO_SPEED = 4.0
NORTH = [np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)]  # yaw +90 deg: the ego's x axis is global +y


def _ego_xy(t: float) -> list[float]:
    return [100.0, 200.0 + EGO_SPEED * t, 0.0]


def write_tables(root: Path, location: str = "test-town") -> dict[str, list[dict]]:
    """A small but complete nuScenes table folder ``root/v1.0-test`` (returned as written)."""
    tables: dict[str, list[dict]] = {
        name: []
        for name in (
            "scene",
            "sample",
            "sample_data",
            "ego_pose",
            "calibrated_sensor",
            "sensor",
            "sample_annotation",
            "instance",
            "category",
            "attribute",
            "visibility",
            "log",
            "map",
        )
    }
    tables["log"].append(
        {"token": "log0", "logfile": "n000-test", "vehicle": "v", "date_captured": "", "location": location}
    )
    tables["scene"].append(
        {
            "token": "scene0",
            "name": "scene-0001",
            "log_token": "log0",
            "nbr_samples": 5,
            "first_sample_token": "s0",
            "last_sample_token": "s4",
            "description": "",
        }
    )
    tables["sensor"] += [
        {"token": "sen-lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": "sen-cam", "channel": "CAM_FRONT", "modality": "camera"},
    ]
    tables["calibrated_sensor"] += [
        {
            "token": "cal-lidar",
            "sensor_token": "sen-lidar",
            "translation": [0.9, 0.0, 1.8],
            "rotation": [1.0, 0.0, 0.0, 0.0],
            "camera_intrinsic": [],
        },
        {
            "token": "cal-cam",
            "sensor_token": "sen-cam",
            "translation": [1.7, 0.0, 1.5],
            "rotation": [0.5, -0.5, 0.5, -0.5],
            "camera_intrinsic": [[1000.0, 0, 800.0], [0, 1000.0, 450.0], [0, 0, 1]],
        },
    ]
    tables["category"] += [
        {"token": "cat-car", "name": "vehicle.car", "description": ""},
        {"token": "cat-ped", "name": "human.pedestrian.adult", "description": ""},
    ]
    tables["attribute"].append({"token": "att-moving", "name": "vehicle.moving", "description": ""})
    tables["visibility"].append({"token": "4", "level": "v80-100", "description": ""})
    for i in range(5):
        tables["sample"].append(
            {
                "token": f"s{i}",
                "scene_token": "scene0",
                "timestamp": T0_US + 500_000 * i,
                "prev": f"s{i - 1}" if i else "",
                "next": f"s{i + 1}" if i < 4 else "",
                "data": {},
            }
        )
    for k in range(41):  # LiDAR at 20 Hz from 0 to 2 s; every 10th is a keyframe
        t = 0.05 * k
        tables["ego_pose"].append(
            {"token": f"ep{k}", "timestamp": T0_US + 50_000 * k, "translation": _ego_xy(t), "rotation": NORTH}
        )
        tables["sample_data"].append(
            {
                "token": f"sd-lidar{k}",
                "sample_token": f"s{round(k / 10)}",
                "ego_pose_token": f"ep{k}",
                "calibrated_sensor_token": "cal-lidar",
                "timestamp": T0_US + 50_000 * k,
                "fileformat": "pcd",
                "is_key_frame": k % 10 == 0,
                "height": 0,
                "width": 0,
                "filename": f"samples/LIDAR_TOP/l{k}.pcd.bin",
                "prev": f"sd-lidar{k - 1}" if k else "",
                "next": f"sd-lidar{k + 1}" if k < 40 else "",
            }
        )
    for i in range(5):  # the camera fires 40 ms before each LiDAR keyframe, with its own ego pose
        t = 0.5 * i - 0.04
        tables["ego_pose"].append(
            {
                "token": f"ep-cam{i}",
                "timestamp": T0_US + 500_000 * i - 40_000,
                "translation": _ego_xy(t),
                "rotation": NORTH,
            }
        )
        tables["sample_data"].append(
            {
                "token": f"sd-cam{i}",
                "sample_token": f"s{i}",
                "ego_pose_token": f"ep-cam{i}",
                "calibrated_sensor_token": "cal-cam",
                "timestamp": T0_US + 500_000 * i - 40_000,
                "fileformat": "jpg",
                "is_key_frame": True,
                "height": 900,
                "width": 1600,
                "filename": f"samples/CAM_FRONT/c{i}.jpg",
                "prev": "",
                "next": "",
            }
        )

    def annotate(instance: str, category: str, samples: list[int], xy: callable, yaw: float) -> None:
        tokens = [f"{instance}-a{i}" for i in samples]
        tables["instance"].append(
            {
                "token": instance,
                "category_token": category,
                "nbr_annotations": len(tokens),
                "first_annotation_token": tokens[0],
                "last_annotation_token": tokens[-1],
            }
        )
        for n, (i, token) in enumerate(zip(samples, tokens)):
            tables["sample_annotation"].append(
                {
                    "token": token,
                    "sample_token": f"s{i}",
                    "instance_token": instance,
                    "translation": [*xy(0.5 * i), 1.0],
                    "size": [2.0, 4.5, 1.6],
                    "rotation": [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)],
                    "attribute_tokens": ["att-moving"],
                    "visibility_token": "4",
                    "num_lidar_pts": 10 + i,
                    "num_radar_pts": 1,
                    "prev": tokens[n - 1] if n else "",
                    "next": tokens[n + 1] if n + 1 < len(tokens) else "",
                }
            )

    annotate("car", "cat-car", [0, 1, 2, 3, 4], lambda t: [110.0 + 2.0 * t, 200.0], 0.0)  # 2 m/s east, all keyframes
    annotate("ped-gap", "cat-ped", [0, 4], lambda t: [90.0, 210.0 + t], 0.0)  # neighbours 2 s apart
    annotate("ped-lone", "cat-ped", [2], lambda t: [95.0, 205.0], 0.0)  # a single annotation
    folder = root / "v1.0-test"
    folder.mkdir(parents=True)
    for name, rows in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(rows))
    return tables


@pytest.fixture
def tables_root(tmp_path: Path) -> Path:
    write_tables(tmp_path / "nusc")
    return tmp_path / "nusc"


def test_box_velocity_follows_the_devkit_rule(tables_root: Path) -> None:
    samples = NuScenesAdapter(tables_root, check_files=False).convert_scene("scene0").samples
    assert [s.token for s in samples] == ["s0", "s1", "s2", "s3", "s4"]
    for s in samples:
        by_track = {b.track_id: b for b in s.boxes}
        # global (2, 0) m/s east; the ego's x axis points north, its y axis west: (0, -2) in the ego frame
        np.testing.assert_allclose(by_track["car"].velocity, [0.0, -2.0], atol=1e-9)
        if "ped-gap" in by_track:  # one-sided difference over 2.0 s > 1.5 s: unknown
            assert np.isnan(by_track["ped-gap"].velocity).all()
        if "ped-lone" in by_track:
            assert np.isnan(by_track["ped-lone"].velocity).all()
        car = by_track["car"]
        assert car.category.value == "car" and car.source_label == "vehicle.car"
        assert car.attribute == "vehicle.moving" and car.visibility == "4"
        assert car.num_lidar_points == 10 + s.frame_index and car.num_radar_points == 1
        np.testing.assert_allclose(car.size, [4.5, 2.0, 1.6])


def test_ego_and_agent_trajectories_at_2hz(tables_root: Path) -> None:
    first, _, middle, _, last = NuScenesAdapter(tables_root, check_files=False).convert_scene("scene0").samples
    # from s0 the ego drives 4 m/s straight ahead for 2 s: 4 valid future poses, then none
    np.testing.assert_array_equal(first.ego_future.valid, [True] * 4 + [False] * 4)
    np.testing.assert_allclose(
        first.ego_future.poses[:4], [[EGO_SPEED * t, 0.0, 0.0] for t in (0.5, 1.0, 1.5, 2.0)], atol=1e-9
    )
    assert not first.ego_past.valid.any()
    np.testing.assert_array_equal(last.ego_past.valid, [True] * 4)
    np.testing.assert_allclose(
        last.ego_past.poses, [[EGO_SPEED * t, 0.0, 0.0] for t in (-2.0, -1.5, -1.0, -0.5)], atol=1e-9
    )
    np.testing.assert_allclose(middle.ego.velocity, [EGO_SPEED, 0.0], atol=1e-9)
    np.testing.assert_allclose(middle.ego.acceleration, [0.0, 0.0], atol=1e-9)
    # the car, 10 m east of the ego at s0 (ego frame: -y) moving east at 2 m/s, heading -90 deg in the ego frame
    car = next(b for b in first.boxes if b.track_id == "car")
    np.testing.assert_allclose(car.center, [0.0, -10.0, 1.0], atol=1e-9)
    np.testing.assert_array_equal(car.future.valid, [True] * 4 + [False] * 4)
    expected = [
        [0.0, -(10.0 + 2.0 * t), -np.pi / 2] for t in (0.5, 1.0, 1.5, 2.0)
    ]  # future poses are in the s0 ego frame
    np.testing.assert_allclose(car.future.poses[:4], expected, atol=1e-9)
    # the pedestrian seen at 0 s and 2 s only is not bridged across the 2 s gap
    assert not next(b for b in first.boxes if b.track_id == "ped-gap").future.valid.any()


def test_camera_pose_includes_the_ego_motion_since_its_exposure(tables_root: Path) -> None:
    sample = NuScenesAdapter(tables_root, check_files=False).convert_scene("scene0").samples[2]
    cam = next(s for s in sample.sensors if s.channel == "CAM_FRONT")
    lidar = next(s for s in sample.sensors if s.channel == "LIDAR_TOP")
    # 40 ms earlier the ego was 0.16 m behind: the camera sits that much further back in the keyframe's frame
    np.testing.assert_allclose(cam.sensor_to_ego.translation, [1.7 - EGO_SPEED * 0.04, 0.0, 1.5], atol=1e-9)
    np.testing.assert_allclose(np.abs(cam.sensor_to_ego.rotation), [0.5] * 4, atol=1e-12)
    np.testing.assert_allclose(lidar.sensor_to_ego.translation, [0.9, 0.0, 1.8])
    assert (cam.width, cam.height, cam.timestamp_us) == (1600, 900, T0_US + 1_000_000 - 40_000)
    assert cam.path == "samples/CAM_FRONT/c2.jpg" and cam.intrinsics[0, 2] == 800.0


def test_lidar_sweeps_before_the_keyframe(tables_root: Path) -> None:
    samples = NuScenesAdapter(tables_root, check_files=False, sweeps=3).convert_scene("scene0").samples
    sweeps = [s for s in samples[2].sensors if s.channel.startswith("LIDAR_TOP_SWEEP_")]
    assert [s.channel for s in sweeps] == ["LIDAR_TOP_SWEEP_1", "LIDAR_TOP_SWEEP_2", "LIDAR_TOP_SWEEP_3"]
    assert [s.path for s in sweeps] == [
        "samples/LIDAR_TOP/l19.pcd.bin",
        "samples/LIDAR_TOP/l18.pcd.bin",
        "samples/LIDAR_TOP/l17.pcd.bin",
    ]
    for k, sweep in enumerate(sweeps, start=1):  # the ego was 4 m/s x 50 ms x k behind: so is each sweep's LiDAR
        assert sweep.timestamp_us == T0_US + 1_000_000 - 50_000 * k and sweep.format == "pcd.bin"
        np.testing.assert_allclose(sweep.sensor_to_ego.translation, [0.9 - EGO_SPEED * 0.05 * k, 0.0, 1.8], atol=1e-9)
    assert not any(
        s.channel.startswith("LIDAR_TOP_SWEEP_") for s in samples[0].sensors
    )  # nothing before the first sweep


def test_camera_sweeps_are_not_kept_and_change_nothing(tables_root: Path, tmp_path: Path) -> None:
    """Camera records between keyframes (and their ego poses) are dropped at load; the samples are the same."""
    before = NuScenesAdapter(tables_root, check_files=False, sweeps=2).convert_scene("scene0").samples
    folder = tables_root / "v1.0-test"
    data, poses = (json.loads((folder / f"{n}.json").read_text()) for n in ("sample_data", "ego_pose"))
    for k in range(4):  # 12 Hz camera sweeps between the keyframes, each with its own (unrelated) pose
        poses.append(
            {
                "token": f"ep-cam-sweep{k}",
                "timestamp": T0_US + 80_000 * k,
                "translation": [0.0, 0.0, 0.0],
                "rotation": NORTH,
            }
        )
        data.append(
            {
                "token": f"sd-cam-sweep{k}",
                "sample_token": "s0",
                "ego_pose_token": f"ep-cam-sweep{k}",
                "calibrated_sensor_token": "cal-cam",
                "timestamp": T0_US + 80_000 * k,
                "fileformat": "jpg",
                "is_key_frame": False,
                "height": 900,
                "width": 1600,
                "filename": f"sweeps/CAM_FRONT/c{k}.jpg",
                "prev": "",
                "next": "",
            }
        )
    (folder / "sample_data.json").write_text(json.dumps(data))
    (folder / "ego_pose.json").write_text(json.dumps(poses))
    tables = load_tables(folder)
    assert len(tables.rows["sample_data"]) == len(data) - 4 and len(tables.rows["ego_pose"]) == len(poses) - 4
    assert "sd-lidar3" in tables.rows["sample_data"] and "ep3" in tables.rows["ego_pose"]  # LiDAR sweeps stay
    after = NuScenesAdapter(tables_root, check_files=False, sweeps=2).convert_scene("scene0").samples
    for a, b in zip(before, after, strict=True):
        assert [(r.channel, r.path, r.timestamp_us) for r in a.sensors] == [
            (r.channel, r.path, r.timestamp_us) for r in b.sensors
        ]
        np.testing.assert_array_equal(a.ego_future.poses, b.ego_future.poses)
        np.testing.assert_array_equal(a.ego.velocity, b.ego.velocity)


@pytest.mark.parametrize(
    "text", ['[{"token": "a"} {"token": "b"}]', '[{"token": "a"},', '{"token": "a"}', "", '[{"token": "a"}] x']
)
def test_a_table_that_is_no_json_list_names_the_file(tmp_path: Path, text: str) -> None:
    (tmp_path / "t.json").write_text(text)
    with pytest.raises(InputError) as err:
        list(iter_json_list(tmp_path / "t.json", chunk_chars=3))
    assert err.value.path == str(tmp_path / "t.json")


def test_missing_table_names_the_file(tables_root: Path) -> None:
    (tables_root / "v1.0-test" / "instance.json").unlink()
    with pytest.raises(InputError, match=r"instance\.json.*file missing"):
        NuScenesAdapter(tables_root, check_files=False).scenes()


def test_dangling_token_names_file_record_and_field(tables_root: Path, tmp_path: Path) -> None:
    path = tables_root / "v1.0-test" / "sample_annotation.json"
    rows = json.loads(path.read_text())
    rows[1]["instance_token"] = "no-such-instance"
    path.write_text(json.dumps(rows))
    with pytest.raises(InputError) as err:
        NuScenesAdapter(tables_root, check_files=False).convert_scene("scene0")
    assert err.value.path == str(path) and err.value.record == rows[1]["token"] and err.value.field == "instance_token"
    manifest = convert(NuScenesAdapter(tables_root, check_files=False), tmp_path / "ds", progress=False)
    assert manifest.counts["skipped"] == 1 and manifest.skipped[0]["scene"] == "scene0"
    assert "no-such-instance" in manifest.skipped[0]["reason"]


def test_missing_and_truncated_sensor_files(tables_root: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        NuScenesAdapter(tables_root, require_sensors=True).convert_scene("scene0")
    # by default each keyframe is kept without its two absent files (a camera and a LiDAR sweep)
    scene = NuScenesAdapter(tables_root).convert_scene("scene0")
    assert len(scene.samples) == 5 and all(s.sensors == () for s in scene.samples)
    assert sorted((a.sample_token, a.channel) for a in scene.absent_sensors) == sorted(
        (s.token, c) for s in scene.samples for c in ("CAM_FRONT", "LIDAR_TOP")
    )
    for i in range(5):
        (tables_root / "samples" / "CAM_FRONT").mkdir(parents=True, exist_ok=True)
        (tables_root / "samples" / "CAM_FRONT" / f"c{i}.jpg").write_bytes(b"\xff\xd8jpeg")
        (tables_root / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
        (tables_root / "samples" / "LIDAR_TOP" / f"l{10 * i}.pcd.bin").write_bytes(bytes(20 * 3))
    whole = NuScenesAdapter(tables_root, require_sensors=True).convert_scene("scene0")
    assert len(whole.samples) == 5 and whole.absent_sensors == () and all(len(s.sensors) == 2 for s in whole.samples)
    (tables_root / "samples" / "LIDAR_TOP" / "l20.pcd.bin").write_bytes(bytes(20 * 3 + 7))
    with pytest.raises(InputError, match="67 bytes"):
        NuScenesAdapter(tables_root).convert_scene("scene0")


# --------------------------------------------------------------------------------------
# the map expansion
# --------------------------------------------------------------------------------------


def _square(x0: float, y0: float, size: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x0 + size, y0), (x0 + size, y0 + size), (x0, y0 + size)]


def write_expansion(path: Path) -> None:
    """A tiny map expansion: a drivable area of two squares, a crossing, a divider, two connected lanes."""
    nodes, polygons = [], []

    def polygon(token: str, ring: list[tuple[float, float]]) -> str:
        ids = []
        for k, (x, y) in enumerate(ring):
            nodes.append({"token": f"{token}-n{k}", "x": x, "y": y})
            ids.append(f"{token}-n{k}")
        polygons.append({"token": token, "exterior_node_tokens": ids, "holes": []})
        return token

    data = {
        "version": "1.3",
        "drivable_area": [
            {
                "token": "da0",
                "polygon_tokens": [polygon("p-da0", _square(50, 150, 100)), polygon("p-da1", _square(150, 150, 20))],
            }
        ],
        "road_segment": [
            {
                "token": "rs0",
                "polygon_token": polygon("p-rs0", _square(90, 190, 20)),
                "is_intersection": True,
                "drivable_area_token": "da0",
            }
        ],
        "road_block": [],
        "ped_crossing": [
            {"token": "pc0", "polygon_token": polygon("p-pc0", _square(95, 230, 10)), "road_segment_token": "rs0"}
        ],
        "walkway": [],
        "stop_line": [],
        "carpark_area": [],
        "lane": [
            {
                "token": "lane0",
                "polygon_token": polygon("p-l0", [(98, 150), (102, 150), (102, 200), (98, 200)]),
                "lane_type": "CAR",
            },
            {
                "token": "lane1",
                "polygon_token": polygon("p-l1", [(98, 200), (102, 200), (102, 250), (98, 250)]),
                "lane_type": "CAR",
            },
        ],
        "lane_connector": [{"token": "lc0", "polygon_token": None}],
        "road_divider": [{"token": "rd0", "line_token": "line0", "road_segment_token": "rs0"}],
        "lane_divider": [],
        "line": [{"token": "line0", "node_tokens": ["rd-a", "rd-b"]}],
        "arcline_path_3": {
            "lane0": [
                {
                    "start_pose": [100.0, 150.0, np.pi / 2],
                    "end_pose": [100.0, 200.0, np.pi / 2],
                    "shape": "LSR",
                    "radius": 999.0,
                    "segment_length": [0.0, 50.0, 0.0],
                }
            ],
            "lane1": [
                {
                    "start_pose": [100.0, 200.0, np.pi / 2],
                    "end_pose": [90.0, 210.0, np.pi],
                    "shape": "LSL",
                    "radius": 10.0,
                    "segment_length": [10 * np.pi / 2, 0.0, 0.0],
                }
            ],
        },
        "connectivity": {
            "lane0": {"incoming": [], "outgoing": ["lane1"]},
            "lane1": {"incoming": ["lane0"], "outgoing": []},
        },
    }
    nodes += [{"token": "rd-a", "x": 104.0, "y": 150.0}, {"token": "rd-b", "x": 104.0, "y": 250.0}]
    data["node"], data["polygon"] = nodes, polygons
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def test_map_expansion_becomes_map_elements_written_once(tables_root: Path, tmp_path: Path) -> None:
    write_expansion(tables_root / "maps" / "expansion" / "test-town.json")
    ds_path = tmp_path / "ds"
    convert(NuScenesAdapter(tables_root, check_files=False), ds_path, progress=False)
    assert validate_dataset(ds_path).ok
    ds = Dataset(ds_path)
    sample = ds.sample("s0")
    assert sample.map_id == "nuscenes-test-town"
    elements = {e.element_id: e for e in ds.map_elements(sample.map_id)}
    assert {e.layer.value for e in elements.values()} == {
        "drivable_area",
        "intersection",
        "ped_crossing",
        "lane",
        "road_divider",
    }
    assert "lc0" not in elements  # a connector without a polygon has no area to store
    assert elements["da0"].geometry.area == pytest.approx(100 * 100 + 20 * 20)
    assert elements["lane0"].successors == ("lane1",) and elements["lane1"].predecessors == ("lane0",)
    np.testing.assert_allclose(
        shapely.get_coordinates(elements["lane0"].centerline)[[0, -1]], [[100, 150], [100, 200]], atol=1e-9
    )
    arc = shapely.get_coordinates(elements["lane1"].centerline)
    np.testing.assert_allclose(np.hypot(arc[:, 0] - 90.0, arc[:, 1] - 200.0), 10.0, atol=1e-9)  # on the turning circle
    np.testing.assert_allclose(arc[-1], [90.0, 210.0], atol=1e-9)
    # the local map is in the ego frame: the lane ahead of the ego (which faces north) runs along +x
    local = {e.element_id: e for e in ds.local_map(sample, radius=60.0, layers=["lane"])}
    np.testing.assert_allclose(shapely.get_coordinates(local["lane0"].centerline)[-1], [0.0, 0.0], atol=1e-9)


def test_arcline_right_turn_and_bad_expansion(tmp_path: Path) -> None:
    points = arcline_points([0.0, 0.0, 0.0], "RSS", 5.0, [5 * np.pi / 2, 0.0, 0.0], 0.5)
    np.testing.assert_allclose(points[-1], [5.0, -5.0], atol=1e-9)
    assert np.diff(points, axis=0).__abs__().max() <= 0.5
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"walkway": [{"token": "w0", "polygon_token": "missing"}]}))
    with pytest.raises(InputError, match="polygon token"):
        load_expansion(bad, "m")


def test_scene_names_select_scenes(tables_root: Path) -> None:
    assert NuScenesAdapter(tables_root, scene_names=["scene-0001"]).scenes() == ["scene0"]
    with pytest.raises(InputError, match="scene-9999"):
        NuScenesAdapter(tables_root, scene_names=["scene-9999"]).scenes()
    shutil.copytree(tables_root / "v1.0-test", tables_root / "v1.0-other")
    with pytest.raises(InputError, match="exactly one folder"):
        NuScenesAdapter(tables_root)
    assert NuScenesAdapter(tables_root, "v1.0-other").tables_dir.name == "v1.0-other"
