"""The dataset store: round trips, lazy reads, the local map, atomic commits, resume and resplits."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import shapely

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import MapLayer
from cmmi_bench.core.store import MANIFEST_FILE, Dataset, DatasetWriter, SourceInfo, resplit
from cmmi_bench.core.validate import validate_dataset

SOURCE = SourceInfo("synthetic", "test-1", options={"seed": 0})


def _write(root, scenes, maps=()):
    with DatasetWriter(root, SOURCE) as w:
        for elements in maps:
            w.write_map(elements[0].map_id, elements)
        for samples in scenes:
            w.write_scene(samples[0].scene_token, samples)
    return Dataset(root)


def test_round_trip_samples_boxes_sensors_and_map(tmp_path, scene_factory, map_factory):
    scenes = [scene_factory(f"scene-{i}", n=4, seed=i) for i in range(3)]
    elements = map_factory()
    ds = _write(tmp_path, scenes, [elements])
    # scenes come back sorted by id, samples in stored order, every field equal
    assert list(ds.iter_samples()) == [s for scene in scenes for s in scene]
    assert ds.manifest.counts["samples"] == 12
    assert ds.manifest.counts["boxes"] == sum(len(s.boxes) for sc in scenes for s in sc)
    assert ds.map_elements("map-a") == sorted(
        elements, key=lambda e: [x.element_id for x in elements].index(e.element_id)
    )
    assert validate_dataset(tmp_path).ok


def test_random_access_by_token_and_unknown_token(tmp_path, scene_factory):
    scenes = [scene_factory(f"scene-{i}", n=3, seed=i) for i in range(2)]
    ds = _write(tmp_path, scenes)
    wanted = [scenes[1][2].token, scenes[0][0].token]
    assert ds.samples(wanted) == [scenes[1][2], scenes[0][0]]
    with pytest.raises(KeyError):
        ds.sample("nope")


def test_scan_is_lazy_and_typed(tmp_path, scene_factory):
    ds = _write(tmp_path, [scene_factory(n=5)])
    lazy = ds.scan("boxes")
    assert isinstance(lazy, pl.LazyFrame)
    counts = lazy.group_by("sample_token").len().collect()
    assert counts["len"].sum() == ds.manifest.counts["boxes"]
    assert ds.scan("map").collect().height == 0  # no map written: an empty, typed frame


def test_local_map_crops_and_moves_into_the_ego_frame(tmp_path, scene_factory, map_factory):
    from cmmi_bench.core.geometry import quaternion_from_yaw
    from cmmi_bench.core.schema import EgoState, Pose, Sample

    ds = _write(tmp_path, [scene_factory()], [map_factory()])
    # an ego at global (50, -1.75) facing -x (yaw pi): lane-2's centreline lies along its x axis
    ego = EgoState(Pose([50.0, -1.75, 0.0], quaternion_from_yaw(np.pi)), (0, 0), (0, 0), 0.0)
    sample = Sample("q", "synthetic", "val", "s", "l", "m", 0, 0, ego, map_id="map-a")
    local = {e.element_id: e for e in ds.local_map(sample, radius=60.0)}
    assert "far-0" not in local and "lane-2" in local
    line = np.asarray(local["lane-2"].centerline.coords)
    # global x = 100 is 50 m behind this ego, global x = 0 is 50 m ahead
    np.testing.assert_allclose(line, [[50.0, 0.0], [-50.0, 0.0]], atol=1e-9)
    assert {e.layer for e in ds.local_map(sample, 60.0, layers=[MapLayer.lane])} == {MapLayer.lane}


def test_corrupted_table_is_caught_by_checksum(tmp_path, scene_factory):
    _write(tmp_path, [scene_factory()])
    part = next((tmp_path / "boxes").glob("part-*.parquet"))
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    report = validate_dataset(tmp_path)
    assert not report.ok
    assert any(p.check == "sha256 differs from the manifest" for p in report.problems)


def test_wrong_schema_is_caught(tmp_path, scene_factory):
    ds = _write(tmp_path, [scene_factory()])
    part = ds.part_paths("samples")[0]
    frame = pl.read_parquet(part).with_columns(pl.col("frame_index").cast(pl.Float64)).drop("prompt")
    frame.write_parquet(part)
    problems = validate_dataset(tmp_path).problems
    checks = {p.check for p in problems}
    assert "schema differs from the sample schema" in checks
    assert "sha256 differs from the manifest" in checks


def test_missing_or_foreign_manifest_is_an_input_error(tmp_path):
    with pytest.raises(InputError, match="manifest.json"):
        Dataset(tmp_path)
    (tmp_path / MANIFEST_FILE).write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(InputError, match="field 'format'"):
        Dataset(tmp_path)
    (tmp_path / MANIFEST_FILE).write_text("{ truncated")
    with pytest.raises(InputError, match="valid JSON"):
        Dataset(tmp_path)


def test_rewrite_replaces_generation_and_removes_old_parts(tmp_path, scene_factory):
    _write(tmp_path, [scene_factory("a", seed=1)])
    first = {p.name for p in tmp_path.glob("*/part-*.parquet")}
    with DatasetWriter(tmp_path, SourceInfo("synthetic", "test-2")) as w:
        w.write_scene("b", scene_factory("b", seed=2))
    ds = Dataset(tmp_path)
    assert ds.manifest.generation == 1 and ds.manifest.scenes == ("b",)
    assert not first & {p.name for p in tmp_path.glob("*/part-*.parquet")}


def test_resplit_changes_only_the_split_and_records_why(tmp_path, scene_factory):
    ds = _write(tmp_path, [scene_factory("a", seed=1), scene_factory("b", seed=2)])
    before = {s.token: s for s in ds.iter_samples()}
    others = {name: ds.manifest.tables[name] for name in ("boxes", "sensors", "map")}
    old_samples = ds.part_paths("samples")
    chosen = sorted(before)[:3]
    manifest = resplit(tmp_path, {t: "navtest" for t in chosen}, {"rule": "these three", "counts": {"kept": 3}})
    after = Dataset(tmp_path)
    assert manifest.generation == ds.manifest.generation + 1 and after.manifest.curation == {
        "rule": "these three",
        "counts": {"kept": 3},
    }
    assert {name: after.manifest.tables[name] for name in others} == others  # untouched
    assert not any(p.exists() for p in old_samples)
    for sample in after.iter_samples():
        was = before[sample.token]
        assert sample.split == ("navtest" if sample.token in chosen else was.split)
        assert sample == dataclasses.replace(was, split=sample.split)
    assert validate_dataset(tmp_path).ok
    _write(tmp_path, [scene_factory("a", seed=1)])  # converting again starts without a curation
    assert Dataset(tmp_path).manifest.curation is None


def test_failed_write_leaves_previous_dataset_readable(tmp_path, scene_factory):
    _write(tmp_path, [scene_factory("a", seed=1)])
    before = list(Dataset(tmp_path).iter_samples())
    with pytest.raises(RuntimeError):
        with DatasetWriter(tmp_path, SourceInfo("synthetic", "test-2")) as w:
            w.write_scene("b", scene_factory("b", seed=2))
            raise RuntimeError("converter crashed")
    assert list(Dataset(tmp_path).iter_samples()) == before
    assert validate_dataset(tmp_path).ok


# A conversion in a child process, slow enough to be killed midway. Scenes are a pure
# function of their index, so an uninterrupted run is the reference.
_CHILD = r"""
import sys, time
import numpy as np
from cmmi_bench.core.schema import Sample, EgoState, Pose, Box3D
from cmmi_bench.core.store import DatasetWriter, SourceInfo
root, version, delay = sys.argv[1], sys.argv[2], float(sys.argv[3])
def scene(i):
    rng = np.random.default_rng(i)
    out = []
    for k in range(3):
        boxes = tuple(Box3D(f"{i}-{k}-{j}", f"t{j}", "car", "vehicle.car", rng.uniform(-20, 20, 3), (4.0, 2.0, 1.5),
                            float(rng.uniform(-3, 3)), rng.normal(size=2)) for j in range(4))
        out.append(Sample(f"s{i}-{k}", "synthetic", "train", f"scene-{i:03d}", "log", "town", 10**15 + k * 500000, k,
                          EgoState(Pose(rng.normal(size=3), (1, 0, 0, 0)), (1.0, 0.0), (0.0, 0.0), 0.0),
                          prev_token=f"s{i}-{k-1}" if k else None, next_token=f"s{i}-{k+1}" if k < 2 else None,
                          boxes=boxes))
    return out
