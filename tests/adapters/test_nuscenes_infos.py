"""The mmdetection3d info-pickle adapter on the real nuScenes keyframe and Lyft pickles.

Checked against what the files themselves store independently of the fields the adapter
reads (the LiDAR points, mmdetection3d's own ``lidar2cam`` projection, the annotated point
counts), against a legacy-layout pickle built here from the 1.1 one, and against the Lyft
tables converted by the other adapter.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from cmmi_bench.adapters.nuscenes import NuScenesAdapter
from cmmi_bench.adapters.nuscenes_infos import NuScenesInfosAdapter, log_name_of
from cmmi_bench.cli.app import app
from cmmi_bench.core.conversion import NothingConverted, convert
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.safe_pickle import load_pickle
from cmmi_bench.core.schema import Sample
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.validate import validate_dataset

KEYFRAME = Path("nuscenes_keyframe")
INFO = KEYFRAME / "n015-2018-07-24-11-22-45+0800.pkl"
CAMERAS = {"CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"}
LYFT = Path("lyft_nuscenes_schema")


def _one_sample(adapter: NuScenesInfosAdapter) -> Sample:
    (scene,) = adapter.scenes()
    (sample,) = adapter.convert_scene(scene).samples
    return sample


def _transform(points: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    return points @ matrix[:3, :3].T + matrix[:3, 3]


def _lidar_points_in_ego(root: Path, sample: Sample) -> np.ndarray:
    lidar = next(s for s in sample.sensors if s.channel == "LIDAR_TOP")
    points = np.fromfile(root / lidar.path, dtype=np.float32).reshape(-1, 5)[:, :3].astype(np.float64)
    return _transform(points, lidar.sensor_to_ego.matrix)


def test_keyframe_converts_with_the_real_sweep_six_cameras_and_all_instances(real_data: Path, tmp_path: Path) -> None:
    manifest = convert(NuScenesInfosAdapter(real_data / INFO), tmp_path / "ds", progress=False)
    assert manifest.counts["samples"] == 1 and manifest.counts["boxes"] == 69 and manifest.counts["sensors"] == 7
    assert validate_dataset(tmp_path / "ds").ok
    ds = Dataset(tmp_path / "ds")
    (sample,) = list(ds.iter_samples())
    raw = load_pickle(real_data / INFO)["data_list"][0]
    assert sample.token == raw["token"] and sample.dataset.value == "nuscenes"
    assert sample.timestamp_us == 1532402927647951
    np.testing.assert_allclose(sample.ego.pose.matrix, raw["ego2global"], atol=1e-6)
    sensors = {s.channel: s for s in sample.sensors}
    assert set(sensors) == CAMERAS | {"LIDAR_TOP"}
    lidar = ds.sensor_root / sensors["LIDAR_TOP"].path
    assert lidar.stat().st_size == 34688 * 5 * 4  # the full sweep, referenced in place
    for channel in CAMERAS:
        cam = sensors[channel]
        image = cv2.imread(str(ds.sensor_root / cam.path))
        assert (cam.width, cam.height) == (image.shape[1], image.shape[0]) == (1600, 900)
        np.testing.assert_allclose(cam.intrinsics, raw["images"][channel]["cam2img"])
        assert cam.timestamp_us == round(raw["images"][channel]["timestamp"] * 1e6)
    names = {v: k for k, v in load_pickle(real_data / INFO)["metainfo"]["categories"].items()}
    expected = sorted(names.get(int(i["bbox_label_3d"]), "") for i in raw["instances"])
    assert sorted(b.source_label for b in sample.boxes) == expected


def test_cli_converts_the_keyframe_pickle(real_data: Path, tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["convert", "nuscenes-infos", str(real_data / INFO), str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    assert "1 samples, 69 boxes, 7 sensor refs" in result.output
    bad = CliRunner().invoke(
        app, ["convert", "nuscenes-infos", str(real_data / INFO), str(tmp_path / "ds2"), "--legacy-boxes", "v2"]
    )
    assert bad.exit_code == 2 and "v0 or v1" in bad.output


def test_cli_keeps_keyframes_whose_camera_files_are_absent_and_requires_them_on_request(
    real_data: Path, tmp_path: Path
) -> None:
    """The real Lyft info pickle lists six cameras whose images are not shipped: kept and counted by
    default; with --require-sensors its one scene is skipped and the command exits 2 saying why."""
    info = real_data / LYFT / "lyft_infos.pkl"
    result = CliRunner().invoke(app, ["convert", "nuscenes-infos", str(info), str(tmp_path / "ds")])
    assert result.exit_code == 0, result.output
    manifest = Dataset(tmp_path / "ds").manifest
    cameras = {c["channel"] for c in manifest.absent_sensors}
    assert manifest.counts["samples"] == 1 and len(cameras) == 6 and all(c.startswith("CAM_") for c in cameras)
    assert f"{manifest.counts['absent_sensors']} sensor files absent" in result.stdout
    required = CliRunner().invoke(
        app, ["convert", "nuscenes-infos", str(info), str(tmp_path / "req"), "--require-sensors"]
    )
    assert isinstance(required.exception, NothingConverted) and required.exception.exit_code == 2
    assert "1 skipped as bad input" in str(required.exception) and ".jpeg" in str(required.exception)


def test_lidar_points_project_into_cam_front(real_data: Path) -> None:
    """LiDAR -> ego -> camera with the stored calibration, then the stored intrinsics."""
    sample = _one_sample(NuScenesInfosAdapter(real_data / INFO))
    points = _lidar_points_in_ego(real_data / KEYFRAME, sample)
    cam = next(s for s in sample.sensors if s.channel == "CAM_FRONT")
    in_cam = _transform(points, np.linalg.inv(cam.sensor_to_ego.matrix))
    # "in front": depth > 1 m and within 25 deg left/right and 15 deg up/down of the optical axis
    # (the image spans about 32 x 20 deg each side)
    ahead = (
        (in_cam[:, 2] > 1.0)
        & (np.abs(np.arctan2(in_cam[:, 0], in_cam[:, 2])) < np.radians(25))
        & (np.abs(np.arctan2(in_cam[:, 1], in_cam[:, 2])) < np.radians(15))
    )
    assert ahead.sum() > 1500
    uvw = in_cam[ahead] @ cam.intrinsics.T
    uv = uvw[:, :2] / uvw[:, 2:]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    assert inside.mean() >= 0.99  # measured: all 2,042 of them
    # and the pixels are where mmdetection3d's own stored lidar2cam + cam2img put them
    entry = load_pickle(real_data / INFO)["data_list"][0]
    raw = entry["images"]["CAM_FRONT"]
    lidar_points = np.fromfile(real_data / KEYFRAME / entry["lidar_points"]["lidar_path"], dtype=np.float32).reshape(
        -1, 5
    )[:, :3]
    theirs = (
        _transform(lidar_points.astype(np.float64)[ahead], np.asarray(raw["lidar2cam"])) @ np.asarray(raw["cam2img"]).T
    )
    np.testing.assert_allclose(theirs[:, :2] / theirs[:, 2:], uv, atol=0.01)


def test_camera_poses_carry_the_ego_motion_since_each_exposure(real_data: Path) -> None:
    """Each camera sits where its own exposure put it: offset from the rig ``cam2ego`` by the ego's
    motion over its own time gap to the LiDAR keyframe, one constant velocity for all six."""
    sample = _one_sample(NuScenesInfosAdapter(real_data / INFO))
    with open(real_data / INFO, "rb") as f:  # the plain pickle, read here independently
        entry = pickle.load(f)["data_list"][0]
    velocities = []
    for ref in sample.sensors:
        if ref.channel not in CAMERAS:
            continue
        raw = entry["images"][ref.channel]
        motion = ref.sensor_to_ego.matrix @ np.linalg.inv(np.asarray(raw["cam2ego"]))  # keyframe ego <- exposure ego
        dt = raw["timestamp"] - entry["timestamp"]
        assert -0.05 < dt < 0 and abs(np.degrees(np.arctan2(motion[1, 0], motion[0, 0]))) < 0.05
        if dt < -0.005:  # CAM_BACK_LEFT fired 0.5 ms before the sweep: too short to measure a speed on
            velocities.append(motion[:3, 3] / dt)
    velocities = np.array(velocities)
    assert len(velocities) == 5 and 8.0 < np.linalg.norm(velocities.mean(axis=0)) < 11.0  # measured: 9.2 m/s forward
    np.testing.assert_allclose(velocities, velocities.mean(axis=0)[None].repeat(5, 0), atol=0.05)


def test_boxes_hold_their_annotated_lidar_points(real_data: Path) -> None:
    """Counting the sweep's points inside each converted box reproduces ``num_lidar_pts`` (box frame, size order and z
    centre)."""
    sample = _one_sample(NuScenesInfosAdapter(real_data / INFO))
    points = _lidar_points_in_ego(real_data / KEYFRAME, sample)
    counts, annotated = [], []
    for box in sample.boxes:
        d = points - box.center
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        along, across = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        inside = (
            (np.abs(along) <= box.size[0] / 2)
            & (np.abs(across) <= box.size[1] / 2)
            & (np.abs(d[:, 2]) <= box.size[2] / 2)
        )
        counts.append(int(inside.sum()))
        annotated.append(box.num_lidar_points)
    counts, annotated = np.array(counts), np.array(annotated)
    # measured: 63 of 69 exact, 28 points off in total out of 1,009 (the devkit counts in the tilted 3D box)
    assert (counts == annotated).sum() >= 60
    assert np.abs(counts - annotated).sum() <= 0.05 * annotated.sum()


def _legacy_from_v11(path: Path, box_convention: str) -> dict:
    """The legacy ``{'infos', 'metadata'}`` layout of the 1.1 keyframe, written out field by field."""
    data = load_pickle(path)
    names = {v: k for k, v in data["metainfo"]["categories"].items()}

    def pair(matrix: list) -> tuple[list[float], list[float]]:
        m = np.asarray(matrix, dtype=np.float64)
        x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
        return m[:3, 3].tolist(), [w, x, y, z]

    infos = []
    for entry in data["data_list"]:
        l2e_t, l2e_r = pair(entry["lidar_points"]["lidar2ego"])
        e2g_t, e2g_r = pair(entry["ego2global"])
        cams = {}
        for channel, cam in entry["images"].items():
            s2e_t, s2e_r = pair(cam["cam2ego"])
            cam2lidar = np.linalg.inv(np.asarray(cam["lidar2cam"], dtype=np.float64))
            cams[channel] = {
                "data_path": f"./data/nuscenes/samples/{channel}/{cam['img_path']}",
                "type": channel,
                "sample_data_token": cam["sample_data_token"],
                "sensor2ego_translation": s2e_t,
                "sensor2ego_rotation": s2e_r,
                "sensor2lidar_rotation": cam2lidar[:3, :3],
                "sensor2lidar_translation": cam2lidar[:3, 3],
                "cam_intrinsic": np.asarray(cam["cam2img"]),
                "timestamp": round(cam["timestamp"] * 1e6),
            }
        boxes = np.array([i["bbox_3d"] for i in entry["instances"]], dtype=np.float64)
        if box_convention == "v0":
            boxes = boxes[:, [0, 1, 2, 4, 3, 5, 6]]
            boxes[:, 6] = -boxes[:, 6] - np.pi / 2
        infos.append(
            {
                "token": entry["token"],
                "timestamp": round(entry["timestamp"] * 1e6),
                "lidar_path": f"./data/nuscenes/samples/LIDAR_TOP/{entry['lidar_points']['lidar_path']}",
                "sweeps": [],
                "cams": cams,
                "lidar2ego_translation": l2e_t,
                "lidar2ego_rotation": l2e_r,
                "ego2global_translation": e2g_t,
                "ego2global_rotation": e2g_r,
                "gt_boxes": boxes,
                "gt_names": np.array([names.get(int(i["bbox_label_3d"]), "") for i in entry["instances"]]),
                "gt_velocity": np.array([i["velocity"] for i in entry["instances"]]),
                "num_lidar_pts": np.array([int(i["num_lidar_pts"]) for i in entry["instances"]]),
                "num_radar_pts": np.array([int(i["num_radar_pts"]) for i in entry["instances"]]),
                "valid_flag": np.array([bool(i["bbox_3d_isvalid"]) for i in entry["instances"]]),
            }
        )
    return {"infos": infos, "metadata": {"version": data["metainfo"]["version"]}}


def _assert_same_sample(a: Sample, b: Sample) -> None:
    """Equal up to the float32 matrices of the 1.1 file turned into quaternions for the legacy one (~1e-7)."""
    assert (a.token, a.timestamp_us, a.dataset, a.log_name) == (b.token, b.timestamp_us, b.dataset, b.log_name)
    np.testing.assert_allclose(a.ego.pose.matrix, b.ego.pose.matrix, atol=1e-6)
    assert len(a.boxes) == len(b.boxes)
    for x, y in zip(a.boxes, b.boxes):
        assert (x.category, x.source_label, x.num_lidar_points, x.num_radar_points) == (
            y.category,
            y.source_label,
            y.num_lidar_points,
            y.num_radar_points,
        )
        np.testing.assert_allclose(x.center, y.center, atol=1e-5)
        np.testing.assert_allclose(x.size, y.size, atol=1e-12)
        np.testing.assert_allclose(x.velocity, y.velocity, atol=1e-6)
        assert abs(np.angle(np.exp(1j * (x.yaw - y.yaw)))) < 1e-6
    for x, y in zip(a.sensors, b.sensors, strict=True):
        assert (x.channel, x.path, x.width, x.height, x.timestamp_us) == (
            y.channel,
            y.path,
            y.width,
            y.height,
            y.timestamp_us,
        )
        np.testing.assert_allclose(x.sensor_to_ego.matrix, y.sensor_to_ego.matrix, atol=1e-6)


@pytest.mark.parametrize("convention", ["v1", "v0"])
def test_legacy_layout_converts_to_the_same_sample(real_data: Path, tmp_path: Path, convention: str) -> None:
    legacy = tmp_path / "nuscenes_infos_legacy.pkl"
    legacy.write_bytes(pickle.dumps(_legacy_from_v11(real_data / INFO, convention), protocol=4))
    converted = _one_sample(NuScenesInfosAdapter(legacy, real_data / KEYFRAME, legacy_boxes=convention))
    _assert_same_sample(converted, _one_sample(NuScenesInfosAdapter(real_data / INFO)))


def test_real_lyft_info_pickles(real_data: Path) -> None:
    # the 1.1 pickle: flavour from the version (its metainfo says 'Nuscenes'), classes from CLASSES
    adapter = NuScenesInfosAdapter(real_data / LYFT / "lyft_infos.pkl", check_files=False)
    sample = _one_sample(adapter)
    raw = load_pickle(real_data / LYFT / "lyft_infos.pkl")
    classes = raw["metainfo"]["CLASSES"]
    assert sample.dataset.value == "lyft"
    assert [b.source_label for b in sample.boxes] == [
        classes[i["bbox_label_3d"]] for i in raw["data_list"][0]["instances"]
    ]
    assert [b.category.value for b in sample.boxes] == ["car", "other_vehicle", "pedestrian"]
    lidar = next(s for s in sample.sensors if s.channel == "LIDAR_TOP")
    assert lidar.path == "lidar/host-a017_lidar1_1236118886901125926.bin" and (real_data / LYFT / lidar.path).is_file()
    # the legacy pickle of the Lyft tables' sample: the same boxes and cameras as the tables adapter gives
    from_infos = _one_sample(NuScenesInfosAdapter(real_data / LYFT / "lyft_infos_val.pkl", check_files=False))
    (from_tables,) = (lambda a: a.convert_scene(a.scenes()[0]).samples)(
        NuScenesAdapter(real_data / LYFT / "v1.01-train", flavour="lyft", check_files=False)
    )
    assert from_infos.token == from_tables.token
    np.testing.assert_allclose(from_infos.ego.pose.matrix, from_tables.ego.pose.matrix, atol=1e-12)
    for x, y in zip(from_infos.boxes, from_tables.boxes, strict=True):
        np.testing.assert_allclose(x.center, y.center, atol=1e-9)
        np.testing.assert_allclose(x.size, y.size, atol=1e-12)
        # mmdetection3d's heading in the tilted LiDAR plane vs the tables' global yaw minus the ego yaw
        assert abs(np.angle(np.exp(1j * (x.yaw - y.yaw)))) < 2e-3
        assert x.source_label == y.source_label
    tables_cams = {s.channel: s for s in from_tables.sensors}
    for cam in (s for s in from_infos.sensors if s.modality.value == "camera"):
        # mmdetection3d's sensor2lidar (through the global frame) = the tables' calibration with the ego motion folded
        # in
        np.testing.assert_allclose(cam.sensor_to_ego.matrix, tables_cams[cam.channel].sensor_to_ego.matrix, atol=1e-9)
        np.testing.assert_allclose(cam.intrinsics, tables_cams[cam.channel].intrinsics)


def test_legacy_sweeps_are_placed_in_the_keyframe_ego_frame(real_data: Path) -> None:
    """The sweeps' poses (from mmdetection3d's sensor2lidar) against the sweep records' own ego and sensor poses."""
    sample = _one_sample(NuScenesInfosAdapter(real_data / LYFT / "lyft_infos_val.pkl", check_files=False, sweeps=4))
    entry = load_pickle(real_data / LYFT / "lyft_infos_val.pkl")["infos"][0]

    def matrix(translation: list, wxyz: list) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat([*wxyz[1:], wxyz[0]]).as_matrix()
        m[:3, 3] = translation
        return m

    keyframe = matrix(entry["ego2global_translation"], entry["ego2global_rotation"])
    sweeps = [s for s in sample.sensors if s.channel.startswith("LIDAR_TOP_SWEEP_")]
    assert [s.channel for s in sweeps] == [f"LIDAR_TOP_SWEEP_{k}" for k in range(1, 5)]
    for ref, raw in zip(sweeps, entry["sweeps"], strict=False):
        expected = (
            np.linalg.inv(keyframe)
            @ matrix(raw["ego2global_translation"], raw["ego2global_rotation"])
            @ matrix(raw["sensor2ego_translation"], raw["sensor2ego_rotation"])
        )
        np.testing.assert_allclose(ref.sensor_to_ego.matrix, expected, atol=1e-6)
        assert ref.timestamp_us == round(raw["timestamp"]) and ref.path.endswith(Path(raw["data_path"]).name)


