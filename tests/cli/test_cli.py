"""The command line: every command listed, real help, exit codes, stdout vs stderr."""

import json
import subprocess
import sys

import pytest

from cmmi_bench.core.store import DatasetWriter, SourceInfo

COMMANDS = [
    "convert",
    "validate",
    "info",
    "train",
    "run",
    "eval",
    "table",
    "plot",
    "models",
    "viz",
    "export-mcap",
    "demo",
    "bench",
]


def cli(*args, check_rc=None):
    proc = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", *map(str, args)], capture_output=True, text=True, timeout=120
    )
    if check_rc is not None:
        assert proc.returncode == check_rc, proc.stderr + proc.stdout
    return proc


def test_help_lists_every_command_with_help_text():
    out = cli("--help", check_rc=0).stdout
    for name in COMMANDS:
        assert name in out
    for name in COMMANDS:
        sub = cli(name, "--help", check_rc=0).stdout
        assert "Usage" in sub and len(sub.split()) > 12


@pytest.fixture
def dataset(tmp_path, scene_factory, map_factory):
    root = tmp_path / "ds"
    with DatasetWriter(root, SourceInfo("synthetic", "t")) as w:
        w.write_map("map-a", map_factory())
        for i in range(2):
            w.write_scene(f"scene-{i}", scene_factory(f"scene-{i}", n=3, seed=i))
    return root


def test_info_json_reports_counts(dataset, scene_factory):
    summary = json.loads(cli("info", dataset, "--format", "json", check_rc=0).stdout)
    expected_boxes = sum(len(s.boxes) for i in range(2) for s in scene_factory(f"scene-{i}", n=3, seed=i))
    assert summary["samples"] == 6 and summary["boxes"] == expected_boxes and summary["scenes"] == 2
    assert summary["map_elements"] == 8


@pytest.mark.parametrize("fmt", ["rich", "markdown", "latex", "csv"])
def test_info_formats(dataset, fmt):
    out = cli("info", dataset, "--format", fmt, check_rc=0).stdout
    assert "samples" in out


def test_validate_ok_and_json(dataset):
    assert "ok" in cli("validate", dataset, check_rc=0).stdout
    report = json.loads(cli("validate", dataset, "--format", "json", check_rc=0).stdout)
    assert report["ok"] is True and report["problems"] == []


def test_validate_reports_corruption_with_exit_1(dataset):
    part = next((dataset / "samples").glob("part-*.parquet"))
    part.write_bytes(part.read_bytes()[:-10])
    proc = cli("validate", dataset, check_rc=1)
    assert "sha256" in proc.stdout and "invalid" in proc.stderr


def test_bad_input_is_exit_2_on_stderr_without_traceback(tmp_path):
    proc = cli("info", tmp_path, check_rc=2)
    assert "manifest.json" in proc.stderr and "Traceback" not in proc.stderr and proc.stdout == ""


def test_open_loop_on_a_folder_that_is_not_a_dataset_is_exit_2(tmp_path):
    proc = cli(
        "eval", "nuscenes-plan", "--data", tmp_path, "--convention", "uniad", "--out", tmp_path / "o", check_rc=2
    )
    assert "manifest.json" in proc.stderr and not (tmp_path / "o").exists()