with DatasetWriter(root, SourceInfo("synthetic", version)) as w:
    done = w.done()
    for i in range(12):
        if f"scene-{i:03d}" in done:
            continue
        w.write_scene(f"scene-{i:03d}", scene(i))
        print("wrote", i, flush=True)
        time.sleep(delay)
"""


def _run_child(root: Path, version: str, delay: float) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(root), version, str(delay)], stdout=subprocess.PIPE, text=True
    )


def _table_bytes(root: Path) -> dict[str, list[bytes]]:
    ds = Dataset(root)
    return {t: [p.read_bytes() for p in ds.part_paths(t)] for t in ("samples", "boxes", "sensors", "map")}


def test_sigkill_midway_then_resume_is_identical_to_uninterrupted(tmp_path):
    reference, target = tmp_path / "reference", tmp_path / "target"
    assert _run_child(reference, "v2", 0.0).wait(timeout=120) == 0

    # an earlier, complete dataset sits in the target folder
    assert _run_child(target, "v1", 0.0).wait(timeout=120) == 0
    previous = list(Dataset(target).iter_samples())

    child = _run_child(target, "v2", 0.3)
    for _ in range(4):  # let it finish a few scenes, then kill it without warning
        child.stdout.readline()
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    time.sleep(0.05)

    # the previous dataset is untouched and valid: the killed run never reached its commit
    assert list(Dataset(target).iter_samples()) == previous
    assert validate_dataset(target).ok

    resumed = _run_child(target, "v2", 0.0)
    out, _ = resumed.communicate(timeout=120)
    assert resumed.returncode == 0
    assert 0 < out.count("wrote") < 12  # it skipped the finished scenes
    assert _table_bytes(target) == _table_bytes(reference)
    assert validate_dataset(target).ok
    assert not list(target.glob(".*tmp-*")) and not list(target.glob("*/.*tmp-*"))


def test_payloads_are_copied_into_self_contained_datasets(tmp_path, scene_factory):
    src = tmp_path / "img.jpg"
    src.write_bytes(b"\xff\xd8jpeg")
    with DatasetWriter(tmp_path / "ds", SOURCE) as w:
        rel = w.add_payload("cam/img.jpg", src)
        w.write_scene("scene-0", scene_factory())
    ds = Dataset(tmp_path / "ds")
    assert (ds.sensor_root / rel).read_bytes() == b"\xff\xd8jpeg"
    with pytest.raises(ValueError):
        DatasetWriter(tmp_path / "other", SOURCE, sensor_root=tmp_path).add_payload("x", b"")


def test_map_geometry_round_trips_exactly(tmp_path, map_factory):
    elements = map_factory()
    with DatasetWriter(tmp_path, SOURCE) as w:
        w.write_map("map-a", elements)
    back = {e.element_id: e for e in Dataset(tmp_path).map_elements("map-a")}
    for e in elements:
        assert back[e.element_id] == e
        assert shapely.equals_exact(back[e.element_id].geometry, e.geometry, 0.0)


def test_a_schema_1_0_dataset_without_sensor_roles_reads_and_validates(tmp_path, scene_factory):
    """Schema 1.1 added the sensors' ``role`` column; a 1.0 dataset gets its channels' default roles."""
    from cmmi_bench.core.atomic import sha256_file

    scene = scene_factory(n=2)
    ds = _write(tmp_path, [scene])
    manifest = json.loads((tmp_path / MANIFEST_FILE).read_text())
    for part in manifest["tables"]["sensors"]:  # what a 1.0 writer wrote: no role column
        path = tmp_path / part["path"]
        pl.read_parquet(path).drop("role").write_parquet(path)
        part["sha256"] = sha256_file(path)
    manifest["schema_version"] = "1.0.0"
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(manifest))
    old = Dataset(tmp_path)
    assert ds.manifest.schema_version == "1.1.0" and list(old.iter_samples()) == scene  # roles from the channels
    assert (
        old.sample(scene[1].token).front_camera.channel == "CAM_FRONT"
        and old.samples([scene[0].token])[0].lidar.channel == "LIDAR_TOP"
    )
    assert old.scan("sensors").collect()["role"].null_count() == 4
    report = validate_dataset(tmp_path)
    assert report.ok, report.problems
