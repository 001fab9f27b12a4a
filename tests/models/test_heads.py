"""The detection head's classes (the nuScenes ten, the AV2 categories) and its velocity
regression: decoding at the heatmap peaks and the masked L1 loss, against numpy."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from cmmi_bench.core.taxonomy import unify
from cmmi_bench.models.config import detection_classes_for, preset
from cmmi_bench.models.heads import DetectionHead, DetectionOutput, decode_boxes, to_predicted_boxes, velocity_loss
from metrics.av2_detection import AV2Category
from metrics.nuscenes_detection.constants import CLASSES

TINY = replace(preset("tiny"), bev_channels=8)


def test_the_head_predicts_the_nuscenes_ten_by_default_and_the_av2_categories_on_av2() -> None:
    assert [c.value for c in TINY.detection_classes] == [c.value for c in CLASSES]  # the devkit's names and order
    head = DetectionHead(TINY)
    assert head(torch.zeros(1, 8, 4, 4)).heatmap.shape[1] == 10
    av2 = detection_classes_for("av2")
    assert {unify("av2", c.value) for c in AV2Category} <= set(av2) and len(set(av2)) == len(av2)
    assert DetectionHead(replace(TINY, detection_classes=av2))(torch.zeros(1, 8, 4, 4)).heatmap.shape[1] == len(av2)


def test_velocity_is_decoded_at_each_peak_and_reaches_the_run_format() -> None:
    f = 8
    gen = torch.Generator().manual_seed(0)
    heat = torch.full((1, 10, f, f), -9.0)
    peaks = [(0, 2, 5), (5, 6, 1), (9, 3, 3)]  # (class, row, col)
    for c, r, k in peaks:
        heat[0, c, r, k] = 4.0
    velocity = torch.randn(1, 2, f, f, generator=gen) * 5
    out = DetectionOutput(heat, torch.zeros(1, 8, f, f), velocity)
    decoded = decode_boxes(out, replace(TINY, bev_range=8.0), top_k=5, threshold=0.5)
    boxes = to_predicted_boxes(decoded, 0, TINY)
    assert len(boxes) == 3
    v = velocity.numpy()[0]
    expected = {TINY.detection_classes[c]: (v[0, r, k], v[1, r, k]) for c, r, k in peaks}
    for box in boxes:
        assert box.velocity == pytest.approx(expected[box.category], abs=1e-6)
    without = decode_boxes(DetectionOutput(heat, torch.zeros(1, 8, f, f)), TINY, top_k=5)
    assert float(without.velocity.abs().max()) == 0.0  # an output without velocity decodes as standing still


def test_velocity_loss_is_the_l1_at_centre_cells_with_known_velocity() -> None:
    gen = torch.Generator().manual_seed(1)
    pred, target = torch.randn(2, 2, 6, 6, generator=gen), torch.randn(2, 2, 6, 6, generator=gen)
    mask = torch.rand(2, 6, 6, generator=gen) < 0.3
    target[0, :, 1, 1] = float("nan")
    mask[0, 1, 1] = True  # a centre whose velocity the source does not know
    p, t, m = pred.numpy(), target.numpy(), mask.numpy()
    errors = [
        abs(p[b, a, r, k] - t[b, a, r, k])
        for b, r, k in zip(*np.nonzero(m))
        for a in range(2)
        if np.isfinite(t[b, a, r, k])
    ]
    assert float(velocity_loss(pred, target, mask)) == pytest.approx(np.mean(errors), rel=1e-6)
    head = DetectionHead(TINY)
    loss = velocity_loss(head(torch.randn(2, 8, 6, 6, generator=gen)).velocity, target, mask)
    loss.backward()
    assert head.velocity.weight.grad is not None and float(head.velocity.weight.grad.abs().sum()) > 0


def test_the_detection_loss_adds_the_velocity_term_when_the_batch_has_velocity_targets() -> None:
    from pathlib import Path

    from cmmi_bench.models.cmmi import PERCEPTION, CMMIModel
    from cmmi_bench.models.data import DrivingDataset, collate
    from cmmi_bench.models.heads import box_regression_loss, focal_heatmap_loss

    base = replace(TINY, dim=16, heads=2, layers=1, max_points=512, steps=2, flow_layers=1)
    ds = DrivingDataset(Path(__file__).resolve().parents[2] / "data_samples" / "synthetic", base, limit=2)
    batch = collate([ds[0], ds[1]])
    torch.manual_seed(0)
    model = CMMIModel(base).eval()
    velocity = batch["box_velocity"]  # the loader's targets: the boxes' velocities at their centre cells
    assert bool(torch.isfinite(velocity).any()) and not bool(
        torch.isfinite(velocity).any(dim=1)[~batch["box_mask"]].any()
    )
    with torch.no_grad():
        plain = model.losses({k: v for k, v in batch.items() if k != "box_velocity"}, PERCEPTION)["det"]
        with_velocity = model.losses(batch, PERCEPTION)["det"]
        det = model.detection(model.encode(batch).bev_map)
    base_loss = focal_heatmap_loss(det.heatmap, batch["heatmap"]) + box_regression_loss(
        det.regression, batch["box_regression"], batch["box_mask"]
    )
    assert float(plain) == pytest.approx(float(base_loss), rel=1e-6)
    assert bool(batch["box_mask"].any())
    assert float(with_velocity) == pytest.approx(
        float(base_loss + velocity_loss(det.velocity, velocity, batch["box_mask"])), rel=1e-6
    )
