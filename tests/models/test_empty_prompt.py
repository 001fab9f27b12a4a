"""A sample with no usable prompt text (``Sample.prompt == ""``) never crashes a model: its text
interaction has an empty set to transport to, so its tokens pass through and it adds no text loss."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from cmmi_bench.models.cmmi import PERCEPTION, CMMIModel
from cmmi_bench.models.config import preset
from cmmi_bench.models.data import DrivingDataset, collate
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
    ds = DrivingDataset(SAMPLES, BASE, limit=3)
    out = collate([ds[0], ds[1], ds[2]])
    out["text_mask"] = out["text_mask"].clone()
    out["text_mask"][1] = False  # item 1 has no prompt tokens
    out["text"] = torch.where(out["text_mask"], out["text"], torch.zeros_like(out["text"]))
    return out


@pytest.mark.parametrize("ablation", [None, "no-dcmt"])
def test_an_item_without_text_trains_and_keeps_its_tokens(batch, ablation):
    torch.manual_seed(0)
    model = CMMIModel(resolve("cmmi", ablation).config(base=BASE))
    losses = model.losses(batch, PERCEPTION, generator=torch.Generator().manual_seed(0))
    total = model.total_loss(losses)
    total.backward()
    assert torch.isfinite(total) and "ot" in losses
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in model.parameters())
    model.eval()  # batch statistics would tie the items together
    with torch.no_grad():
        enc = model.encode(batch)
        # the text-free item equals what the interaction-free model gives it; the others were changed
        plain = replace(model.config, prompts="none")
        bare = CMMIModel(plain)
        bare.load_state_dict(model.state_dict(), strict=False)
        bare.eval()
        ref = bare.encode(batch)
    torch.testing.assert_close(enc.bev[1], ref.bev[1])
    assert not torch.allclose(enc.bev[0], ref.bev[0])
    # the same item alone in its batch: an all-empty text batch
    alone = {k: v[1:2] if isinstance(v, torch.Tensor) else v[1:2] for k, v in batch.items()}
    with torch.no_grad():
        torch.testing.assert_close(model.encode(alone).bev, ref.bev[1:2])
