"""`validate` flags each broken invariant, by name, and passes clean data."""

import dataclasses

import numpy as np
import polars as pl
import pytest
import shapely

from cmmi_bench.core.schema import MapElement
from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.core.validate import validate_dataset


def _write(root, scene, elements=None):
    with DatasetWriter(root, SourceInfo("synthetic", "t")) as w:
        if elements:
            w.write_map(elements[0].map_id, elements)
        w.write_scene(scene[0].scene_token, scene)


def _checks(root):
    return {p.check for p in validate_dataset(root).problems}


def test_clean_dataset_passes(tmp_path, scene_factory, map_factory):
    _write(tmp_path, scene_factory(), map_factory())
    report = validate_dataset(tmp_path)
    assert report.ok and report.checks_run > 20


def _rewrite_part(root, table, edit):
    """Edit a stored part in place, keeping its manifest checksum valid, to reach the invariant checks."""
    import json

    from cmmi_bench.core.atomic import sha256_file

    ds = Dataset(root)
    part = ds.part_paths(table)[0]
    edit(pl.read_parquet(part)).write_parquet(part)
    manifest = json.loads((root / "manifest.json").read_text())
    for p in manifest["tables"][table]:
        p["sha256"] = sha256_file(root / p["path"])
    (root / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    "table, edit, check",
    [
        (
            "samples",
            lambda f: f.with_columns(pl.col("ego_rotation").arr.eval(pl.element() * 2.0)),
            "ego_rotation not a unit quaternion",
        ),
        (
            "samples",
            lambda f: f.with_columns(pl.lit(float("nan")).alias("ego_yaw_rate")),
            "ego velocity/acceleration/yaw rate not finite",
        ),
        ("samples", lambda f: f.with_columns(pl.lit("nowhere").alias("next_token")), "next_token points to no sample"),
        ("samples", lambda f: f.with_columns(pl.col("token").first().alias("token")), "duplicate token"),
        (
            "samples",
            lambda f: f.with_columns(pl.lit("turn-around").alias("command")),
            "command not left/straight/right/unknown",
        ),
        ("samples", lambda f: f.with_columns(pl.lit("other-map").alias("map_id")), "map_id not in the map table"),
        ("boxes", lambda f: f.with_columns(pl.lit("ufo").alias("category")), "category not in the unified taxonomy"),
        ("boxes", lambda f: f.with_columns(pl.col("size").arr.eval(pl.element() * 0.0)), "size not in (0, 60] m"),
        ("boxes", lambda f: f.with_columns(pl.lit("ghost").alias("sample_token")), "sample_token points to no sample"),
        (
            "sensors",
            lambda f: f.with_columns(pl.lit(None, dtype=f.schema["intrinsics"]).alias("intrinsics")),
            "camera without intrinsics or image size",
        ),
        (
            "map",
            lambda f: f.with_columns(pl.lit("lane_divider").alias("layer")),
            "geometry type does not fit the layer (lines vs polygons)",
        ),
    ],
)
def test_each_broken_invariant_is_named(tmp_path, scene_factory, map_factory, table, edit, check):
    scene = [s for s in scene_factory(n=4, seed=5)]
    assert any(s.boxes for s in scene)
    _write(tmp_path, scene, map_factory())
    _rewrite_part(tmp_path, table, edit)
    assert check in _checks(tmp_path)


def test_prev_next_must_be_reciprocal(tmp_path, scene_factory):
    scene = scene_factory(n=3)
    scene[2] = dataclasses.replace(scene[2], prev_token=scene[0].token)
    _write(tmp_path, scene)
    assert "prev_token's sample does not point back with next_token" in _checks(tmp_path)


def test_missing_part_file(tmp_path, scene_factory):
    _write(tmp_path, scene_factory())
    Dataset(tmp_path).part_paths("sensors")[0].unlink()
    assert "part file missing" in _checks(tmp_path)


def test_truncated_part_file(tmp_path, scene_factory):
    _write(tmp_path, scene_factory())
    part = Dataset(tmp_path).part_paths("samples")[0]
    part.write_bytes(part.read_bytes()[:100])
    assert {"not a readable Parquet file", "sha256 differs from the manifest"} <= _checks(tmp_path)


def test_non_finite_map_geometry(tmp_path, scene_factory):
    bad = MapElement("map-a", "bad", "walkway", shapely.Polygon([(0, 0), (1, 0), (np.inf, 1)]))
    _write(tmp_path, scene_factory(), [bad])
    assert "geometry has non-finite coordinates" in _checks(tmp_path)


def test_problem_reports_examples_and_counts(tmp_path, scene_factory):
    _write(tmp_path, scene_factory(n=3))
    _rewrite_part(tmp_path, "samples", lambda f: f.with_columns(pl.lit("zzz").alias("dataset")))
    (problem,) = [p for p in validate_dataset(tmp_path).problems if p.check.startswith("dataset")]
    assert problem.count == 3 and problem.file.startswith("samples/part-")
    assert "scene-0-t0" in str(problem)
