"""BEV segmentation from a converted dataset and a run: resampling, the CLI path, and the Argoverse 2
ground truth on the real AV2 log against its raw files read here (polars, scipy, shapely)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import shapely
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
from cmmi_bench.core.rasterize import BevGrid, rasterize_av2
from cmmi_bench.core.schema import Box3D
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.taxonomy import AV2_CLASSES, NUSCENES_MAP_CLASSES, ClassSet
from cmmi_bench.metrics.bev_seg_inputs import grid_pose, ground_truth, resample

DATA = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
#: a run grid whose cell centres are BEVFusion's pixel centres (-50 + 0.5 i): resampling is the identity
ALIGNED = {
    "x_min": -50.25,
    "x_max": 49.75,
    "y_min": -50.25,
    "y_max": 49.75,
    "resolution": 0.5,
    "classes": list(reversed(NUSCENES_MAP_CLASSES)),
    "shape": [6, 200, 200],
}


def test_resampling_an_aligned_grid_is_the_identity_and_outside_is_zero() -> None:
    probs = np.random.default_rng(0).random((6, 200, 200)).astype(np.float32)
    np.testing.assert_array_equal(resample(probs, ALIGNED, BevGrid(), (0.0, 0.0, 0.0)), probs)
    small = {**ALIGNED, "x_min": -10.25, "x_max": 9.75, "y_min": -10.25, "y_max": 9.75, "shape": [6, 40, 40]}
    out = resample(probs[:, :40, :40], small, BevGrid(), (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(out[:, 80:120, 80:120], probs[:, :40, :40])
    assert not out[:, :80].any() and not out[:, 120:].any()


def test_resampling_follows_the_grid_pose() -> None:
    # a single hot cell 10 m ahead of the ego; a grid frame turned by 90 deg sees it 10 m to its right
    probs = np.zeros((1, 200, 200), np.float32)
    probs[0, 120, 100] = 1.0  # centre x = -50.25 + 0.5 * 120.5 = 10.0, y = 0.0
    turned = resample(probs, {**ALIGNED, "shape": [1, 200, 200]}, BevGrid(), (0.0, 0.0, np.pi / 2))
    i, j = np.unravel_index(np.argmax(turned[0]), turned.shape[1:])
    assert (i, j) == (100, 80) and turned[0, i, j] == pytest.approx(1.0, abs=1e-5)  # x = 0 m, y = -10 m


def _oracle_run(dataset: Dataset, run: Path, tokens: list[str]) -> None:
    """A run whose arrays are the ground truth itself, on the aligned grid, classes reversed."""
    (run / "bev_seg").mkdir(parents=True)
    predictions = []
    for sample in dataset.samples(tokens):
        gt = ground_truth(dataset, sample)
        # stored on the ego-aligned run grid: undo the lidar pose by rasterising at the origin instead
        assert grid_pose(sample) == pytest.approx((grid_pose(sample)[0], 0.0, 0.0))
        np.save(run / "bev_seg" / f"{sample.token}.npy", gt[::-1].astype(np.float16))
        predictions.append(
            Prediction(sample.token, sample.ego_future.poses, bev_seg_path=f"bev_seg/{sample.token}.npy")
        )
    shift = grid_pose(dataset.sample(tokens[0]))[0]
    info = {**ALIGNED, "x_min": ALIGNED["x_min"] + shift, "x_max": ALIGNED["x_max"] + shift}
    write_run(run, RunInfo(model="oracle", bev_seg=info), predictions)


def test_an_oracle_run_scores_one_on_every_class_present(tmp_path: Path) -> None:
    dataset = Dataset(DATA)
    tokens = dataset.scan("samples").select("token").collect()["token"].to_list()[:6]
    _oracle_run(dataset, tmp_path / "run", tokens)
    result = CliRunner().invoke(
        eval_app, ["bev-seg", "--gt", str(DATA), "--pred", str(tmp_path / "run"), "--out", str(tmp_path / "out")]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "metrics.json").read_text())["summary"]
    present = {
        c for s in dataset.samples(tokens) for c, m in zip(NUSCENES_MAP_CLASSES, ground_truth(dataset, s)) if m.any()
    }
    assert present  # the synthetic map has drivable area and dividers at least
    for name in NUSCENES_MAP_CLASSES:
        assert summary[f"iou_{name}"] == pytest.approx(1.0 if name in present else 0.0, abs=1e-6), name


def test_a_run_without_bev_arrays_is_refused(tmp_path: Path) -> None:
    write_run(tmp_path / "run", RunInfo(model="no-seg"), [Prediction("t", np.zeros((8, 3)))])
    from cmmi_bench.metrics.bev_seg_inputs import iter_run_batches

    with pytest.raises(InputError, match="bev_seg"):
        next(iter_run_batches(Dataset(DATA), tmp_path / "run"))


# --------------------------------------------------------------------------------------
# Argoverse 2 ground truth on the real log, against the raw files read independently here
# --------------------------------------------------------------------------------------

AV2_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"
#: a pixel decided by more than this from a polygon's boundary (m) must agree with point-in-polygon:
#: rounding a vertex to a pixel moves it <= 0.35 m, OpenCV's outline adds <= 1 px more
DECIDED_M = 0.75
_AV2: dict[Path, Path] = {}


@pytest.fixture
def av2_log(real_data: Path) -> Path:
    return real_data / "argoverse2" / "sensor" / "val" / AV2_LOG


@pytest.fixture
def av2_dataset(av2_log: Path, tmp_path_factory) -> Dataset:
    """The real log through ``cmmi-bench convert av2``, once per session."""
    if av2_log not in _AV2:
        out = tmp_path_factory.mktemp("av2-bev")
        result = CliRunner().invoke(app, ["convert", "av2", str(av2_log.parent), str(out)])
        assert result.exit_code == 0, result.output
        _AV2[av2_log] = out
    return Dataset(_AV2[av2_log])


def _cell_centres() -> tuple[np.ndarray, np.ndarray]:
    """(200, 200) x and y (m) of BEVFusion's pixel centres: pixel i at -50 + 0.5 i (module docstring)."""
    centres = -50.0 + 0.5 * np.arange(200)
    return np.meshgrid(centres, centres, indexing="ij")


