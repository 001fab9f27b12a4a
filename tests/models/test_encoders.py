"""Encoders, heads, planner parts and baselines: shapes, layouts and hand-worked values."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import FUTURE_TIMES_S
from cmmi_bench.models.backbone import TinyTransformer, build_backbone
from cmmi_bench.models.baselines import EgoMLP, constant_velocity
from cmmi_bench.models.config import preset
from cmmi_bench.models.encoders import CameraEncoder, EgoEncoder, LidarEncoder, PillarScatter, TextEncoder
from cmmi_bench.models.heads import DetectionHead, SegmentationHead, focal_heatmap_loss, segmentation_loss
from cmmi_bench.models.planner import DFMPlanner, headings_from_waypoints

CFG = replace(preset("tiny"), dim=16, bev_channels=8, heads=2, layers=1, max_points=64)


def test_token_shapes():
    torch.manual_seed(0)
    image_map, visual = CameraEncoder(CFG)(torch.rand(2, 3, 64, 64))
    assert image_map.shape == (2, 16, 4, 4) and visual.shape == (2, CFG.visual_tokens, 16)
    fmap, tokens = LidarEncoder(CFG)(torch.rand(2, 64, 4) * 10, torch.ones(2, 64, dtype=torch.bool))
    assert fmap.shape == (2, 8, CFG.feature_cells, CFG.feature_cells) and tokens.shape == (2, CFG.bev_tokens, 16)
    assert TextEncoder(CFG)(torch.randint(0, 100, (2, CFG.text_len))).shape == (2, CFG.text_len, 16)
    assert EgoEncoder(CFG)(torch.rand(2, 8)).shape == (2, 3, 16)
    assert CFG.visual_tokens == 16 and preset("paper").visual_tokens == 576 and preset("paper").bev_tokens == 196


def test_pillar_scatter_puts_a_point_in_its_cell_and_ignores_masked_points():
    scatter = PillarScatter(CFG, 8)
    points = torch.tensor([[[12.4, -3.2, 0.5, 0.3], [0.0, 0.0, 0.0, 0.0]]])
    grid = scatter(points, torch.tensor([[True, False]]))
    occupied = grid.abs().sum(1)[0].nonzero().tolist()
    # row along +x from -range, column along +y: floor((12.4 + 32) / 1) = 44, floor((-3.2 + 32) / 1) = 28
    assert occupied == [[44, 28]]


def test_heads_shapes_and_focal_loss_value():
    bev = torch.rand(2, 8, CFG.feature_cells, CFG.feature_cells)
    det = DetectionHead(CFG)(bev)
    assert det.heatmap.shape == (2, len(CFG.detection_classes), 32, 32) and det.regression.shape == (2, 8, 32, 32)
    assert SegmentationHead(CFG)(bev).shape == (2, 6, CFG.seg_cells, CFG.seg_cells)
    # one positive at p = 0.5, everything else a negative far from any peak at p ~ 1e-4 (clamped)
    target = torch.zeros(1, 1, 3, 3)
    target[0, 0, 1, 1] = 1.0
    logits = torch.full((1, 1, 3, 3), -20.0)
    logits[0, 0, 1, 1] = 0.0
    expected = -math.log(0.5) * 0.25 + 8 * (-math.log(1 - 1e-4) * 1e-8)
    assert float(focal_heatmap_loss(logits, target)) == pytest.approx(expected, rel=1e-4)
    assert float(segmentation_loss(torch.zeros(1, 1, 2, 2), torch.ones(1, 1, 2, 2))) == pytest.approx(
        math.log(2), rel=1e-6
    )


def test_backbone_masks_padding_and_hf_backbones_need_a_weights_folder():
    net = TinyTransformer(16, 2, 1)  # dropout 0: train mode is deterministic
    ctx, q = torch.randn(1, 4, 16), torch.randn(1, 3, 16)
    mask = torch.tensor([[True, True, False, False]])
    a = net(ctx, mask, q)
    ctx2 = ctx.clone()
    ctx2[0, 2:] = 100.0  # padded tokens must not matter
    assert torch.allclose(a, net(ctx2, mask, q), atol=1e-5)
    with pytest.raises(InputError, match="backbone_path"):  # tests/models/test_hf_backbone.py loads real ones
        build_backbone(replace(CFG, backbone="janus-1.5b"))


def test_headings_and_constant_velocity():
    xy = torch.tensor([[1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert headings_from_waypoints(xy).tolist() == pytest.approx([0.0, 0.0, math.pi / 2])
    cv = constant_velocity(torch.tensor([[4.0, 1.0, 0.0, 0.0, 0, 1, 0, 0]]))[0].numpy()
    np.testing.assert_allclose(cv[:, 0], 4.0 * FUTURE_TIMES_S, rtol=1e-6)
    np.testing.assert_allclose(cv[:, 1], 1.0 * FUTURE_TIMES_S, rtol=1e-6)
    np.testing.assert_allclose(cv[:, 2], math.atan2(1.0, 4.0), rtol=1e-6)
    mlp = EgoMLP(CFG)
    assert mlp(torch.rand(3, 8)).shape == (3, 8, 2)


def test_planner_losses_and_samples_have_the_documented_shapes():
    torch.manual_seed(0)
    cfg = replace(CFG, steps=3)
    planner = DFMPlanner(cfg)
    ctx, mask = torch.randn(2, 5, 16), torch.ones(2, 5, dtype=torch.bool)
    target = torch.cumsum(torch.rand(2, 8, 2), 1)
    losses = planner.losses(
        ctx, mask, target, torch.ones(2, 8, dtype=torch.bool), generator=torch.Generator().manual_seed(0)
    )
    assert all(torch.isfinite(v) for v in (losses.dfm, losses.plan, losses.match))
    losses.plan.backward()
    assert planner.slot.grad is not None and torch.isfinite(planner.slot.grad).all()
    cands = planner.sample(ctx, mask, 3, generator=torch.Generator().manual_seed(0))
    assert cands.shape == (2, 3, 8, 2)
    values = planner.tokenizer.values()
    assert bool(torch.isin(cands.flatten(), values).all())  # decoded token values