class Foreign:
    """Not a container or an array: a pickle naming it must be refused, not imported."""


def test_attributes_come_from_the_cam_instances(real_data: Path, tmp_path: Path) -> None:
    """Each camera record's ``attr_label`` lands on the converted box whose centre projects onto the
    record's own ``center_2d`` (a field the adapter does not read), and agrees with the class and speed."""
    sample = _one_sample(NuScenesInfosAdapter(real_data / INFO))
    with open(real_data / INFO, "rb") as f:
        entry = pickle.load(f)["data_list"][0]
    attribute_names = (
        "cycle.with_rider",
        "cycle.without_rider",
        "pedestrian.moving",
        "pedestrian.standing",
        "pedestrian.sitting_lying_down",
        "vehicle.moving",
        "vehicle.parked",
        "vehicle.stopped",
        "",
    )
    centres = np.array([b.center for b in sample.boxes])
    sensors = {s.channel: s for s in sample.sensors}
    records, attributed = 0, set()
    for channel, cam_records in entry["cam_instances"].items():
        cam = sensors[channel]
        in_cam = _transform(centres, np.linalg.inv(cam.sensor_to_ego.matrix))
        uv = in_cam @ cam.intrinsics.T
        uv = uv[:, :2] / np.where(in_cam[:, 2:] > 0, uv[:, 2:], np.nan)
        for record in cam_records:
            hit = np.flatnonzero(np.linalg.norm(uv - record["center_2d"], axis=1) < 1.0)
            assert len(hit) == 1, (channel, record["center_2d"])
            assert sample.boxes[hit[0]].attribute == attribute_names[record["attr_label"]]
            records += 1
            attributed |= {int(hit[0])} if attribute_names[record["attr_label"]] else set()
    assert records == 84
    kinds = {
        "pedestrian": "pedestrian.",
        "car": "vehicle.",
        "truck": "vehicle.",
        "bus": "vehicle.",
        "construction_vehicle": "vehicle.",
        "trailer": "vehicle.",
        "bicycle": "cycle.",
        "motorcycle": "cycle.",
    }
    named = [b for b in sample.boxes if b.attribute]
    assert {i for i, b in enumerate(sample.boxes) if b.attribute} == attributed and len(named) == 43  # of 69 boxes
    for box in named:
        assert box.attribute.startswith(kinds[box.source_label]), (box.source_label, box.attribute)
        speed = float(np.linalg.norm(box.velocity))
        if np.isfinite(speed):
            assert (speed > 0.5) == box.attribute.endswith(".moving") or box.source_label == "bicycle", (
                box.attribute,
                speed,
            )
    # a camera record that matches no instance, and an attribute index out of range, name the record
    for change, field in (
        ({"bbox_3d": [100.0, 0.0, 5.0, 1.0, 1.0, 1.0, 0.0]}, "bbox_3d"),
        ({"attr_label": 9}, "attr_label"),
    ):
        data = pickle.loads((real_data / INFO).read_bytes())
        data["data_list"][0]["cam_instances"]["CAM_BACK"][1].update(change)
        bad = tmp_path / f"bad-{field}.pkl"
        bad.write_bytes(pickle.dumps(data))
        with pytest.raises(InputError) as err:
            NuScenesInfosAdapter(bad).scenes()
        assert (
            err.value.field == field and err.value.record == "ca9a282c9e77460f8360f564131a8af5/cam_instances/CAM_BACK/1"
        )