def _assert_decided_cells_agree(mask: np.ndarray, area: shapely.Geometry, x: np.ndarray, y: np.ndarray) -> int:
    """Cells farther than DECIDED_M from the area's boundary are set exactly when inside; returns how many were
    checked."""
    inside = shapely.contains_xy(area, x, y)
    far = shapely.distance(area.boundary, shapely.points(x, y)) > DECIDED_M
    np.testing.assert_array_equal(mask[far], inside[far])
    return int(far.sum())


def _raw_footprints(annotations: pl.DataFrame) -> list[shapely.Polygon]:
    """Each cuboid's ground footprint: its bottom corners rotated by the full quaternion (scipy), x/y kept."""
    from scipy.spatial.transform import Rotation

    rows = annotations.select("qw", "qx", "qy", "qz", "tx_m", "ty_m", "length_m", "width_m").to_numpy()
    unit = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float) / 2
    polygons = []
    for qw, qx, qy, qz, tx, ty, length, width in rows:
        local = np.column_stack([unit[:, 0] * length, unit[:, 1] * width, np.zeros(4)])
        corners = Rotation.from_quat([qx, qy, qz, qw]).apply(local)[:, :2] + [tx, ty]
        polygons.append(shapely.Polygon(corners))
    return polygons


@pytest.mark.parametrize("frame_index", [0, 80, 155])
def test_av2_ground_truth_matches_point_in_polygon_on_the_raw_log(
    av2_dataset: Dataset, av2_log: Path, frame_index: int
) -> None:
    from scipy.spatial.transform import Rotation

    token = av2_dataset.scan("samples").filter(pl.col("frame_index") == frame_index).collect()["token"][0]
    sample = av2_dataset.sample(token)
    timestamp_ns = int(token.rsplit("_", 1)[1])
    label = ground_truth(av2_dataset, sample, classes=ClassSet.av2)
    assert label.shape == (6, 200, 200) and label.dtype == bool
    x, y = _cell_centres()  # the grid frame is the egovehicle frame: AV2 sweeps are stored in it

    # drivable: the JSON's drivable_areas in the city frame; cell centres moved there by the raw pose row
    archive = json.loads(next((av2_log / "map").glob("log_map_archive_*.json")).read_text())
    drivable = shapely.union_all(
        [shapely.Polygon([(p["x"], p["y"]) for p in a["area_boundary"]]) for a in archive["drivable_areas"].values()]
    )
    pose = (
        pl.read_ipc(av2_log / "city_SE3_egovehicle.feather")
        .filter(pl.col("timestamp_ns") == timestamp_ns)
        .row(0, named=True)
    )
    rotation = Rotation.from_quat([pose["qx"], pose["qy"], pose["qz"], pose["qw"]])
    city = rotation.apply(np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])) + [
        pose["tx_m"],
        pose["ty_m"],
        pose["tz_m"],
    ]
    checked = _assert_decided_cells_agree(label[0], drivable, city[:, 0].reshape(x.shape), city[:, 1].reshape(x.shape))
    assert checked > 0.9 * x.size and 0.05 * x.size < label[0].sum() < 0.95 * x.size

    # objects: annotations.feather's cuboids of each class's AV2 categories at this timestamp
    annotations = pl.read_ipc(av2_log / "annotations.feather").filter(pl.col("timestamp_ns") == timestamp_ns)
    categories = {
        "bicycle": ["BICYCLE"],
        "stop_sign": ["STOP_SIGN"],
        "pedestrian": ["PEDESTRIAN"],
        "bollard": ["BOLLARD"],
        "vehicle": [
            "REGULAR_VEHICLE",
            "LARGE_VEHICLE",
            "BUS",
            "BOX_TRUCK",
            "TRUCK",
            "VEHICULAR_TRAILER",
            "TRUCK_CAB",
            "SCHOOL_BUS",
            "ARTICULATED_BUS",
        ],  # av2-api's LCA["VEHICLE"]
    }
    patch = shapely.box(-50 + DECIDED_M, -50 + DECIDED_M, 49.5 - DECIDED_M, 49.5 - DECIDED_M)
    present = set()
    for c, name in enumerate(AV2_CLASSES[1:], start=1):
        footprints = _raw_footprints(annotations.filter(pl.col("category").is_in(categories[name])))
        if not footprints:
            assert not label[c].any(), name
            continue
        present.add(name)
        _assert_decided_cells_agree(label[c], shapely.union_all(footprints), x, y)
        for footprint in footprints:  # every cuboid on the grid leaves at least one pixel, however small
            if patch.contains(footprint):
                near = shapely.contains_xy(footprint.buffer(DECIDED_M), x, y)
                assert label[c][near].any(), (name, footprint)
    assert {"vehicle", "pedestrian"} <= present  # the checks above had objects to check


