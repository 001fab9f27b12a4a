"""End to end on the real third-party samples: convert -> train --max-steps 2 -> run -> the matching eval.

Each step is the command a user runs (in process, through the typer app), on data nobody here
wrote (``../shared/real``, read in place). Outputs must be finite and every refusal an
:class:`InputError` naming the file, field and record (the console script prints it and exits 2).
The real samples hold no NAVSIM sensor data; a NAVSIM / OpenScene-layout log is written here
instead, with its sensor files in their real formats (``tests/tools/openscene_sensors.py``).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.conversion import NothingConverted
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.metric_report import read_report
from cmmi_bench.core.predictions import read_predictions
from cmmi_bench.core.store import Dataset
from cmmi_bench.sensors.point_cloud import decode_point_cloud

TESTS = Path(__file__).resolve().parents[1]
TOOLS = TESTS / "tools"
sys.path[:0] = [str(TOOLS), str(TESTS / "adapters")]
from devkit_venvs import AV2_API, ensure_venv  # noqa: E402
from openscene_sensors import write_sensor_blobs  # noqa: E402
from test_navsim import make_frame, write_log  # noqa: E402
from test_nuplan_map import build_test_map  # noqa: E402

KEYFRAME_INFO = Path("nuscenes_keyframe") / "n015-2018-07-24-11-22-45+0800.pkl"
AV2_ROOT = Path("argoverse2")
AV2_SPLIT = AV2_ROOT / "sensor" / "val"
STEPS = ["--max-steps", "2", "--split", "all", "--seed", "0"]
#: frames of the written NAVSIM log: three navtest scenes (4 history + 10 future frames each)
NAVSIM_FRAMES = 16

pytestmark = pytest.mark.slow


def _ok(*args: object) -> str:
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, f"{' '.join(map(str, args[:2]))} failed:\n{result.output}\n{result.exception!r}"
    return result.output


def _finite_run(run: Path) -> None:
    frame = read_predictions(run)
    assert frame.height > 0
    trajectories = np.asarray(frame["trajectory"].to_list(), dtype=np.float64)
    assert np.isfinite(trajectories).all()


def _finite_summary(out: Path, keys: tuple[str, ...]) -> dict[str, float]:
    summary = json.loads((out / "metrics.json").read_text())["summary"]
    for key in keys:
        assert isinstance(summary[key], float | int) and math.isfinite(summary[key]), (key, summary[key])
    return summary


def test_nuscenes_keyframe_trains_runs_and_is_scored(real_data: Path, tmp_path: Path) -> None:
    data, train, run = tmp_path / "ds", tmp_path / "train", tmp_path / "run"
    _ok("convert", "nuscenes-infos", real_data / KEYFRAME_INFO, data)
    _ok("train", "--model", "cmmi", "--data", data, "--out", train, *STEPS)
    _ok("run", "--data", data, "--checkpoint", train / "checkpoints" / "last.pt", "--out", run, "--steps", "2")
    _finite_run(run)
    _ok("eval", "nuscenes-det", "--gt", data, "--pred", run, "--out", tmp_path / "det")
    _finite_summary(tmp_path / "det", ("mean_ap", "nd_score"))
    _ok("eval", "nuscenes-plan", "--data", data, "--pred", run, "--convention", "uniad", "--out", tmp_path / "plan")


def test_av2_log_without_camera_refuses_full_cmmi_and_trains_lidar_only(real_data: Path, tmp_path: Path) -> None:
    """The real AV2 log has LiDAR (two sweeps) and no camera images: full CMMI is refused with an
    error naming the sample and the front camera; the lidar-only ablation trains and runs, the
    keyframes without a sweep fed zeros and counted in train.json."""
    data = tmp_path / "ds"
    _ok("convert", "av2", real_data / AV2_ROOT, data)
    full = CliRunner().invoke(
        app, ["train", "--model", "cmmi", "--data", str(data), "--out", str(tmp_path / "full"), *STEPS]
    )
    # the console script turns an InputError into its message on stderr and exit 2
    assert isinstance(full.exception, InputError), full.output
    assert "ring_front_center" in str(full.exception) and "front_camera" in str(full.exception)
    train, run = tmp_path / "lidar", tmp_path / "run"
    _ok(
        "train",
        "--model",
        "cmmi",
        "--ablation",
        "lidar-only",
        "--allow-missing-sensors",
        "--data",
        data,
        "--out",
        train,
        *STEPS,
    )
    missing = json.loads((train / "train.json").read_text())["missing_sensors"]
    assert missing, "the keyframes without a sweep are counted"
    _ok(
        "run",
        "--data",
        data,
        "--ablation",
        "lidar-only",
        "--allow-missing-sensors",
        "--checkpoint",
        train / "checkpoints" / "last.pt",
        "--out",
        run,
        "--steps",
        "2",
    )
    _finite_run(run)
    det = tmp_path / "det"
    _ok("eval", "av2-det", "--gt", data, "--pred", run, "--dataset-dir", real_data / AV2_SPLIT, "--out", det)
    _finite_summary(det, ("map", "mate", "mase", "maoe", "cds"))
    # the tables scored, as eval wrote them, load in av2-api's own evaluate, which scores them alike
    runner = [
        str(ensure_venv(AV2_API)),
        str(TOOLS / "av2_detection_runner.py"),
        str(det),
        "2",
        str(real_data / AV2_SPLIT),
    ]
    proc = subprocess.run(runner, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-4000:]
    official = json.loads((det / "official.json").read_text())
    assert official["rounded"] == read_report(det).extra["av2_table"]


def test_navsim_log_with_openscene_pcd_clouds_trains_runs_and_is_scored(tmp_path: Path) -> None:
    """A NAVSIM log (OpenScene pickle, nuPlan map GeoPackage) whose LiDAR files are OpenScene's
    merged binary ``.pcd`` clouds and whose cameras are 1920 x 1080 JPEGs: every frame keeps its
    sensors, the loader decodes them (no zeros fed) and the run is scored by eval navsim v1 and v2."""
    frames = [make_frame(i) for i in range(NAVSIM_FRAMES)]
    maps = build_test_map(tmp_path / "maps")
    logs = write_log(tmp_path / "navsim_logs" / "navtest", frames)
    blobs = tmp_path / "sensor_blobs" / "navtest"
    written = write_sensor_blobs(blobs, frames)
    data, train, run = tmp_path / "ds", tmp_path / "train", tmp_path / "run"
    _ok(
        "convert",
        "navsim",
        logs,
        data,
        "--maps",
        maps,
        "--sensor-blobs",
        blobs,
        "--scene-filter",
        "navtest",
        "--require-sensors",
    )
    dataset = Dataset(data)
    samples = list(dataset.iter_samples())
    assert len(samples) == NAVSIM_FRAMES
    for sample in samples[:2]:
        lidar = sample.lidar
        assert lidar is not None and lidar.format == "pcd"
        points = decode_point_cloud(dataset.sensor_root / lidar.path, lidar.format, record=sample.token)
        assert points.shape == (written[lidar.path], 5) and np.isfinite(points).all()
    _ok("train", "--model", "cmmi", "--data", data, "--out", train, *STEPS)
    missing = json.loads((train / "train.json").read_text())["missing_sensors"]
    assert missing["front_camera"] == missing["reference_lidar"] == 0 and missing["samples"] == NAVSIM_FRAMES
    _ok(
        "run",
        "--data",
        data,
        "--checkpoint",
        train / "checkpoints" / "last.pt",
        "--out",
        run,
        "--steps",
        "2",
        "--navtest",
    )
    _finite_run(run)
    scenes = NAVSIM_FRAMES - 13  # one scene per start frame with 13 frames after it
    for version, score in (("v1", "pdms"), ("v2", "epdms")):
        _ok("eval", "navsim", "--data", data, "--pred", run, "--version", version, "--out", tmp_path / version)
        summary = _finite_summary(tmp_path / version, (score, "nc", "dac", "ep", "ttc"))
        assert summary["scenes"] == scenes


@pytest.mark.parametrize("name", ["talker.mcap", "only_topics.mcap"])
def test_mcap_recordings_without_driving_topics_convert_to_nothing_and_say_so(
    real_data: Path, tmp_path: Path, name: str
) -> None:
    result = CliRunner().invoke(app, ["convert", "mcap", str(real_data / "mcap" / name), str(tmp_path / "ds")])
    # the console script exits 2 on this error (tests/cli checks that mapping)
    assert isinstance(result.exception, NothingConverted) and "wrote 0 samples" in str(result.exception), result.output
