"""nuScenes open-loop inputs from a converted dataset: frames, grid layouts, and the CLI path."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from typer.testing import CliRunner

from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.geometry import quaternion_from_yaw
from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
from cmmi_bench.core.schema import FUTURE_STEPS, Box3D, EgoState, MapElement, Pose, Sample, SensorRef, Trajectory
from cmmi_bench.core.store import Dataset, DatasetWriter, SourceInfo
from cmmi_bench.metrics import open_loop
from cmmi_bench.metrics.open_loop_inputs import occupancy_grid, road_mask

STEP_S = 0.5
T = np.arange(1, FUTURE_STEPS + 1) * STEP_S


def _box(x: float, y: float, category: str = "car", length: float = 4.0, width: float = 2.0) -> Box3D:
    still = np.tile([x, y, 0.0], (FUTURE_STEPS, 1))
    return Box3D(
        f"b-{x}-{y}",
        f"trk-{x}-{y}",
        category,
        category,
        [x, y, 0.8],
        [length, width, 1.6],
        0.0,
        [0.0, 0.0],
        future=Trajectory(still, np.ones(FUTURE_STEPS, bool)),
    )


def _sample(token: str, boxes: tuple[Box3D, ...], future_y: float, lidar_x: float = 0.0) -> Sample:
    future = np.column_stack([5.0 * T, np.full(FUTURE_STEPS, future_y), np.zeros(FUTURE_STEPS)])
    return Sample(
        token=token,
        dataset="synthetic",
        split="val",
        scene_token="scene",
        log_name="log",
        map_location="town",
        timestamp_us=0,
        frame_index=0,
        ego=EgoState(Pose([100.0, 50.0, 0.0], quaternion_from_yaw(0.0)), [5.0, 0.0], [0.0, 0.0], 0.0),
        map_id="m",
        ego_future=Trajectory(future, np.ones(FUTURE_STEPS, bool)),
        boxes=boxes,
        sensors=(SensorRef("LIDAR_TOP", "lidar", "l.bin", "pcd.bin", 0, Pose([lidar_x, 0.0, 1.8], [1.0, 0, 0, 0])),),
    )


@pytest.mark.parametrize(
    ("convention", "inside", "outside"),
    [
        ("uniad", (110, 100), (100, 100)),  # row = (forward + 50) / 0.5, col = (50 - left) / 0.5
        ("vad", (90, 100), (110, 100)),  # rows flipped: row 0 is 50 m ahead
        ("bev-planner", (500, 550), (500, 500)),  # row = (left + 50) / 0.1, col = (forward + 50) / 0.1
    ],
)
def test_a_box_ahead_lands_in_each_layout(convention: str, inside: tuple[int, int], outside: tuple[int, int]) -> None:
    spec = open_loop.convention_spec(convention)
    grid = occupancy_grid(_sample("s", (_box(5.0, 0.0),), 0.0), spec, np.zeros(2))
    assert grid.shape == (6, spec.grid_size, spec.grid_size)
    assert grid[:, inside[0], inside[1]].all() and not grid[:, outside[0], outside[1]].any()
    # 4 m x 2 m: the filled area is the box's, to a pixel along each edge
    area = grid[0].sum() * spec.resolution_m**2
    assert 8.0 <= area <= (4 + 2 * spec.resolution_m) * (2 + 2 * spec.resolution_m)


def test_occupancy_keeps_the_conventions_categories() -> None:
    pedestrian = (_box(5.0, 0.0, "pedestrian", 0.6, 0.6),)
    assert not occupancy_grid(_sample("s", pedestrian, 0.0), open_loop.convention_spec("uniad"), np.zeros(2)).any()
    assert occupancy_grid(_sample("s", pedestrian, 0.0), open_loop.convention_spec("vad"), np.zeros(2)).any()


def _dataset(root: Path) -> Dataset:
    samples = [
        _sample("blocked", (_box(12.0, 0.0),), future_y=4.0, lidar_x=1.0),
        _sample("free", (), future_y=0.0, lidar_x=1.0),
    ]
    road = [
        MapElement("m", "rb-0", "road_boundary", shapely.LineString([(50.0, 58.0), (200.0, 58.0)])),
        MapElement("m", "da-0", "drivable_area", shapely.box(50.0, 40.0, 200.0, 58.0)),
    ]
    with DatasetWriter(root, SourceInfo("synthetic", "open-loop-test")) as writer:
        writer.write_scene("scene", samples)
        writer.write_map("m", road)
        writer.commit()
    return Dataset(root)


def test_road_masks_come_from_the_map(tmp_path: Path) -> None:
    dataset = _dataset(tmp_path / "ds")
    sample = dataset.sample("free")
    boundary = road_mask(dataset, sample, open_loop.convention_spec("bev-planner"), np.zeros(2))
    drivable = road_mask(dataset, sample, open_loop.convention_spec("omnidrive"), np.zeros(2))
    assert boundary[580, :].any() and not boundary[560, :].any()  # the line 8 m to the left: row (8 + 50) / 0.1
    assert drivable[500, 500] and not drivable[700, 500]  # on the road at the origin, off it 20 m to the left
    assert road_mask(dataset, sample, open_loop.convention_spec("uniad"), np.zeros(2)) is None


def test_cli_scores_a_run_that_drives_through_a_parked_car(tmp_path: Path) -> None:
    _dataset(tmp_path / "ds")
    straight = np.column_stack([5.0 * T, np.zeros(FUTURE_STEPS), np.zeros(FUTURE_STEPS)])
    write_run(
        tmp_path / "run", RunInfo(model="straight"), [Prediction("blocked", straight), Prediction("free", straight)]
    )
    result = CliRunner().invoke(
        eval_app,
        [
            "nuscenes-plan",
            "--convention",
            "uniad",
            "--data",
            str(tmp_path / "ds"),
            "--pred",
            str(tmp_path / "run"),
            "--out",
            str(tmp_path / "out"),
        ],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "metrics.json").read_text())["summary"]
    # Independently: the car spans x 10..14 m; the ego box (centre 0.5 m ahead, 4.084 m long) at
    # 5 m/s reaches it at 2.0 s (x = 10) and still overlaps at 3.0 s (x = 15), not at 1.0 s (x = 5).
    # The logged ego swerved 4 m left, so its box never collides (UniAD's GT exclusion is moot).
    assert (summary["collision_1s"], summary["collision_2s"], summary["collision_3s"]) == (0.0, 50.0, 50.0)
    # L2: 4 m lateral on "blocked" at every step, 0 on "free"
    assert summary["l2_1s"] == pytest.approx(2.0) and summary["l2_avg"] == pytest.approx(2.0)


def test_cli_scores_the_logged_expert_without_pred(tmp_path: Path) -> None:
    _dataset(tmp_path / "ds")
    result = CliRunner().invoke(
        eval_app,
        ["nuscenes-plan", "--convention", "omnidrive", "--data", str(tmp_path / "ds"), "--out", str(tmp_path / "out")],
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["summary"]["l2_avg"] == 0.0 and metrics["inputs"]["samples"] == 2
    assert metrics["summary"]["intersection_avg"] == 0.0
