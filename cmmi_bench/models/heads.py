"""Perception heads on the fused BEV map: 3-D detection (centre heatmap + box regression +
velocity) and BEV map segmentation, their losses, and decoding to the run format.

The detection head follows BEVFusion's (the paper: "we follow BEVFusion [and] use the same
formulation for 3D object detection"): one heatmap channel per class of
``config.detection_classes`` (by default the ten nuScenes classes, the ones NDS is defined
over; the AV2 categories when trained on AV2, :func:`~cmmi_bench.models.config.detection_classes_for`)
and a velocity regression ``(vx, vy)`` per centre cell, in m/s in the ego frame, which NDS's
mAVE scores. The velocity is trained where a batch carries ``box_velocity`` targets
(:func:`velocity_loss`).

Layouts follow :mod:`cmmi_bench.models.data` (BevGridSpec): row ``r`` along +x, column ``c``
along +y; a feature-map cell ``(r, c)`` covers ``x in [x_min + r s, x_min + (r + 1) s)`` for
cell size ``s`` (and likewise y).

Examples
--------
>>> import torch
>>> from cmmi_bench.models.config import preset
>>> cfg = preset("tiny")
>>> out = DetectionHead(cfg)(torch.zeros(1, cfg.bev_channels, 32, 32))
>>> tuple(out.heatmap.shape), tuple(out.regression.shape), tuple(out.velocity.shape)
((1, 10, 32, 32), (1, 8, 32, 32), (1, 2, 32, 32))
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cmmi_bench.core.predictions import PredictedBox
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.data import BOX_REGRESSION


@dataclass(frozen=True)
class DetectionOutput:
    """``heatmap`` (B, C, F, F) logits, ``regression`` (B, 8, F, F) raw box parameters and
    ``velocity`` (B, 2, F, F) ``(vx, vy)`` m/s in the ego frame (None: not predicted, decoded as 0)."""

    heatmap: Tensor
    regression: Tensor
    velocity: Tensor | None = None


@dataclass(frozen=True)
class DecodedBoxes:
    """Top-J detections per sample: ``boxes`` (B, J, 7) x, y, z, l, w, h, yaw (ego frame,
    metres, rad), ``scores`` (B, J), ``labels`` (B, J) long, ``mask`` (B, J) bool (score >= threshold),
    ``velocity`` (B, J, 2) vx, vy (ego frame, m/s)."""

    boxes: Tensor
    scores: Tensor
    labels: Tensor
    mask: Tensor
    velocity: Tensor


class DetectionHead(nn.Module):
    """CenterPoint-style head: conv -> per-class centre heatmap logits, conv -> box regression, conv -> velocity."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c = config.bev_channels
        self.shared = nn.Sequential(nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True))
        self.heatmap = nn.Conv2d(c, len(config.detection_classes), 1)
        self.regression = nn.Conv2d(c, BOX_REGRESSION, 1)
        self.velocity = nn.Conv2d(c, 2, 1)
        assert self.heatmap.bias is not None  # a Conv2d built with its default bias=True
        nn.init.constant_(self.heatmap.bias, -2.19)  # sigmoid prior 0.1 (CenterNet)

    def forward(self, bev: Tensor) -> DetectionOutput:
        x = self.shared(bev)
        return DetectionOutput(self.heatmap(x), self.regression(x), self.velocity(x))


