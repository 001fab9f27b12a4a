"""The ``bevfusion`` ablation: LSS camera-to-BEV geometry, one camera pass, forward + backward.

The geometry is checked against a plain numpy pinhole unprojection of the sample's raw camera
record (intrinsics scaled to the resized image, camera pose rotated with scipy), and the
scaled intrinsics against the synthetic renderer's camera built natively at the model's size.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cmmi_bench.core.schema import SensorModality
from cmmi_bench.core.store import Dataset
from cmmi_bench.models.camera_lift import LiftSplat
from cmmi_bench.models.cmmi import PERCEPTION, PLANNING, CMMIModel
from cmmi_bench.models.config import preset
from cmmi_bench.models.data import DrivingDataset, collate
from cmmi_bench.models.registry import resolve
from cmmi_bench.synth.camera import default_front_camera

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
BASE = replace(
    preset("tiny"),
    dim=16,
    bev_channels=8,
    camera_bev_channels=8,
    heads=2,
    layers=1,
    max_points=512,
    steps=2,
    refine_iterations=2,
    flow_layers=1,
)


@pytest.fixture(scope="module")
def dataset():
    return DrivingDataset(SAMPLES, BASE, limit=2)


@pytest.fixture(scope="module")
def batch(dataset):
    return collate([dataset[0], dataset[1]])


def _raw_camera(token: str):
    """The front camera record read here: (K (3, 3), width, height, R (3, 3), t (3,))."""
    ref = next(r for r in Dataset(SAMPLES).sample(token).sensors if r.modality is SensorModality.camera)
    w, x, y, z = ref.sensor_to_ego.rotation
    return (
        ref.intrinsics,
        ref.width,
        ref.height,
        Rotation.from_quat([x, y, z, w]).as_matrix(),
        ref.sensor_to_ego.translation,
    )


def test_batch_carries_the_calibration_of_the_resized_image(dataset):
    k, width, height, rotation, translation = _raw_camera(dataset.tokens[0])
    item = dataset[0]
    s = BASE.image_size
    # pixel centres at integer coordinates: u' = (u + 0.5) * s / W - 0.5
    expected = np.array(
        [
            [k[0, 0] * s / width, 0.0, (k[0, 2] + 0.5) * s / width - 0.5],
            [0.0, k[1, 1] * s / height, (k[1, 2] + 0.5) * s / height - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(item["intrinsics"].numpy(), expected, rtol=1e-6)
    # the synthetic images come from the renderer's default camera: built natively at s x s
    # pixels it has the same intrinsics as the scaled record
    np.testing.assert_allclose(item["intrinsics"].numpy(), default_front_camera(s, s).intrinsics, rtol=1e-6)
    np.testing.assert_allclose(item["camera_to_ego"].numpy()[:3, :3], rotation, atol=1e-6)
    np.testing.assert_allclose(item["camera_to_ego"].numpy()[:3, 3], translation, atol=1e-6)
    assert item["camera_to_ego"].numpy()[3].tolist() == [0.0, 0.0, 0.0, 1.0] and bool(item["has_calibration"])


def _hand_cell(
    k: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    pixel: tuple[int, int],
    depth: float,
    feature_size: int,
) -> tuple[int, int, float]:
    """The BEV cell (row along +x, column along +y) and ego z of a feature pixel's frustum point,
    from the pinhole formula: x_c = (u - c_x) / f_x z, y_c = (v - c_y) / f_y z, then R p + t."""
    stride = BASE.image_size / feature_size
    r, c = pixel
    u, v = (c + 0.5) * stride - 0.5, (r + 0.5) * stride - 0.5
    p_cam = np.array([(u - k[0, 2]) / k[0, 0] * depth, (v - k[1, 2]) / k[1, 1] * depth, depth])
    p_ego = rotation @ p_cam + translation
    cell = 2 * BASE.bev_range / BASE.feature_cells
    row, col = (p_ego[0] + BASE.bev_range) / cell, (p_ego[1] + BASE.bev_range) / cell
    # a point on a cell edge could fall either way by rounding: the chosen pixels are not
    assert min(row % 1, 1 - row % 1, col % 1, 1 - col % 1) > 1e-3
    return int(np.floor(row)), int(np.floor(col)), float(p_ego[2])


def test_a_one_hot_depth_splats_into_the_hand_computed_bev_cell(dataset):
    k, width, height, rotation, translation = _raw_camera(dataset.tokens[0])
    item = dataset[0]
    s = BASE.image_size
    k_resized = k.copy()
    k_resized[0] *= s / width
    k_resized[1] *= s / height
    k_resized[0, 2] += 0.5 * s / width - 0.5
    k_resized[1, 2] += 0.5 * s / height - 0.5
    lift = LiftSplat(BASE, BASE.dim)
    h = w = BASE.image_size // BASE.patch_size
    low, _, step = BASE.camera_depth
    # (pixel (row, column), depth bin) per batch element: left of centre and near, right and farther
    picks = [((2, 0), 5), ((3, 3), 2)]
    depth = torch.zeros(2, BASE.depth_bins, h, w)
    for b, ((r, c), d) in enumerate(picks):
        depth[b, d, r, c] = 1.0
    context = torch.arange(1.0, BASE.camera_bev_channels + 1).view(1, -1, 1, 1).expand(2, -1, h, w)
    lift.depth_and_context = lambda fmap: (depth, context)
    calib = (item["intrinsics"][None].expand(2, 3, 3), item["camera_to_ego"][None].expand(2, 4, 4))
    bev = lift(torch.zeros(2, BASE.dim, h, w), *calib)
    assert bev.shape == (2, BASE.camera_bev_channels, BASE.feature_cells, BASE.feature_cells)
    for b, (pixel, d) in enumerate(picks):
        row, col, z = _hand_cell(k_resized, rotation, translation, pixel, low + (d + 0.5) * step, h)
        assert BASE.camera_height_range[0] <= z < BASE.camera_height_range[1]
        assert bev[b].abs().sum(0).nonzero().tolist() == [[row, col]], (b, row, col)
        assert bev[b, :, row, col].tolist() == context[0, :, 0, 0].tolist()  # alpha = 1 times the context
    # the last bin (39.75 m along the axis) lies beyond the 32 m grid: dropped, nothing lands
    far = torch.zeros_like(depth)
    far[:, -1, 2, 1] = 1.0
    lift.depth_and_context = lambda fmap: (far, context)
    assert (
        _hand_cell(k_resized, rotation, translation, (2, 1), low + (BASE.depth_bins - 0.5) * step, h)[0]
        >= BASE.feature_cells
    )
    assert lift(torch.zeros(2, BASE.dim, h, w), *calib).abs().sum() == 0
    # a sample without calibration gets no camera BEV
    lift.depth_and_context = lambda fmap: (depth, context)
    masked = lift(torch.zeros(2, BASE.dim, h, w), *calib, torch.tensor([True, False]))
    assert torch.equal(masked[0], bev[0]) and masked[1].abs().sum() == 0


def test_depth_is_a_distribution_over_the_bins_and_mass_is_conserved(batch):
    """Every frustum point inside the grid and height range carries alpha * context; the sum over
    the BEV map equals the sum over the lifted points that land (nothing is lost or duplicated)."""
    torch.manual_seed(0)
    lift = LiftSplat(BASE, BASE.dim)
    fmap = torch.randn(2, BASE.dim, 4, 4)
    depth, context = lift.depth_and_context(fmap)
    assert torch.allclose(depth.sum(1), torch.ones(2, 4, 4)) and (depth >= 0).all()
    lift.height_range = (-1e9, 1e9)
    lift.bev_range = 1e6  # every point lands: the total is the lifted total
    bev = lift(fmap, batch["intrinsics"], batch["camera_to_ego"])
    lifted = (depth[:, None] * context[:, :, None]).sum((2, 3, 4))
    assert torch.allclose(bev.sum((2, 3)), lifted, atol=1e-4)


def test_camera_encoder_runs_once_per_forward(batch):
    torch.manual_seed(0)
    model = CMMIModel(resolve("cmmi", "bevfusion").config(base=BASE)).eval()
    calls = {"camera": 0, "stem": 0, "lift": 0}
    model.camera.register_forward_hook(lambda *_: calls.__setitem__("camera", calls["camera"] + 1))
    model.camera.stem.register_forward_hook(lambda *_: calls.__setitem__("stem", calls["stem"] + 1))
    model.camera_bev.register_forward_hook(lambda *_: calls.__setitem__("lift", calls["lift"] + 1))
    with torch.no_grad():
        model.encode(batch)
        assert calls == {"camera": 1, "stem": 1, "lift": 1}
        model.losses(batch, PLANNING, generator=torch.Generator().manual_seed(0))
        model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert calls == {"camera": 3, "stem": 3, "lift": 3}


def test_bevfusion_forward_backward_reaches_the_lift_and_the_fuser(batch):
    torch.manual_seed(0)
    model = CMMIModel(resolve("cmmi", "bevfusion").config(base=BASE)).train()
    assert model.agot is None and model.fuser[0].in_channels == BASE.bev_channels + BASE.camera_bev_channels
    for stage in (PERCEPTION, PLANNING):
        model.zero_grad()
        losses = model.losses(batch, stage, generator=torch.Generator().manual_seed(0))
        assert {"det", "seg"} <= set(losses) if stage == PERCEPTION else {"dfm", "plan", "aux_det"} <= set(losses)
        total = model.total_loss(losses)
        assert torch.isfinite(total)
        total.backward()
        for module in (model.camera_bev.depth_net, model.fuser[0], model.camera.stem[0][0]):
            assert module.weight.grad is not None and module.weight.grad.abs().sum() > 0, (stage, module)
    with torch.no_grad():
        out = model.eval().predict(batch, generator=torch.Generator().manual_seed(0))
    assert out.trajectory.shape == (2, 8, 3) and torch.isfinite(out.trajectory).all()


def _bilinear_matrix(size: int, grid: int) -> np.ndarray:
    """(size, grid) half-pixel-centre bilinear resize weights from ``grid`` cells to ``size``."""
    w = np.zeros((size, grid))
    for i in range(size):
        src = max(0.0, (i + 0.5) * grid / size - 0.5)
        i0 = min(int(np.floor(src)), grid - 1)
        i1, frac = min(i0 + 1, grid - 1), src - min(int(np.floor(src)), grid - 1)
        w[i, i0] += 1 - frac
        w[i, i1] += frac
    return w


def test_the_camera_reaches_the_fuser_at_the_token_grid_resolution(batch):
    """The camera BEV map enters the ConvFuser as CMMI's camera path reaches the heads: the
    mean over each bev_pool x bev_pool block, bilinearly resized back (numpy); so a cell-level
    checkerboard arrives as its mean, 0.5, everywhere."""
    torch.manual_seed(0)
    model = CMMIModel(resolve("cmmi", "bevfusion").config(base=BASE)).eval()
    f, g, c = BASE.feature_cells, BASE.bev_pool, BASE.camera_bev_channels
    rng = np.random.default_rng(0)
    checker = (np.indices((f, f)).sum(0) % 2).astype(np.float32)
    camera = np.stack([np.broadcast_to(checker, (c, f, f)), rng.random((c, f, f), dtype=np.float32)])  # (B=2, C, F, F)
    model.camera_bev.register_forward_hook(lambda *_: torch.from_numpy(camera.copy()))
    seen = []
    model.fuser.register_forward_pre_hook(lambda _, args: seen.append(args[0][:, -c:].numpy()))
    with torch.no_grad():
        model.encode(batch)
    block = camera.reshape(2, c, g, f // g, g, f // g).mean((3, 5))
    w = _bilinear_matrix(f, g)
    expected = np.einsum("ip,ncpq,jq->ncij", w, block, w)
    np.testing.assert_allclose(seen[0], expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(seen[0][0], 0.5, atol=1e-6)