def test_bad_pickles_give_clear_errors(real_data: Path, tmp_path: Path) -> None:
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps({"infos": [Foreign()], "metadata": {}}))
    with pytest.raises(InputError, match="Foreign"):
        NuScenesInfosAdapter(evil).scenes()
    wrong = tmp_path / "list.pkl"
    wrong.write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(InputError, match="data_list"):
        NuScenesInfosAdapter(wrong).scenes()
    legacy = _legacy_from_v11(real_data / INFO, "v1")
    del legacy["infos"][0]["lidar_path"]
    broken = tmp_path / "broken.pkl"
    broken.write_bytes(pickle.dumps(legacy))
    with pytest.raises(InputError) as err:
        NuScenesInfosAdapter(broken, real_data / KEYFRAME).scenes()
    assert (
        err.value.field == "lidar_path"
        and err.value.record == "ca9a282c9e77460f8360f564131a8af5"
        and err.value.path == str(broken)
    )
    # sensor files that are not there: the keyframe is kept without them, each absence counted
    (tmp_path / "copy.pkl").write_bytes((real_data / INFO).read_bytes())
    manifest = convert(NuScenesInfosAdapter(tmp_path / "copy.pkl"), tmp_path / "ds", progress=False)
    assert (manifest.counts["samples"], manifest.counts["sensors"], manifest.counts["absent_sensors"]) == (
        1,
        0,
        1 + len(CAMERAS),
    )
    assert {a["channel"] for a in manifest.absent_sensors} == CAMERAS | {"LIDAR_TOP"}
    # ... unless they are required: then the scene is skipped and the reason names the record
    manifest = convert(
        NuScenesInfosAdapter(tmp_path / "copy.pkl", require_sensors=True), tmp_path / "req", progress=False
    )
    assert manifest.counts["skipped"] == 1 and "ca9a282c9e77460f8360f564131a8af5" in manifest.skipped[0]["reason"]


