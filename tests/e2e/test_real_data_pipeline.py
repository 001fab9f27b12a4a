"""End to end on the real third-party samples: convert -> train --max-steps 2 -> run -> the matching eval.

Each step is the command a user runs (in process, through the typer app), on data nobody here
wrote (``../shared/real``, read in place). Outputs must be finite and every refusal an
:class:`InputError` naming the file, field and record (the console script prints it and exits 2).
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

TOOLS = Path(__file__).resolve().parents[1] / "tools"
sys.path.insert(0, str(TOOLS))
from devkit_venvs import AV2_API, ensure_venv  # noqa: E402

KEYFRAME_INFO = Path("nuscenes_keyframe") / "n015-2018-07-24-11-22-45+0800.pkl"
AV2_ROOT = Path("argoverse2")
AV2_SPLIT = AV2_ROOT / "sensor" / "val"
STEPS = ["--max-steps", "2", "--split", "all", "--seed", "0"]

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


@pytest.mark.parametrize("name", ["talker.mcap", "only_topics.mcap"])
def test_mcap_recordings_without_driving_topics_convert_to_nothing_and_say_so(
    real_data: Path, tmp_path: Path, name: str
) -> None:
    result = CliRunner().invoke(app, ["convert", "mcap", str(real_data / "mcap" / name), str(tmp_path / "ds")])
    # the console script exits 2 on this error (tests/cli checks that mapping)
    assert isinstance(result.exception, NothingConverted) and "wrote 0 samples" in str(result.exception), result.output
