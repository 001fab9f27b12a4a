"""`--executor ray` against the local executor: the same datasets and the same NAVSIM scores.

One local Ray instance (2 CPUs, no dashboard) serves the whole module: starting one costs
seconds. The executors reuse an instance that is already running and leave it running.
"""

from __future__ import annotations

import json
import operator
import os
import sys
from pathlib import Path

import polars as pl
import pytest
import ray
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.errors import MissingExtra
from cmmi_bench.core.executors import WORKER_THREAD_VARIABLES, LocalExecutor, RayExecutor
from cmmi_bench.core.store import MANIFEST_FILE, DatasetWriter
from cmmi_bench.metrics.navsim.dataset import evaluate
from cmmi_bench.metrics.protocols import NavsimVersion
from cmmi_bench.synth.adapter import SyntheticAdapter
from cmmi_bench.synth.world import SynthConfig

# 2 scenes of 6.5 s: enough 2 Hz history and future for NAVSIM scenes; tiny camera images
SCENES, SEED, DURATION, IMAGE = 2, 4, 6.5, (32, 24)
CONFIG = SynthConfig(duration_s=DURATION, event_share=1.0, image_width=IMAGE[0], image_height=IMAGE[1])


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_dataset(tmp_path_factory) -> Path:
    """The synthetic dataset converted in this process (the local executor)."""
    root = tmp_path_factory.mktemp("local") / "ds"
    convert(SyntheticAdapter(SCENES, SEED, CONFIG), root, executor=LocalExecutor(1), progress=False)
    return root


def _files(root: Path) -> dict[str, bytes]:
    """Every file of a dataset folder by relative path; the manifest without its creation time."""
    files = {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    manifest = json.loads(files.pop(MANIFEST_FILE))
    manifest.pop("created_utc")
    files[MANIFEST_FILE] = json.dumps(manifest, sort_keys=True).encode()
    return files


def test_ray_keeps_order_and_raises_the_tasks_own_error(local_ray):
    # 7 items through at most 4 tasks in flight (2 per CPU): refilled as tasks finish
    assert RayExecutor().map(operator.add, 10, list(range(7))) == [10 + i for i in range(7)]
    assert sorted(RayExecutor().imap_unordered(operator.mul, 3, [1, 2, 5])) == [3, 6, 15]
    with pytest.raises(ZeroDivisionError) as raised:
        RayExecutor().map(operator.truediv, 1.0, [1.0, 0.0])
    assert type(raised.value) is ZeroDivisionError  # not Ray's wrapper: the CLI maps errors by type
    assert ray.is_initialized()  # an instance the executor did not start stays up


def test_cli_convert_on_ray_writes_the_same_bytes(local_ray, local_dataset, tmp_path):
    out = tmp_path / "ray"
    args = [
        "convert",
        "synthetic",
        str(out),
        "--scenes",
        str(SCENES),
        "--seed",
        str(SEED),
        "--duration",
        str(DURATION),
        "--event-share",
        "1",
        "--image-size",
        f"{IMAGE[0]}x{IMAGE[1]}",
        "--executor",
        "ray",
    ]
    done = CliRunner().invoke(app, args)
    assert done.exit_code == 0, done.output
    ray_files, local_files = _files(out), _files(local_dataset)
    # parts of 4 tables per scene and map, camera and LiDAR payloads, the manifest
    assert any(name.startswith("payloads/") for name in ray_files) and len(ray_files) > 4 * SCENES
    assert sorted(ray_files) == sorted(local_files)
    assert ray_files == local_files


def test_ray_resumes_an_interrupted_conversion(local_ray, local_dataset, tmp_path):
    out = tmp_path / "ray"
    adapter = SyntheticAdapter(SCENES, SEED, CONFIG)
    first = adapter.scenes()[0]
    scene = adapter.convert_scene(first)
    writer = DatasetWriter(out, adapter.source_info(), sensor_root=adapter.sensor_root)
    for map_id, elements in scene.maps.items():
        writer.write_map(map_id, elements)
    for rel, data in scene.payloads.items():
        writer.add_payload(rel, data)
    writer.write_scene(first, scene.samples)  # no commit: the journal stays, as after a crash
    assert not (out / MANIFEST_FILE).exists()
    manifest = convert(adapter, out, executor=RayExecutor(), progress=False)
    assert manifest.scenes == tuple(sorted(adapter.scenes()))
    assert _files(out) == _files(local_dataset)


def test_navsim_eval_on_ray_in_chunks_equals_local(local_ray, local_dataset, tmp_path):
    local = evaluate(local_dataset, None, None, NavsimVersion.V2)
    scenes = local.summary()["scenes"]
    assert scenes > 4  # more chunks than one
    out = tmp_path / "ray"
    args = [
        "eval",
        "navsim",
        "--data",
        str(local_dataset),
        "--pred",
        "expert",
        "--version",
        "v2",
        "--out",
        str(out),
        "--executor",
        "ray",
        "--chunk-scenes",
        "3",
    ]
    done = CliRunner().invoke(app, args)
    assert done.exit_code == 0, done.output
    report = json.loads((out / "metrics.json").read_text())
    assert report["summary"] == local.summary()
    assert pl.read_parquet(out / "per_sample.parquet").equals(local.per_scene())


def test_address_without_ray_is_a_usage_error(tmp_path):
    done = CliRunner().invoke(app, ["convert", "synthetic", str(tmp_path / "x"), "--scenes", "1", "--address", "auto"])
    assert done.exit_code == 2
    assert not (tmp_path / "x").exists()


def test_ray_missing_is_reported_before_anything_is_written(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the ray extra were not installed
    done = CliRunner().invoke(app, ["convert", "synthetic", str(tmp_path / "x"), "--scenes", "1", "--executor", "ray"])
    assert isinstance(done.exception, MissingExtra)  # main() turns it into exit code 2
    assert not (tmp_path / "x").exists()


def test_local_workers_start_with_one_math_thread_unless_the_environment_says(monkeypatch):
    for name in WORKER_THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    seen = LocalExecutor(2).map(os.getenv, "OPENBLAS_NUM_THREADS", ["unset", "unset"])
    assert seen == ["1", "1"]
    assert LocalExecutor(2).map(os.getenv, "MKL_NUM_THREADS", ["unset"]) == ["3"]  # the user's choice stays
    assert "OPENBLAS_NUM_THREADS" not in os.environ  # this process's environment is left as it was
