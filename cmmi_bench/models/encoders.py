"""Encoders: front camera -> visual tokens, LiDAR -> BEV map and tokens, prompt -> text tokens,
ego status -> ego tokens. All batch-first, (B, N, D) tokens.

Examples
--------
>>> import torch
>>> from cmmi_bench.models.config import preset
>>> cfg = preset("tiny")
>>> feature_map, tokens = CameraEncoder(cfg)(torch.zeros(2, 3, 64, 64))
>>> feature_map.shape, tokens.shape
(torch.Size([2, 32, 4, 4]), torch.Size([2, 16, 32]))
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.data import EGO_FEATURES, POINT_FEATURES


def _conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class CameraEncoder(nn.Module):
    """(B, 3, S, S) RGB in [0, 1] -> (B, D, S/p, S/p) feature map and (B, (S/p)^2, D) visual tokens.

    A stride-2 conv stem and a patch embedding give the feature map; the tokens are its pixels,
    row-major, plus learned position embeddings. One pass gives both (the ``bevfusion`` fusion
    lifts the map to BEV while the tokens go on to DCMT and the planner).
    """

    mean: Tensor  # (1, 3, 1, 1) ImageNet RGB mean (a buffer)
    std: Tensor  # (1, 3, 1, 1) ImageNet RGB standard deviation (a buffer)

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, p = config.dim, config.patch_size
        self.stem = nn.Sequential(_conv_block(3, d // 2, 2), _conv_block(d // 2, d // 2))
        self.patch = nn.Conv2d(d // 2, d, p // 2, p // 2)
        self.pos = nn.Parameter(torch.zeros(1, config.visual_tokens, d))
        nn.init.normal_(self.pos, std=0.02)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """Returns ``(feature_map (B, D, S/p, S/p), tokens (B, (S/p)^2, D))``."""
        fmap: Tensor = self.patch(self.stem((image - self.mean) / self.std))
        return fmap, fmap.flatten(2).transpose(1, 2) + self.pos


class PillarScatter(nn.Module):
    """(B, P, 4) ego-frame points (x, y, z, intensity) with a (B, P) mask -> (B, C, G, G) pillar BEV.

    A shared point MLP over (x, y, z, intensity, offset from the pillar centre), mean-pooled per
    pillar (max-pooling, PointPillars' choice, has a far slower backward on CPU); empty pillars are 0.
    Row ``i`` runs along +x, column ``j`` along +y (the BevGridSpec layout of :mod:`cmmi_bench.models.data`).
    """

    def __init__(self, config: ModelConfig, channels: int) -> None:
        super().__init__()
        self.range = config.bev_range
        self.cells = config.pillar_cells
        self.res = config.pillar_resolution
        self.mlp = nn.Sequential(
            nn.Linear(POINT_FEATURES + 2, channels),
            nn.LayerNorm(channels),
            nn.ReLU(inplace=True),
            nn.Linear(channels, channels),
        )

    def forward(self, points: Tensor, mask: Tensor) -> Tensor:
        b, p, _ = points.shape
        g = self.cells
        row = ((points[..., 0] + self.range) / self.res).floor().clamp(0, g - 1)
        col = ((points[..., 1] + self.range) / self.res).floor().clamp(0, g - 1)
        centre_x = (row + 0.5) * self.res - self.range
        centre_y = (col + 0.5) * self.res - self.range
        feats = torch.cat(
            [
                points / torch.tensor([self.range, self.range, 4.0, 1.0], device=points.device),
                ((points[..., :2] - torch.stack([centre_x, centre_y], -1)) / self.res),
            ],
            -1,
        )
        feats = torch.relu(self.mlp(feats))  # (B, P, C)
        index = (row * g + col).long() + (torch.arange(b, device=points.device) * g * g)[:, None]
        index = torch.where(mask, index, torch.full_like(index, b * g * g)).reshape(
            -1
        )  # masked points go to a dump cell
        c = feats.shape[-1]
        total = torch.zeros(b * g * g + 1, c, device=points.device, dtype=feats.dtype).index_add(
            0, index, feats.reshape(-1, c)
        )
        count = torch.zeros(b * g * g + 1, device=points.device, dtype=feats.dtype).index_add(
            0, index, torch.ones_like(index, dtype=feats.dtype)
        )
        grid = total / count.clamp(min=1.0)[:, None]
        return grid[:-1].view(b, g, g, c).permute(0, 3, 1, 2).contiguous()


class LidarEncoder(nn.Module):
    """LiDAR -> BEV feature map (B, C, F, F) (F = pillar cells / stride) and pooled BEV tokens
    (B, bev_pool^2, D), row-major over the pooled grid (rows along +x, columns along +y).

    :meth:`feature_map` and :meth:`tokens` are the two halves of :meth:`forward`, so that a
    fused map (camera BEV + LiDAR BEV, the ``bevfusion`` fusion) can be tokenised instead.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        c = config.bev_channels
        self.scatter = PillarScatter(config, c)
        layers, stride = [], config.bev_stride
        while stride > 1:
            layers.append(_conv_block(c, c, 2))
            stride //= 2
        layers += [_conv_block(c, c), _conv_block(c, c)]
        self.backbone = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(config.bev_pool)
        self.project = nn.Sequential(nn.Linear(c, config.dim), nn.GELU(), nn.Linear(config.dim, config.dim))
        self.pos = nn.Parameter(torch.zeros(1, config.bev_tokens, config.dim))
        nn.init.normal_(self.pos, std=0.02)

    def feature_map(self, points: Tensor, mask: Tensor) -> Tensor:
        """(B, P, 4) ego-frame points and (B, P) mask -> (B, C, F, F) BEV feature map."""
        fmap: Tensor = self.backbone(self.scatter(points, mask))
        return fmap

    def tokens(self, fmap: Tensor) -> Tensor:
        """(B, C, F, F) BEV feature map -> (B, bev_pool^2, D) pooled BEV tokens."""
        projected: Tensor = self.project(self.pool(fmap).flatten(2).transpose(1, 2))
        return projected + self.pos

    def forward(self, points: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Returns ``(feature_map (B, C, F, F), tokens (B, M, D))``."""
        fmap = self.feature_map(points, mask)
        return fmap, self.tokens(fmap)


class TextEncoder(nn.Module):
    """(B, L) word-hash ids (0 = padding) -> (B, L, D) text tokens (embedding + position)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.embed = nn.Embedding(config.text_vocab, config.dim, padding_idx=0)
        self.pos = nn.Parameter(torch.zeros(1, config.text_len, config.dim))
        nn.init.normal_(self.pos, std=0.02)

    def forward(self, ids: Tensor) -> Tensor:
        embedded: Tensor = self.embed(ids)
        return embedded + self.pos[:, : ids.shape[1]]


class EgoEncoder(nn.Module):
    """(B, 8) ego status (velocity, acceleration, command one-hot) -> (B, 3, D) ego tokens
    (one each for velocity, acceleration and command)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.dim
        self.velocity = nn.Sequential(nn.Linear(2, d), nn.GELU(), nn.Linear(d, d))
        self.acceleration = nn.Sequential(nn.Linear(2, d), nn.GELU(), nn.Linear(d, d))
        self.command = nn.Linear(EGO_FEATURES - 4, d)

    def forward(self, ego: Tensor) -> Tensor:
        return torch.stack(
            [self.velocity(ego[:, 0:2] / 10.0), self.acceleration(ego[:, 2:4] / 3.0), self.command(ego[:, 4:])], 1
        )
