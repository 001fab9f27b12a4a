"""The model's torch dataset: shapes, frames, and targets checked against the raw records."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely
import torch
from scipy.spatial.transform import Rotation

from cmmi_bench.core.schema import MapLayer
from cmmi_bench.core.store import Dataset
from cmmi_bench.models.config import preset
from cmmi_bench.models.data import DrivingDataset, collate, detection_targets, ego_status, hash_words
from cmmi_bench.models.heads import DetectionOutput, decode_boxes

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"


@pytest.fixture(scope="module")
def tiny():
    return preset("tiny")


@pytest.fixture(scope="module")
def ds(tiny):
    return DrivingDataset(SAMPLES, tiny, limit=12)


def test_item_shapes_and_types(ds, tiny):
    item = ds[3]
    assert item["image"].shape == (3, tiny.image_size, tiny.image_size) and item["image"].dtype == torch.float32
    assert 0.0 <= float(item["image"].min()) and float(item["image"].max()) <= 1.0 and bool(item["has_image"])
    assert item["points"].shape == (tiny.max_points, 4) and item["point_mask"].any()
    assert item["text"].shape == (tiny.text_len,) and item["text"].dtype == torch.int64
    assert item["seg"].shape == (6, tiny.seg_cells, tiny.seg_cells)
    f = tiny.feature_cells
    assert item["heatmap"].shape == (len(tiny.detection_classes), f, f) and item["box_regression"].shape == (8, f, f)
    batch = collate([ds[0], ds[1]])
    assert batch["token"] == ds.tokens[:2] and batch["points"].shape[0] == 2


def test_points_are_in_the_ego_frame(ds, tiny):
    """Reading the .pcd.bin bytes and the sensor pose here with numpy/scipy gives the same points."""
    raw_ds = Dataset(SAMPLES)
    sample = raw_ds.sample(ds.tokens[2])
    ref = next(r for r in sample.sensors if r.modality.value == "lidar")
    raw = np.fromfile(raw_ds.sensor_root / ref.path, dtype="<f4").reshape(-1, 5)
    w, x, y, z = ref.sensor_to_ego.rotation
    ego = Rotation.from_quat([x, y, z, w]).apply(raw[:, :3].astype(np.float64)) + ref.sensor_to_ego.translation
    ego = ego[(np.abs(ego[:, 0]) < tiny.bev_range) & (np.abs(ego[:, 1]) < tiny.bev_range)]
    got = ds[2]["points"][ds[2]["point_mask"]].numpy()
    if len(ego) > tiny.max_points:
        ego = ego[np.linspace(0, len(ego) - 1, tiny.max_points).round().astype(int)]
    np.testing.assert_allclose(got[:, :3], ego, atol=1e-4)
    assert ego[:, 2].min() > -1.0  # a rear-axle frame on the ground: no point far below it


def test_targets_are_the_logged_future_and_ego_status(ds):
    sample = Dataset(SAMPLES).sample(ds.tokens[5])
    item = ds[5]
    np.testing.assert_allclose(item["target"].numpy(), sample.ego_future.poses, atol=1e-5)
    assert item["target_valid"].tolist() == sample.ego_future.valid.tolist()
    status = ego_status(sample)
    assert status[:2].tolist() == pytest.approx(sample.ego.velocity.tolist(), abs=1e-5) and status[4:].sum() == 1.0


def test_a_box_lands_in_the_heatmap_cell_that_contains_its_centre(tiny):
    centers = np.array([[10.3, -4.7, 0.8], [-20.0, 15.2, 1.0]])
    sizes = np.array([[4.5, 1.9, 1.6], [0.6, 0.6, 1.7]])
    yaws = np.array([0.4, -2.0])
    velocities = np.array([[3.0, -0.5], [np.nan, np.nan]])
    heat, reg, mask, velocity = detection_targets(centers, sizes, yaws, velocities, np.array([0, 3]), tiny)
    cell = 2 * tiny.bev_range / tiny.feature_cells
    for j, c in enumerate((0, 3)):
        r, k = np.unravel_index(np.argmax(heat[c]), heat[c].shape)
        assert heat[c, r, k] == 1.0 and mask[r, k]
        # the cell centre, from the documented layout (row along +x from x_min, column along +y)
        cx, cy = -tiny.bev_range + (r + 0.5) * cell, -tiny.bev_range + (k + 0.5) * cell
        assert abs(cx - centers[j, 0]) <= cell / 2 and abs(cy - centers[j, 1]) <= cell / 2
        # the velocity target sits at the centre cell (NaN stays unknown), nowhere else
        np.testing.assert_array_equal(velocity[:, r, k], velocities[j].astype(np.float32))
    assert np.isnan(velocity[:, ~mask]).all() and int(mask.sum()) == 2
    # decoding perfect head outputs gives the boxes back
    logits = torch.logit(torch.from_numpy(heat).clamp(1e-6, 1 - 1e-6))[None]
    decoded = decode_boxes(DetectionOutput(logits, torch.from_numpy(reg)[None]), tiny, threshold=0.99)
    kept = decoded.boxes[0][decoded.mask[0]].numpy()
    order = np.argsort(kept[:, 0])[::-1]
    np.testing.assert_allclose(kept[order][:, :3], centers, atol=1e-4)
    np.testing.assert_allclose(kept[order][:, 3:6], sizes, atol=1e-4)
    np.testing.assert_allclose(kept[order][:, 6], yaws, atol=1e-5)


def _full_grid_heatmap(centers, sizes, labels, config):
    """The heatmap the way it was first written: every Gaussian evaluated over the whole grid, then
    cut to the (2 radius + 1)^2 window (the loader evaluates it on the window only)."""
    from cmmi_bench.models.data import gaussian_radius, world_to_cell

    cells = config.feature_cells
    cell = 2 * config.bev_range / cells
    heat = np.zeros((len(config.detection_classes), cells, cells), dtype=np.float32)
    rc = world_to_cell(centers[:, :2], -config.bev_range, -config.bev_range, cell)
    rows, cols = np.arange(cells)[:, None], np.arange(cells)[None, :]
    for j in range(len(centers)):
        r, c = int(np.floor(rc[j, 0])), int(np.floor(rc[j, 1]))
        if not (0 <= r < cells and 0 <= c < cells):
            continue
        radius = gaussian_radius(sizes[j, 0], sizes[j, 1], cell)
        sigma = (2 * radius + 1) / 6.0
        g = np.exp(-((rows - r) ** 2 + (cols - c) ** 2) / (2 * sigma**2)).astype(np.float32)
        g[np.abs(rows - r).repeat(cells, 1) > radius] = 0.0
        g[np.abs(cols - c).repeat(cells, 0) > radius] = 0.0
        heat[labels[j]] = np.maximum(heat[labels[j]], g)
    return heat


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_heatmap_equals_the_full_grid_gaussians(name):
    """Overlapping boxes of one class, boxes at the grid's edges and corners, one outside it."""
    config = preset(name)
    rng = np.random.default_rng(0)
    r = config.bev_range
    centers = np.vstack(
        [
            rng.uniform(-r, r, (40, 3)),
            [[r - 0.1, r - 0.1, 0], [-r, -r + 0.2, 0], [0.0, r - 0.05, 0], [r + 5, 0, 0], [1.0, 1.0, 0], [1.3, 1.2, 0]],
        ]
    )
    sizes = np.column_stack(
        [rng.uniform(0.3, 14.0, len(centers)), rng.uniform(0.3, 3.0, len(centers)), np.full(len(centers), 1.5)]
    )
    labels = np.r_[rng.integers(0, len(config.detection_classes), 40), [0, 1, 2, 3, 4, 4]]
    heat, *_ = detection_targets(centers, sizes, np.zeros(len(centers)), np.zeros((len(centers), 2)), labels, config)
    np.testing.assert_array_equal(heat, _full_grid_heatmap(centers, sizes, labels, config))


