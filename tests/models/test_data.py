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
    heat, reg, mask = detection_targets(centers, sizes, yaws, np.array([0, 3]), tiny)
    cell = 2 * tiny.bev_range / tiny.feature_cells
    for j, c in enumerate((0, 3)):
        r, k = np.unravel_index(np.argmax(heat[c]), heat[c].shape)
        assert heat[c, r, k] == 1.0 and mask[r, k]
        # the cell centre, from the documented layout (row along +x from x_min, column along +y)
        cx, cy = -tiny.bev_range + (r + 0.5) * cell, -tiny.bev_range + (k + 0.5) * cell
        assert abs(cx - centers[j, 0]) <= cell / 2 and abs(cy - centers[j, 1]) <= cell / 2
    # decoding perfect head outputs gives the boxes back
    logits = torch.logit(torch.from_numpy(heat).clamp(1e-6, 1 - 1e-6))[None]
    decoded = decode_boxes(DetectionOutput(logits, torch.from_numpy(reg)[None]), tiny, threshold=0.99)
    kept = decoded.boxes[0][decoded.mask[0]].numpy()
    order = np.argsort(kept[:, 0])[::-1]
    np.testing.assert_allclose(kept[order][:, :3], centers, atol=1e-4)
    np.testing.assert_allclose(kept[order][:, 3:6], sizes, atol=1e-4)
    np.testing.assert_allclose(kept[order][:, 6], yaws, atol=1e-5)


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
