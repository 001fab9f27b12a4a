"""The planner's sequence backbone: a bidirectional transformer over [context tokens, query tokens].

``tiny`` is a small pre-norm transformer encoder that trains on 2 CPU cores. The Hugging Face
backbones of the paper (``janus-1.5b``, ``qwen2.5-3b``, ``llava-7b``) are the decoders of those
models, loaded from a local folder (``config.backbone_path``) through the optional extra ``hf``:
:class:`~cmmi_bench.models.hf_backbone.HFBackbone` says which submodule of each is used.

Interface: ``backbone(context (B, N, D), context_mask (B, N) bool, queries (B, L, D)) -> (B, L, D)``,
the hidden states at the query positions (the waypoint tokens the DFM posterior reads).

Examples
--------
>>> import torch
>>> net = TinyTransformer(dim=16, heads=2, layers=1)
>>> net(torch.zeros(2, 5, 16), torch.ones(2, 5, dtype=torch.bool), torch.zeros(2, 3, 16)).shape
torch.Size([2, 3, 16])
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.hf_backbone import ARCHITECTURES, HFBackbone

#: ``tiny`` (here) and the Hugging Face backbones of :mod:`cmmi_bench.models.hf_backbone`.
BACKBONES = ("tiny", *ARCHITECTURES)


class TinyTransformer(nn.Module):
    """A pre-norm transformer encoder; padded context tokens are masked out of attention."""

    def __init__(self, dim: int, heads: int, layers: int, dropout: float = 0.0) -> None:
        super().__init__()
        layer = nn.TransformerEncoderLayer(
            dim, heads, 4 * dim, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def forward(self, context: Tensor, context_mask: Tensor, queries: Tensor) -> Tensor:
        x = torch.cat([context, queries], 1)
        keep = torch.cat([context_mask, torch.ones(queries.shape[:2], dtype=torch.bool, device=queries.device)], 1)
        out = self.encoder(x, src_key_padding_mask=~keep)
        planned: Tensor = self.norm(out[:, context.shape[1] :])
        return planned


def build_backbone(config: ModelConfig) -> nn.Module:
    """The backbone named by ``config.backbone`` (a Hugging Face one reads ``config.backbone_path``)."""
    if config.backbone == "tiny":
        return TinyTransformer(config.dim, config.heads, config.layers)
    if config.backbone in ARCHITECTURES:
        return HFBackbone(config)
    raise ValueError(f"unknown backbone {config.backbone!r} ({', '.join(BACKBONES)})")