def test_av2_label_keeps_only_the_listed_categories() -> None:
    stop = Box3D("s", "t1", "sign", "STOP_SIGN", (5.0, 5.0, 1.0), (0.2, 0.8, 2.0), 0.0, (0.0, 0.0))
    sign = Box3D("g", "t2", "sign", "SIGN", (-5.0, -5.0, 1.0), (0.2, 0.8, 2.0), 0.0, (0.0, 0.0))
    label = rasterize_av2([], [stop, sign])
    assert label[3].any() and np.argwhere(label[3]).mean(axis=0).tolist() == pytest.approx([110.0, 110.0], abs=1.0)
    assert label.sum() == label[3].sum()  # SIGN is no class; nothing else is drawn


def test_av2_classes_need_an_av2_dataset() -> None:
    dataset = Dataset(DATA)
    with pytest.raises(InputError, match="Argoverse 2"):
        ground_truth(dataset, next(dataset.iter_samples()), classes=ClassSet.av2)


def test_cli_scores_an_av2_run_on_the_converted_log(av2_dataset: Dataset, tmp_path: Path) -> None:
    tokens = av2_dataset.scan("samples").sort("frame_index").collect()["token"].to_list()[::40]
    order = ["pedestrian", "vehicle", "bollard", "drivable", "stop_sign", "bicycle"]
    (tmp_path / "run" / "bev_seg").mkdir(parents=True)
    predictions = []
    for sample in av2_dataset.samples(tokens):
        assert grid_pose(sample) == (0.0, 0.0, 0.0)
        gt = ground_truth(av2_dataset, sample, classes=ClassSet.av2)
        probs = np.stack([gt[AV2_CLASSES.index(name)] for name in order]).astype(np.float16)
        probs[order.index("pedestrian")] = 0.2  # never reaches a threshold: IoU 0
        np.save(tmp_path / "run" / "bev_seg" / f"{sample.token}.npy", probs)
        predictions.append(
            Prediction(sample.token, sample.ego_future.poses, bev_seg_path=f"bev_seg/{sample.token}.npy")
        )
    write_run(tmp_path / "run", RunInfo(model="oracle", bev_seg={**ALIGNED, "classes": order}), predictions)
    args = [
        "bev-seg",
        "--gt",
        str(av2_dataset.root),
        "--pred",
        str(tmp_path / "run"),
        "--classes",
        "av2",
        "--out",
        str(tmp_path / "out"),
    ]
    result = CliRunner().invoke(eval_app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "metrics.json").read_text())["summary"]
    assert summary["iou_drivable"] == summary["iou_vehicle"] == summary["iou_bollard"] == pytest.approx(1.0, abs=1e-6)
    assert summary["iou_pedestrian"] == 0.0 and summary["iou_stop_sign"] == 0.0  # no stop sign in this log
    assert summary["miou"] == pytest.approx(np.mean([summary[f"iou_{n}"] for n in AV2_CLASSES]), abs=1e-6)