def test_scenes_ego_trajectories_and_agent_futures_from_keyframes(real_data: Path, tmp_path: Path) -> None:
    """Three copies of the keyframe: +0.5 s with the ego 2 m further along its x axis (same log), then +5 s (a new
    scene)."""
    legacy = _legacy_from_v11(real_data / INFO, "v1")
    first = legacy["infos"][0]
    n = len(first["gt_names"])
    first["instance_tokens"] = [f"inst{i}" for i in range(n)]
    step = 2.0 * Rotation.from_quat([*first["ego2global_rotation"][1:], first["ego2global_rotation"][0]]).apply(
        [1.0, 0.0, 0.0]
    )
    later = {
        **first,
        "token": "later",
        "timestamp": first["timestamp"] + 500_000,
        "ego2global_translation": (np.array(first["ego2global_translation"]) + step).tolist(),
    }
    apart = {
        **first,
        "token": "apart",
        "timestamp": first["timestamp"] + 5_000_000,
        "instance_tokens": [f"other{i}" for i in range(n)],
    }
    legacy["infos"] = [later, apart, first]  # any order
    path = tmp_path / "three.pkl"
    path.write_bytes(pickle.dumps(legacy))
    adapter = NuScenesInfosAdapter(path, real_data / KEYFRAME)
    assert adapter.scenes() == sorted([first["token"], "apart"])
    s0, s1 = adapter.convert_scene(first["token"]).samples
    assert (s0.token, s1.token, s0.next_token, s1.prev_token, s1.frame_index) == (
        first["token"],
        "later",
        "later",
        first["token"],
        1,
    )
    assert s0.scene_token == s1.scene_token == first["token"] and s0.log_name == "n015-2018-07-24-11-22-45+0800"
    np.testing.assert_array_equal(s0.ego_future.valid, [True] + [False] * 7)
    # headings are those of horizontal directions seen from the tilted ego frame: 0 to within pitch x roll (~2e-4 rad
    # here)
    np.testing.assert_allclose(s0.ego_future.poses[0], [2.0, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(s0.ego_future.poses[0, :2], [2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(s1.ego_past.poses[-1, :2], [-2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(s0.ego.velocity, [4.0, 0.0], atol=1e-5)  # one-sided: 2 m in 0.5 s
    for box in s0.boxes:  # every object moved with the ego: 2 m further along the ego's x axis half a second later
        assert box.future.valid.tolist() == [True] + [False] * 7
        np.testing.assert_allclose(box.future.poses[0, :2], box.center[:2] + [2.0, 0.0], atol=1e-6)
        # a track keeps only the global heading of the box (tilted in the LiDAR plane here): equal to ~pitch x roll
        assert abs(np.angle(np.exp(1j * (box.future.poses[0, 2] - box.yaw)))) < 1e-3
    (alone,) = adapter.convert_scene("apart").samples
    assert alone.prev_token is None and not alone.ego_future.valid.any() and not alone.boxes[0].future.valid.any()
    # with scene tokens, entries group by them whatever their times
    for info in legacy["infos"]:
        info["scene_token"] = "sceneA"
    path.write_bytes(pickle.dumps(legacy))
    assert NuScenesInfosAdapter(path, real_data / KEYFRAME).scenes() == ["sceneA"]
    assert log_name_of("host-a017_lidar1_1236118886901125926.bin") == "host-a017"


def test_command_from_the_logged_future_and_prompt_from_the_pose_history(real_data: Path, tmp_path: Path) -> None:
    """The info pickles log neither a command nor an ego speed: the keyframe 0.5 s later, 2 m ahead and
    2.5 m to the left, makes the command ``left`` (lateral-offset rule) and the velocity (4, 5) m/s."""
    from cmmi_bench.core.prompt import COMMAND_RULE

    legacy = _legacy_from_v11(real_data / INFO, "v1")
    first = legacy["infos"][0]
    q = first["ego2global_rotation"]
    step = Rotation.from_quat([*q[1:], q[0]]).apply([2.0, 2.5, 0.0])
    later = {
        **first,
        "token": "later",
        "timestamp": first["timestamp"] + 500_000,
        "ego2global_translation": (np.array(first["ego2global_translation"]) + step).tolist(),
    }
    legacy["infos"] = [first, later]
    path = tmp_path / "two.pkl"
    path.write_bytes(pickle.dumps(legacy))
    manifest = convert(NuScenesInfosAdapter(path, real_data / KEYFRAME), tmp_path / "ds", progress=False)
    assert manifest.source["options"]["command_rule"] == COMMAND_RULE
    s0, s1 = Dataset(tmp_path / "ds").iter_samples()
    assert (s0.command.value, s1.command.value) == ("left", "unknown")  # the last keyframe has no future
    assert s0.prompt.startswith(
        "The navigation information is: left. The current position is (0.00,0.00). Current velocity is: (4.00,5.00)"
    )
    assert s1.prompt.startswith("The navigation information is: unknown.") and s1.prompt.endswith(
        "with 8 new waypoints."
    )