class SegmentationHead(nn.Module):
    """conv3x3-BN-ReLU-conv1x1 -> (B, C, H, W) per-class logits (multi-label, sigmoid), bilinearly
    resized from the feature map to the segmentation raster."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c = config.bev_channels
        self.cells = config.seg_cells
        self.net = nn.Sequential(
            nn.Conv2d(c, c, 3, padding=1, bias=False),
            nn.BatchNorm2d(c),
            nn.ReLU(inplace=True),
            nn.Conv2d(c, len(config.seg_classes), 1),
        )

    def forward(self, bev: Tensor) -> Tensor:
        logits: Tensor = self.net(bev)
        if logits.shape[-1] != self.cells:
            logits = F.interpolate(logits, size=(self.cells, self.cells), mode="bilinear", align_corners=False)
        return logits


def focal_heatmap_loss(logits: Tensor, target: Tensor, alpha: float = 2.0, beta: float = 4.0) -> Tensor:
    """CenterNet's penalty-reduced focal loss, summed over cells and divided by the number of peaks.

    ``logits`` and ``target`` (B, C, F, F); cells with ``target == 1`` are positives.
    """
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1.0).float()
    pos_loss = -torch.log(p) * (1 - p) ** alpha * pos
    neg_loss = -torch.log(1 - p) * p**alpha * (1 - target) ** beta * (1 - pos)
    return (pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1.0)


def box_regression_loss(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean L1 over the 8 regression channels at centre cells; ``mask`` (B, F, F) bool."""
    m = mask[:, None].float()
    return (F.l1_loss(pred, target, reduction="none") * m).sum() / (m.sum() * pred.shape[1]).clamp(min=1.0)


def velocity_loss(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean L1 of the (B, 2, F, F) velocity at centre cells (``mask`` (B, F, F) bool) where the
    target (B, 2, F, F), m/s, is known: NaN targets (nuScenes leaves some velocities unknown) count nothing."""
    known = (mask[:, None] & torch.isfinite(target)).to(pred.dtype)
    error = (pred - torch.nan_to_num(target)).abs() * known
    return error.sum() / known.sum().clamp(min=1.0)


def segmentation_loss(logits: Tensor, target: Tensor) -> Tensor:
    """Per-class sigmoid binary cross-entropy (BEVFusion's vanilla head with BCE), mean over cells."""
    return F.binary_cross_entropy_with_logits(logits, target)


def decode_boxes(out: DetectionOutput, config: ModelConfig, top_k: int = 32, threshold: float = 0.3) -> DecodedBoxes:
    """Peaks of the heatmap (3x3 max-pool NMS) -> top-``top_k`` boxes in the ego frame."""
    heat = torch.sigmoid(out.heatmap)
    b, c, f, _ = heat.shape
    peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).float()
    scores, flat = peaks.flatten(1).topk(min(top_k, c * f * f), dim=1)
    labels = flat // (f * f)
    cell = flat % (f * f)
    row, col = (cell // f).float(), (cell % f).float()
    reg = out.regression.flatten(2).gather(2, cell[:, None].expand(-1, BOX_REGRESSION, -1))  # (B, 8, J)
    size = 2 * config.bev_range / f
    x = (row + reg[:, 0]) * size - config.bev_range
    y = (col + reg[:, 1]) * size - config.bev_range
    lwh = reg[:, 3:6].clamp(-5, 5).exp()
    yaw = torch.atan2(reg[:, 6], reg[:, 7])
    boxes = torch.stack([x, y, reg[:, 2], lwh[:, 0], lwh[:, 1], lwh[:, 2], yaw], -1)
    if out.velocity is None:
        velocity = boxes.new_zeros(b, scores.shape[1], 2)
    else:
        velocity = out.velocity.flatten(2).gather(2, cell[:, None].expand(-1, 2, -1)).transpose(1, 2)  # (B, J, 2)
    return DecodedBoxes(boxes, scores, labels, scores >= threshold, velocity)


def to_predicted_boxes(decoded: DecodedBoxes, index: int, config: ModelConfig) -> tuple[PredictedBox, ...]:
    """The kept detections of batch item ``index`` as the run format's :class:`PredictedBox`."""
    keep = decoded.mask[index].nonzero().flatten().tolist()
    boxes, scores, labels = (
        decoded.boxes[index].detach().cpu().double(),
        decoded.scores[index].detach().cpu(),
        decoded.labels[index].cpu(),
    )
    velocity = decoded.velocity[index].detach().cpu().double()
    return tuple(
        PredictedBox(
            center=(float(boxes[j, 0]), float(boxes[j, 1]), float(boxes[j, 2])),
            size=(float(boxes[j, 3]), float(boxes[j, 4]), float(boxes[j, 5])),
            yaw=float(boxes[j, 6]),
            velocity=(float(velocity[j, 0]), float(velocity[j, 1])),
            category=config.detection_classes[int(labels[j])],
            score=float(scores[j]),
        )
        for j in keep
    )
