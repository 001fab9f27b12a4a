"""The Argoverse 2 adapter on the real AV2 log: keyframes, boxes, poses and map against the raw
feather/JSON files read independently here (polars, scipy's Slerp, shapely), plus sensor
handling and bad input on small copies of that log."""

from __future__ import annotations

import doctest
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import shapely
from scipy.spatial.transform import Rotation, Slerp
from typer.testing import CliRunner

from cmmi_bench.adapters import av2 as av2_module
from cmmi_bench.adapters import av2_map
from cmmi_bench.adapters.av2 import AV2Adapter, interpolate_poses, read_pose_table
from cmmi_bench.cli.app import app
from cmmi_bench.core.conversion import NothingConverted, convert
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.validate import validate_dataset

LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


_CONVERTED: dict[Path, Dataset] = {}


@pytest.fixture
def log_dir(real_data) -> Path:
    return real_data / "argoverse2" / "sensor" / "val" / LOG_ID


@pytest.fixture
def converted(log_dir, tmp_path_factory) -> Dataset:
    """The real log converted once for the module, through ``cmmi-bench convert av2``."""
    if log_dir not in _CONVERTED:
        out = tmp_path_factory.mktemp("av2")
        result = CliRunner().invoke(app, ["convert", "av2", str(log_dir.parent), str(out)])
        assert result.exit_code == 0, result.output
        assert "1 scenes, 156 samples, 11364 boxes, 2 sensor refs" in result.stdout
        _CONVERTED[log_dir] = Dataset(out)
    return _CONVERTED[log_dir]


def _yaw(wxyz: np.ndarray) -> np.ndarray:
    """Heading of quaternions via scipy (x, y, z, w order): the z of the intrinsic ZYX Euler angles."""
    return Rotation.from_quat(wxyz[:, [1, 2, 3, 0]]).as_euler("ZYX")[:, 0]


def _link_log(src: Path, dst: Path, *, skip: tuple[str, ...] = ()) -> Path:
    """A copy of an AV2 log made of symlinks to the real files (except ``skip``, relative paths)."""
    for path in src.rglob("*"):
        rel = path.relative_to(src)
        if path.is_file() and rel.as_posix() not in skip:
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            os.symlink(path, dst / rel)
    return dst


def _few_keyframes(src: Path, dst: Path, count: int | None = None, *, with_sweeps: bool = False) -> list[int]:
    """Write an annotations.feather with only the first ``count`` timestamps of the real one, or
    only the timestamps of the real lidar sweeps (``with_sweeps``)."""
    table = pl.read_ipc(src / "annotations.feather")
    if with_sweeps:
        keep = sorted(int(p.stem) for p in (src / "sensors" / "lidar").glob("*.feather"))
    else:
        keep = table["timestamp_ns"].unique().sort()[:count].to_list()
    table.filter(pl.col("timestamp_ns").is_in(keep)).write_ipc(dst / "annotations.feather")
    return keep


# --- the real log --------------------------------------------------------------------------


def test_real_log_converts_and_validates(converted, log_dir):
    assert validate_dataset(converted.root).problems == []
    annotations = pl.read_ipc(log_dir / "annotations.feather")
    counts = converted.manifest.counts
    assert counts["scenes"] == 1 and counts["skipped"] == 0
    assert counts["samples"] == annotations["timestamp_ns"].n_unique() == 156
    assert counts["boxes"] == annotations.height == 11_364
    samples = converted.scan("samples").sort("frame_index").collect()
    assert samples["token"].to_list() == [f"{LOG_ID}_{t}" for t in annotations["timestamp_ns"].unique().sort()]
    assert set(samples["split"]) == {"val"} and set(samples["map_location"]) == {"PIT"}


