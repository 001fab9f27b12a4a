"""``export-mcap``: the Foxglove file it writes, and the way back through the MCAP adapter.

The round trip compares the samples read back against the dataset's own samples field by
field; the Foxglove checks read the written file with the ``mcap`` library and ``json``
alone, against the field lists of Foxglove's published schemas (docs.foxglove.dev).
"""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from cmmi_bench.adapters.mcap import McapAdapter, TopicRole, list_topics
from cmmi_bench.cli.app import app
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import PredictedBox, Prediction, RunInfo, write_run
from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.core.validate import validate_dataset
from cmmi_bench.render.mcap_export import export_mcap
from cmmi_bench.sensors.image import encode_jpeg
from cmmi_bench.sensors.point_cloud import encode_pcd_bin

SYNTHETIC = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
TWO_SCENES = ["synthetic-0-00000", "synthetic-0-00003"]

#: Top-level fields of the Foxglove schemas written (docs.foxglove.dev/docs/visualization/message-schemas).
FOXGLOVE_FIELDS = {
    "foxglove.FrameTransforms": {"transforms"},
    "foxglove.PointCloud": {"timestamp", "frame_id", "pose", "point_stride", "fields", "data"},
    "foxglove.CompressedImage": {"timestamp", "frame_id", "data", "format"},
    "foxglove.CameraCalibration": {"timestamp", "frame_id", "width", "height", "distortion_model", "D", "K", "R", "P"},
    "foxglove.SceneUpdate": {"deletions", "entities"},
}
FRAME_TRANSFORM_FIELDS = {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
SCENE_ENTITY_FIELDS = {
    "timestamp",
    "frame_id",
    "id",
    "lifetime",
    "frame_locked",
    "metadata",
    "arrows",
    "cubes",
    "spheres",
    "cylinders",
    "lines",
    "triangles",
    "texts",
    "models",
}


def assert_close(a, b, path: str = "sample", *, skip: frozenset[str] = frozenset()) -> None:
    """Field-by-field equality: floats to 1e-9 (angles modulo 2 pi), everything else exactly."""
    if hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b), path
        for f in fields(a):
            if f.name not in skip:
                assert_close(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}", skip=skip)
    elif isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close(x, y, f"{path}[{i}]", skip=skip)
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.shape == b.shape, path
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, atol=1e-9, rtol=0, equal_nan=True, err_msg=path)
        else:
            np.testing.assert_array_equal(b, a, err_msg=path)
    elif isinstance(a, float):
        if path.endswith(".yaw"):
            assert abs((a - b + np.pi) % (2 * np.pi) - np.pi) < 1e-9, path
        else:
            assert (a != a and b != b) or abs(a - b) < 1e-9, path
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def test_synthetic_dataset_exports_and_converts_back_to_equal_samples(tmp_path):
    original = Dataset(SYNTHETIC)
    out = tmp_path / "two.mcap"
    summary = export_mcap(SYNTHETIC, out, scenes=TWO_SCENES, progress=False)
    expected = [s for s in original.iter_samples() if s.scene_token in TWO_SCENES]
    assert (summary.scenes, summary.samples, summary.skipped_sensors) == (2, len(expected), ())
    assert not list(tmp_path.glob(".*tmp*"))  # the temporary file was renamed into place
    adapter = McapAdapter(out)
    assert adapter.scenes() == TWO_SCENES  # a file with several exported scenes is split back into them
    manifest = convert(adapter, tmp_path / "back", progress=False)
    assert manifest.counts["samples"] == len(expected) and manifest.counts["skipped"] == 0
    assert validate_dataset(tmp_path / "back").ok
    back = Dataset(tmp_path / "back")
    got = list(back.iter_samples())
    assert [s.token for s in got] == [s.token for s in expected]
    for a, b in zip(expected, got):
        assert_close(a, b, a.token)  # every field: ids, timestamps, ego, trajectories, boxes, sensors (paths too)
        for ref in a.sensors:  # and the sensor files themselves, byte for byte
            assert (back.sensor_root / ref.path).read_bytes() == (original.sensor_root / ref.path).read_bytes()
    for map_id in {s.map_id for s in expected}:
        assert back.map_elements(map_id) == original.map_elements(map_id)


@pytest.fixture
def rich_dataset(tmp_path, scene_factory, map_factory) -> Path:
    """Two scenes of :func:`make_scene` (NaN velocities, lights, random box futures), with sensor
    files under a separate sensor root; both scenes share their timestamps."""
    sensors = tmp_path / "sensors"
    root = tmp_path / "rich"
    rng = np.random.default_rng(3)
    with DatasetWriter(root, SourceInfo("synthetic", "t"), sensor_root=sensors) as w:
        w.write_map("map-a", map_factory())
        for i in range(2):
            scene = scene_factory(f"scene-{i}", n=3, seed=i)
            for s in scene:
                (sensors / "cam").mkdir(parents=True, exist_ok=True)
                (sensors / "lidar").mkdir(parents=True, exist_ok=True)
                (sensors / f"cam/{s.token}.jpg").write_bytes(
                    encode_jpeg(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))
                )
                (sensors / f"lidar/{s.token}.pcd.bin").write_bytes(
                    encode_pcd_bin(rng.normal(size=(50, 5)).astype(np.float32))
                )
            w.write_scene(f"scene-{i}", scene)
    return root