def test_segmentation_target_matches_the_map_at_cell_centres(ds, tiny):
    """The drivable-area channel equals a shapely point-in-polygon test at the cell centres."""
    raw_ds = Dataset(SAMPLES)
    sample = raw_ds.sample(ds.tokens[4])
    elements = raw_ds.local_map(sample, radius=tiny.bev_range * 1.5, layers=[MapLayer.drivable_area])
    area = shapely.union_all([e.geometry for e in elements])
    res, n = tiny.bev_resolution, tiny.seg_cells
    centres = -tiny.bev_range + (np.arange(n) + 0.5) * res
    xx, yy = np.meshgrid(centres, centres, indexing="ij")  # row along +x, column along +y
    inside = shapely.contains_xy(area, xx.ravel(), yy.ravel()).reshape(n, n)
    seg = ds[4]["seg"][0].numpy().astype(bool)
    assert inside.sum() > 100  # the sample is on a road
    assert (seg == inside).mean() > 0.97  # boundary cells may differ by the rasteriser's vertex rounding


def test_word_hash_ids_are_stable_and_padded():
    a, mask = hash_words("Turn left at the next intersection.", 2048, 10)
    b, _ = hash_words("turn LEFT at the next intersection .", 2048, 10)
    assert a.tolist() == b.tolist() and mask.sum() == 7 and (a[~mask] == 0).all() and (a[mask] > 0).all()