def test_boxes_per_keyframe_match_annotations_feather(converted, log_dir):
    raw = pl.read_ipc(log_dir / "annotations.feather").with_row_index("row")
    ours = converted.scan("boxes").collect()
    samples = converted.scan("samples").select("token", "timestamp_us").collect()
    ours = ours.join(samples, left_on="sample_token", right_on="token")
    for ts, group in raw.group_by("timestamp_ns", maintain_order=True):
        mine = ours.filter(pl.col("timestamp_us") == ts[0] // 1000).sort("box_index")
        assert mine["track_id"].to_list() == group["track_uuid"].to_list()  # same boxes, file order
        assert mine["source_label"].to_list() == group["category"].to_list()
        assert mine["num_lidar_points"].to_list() == group["num_interior_pts"].to_list()
        np.testing.assert_array_equal(mine["center"].to_numpy(), group.select("tx_m", "ty_m", "tz_m").to_numpy())
        np.testing.assert_array_equal(
            mine["size"].to_numpy(), group.select("length_m", "width_m", "height_m").to_numpy()
        )
        np.testing.assert_allclose(
            mine["yaw"].to_numpy(), _yaw(group.select("qw", "qx", "qy", "qz").to_numpy()), atol=1e-6
        )
    assert set(ours["category"]) >= {"car", "pedestrian", "bicycle", "truck"}


def test_keyframe_poses_are_the_raw_rows(converted, log_dir):
    raw = pl.read_ipc(log_dir / "city_SE3_egovehicle.feather")
    samples = converted.scan("samples").collect()
    joined = samples.with_columns((pl.col("timestamp_us") * 1000).alias("ts")).join(
        raw, left_on="ts", right_on="timestamp_ns"
    )
    # every annotation timestamp is a pose timestamp in this log, so no keyframe interpolates
    assert joined.height == samples.height == 156
    np.testing.assert_array_equal(
        joined["ego_translation"].to_numpy(), joined.select("tx_m", "ty_m", "tz_m").to_numpy()
    )
    q = joined.select("qw", "qx", "qy", "qz").to_numpy()
    np.testing.assert_allclose(
        joined["ego_rotation"].to_numpy(), q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-15
    )


def test_pose_interpolation_agrees_with_scipy_slerp_and_lerp(log_dir):
    raw = pl.read_ipc(log_dir / "city_SE3_egovehicle.feather").sort("timestamp_ns")
    ts = raw["timestamp_ns"].to_numpy()
    rng = np.random.default_rng(0)
    query = rng.integers(ts[0], ts[-1], 400)
    t, q, valid = interpolate_poses(read_pose_table(log_dir / "city_SE3_egovehicle.feather"), query)
    assert valid.all()
    rel_ts, rel_query = (ts - ts[0]).astype(np.float64), (query - ts[0]).astype(np.float64)  # exact in float64
    expected_t = np.column_stack([np.interp(rel_query, rel_ts, raw[c].to_numpy()) for c in ("tx_m", "ty_m", "tz_m")])
    np.testing.assert_allclose(t, expected_t, atol=1e-9)
    scipy_slerp = Slerp(rel_ts, Rotation.from_quat(raw.select("qx", "qy", "qz", "qw").to_numpy()))
    mine = Rotation.from_quat(q[:, [1, 2, 3, 0]])
    angle = (scipy_slerp(rel_query).inv() * mine).magnitude()
    assert angle.max() < 1e-9
    # outside the table: invalid
    assert interpolate_poses(read_pose_table(log_dir / "city_SE3_egovehicle.feather"), [ts[0] - 1, ts[-1] + 1])[
        2
    ].tolist() == [False, False]


def test_ego_future_is_the_hand_interpolated_pose_in_the_ego_frame(converted, log_dir):
    raw = pl.read_ipc(log_dir / "city_SE3_egovehicle.feather").sort("timestamp_ns")
    ts = raw["timestamp_ns"].to_numpy()
    timestamp_us = converted.scan("samples").filter(pl.col("frame_index") == 40).collect()["timestamp_us"][0]
    sample = converted.samples([f"{LOG_ID}_{timestamp_us * 1000}"])[0]
    t0 = sample.timestamp_us * 1000
    target = t0 + 2_000_000_000  # the 4th future pose, +2.0 s
    i = int(np.searchsorted(ts, target))
    assert ts[i - 1] < target < ts[i]  # really between two rows
    a = (target - ts[i - 1]) / (ts[i] - ts[i - 1])
    xy = (1 - a) * np.array(raw.select("tx_m", "ty_m").row(i - 1)) + a * np.array(raw.select("tx_m", "ty_m").row(i))
    rotations = Rotation.from_quat(raw.select("qx", "qy", "qz", "qw").to_numpy()[[i - 1, i]])
    yaw = Slerp([0.0, 1.0], rotations)([a]).as_euler("ZYX")[0, 0]
    ego_yaw = sample.ego.pose.yaw
    d = xy - sample.ego.pose.translation[:2]
    expected = [
        np.cos(ego_yaw) * d[0] + np.sin(ego_yaw) * d[1],
        -np.sin(ego_yaw) * d[0] + np.cos(ego_yaw) * d[1],
        yaw - ego_yaw,
    ]
    assert sample.ego_future.valid.all()
    np.testing.assert_allclose(sample.ego_future.poses[3], expected, atol=1e-9)
    # the first keyframe has 0.087 s of poses before it: no valid past
    first = converted.samples([converted.scan("samples").filter(pl.col("frame_index") == 0).collect()["token"][0]])[0]
    assert not first.ego_past.valid.any()


def test_box_velocity_is_the_centred_difference_of_the_track(converted, log_dir):
    raw = pl.read_ipc(log_dir / "annotations.feather")
    poses = pl.read_ipc(log_dir / "city_SE3_egovehicle.feather")
    track = raw.filter(pl.col("category") == "REGULAR_VEHICLE")["track_uuid"][0]
    rows = raw.filter(pl.col("track_uuid") == track).sort("timestamp_ns").join(poses, on="timestamp_ns", suffix="_ego")
    assert rows.height > 3
    r = Rotation.from_quat(rows.select("qx_ego", "qy_ego", "qz_ego", "qw_ego").to_numpy())
    city = (
        r.apply(rows.select("tx_m", "ty_m", "tz_m").to_numpy())
        + rows.select("tx_m_ego", "ty_m_ego", "tz_m_ego").to_numpy()
    )
    t = rows["timestamp_ns"].to_numpy() / 1e9
    k = rows.height // 2
    v_city = (city[k + 1] - city[k - 1]) / (t[k + 1] - t[k - 1])
    expected = r[k].inv().apply(v_city)[:2]
    token = f"{LOG_ID}_{rows['timestamp_ns'][k]}:{track}"
    box = converted.scan("boxes").filter(pl.col("token") == token).collect()
    np.testing.assert_allclose(
        box["velocity"].to_numpy()[0], expected, rtol=1e-5, atol=1e-7
    )  # city-frame differences of ~5 km coordinates


def test_drivable_area_contains_the_ego_at_every_keyframe(converted, log_dir):
    archive = next((log_dir / "map").glob("log_map_archive_*.json"))
    raw = json.loads(archive.read_text())
    layers = converted.scan("map").group_by("layer").len().collect()
    by_layer = dict(zip(layers["layer"], layers["len"]))
    assert by_layer["drivable_area"] == len(raw["drivable_areas"])
    assert by_layer["ped_crossing"] == len(raw["pedestrian_crossings"])
    assert by_layer["lane"] + by_layer["lane_connector"] == len(raw["lane_segments"])
    assert by_layer["lane_connector"] == sum(bool(s["is_intersection"]) for s in raw["lane_segments"].values())
    # the drivable area built straight from the JSON, independently of the adapter
    area = shapely.union_all(
        [shapely.Polygon([(p["x"], p["y"]) for p in a["area_boundary"]]) for a in raw["drivable_areas"].values()]
    )
    ego = converted.scan("samples").collect()["ego_translation"].to_numpy()[:, :2]
    assert shapely.contains_xy(area, ego[:, 0], ego[:, 1]).all()
    stored = shapely.union_all(
        [e.geometry for e in converted.map_elements(converted.manifest.tables["map"][0].key, layers=["drivable_area"])]
    )
    assert shapely.contains_xy(stored, ego[:, 0], ego[:, 1]).all()
    assert abs(stored.area - area.area) < 1e-6 * area.area


def test_lidar_refs_are_exactly_the_sweeps_on_disk(converted, log_dir):
    sensors = converted.scan("sensors").collect()
    sweeps = sorted(p.name for p in (log_dir / "sensors" / "lidar").glob("*.feather"))
    assert sorted(Path(p).name for p in sensors["path"]) == sweeps and set(sensors["channel"]) == {"lidar"}
    for path in sensors["path"]:
        assert (converted.sensor_root / path).is_file()


# --- sensors on small copies of the log ------------------------------------------------------


def test_require_sensors_names_the_missing_sweep(log_dir, tmp_path):
    log = _link_log(log_dir, tmp_path / "val" / LOG_ID, skip=("annotations.feather",))
    stamps = _few_keyframes(log_dir, log, 3)
    adapter = AV2Adapter(tmp_path, require_sensors=True)
    with pytest.raises(InputError) as err:
        adapter.convert_scene(f"val/{LOG_ID}")
    assert err.value.path.endswith(f"sensors/lidar/{stamps[0]}.feather") and err.value.record == f"{LOG_ID}_{stamps[0]}"
    # the default leaves the sweep (and the cameras, which have no images here) out, keeps the keyframe and says so
    scene = AV2Adapter(tmp_path).convert_scene(f"val/{LOG_ID}")
    assert [len(s.sensors) for s in scene.samples] == [0, 0, 0]
    cameras = pl.read_ipc(log_dir / "calibration" / "intrinsics.feather")["sensor_name"].to_list()
    expected = {(f"{LOG_ID}_{ts}", channel) for ts in stamps for channel in ["lidar", *cameras]}
    assert {(a.sample_token, a.channel) for a in scene.absent_sensors} == expected
    assert f"val/{LOG_ID}/sensors/lidar/{stamps[0]}.feather" in {a.path for a in scene.absent_sensors}


def test_absent_sensors_are_counted_in_the_manifest(converted, log_dir):
    """Every keyframe without its sweep, and every calibrated camera without an image, per channel."""
    keyframes = pl.read_ipc(log_dir / "annotations.feather")["timestamp_ns"].unique().to_list()
    sweeps = {int(p.stem) for p in (log_dir / "sensors" / "lidar").glob("*.feather")}
    cameras = pl.read_ipc(log_dir / "calibration" / "intrinsics.feather")["sensor_name"].to_list()
    assert not (log_dir / "sensors" / "cameras").exists()  # the real sample ships no images
    absent = {a["channel"]: a["keyframes"] for a in converted.manifest.absent_sensors}
    assert absent == {"lidar": len(set(keyframes) - sweeps), **{c: len(keyframes) for c in cameras}}
    assert converted.manifest.counts["absent_sensors"] == sum(absent.values())


def test_the_dataset_root_holding_sensor_splits_is_accepted(log_dir, tmp_path):
    log = _link_log(log_dir, tmp_path / "av2" / "sensor" / "val" / LOG_ID, skip=("annotations.feather",))
    stamps = _few_keyframes(log_dir, log, 2)
    adapter = AV2Adapter(tmp_path / "av2")
    assert adapter.scenes() == [f"sensor/val/{LOG_ID}"]
    manifest = convert(adapter, tmp_path / "ds", progress=False)
    assert manifest.counts["samples"] == len(stamps) and manifest.counts["skipped"] == 0
    assert set(Dataset(tmp_path / "ds").scan("samples").collect()["split"]) == {"val"}


def test_a_conversion_that_writes_nothing_exits_2_with_the_reasons(log_dir, tmp_path):
    (tmp_path / "empty").mkdir()
    none_found = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", "convert", "av2", str(tmp_path / "empty"), str(tmp_path / "ds")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert none_found.returncode == 2 and none_found.stdout == "" and none_found.stderr.startswith("error:")
    assert "wrote 0 samples" in none_found.stderr and "no scenes found" in none_found.stderr
    # every log skipped (--require-sensors on logs without their sweeps): the reason is quoted
    log = _link_log(log_dir, tmp_path / "val" / LOG_ID, skip=("annotations.feather",))
    stamps = _few_keyframes(log_dir, log, 2)
    result = CliRunner().invoke(
        app, ["convert", "av2", str(tmp_path / "val"), str(tmp_path / "ds2"), "--require-sensors"]
    )
    assert isinstance(result.exception, NothingConverted) and result.exception.exit_code == 2, result.output
    assert f"{stamps[0]}.feather" in str(result.exception) and "1 skipped as bad input" in str(result.exception)


def test_log_without_annotations_takes_keyframes_at_its_sweeps(log_dir, tmp_path):
    _link_log(log_dir, tmp_path / "test" / LOG_ID, skip=("annotations.feather",))
    scene = AV2Adapter(tmp_path).convert_scene(f"test/{LOG_ID}")
    sweeps = sorted(int(p.stem) for p in (log_dir / "sensors" / "lidar").glob("*.feather"))
    assert [s.timestamp_us * 1000 for s in scene.samples] == sweeps
    assert all(s.boxes == () and s.split == "test" and len(s.sensors) == 1 for s in scene.samples)


def test_truncated_sweep_is_an_error(log_dir, tmp_path):
    sweep = sorted((log_dir / "sensors" / "lidar").glob("*.feather"))[0]
    log = _link_log(log_dir, tmp_path / LOG_ID, skip=(f"sensors/lidar/{sweep.name}", "annotations.feather"))
    _few_keyframes(log_dir, log, with_sweeps=True)
    (log / "sensors" / "lidar" / sweep.name).write_bytes(sweep.read_bytes()[:5000])
    with pytest.raises(InputError, match="truncated") as err:
        AV2Adapter(log).convert_scene(LOG_ID)
    assert err.value.path.endswith(sweep.name)


def test_nearest_camera_image_within_tolerance_is_attached(log_dir, tmp_path):
    log = _link_log(log_dir, tmp_path / LOG_ID, skip=("annotations.feather",))
    stamps = _few_keyframes(log_dir, log, with_sweeps=True)
    jpeg = b"\xff\xd8" + b"\x00" * 16 + b"\xff\xd9"
    folder = log / "sensors" / "cameras" / "ring_front_center"
    folder.mkdir(parents=True)
    near, far = stamps[0] + 20_000_000, stamps[1] + 70_000_000  # 20 ms and 70 ms away
    for ts in (stamps[0] - 40_000_000, near, far):
        (folder / f"{ts}.jpg").write_bytes(jpeg)
    scene = AV2Adapter(log).convert_scene(LOG_ID)
    cams = [[r for r in s.sensors if r.modality.value == "camera"] for s in scene.samples]
    assert [len(c) for c in cams] == [1, 0] and [len(s.sensors) for s in scene.samples] == [2, 1]  # + the lidar sweeps
    ref = cams[0][0]
    assert ref.path == f"{LOG_ID}/sensors/cameras/ring_front_center/{near}.jpg" and ref.timestamp_us == near // 1000
    intrinsics = (
        pl.read_ipc(log_dir / "calibration" / "intrinsics.feather")
        .filter(pl.col("sensor_name") == "ring_front_center")
        .row(0, named=True)
    )
    assert (ref.width, ref.height) == (intrinsics["width_px"], intrinsics["height_px"])
    assert ref.intrinsics[0, 0] == intrinsics["fx_px"] and ref.intrinsics[1, 2] == intrinsics["cy_px"]
    extrinsics = pl.read_ipc(log_dir / "calibration" / "egovehicle_SE3_sensor.feather").filter(
        pl.col("sensor_name") == "ring_front_center"
    )
    np.testing.assert_allclose(ref.sensor_to_ego.translation, extrinsics.select("tx_m", "ty_m", "tz_m").to_numpy()[0])
    with pytest.raises(InputError, match="within 50 ms"):
        AV2Adapter(log, require_sensors=True).convert_scene(LOG_ID)


# --- bad input -------------------------------------------------------------------------------


def test_unknown_category_and_missing_column_name_file_and_record(log_dir, tmp_path):
    log = _link_log(log_dir, tmp_path / LOG_ID, skip=("annotations.feather",))
    table = pl.read_ipc(log_dir / "annotations.feather").head(50)
    table.with_columns(pl.lit("SPACESHIP").alias("category")).write_ipc(log / "annotations.feather")
    with pytest.raises(InputError) as err:
        AV2Adapter(log).convert_scene(LOG_ID)
    assert (
        err.value.field == "category"
        and err.value.record == "SPACESHIP"
        and err.value.path.endswith("annotations.feather")
    )
    table.drop("num_interior_pts").write_ipc(log / "annotations.feather")
    with pytest.raises(InputError) as err:
        AV2Adapter(log).convert_scene(LOG_ID)
    assert err.value.field == "num_interior_pts"


@pytest.mark.parametrize("points", [2**31, 2**40, -1, 2.5])
def test_a_point_count_the_schema_cannot_hold_names_file_field_and_record(log_dir, tmp_path, points):
    """num_interior_pts goes into an int32 column of counts: beyond int32, negative or fractional is bad input."""
    log = _link_log(log_dir, tmp_path / "val" / LOG_ID, skip=("annotations.feather",))
    table = pl.read_ipc(log_dir / "annotations.feather").head(50)
    if isinstance(points, float):
        table = table.with_columns(pl.col("num_interior_pts").cast(pl.Float64))
    table = table.with_columns(
        pl.when(pl.int_range(pl.len()) == 7)
        .then(points)
        .otherwise(pl.col("num_interior_pts"))
        .alias("num_interior_pts")
    )
    table.write_ipc(log / "annotations.feather")
    row = table.row(7, named=True)
    result = CliRunner().invoke(app, ["convert", "av2", str(tmp_path / "val"), str(tmp_path / "ds"), "--strict"])
    err = result.exception
    assert isinstance(err, InputError), result.output
    assert err.path == str(log / "annotations.feather") and err.field == "num_interior_pts"
    assert err.record == f"{row['timestamp_ns']}/{row['track_uuid']}" and err.got == str(points)


def test_bad_scene_is_skipped_and_reported_unless_strict(log_dir, tmp_path):
    log = _link_log(log_dir, tmp_path / "src" / "val" / LOG_ID, skip=("city_SE3_egovehicle.feather",))
    (log / "city_SE3_egovehicle.feather").write_bytes(b"not arrow")
    manifest = convert(AV2Adapter(tmp_path / "src"), tmp_path / "out", progress=False)
    assert manifest.counts["scenes"] == 0 and manifest.skipped[0]["scene"] == f"val/{LOG_ID}"
    assert "city_SE3_egovehicle.feather" in manifest.skipped[0]["reason"]
    with pytest.raises(InputError):
        convert(AV2Adapter(tmp_path / "src"), tmp_path / "out2", strict=True, progress=False)


def test_pose_table_rejects_non_unit_quaternions(tmp_path):
    pl.DataFrame(
        {
            "timestamp_ns": [0, 1],
            "qw": [1.0, 2.0],
            "qx": [0.0, 0.0],
            "qy": [0.0, 0.0],
            "qz": [0.0, 0.0],
            "tx_m": [0.0, 1.0],
            "ty_m": [0.0, 0.0],
            "tz_m": [0.0, 0.0],
        }
    ).write_ipc(tmp_path / "p.feather")
    with pytest.raises(InputError, match="unit quaternion") as err:
        read_pose_table(tmp_path / "p.feather")
    assert err.value.record == 1


def test_docstring_examples_run():
    for module in (av2_module, av2_map):
        assert doctest.testmod(module, raise_on_error=False).failed == 0