def test_every_box_and_sample_field_survives_the_round_trip(rich_dataset, tmp_path):
    with pytest.raises(InputError, match="overlap"):  # two scenes at the same times cannot share a pose stream
        export_mcap(rich_dataset, tmp_path / "both.mcap", progress=False)
    assert not (tmp_path / "both.mcap").exists()
    with pytest.raises(InputError, match="nope"):
        export_mcap(rich_dataset, tmp_path / "x.mcap", scenes=["nope"], progress=False)
    export_mcap(rich_dataset, tmp_path / "one.mcap", scenes=["scene-1"], progress=False)
    convert(McapAdapter(tmp_path / "one.mcap"), tmp_path / "back", progress=False)
    original, back = Dataset(rich_dataset), Dataset(tmp_path / "back")
    expected = [s for s in original.iter_samples() if s.scene_token == "scene-1"]
    got = list(back.iter_samples())
    assert any(np.isnan(b.velocity).any() for s in expected for b in s.boxes)
    for a, b in zip(expected, got, strict=True):
        # this fixture's trajectories are random, not its keyframes' motion: the pose stream cannot carry them;
        # sensors are copied into the dataset, so only their paths change
        assert_close(a, b, a.token, skip=frozenset({"ego_past", "ego_future", "path"}))
        for ra, rb in zip(a.sensors, b.sensors):
            assert (back.sensor_root / rb.path).read_bytes() == (original.sensor_root / ra.path).read_bytes()
    assert back.map_elements("map-a") == original.map_elements("map-a")