def _navsim_like_dataset(
    root: Path, samples_factory, *, drop_lidar_of: int | None = None, drop_camera_of: int | None = None
) -> list[str]:
    """A NAVSIM-shaped dataset: front camera ``CAM_F0``, a side camera ``CAM_L0`` (a different image)
    and the merged cloud ``LIDAR_PC`` as a binary PCD with OpenScene's fields, written by hand."""
    from dataclasses import replace

    from cmmi_bench.core.schema import Pose, SensorRef
    from cmmi_bench.core.store import DatasetWriter, SourceInfo
    from cmmi_bench.sensors.image import encode_png

    k = np.array([[100.0, 0, 32], [0, 100, 32], [0, 0, 1]])
    cam_pose = Pose([1.5, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5])
    (root / "sensors").mkdir(parents=True)
    (root / "sensors" / "front.png").write_bytes(encode_png(np.full((64, 64, 3), 200, np.uint8)))
    (root / "sensors" / "left.png").write_bytes(encode_png(np.full((64, 64, 3), 10, np.uint8)))
    rows = np.array([[5.0, 1.0, 0.5, 30.0, 2.0, 0.0], [-4.0, 2.0, 0.0, 60.0, 5.0, 1.0]], dtype="<f4")
    header = (
        b"VERSION 0.7\nFIELDS x y z intensity ring lidar_info\nSIZE 4 4 4 4 4 4\nTYPE F F F F F F\nCOUNT 1 1 1 1 1 1\n"
        b"WIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n"
    )
    (root / "sensors" / "merged.pcd").write_bytes(header + rows.tobytes())
    samples = []
    for i, s in enumerate(samples_factory(n=3, map_id=None)):
        sensors = [
            SensorRef("CAM_L0", "camera", "sensors/left.png", "png", s.timestamp_us, cam_pose, 64, 64, k)
        ]  # listed first on purpose
        if i != drop_camera_of:
            sensors.append(
                SensorRef(
                    "CAM_F0",
                    "camera",
                    "sensors/front.png",
                    "png",
                    s.timestamp_us,
                    cam_pose,
                    64,
                    64,
                    k,
                    role="front_camera",
                )
            )
        if i != drop_lidar_of:
            sensors.append(
                SensorRef(
                    "LIDAR_PC",
                    "lidar",
                    "sensors/merged.pcd",
                    "pcd",
                    s.timestamp_us,
                    Pose([0.0, 0.0, 2.0], [1.0, 0, 0, 0]),
                    role="reference_lidar",
                )
            )
        samples.append(replace(s, dataset="navsim", sensors=tuple(sensors)))
    with DatasetWriter(root / "ds", SourceInfo("navsim", "test"), sensor_root=root) as w:
        w.write_scene("scene-0", samples)
    return [s.token for s in samples]


