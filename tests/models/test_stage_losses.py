"""The planning stage's auxiliary perception supervision (paper, Implementation Details: fine-tuning
"applied auxiliary supervision ... cross-entropy loss for HD semantic maps and L1 loss for 3D
bounding boxes"): its terms, their weights, and which parameters the planning stage trains."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from cmmi_bench.models.cmmi import PERCEPTION, PLANNING, CMMIModel
from cmmi_bench.models.config import preset
from cmmi_bench.models.data import DrivingDataset, collate
from cmmi_bench.models.heads import box_regression_loss, focal_heatmap_loss, segmentation_loss, velocity_loss
from cmmi_bench.models.registry import resolve

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
BASE = replace(
    preset("tiny"),
    dim=16,
    bev_channels=8,
    heads=2,
    layers=1,
    max_points=512,
    steps=2,
    refine_iterations=2,
    flow_layers=1,
)


@pytest.fixture(scope="module")
def batch():
    ds = DrivingDataset(SAMPLES, BASE, limit=2)
    return collate([ds[0], ds[1]])


def _head_ids(model: CMMIModel) -> set[int]:
    return {id(p) for m in (model.detection, model.segmentation) for p in m.parameters()}


def test_planning_stage_supervises_perception_with_the_weighted_terms(batch):
    torch.manual_seed(0)
    cfg = replace(resolve("cmmi").config(base=BASE), planning_perception_weight=0.25, det_weight=2.0, seg_weight=3.0)
    model = CMMIModel(cfg).eval()
    with torch.no_grad():
        losses = model.losses(batch, PLANNING, generator=torch.Generator().manual_seed(0))
        # the perception terms recomputed here from the heads' outputs on the fused BEV map
        fmap = model.encode(batch).bev_map
        det = model.detection(fmap)
        det_expected = (
            focal_heatmap_loss(det.heatmap, batch["heatmap"])
            + box_regression_loss(det.regression, batch["box_regression"], batch["box_mask"])
            + velocity_loss(det.velocity, batch["box_velocity"], batch["box_mask"])
        )
        seg_expected = segmentation_loss(model.segmentation(fmap), batch["seg"])
    assert {"dfm", "plan", "aux_det", "aux_seg"} <= set(losses) and not {"det", "seg"} & set(losses)
    assert float(losses["aux_det"]) == pytest.approx(float(det_expected), rel=1e-6)
    assert float(losses["aux_seg"]) == pytest.approx(float(seg_expected), rel=1e-6)
    total = float(model.total_loss(losses))
    others = {k: v for k, v in losses.items() if not k.startswith("aux_")}
    by_hand = float(model.total_loss(others)) + 0.25 * (2.0 * float(losses["aux_det"]) + 3.0 * float(losses["aux_seg"]))
    assert total == pytest.approx(by_hand, rel=1e-6)
    assert _head_ids(model) <= {id(p) for p in model.trainable(PLANNING)}


def test_weight_zero_is_the_planning_only_stage_with_frozen_heads(batch):
    torch.manual_seed(0)
    model = CMMIModel(replace(resolve("cmmi").config(base=BASE), planning_perception_weight=0.0)).eval()
    calls = []
    model.segmentation.register_forward_hook(lambda *_: calls.append("seg"))
    model.detection.register_forward_hook(lambda *_: calls.append("det"))
    with torch.no_grad():
        losses = model.losses(batch, PLANNING, generator=torch.Generator().manual_seed(0))
    assert not {"aux_det", "aux_seg"} & set(losses) and not calls
    assert not _head_ids(model) & {id(p) for p in model.trainable(PLANNING)}
    assert _head_ids(model) <= {id(p) for p in model.trainable(PERCEPTION)}


def test_one_planning_step_moves_the_heads_only_with_auxiliary_supervision(batch):
    moved = {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        model = CMMIModel(replace(resolve("cmmi").config(base=BASE), planning_perception_weight=weight)).train()
        params = [p for p in model.segmentation.parameters() if p.dim() > 1]
        before = [p.detach().clone() for p in params]
        optimizer = torch.optim.AdamW(model.trainable(PLANNING), lr=1e-2)
        model.total_loss(model.losses(batch, PLANNING, generator=torch.Generator().manual_seed(0))).backward()
        optimizer.step()
        moved[weight] = any(not torch.equal(a, p.detach()) for a, p in zip(before, params))
    assert moved == {0.0: False, 1.0: True}