def read_messages(path: Path) -> tuple[dict[str, str], list[tuple[str, int, dict]]]:
    """(topic -> schema name, [(topic, log time, decoded JSON)]) read with mcap's reader and json only."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        schemas = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        assert all(ch.message_encoding == "json" for ch in summary.channels.values())
        msgs = [(ch.topic, m.log_time, json.loads(m.data)) for _, ch, m in reader.iter_messages()]
    return {t: s.name for t, s in schemas.items()}, msgs


def test_export_writes_foxglove_messages_with_predictions(tmp_path):
    ds = Dataset(SYNTHETIC)
    samples = [s for s in ds.iter_samples() if s.scene_token == TWO_SCENES[0]]
    rng = np.random.default_rng(0)
    preds = []
    for s in samples[:5]:
        cands = rng.normal(size=(3, 8, 3))
        boxes = (
            PredictedBox((10.0, 2.0, 0.8), (4.5, 1.9, 1.6), 0.3, (1.0, 0.0), "car", 0.9),
            PredictedBox((-5.0, 3.0, 0.9), (0.6, 0.6, 1.8), -1.0, (0.0, 0.0), "pedestrian", 0.4),
        )
        preds.append(Prediction(s.token, cands[0], cands, np.array([0.7, 0.2, 0.1]), boxes))
    run = write_run(tmp_path / "run", RunInfo(model="test"), preds)
    out = tmp_path / "pred.mcap"
    summary = export_mcap(SYNTHETIC, out, predictions=run, scenes=[TWO_SCENES[0]], progress=False)
    assert summary.predictions == 5
    schemas, msgs = read_messages(out)
    assert schemas["/tf"] == "foxglove.FrameTransforms" and schemas["/lidar"] == "foxglove.PointCloud"
    assert (
        schemas["/cam/front"] == "foxglove.CompressedImage"
        and schemas["/cam/front/calibration"] == "foxglove.CameraCalibration"
    )
    assert {schemas[t] for t in ("/gt/boxes", "/pred/boxes", "/plan", "/map")} == {"foxglove.SceneUpdate"}
    for topic, _, msg in msgs:
        if schemas[topic] in FOXGLOVE_FIELDS:
            assert set(msg) == FOXGLOVE_FIELDS[schemas[topic]], topic
        if schemas[topic] == "foxglove.FrameTransforms":
            assert all(set(tf) == FRAME_TRANSFORM_FIELDS for tf in msg["transforms"])
        if schemas[topic] == "foxglove.SceneUpdate":
            assert all(set(e) == SCENE_ENTITY_FIELDS for e in msg["entities"])
    by_time = {}
    for topic, t, msg in msgs:
        by_time.setdefault((topic, t), msg)
    for s in samples:
        ns = s.timestamp_us * 1000
        ego = next(tf for tf in by_time[("/tf", ns)]["transforms"] if tf["child_frame_id"] == "base_link")
        assert ego["parent_frame_id"] == "map"
        np.testing.assert_array_equal([ego["translation"][k] for k in "xyz"], s.ego.pose.translation)
        np.testing.assert_array_equal([ego["rotation"][k] for k in "wxyz"], s.ego.pose.rotation)
        assert len(by_time[("/gt/boxes", ns)]["entities"]) == len(s.boxes)
    for p, s in zip(preds, samples):
        ns = s.timestamp_us * 1000
        lines = by_time[("/plan", ns)]["entities"][0]["lines"]
        plan = np.array([[pt["x"], pt["y"]] for pt in lines[-1]["points"]])
        np.testing.assert_allclose(plan, np.vstack([[0.0, 0.0], p.trajectory[:, :2]]))
        assert len(lines) == 4  # three candidates, then the chosen plan
        cubes = [e["cubes"][0] for e in by_time[("/pred/boxes", ns)]["entities"]]
        np.testing.assert_allclose(
            [[c["pose"]["position"][k] for k in "xyz"] for c in cubes], [b.center for b in p.boxes]
        )
        assert [e["metadata"] for e in by_time[("/pred/boxes", ns)]["entities"]][1] == [
            {"key": "category", "value": "pedestrian"},
            {"key": "score", "value": "0.4"},
        ]
    # reading the file back takes the ground truth, not the predictions or drawings
    roles = {t.topic: t.role for t in list_topics([out])}
    assert (
        roles["/gt/boxes"] is TopicRole.boxes
        and roles["/pred/boxes"] is None
        and roles["/plan"] is None
        and roles["/map"] is None
    )


def test_cli_export_then_convert(rich_dataset, tmp_path):
    runner = CliRunner()
    out = tmp_path / "s.mcap"
    result = runner.invoke(app, ["export-mcap", str(rich_dataset), str(out), "--scene", "scene-0"])
    assert result.exit_code == 0, result.output
    assert "3 samples" in result.stdout
    result = runner.invoke(
        app, ["convert", "mcap", str(out), str(tmp_path / "ds"), "--rate", "2", "--topic", "lidar=/lidar", "--strict"]
    )
    assert result.exit_code == 0, result.output
    assert "/gt/boxes" in result.stderr and Dataset(tmp_path / "ds").manifest.counts["samples"] == 3
    truncated = tmp_path / "bad" / "cut.mcap"
    truncated.parent.mkdir()
    truncated.write_bytes(out.read_bytes()[:-100])
    result = runner.invoke(app, ["convert", "mcap", str(truncated.parent), str(tmp_path / "bad_ds"), "--strict"])
    assert isinstance(result.exception, InputError) and str(truncated) in str(
        result.exception
    )  # main() turns it into exit code 2
    result = runner.invoke(app, ["convert", "mcap", str(out), str(tmp_path / "ds2"), "--topic", "sonar=/x"])
    assert result.exit_code == 2


def test_a_lidar_sweep_of_any_stored_format_exports(tmp_path, scene_factory):
    """An AV2 feather sweep (written here with polars) goes out as the .pcd.bin layout and comes back equal."""
    import polars as pl

    from cmmi_bench.sensors.point_cloud import decode_point_cloud

    (sample,) = scene_factory(n=1)
    points = np.array([[1.5, -2.0, 0.25, 40.0, 3.0], [12.0, 4.5, -1.0, 200.0, 17.0]], dtype=np.float32)
    sweep = tmp_path / "sensors" / "lidar" / "0.feather"
    sweep.parent.mkdir(parents=True)
    pl.DataFrame(
        {
            "x": pl.Series(points[:, 0], dtype=pl.Float16),
            "y": pl.Series(points[:, 1], dtype=pl.Float16),
            "z": pl.Series(points[:, 2], dtype=pl.Float16),
            "intensity": pl.Series(points[:, 3].astype(np.uint8)),
            "laser_number": pl.Series(points[:, 4].astype(np.uint8)),
        }
    ).write_ipc(sweep)
    lidar = next(r for r in sample.sensors if r.modality.value == "lidar")
    sample = replace(sample, sensors=(replace(lidar, path="lidar/0.feather", format="feather"),))
    with DatasetWriter(tmp_path / "ds", SourceInfo("synthetic", "t"), sensor_root=tmp_path / "sensors") as w:
        w.write_scene(sample.scene_token, [sample])
    summary = export_mcap(tmp_path / "ds", tmp_path / "x.mcap", progress=False)
    assert summary.skipped_sensors == ()
    convert(McapAdapter(tmp_path / "x.mcap"), tmp_path / "back", progress=False)
    back = Dataset(tmp_path / "back")
    ref = next(back.iter_samples()).lidar
    assert ref.format == "pcd.bin"
    np.testing.assert_array_equal(decode_point_cloud(back.sensor_root / ref.path, ref.format), points)