def test_loader_picks_the_front_camera_and_reference_lidar_by_role(tmp_path, scene_factory, tiny):
    tokens = _navsim_like_dataset(tmp_path, scene_factory)
    ds = DrivingDataset(tmp_path / "ds", tiny)
    item = ds[0]
    assert bool(item["has_image"]) and float(item["image"].mean()) == pytest.approx(
        200 / 255, abs=1e-6
    )  # CAM_F0, not CAM_L0
    points = item["points"][item["point_mask"]].numpy()
    np.testing.assert_allclose(points, [[5.0, 1.0, 2.5, 30.0], [-4.0, 2.0, 2.0, 60.0]])  # the PCD moved up by lidar2ego
    assert ds.missing_sensors() == {"front_camera": 0, "reference_lidar": 0} and ds.tokens == tokens


def test_a_missing_needed_sensor_names_sample_and_channel_unless_allowed(tmp_path, scene_factory, tiny):
    from cmmi_bench.core.errors import InputError

    tokens = _navsim_like_dataset(tmp_path, scene_factory, drop_lidar_of=1)
    strict = DrivingDataset(tmp_path / "ds", tiny)
    with pytest.raises(InputError) as err:
        strict.missing_sensors()
    assert (
        err.value.record == tokens[1] and err.value.field == "LIDAR_PC" and "--allow-missing-sensors" in str(err.value)
    )
    with pytest.raises(InputError):
        strict[1]
    lenient = DrivingDataset(tmp_path / "ds", tiny, allow_missing_sensors=True)
    assert lenient.missing_sensors() == {"front_camera": 0, "reference_lidar": 1}
    assert not lenient[1]["point_mask"].any() and lenient[0]["point_mask"].any()
    # a camera-only model does not need the LiDAR: nothing is missing for it
    from dataclasses import replace

    assert DrivingDataset(tmp_path / "ds", replace(tiny, use_lidar=False)).missing_sensors() == {"front_camera": 0}


def test_train_and_run_exit_2_on_a_missing_sensor_and_count_it_when_allowed(tmp_path, scene_factory):
    import json

    from typer.testing import CliRunner

    from cmmi_bench.cli.app import app
    from cmmi_bench.core.errors import InputError

    # the camera-only DFM baseline has no perception loss: the stage is checked and skipped, no step is taken
    tokens = _navsim_like_dataset(tmp_path, scene_factory, drop_camera_of=1)
    args = ["train", "--data", str(tmp_path / "ds"), "--split", "all", "--stage", "perception", "--model", "dfm"]
    failed = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "a")])
    # the console script's main() prints an InputError as one line and exits with its code, 2
    assert isinstance(failed.exception, InputError) and failed.exception.exit_code == 2
    assert failed.exception.record == tokens[1] and failed.exception.field == "CAM_F0"
    assert not (tmp_path / "a" / "train.json").exists()
    no_split = CliRunner().invoke(app, [*args[:3], *args[5:], "--split", "test", "--out", str(tmp_path / "c")])
    assert (
        isinstance(no_split.exception, InputError)
        and "'train'" in str(no_split.exception)
        and "--split all" in str(no_split.exception)
    )
    allowed = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "b"), "--allow-missing-sensors"])
    assert allowed.exit_code == 0, allowed.stderr
    counts = json.loads((tmp_path / "b" / "train.json").read_text())["missing_sensors"]
    assert counts == {"allowed": True, "samples": 3, "front_camera": 1}  # dfm reads no LiDAR
    run = [
        "run",
        "--model",
        "dfm",
        "--data",
        str(tmp_path / "ds"),
        "--checkpoint",
        str(tmp_path / "b" / "checkpoints" / "last.pt"),
        "--steps",
        "1",
    ]
    assert isinstance(CliRunner().invoke(app, [*run, "--out", str(tmp_path / "r1")]).exception, InputError)
    ran = CliRunner().invoke(app, [*run, "--out", str(tmp_path / "r2"), "--allow-missing-sensors"])
    assert ran.exit_code == 0, ran.stderr
    assert json.loads((tmp_path / "r2" / "run.json").read_text())["options"]["missing_sensors"] == counts
