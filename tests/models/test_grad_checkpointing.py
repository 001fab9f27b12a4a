"""Gradient checkpointing of a Hugging Face backbone: in train mode the decoder recomputes its
layers in the backward pass and the gradients are those without checkpointing; the flag is
refused for a planner without such a backbone."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

transformers = pytest.importorskip("transformers")

from cmmi_bench.cli.app import app  # noqa: E402
from cmmi_bench.core.errors import InputError  # noqa: E402
from cmmi_bench.models.backbone import build_backbone  # noqa: E402
from cmmi_bench.models.config import preset  # noqa: E402

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
CFG = replace(preset("tiny"), steps=2)


@pytest.fixture(scope="module")
def qwen(tmp_path_factory):
    torch.manual_seed(0)
    model = transformers.Qwen2ForCausalLM(
        transformers.Qwen2Config(
            hidden_size=48,
            intermediate_size=64,
            num_hidden_layers=3,
            num_attention_heads=2,
            num_key_value_heads=1,
            vocab_size=96,
            max_position_embeddings=256,
        )
    )
    folder = tmp_path_factory.mktemp("qwen")
    model.save_pretrained(folder)
    return folder


def _gradients(folder: Path, checkpointing: bool) -> tuple[dict[str, torch.Tensor], int, int]:
    """The gradients of a loss, the tensors autograd kept in the forward pass, and the forward
    passes of the first layer's query projection (transformers checkpoints a layer's forward)."""
    torch.manual_seed(1)
    net = build_backbone(replace(CFG, backbone="qwen2.5-3b", backbone_path=str(folder))).train()
    if checkpointing:
        net.enable_gradient_checkpointing()
    calls, kept = [0], [0]
    hook = net.decoder.layers[0].self_attn.q_proj.register_forward_hook(lambda *_: calls.__setitem__(0, calls[0] + 1))
    torch.manual_seed(2)
    ctx, mask, q = (
        torch.randn(2, 5, CFG.dim),
        torch.tensor([[True] * 5, [True, True, True, False, False]]),
        torch.randn(2, 4, CFG.dim),
    )

    def pack(t: torch.Tensor) -> torch.Tensor:
        kept[0] += 1
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        loss = net(ctx, mask, q).pow(2).mean()
    loss.backward()
    hook.remove()
    return {n: p.grad.clone() for n, p in net.named_parameters() if p.grad is not None}, kept[0], calls[0]


def test_checkpointed_gradients_equal_the_plain_ones(qwen):
    plain, plain_kept, plain_calls = _gradients(qwen, False)
    checkpointed, checkpointed_kept, checkpointed_calls = _gradients(qwen, True)
    assert (plain_calls, checkpointed_calls) == (1, 2)  # the layer ran again in the backward pass
    assert checkpointed_kept < plain_kept / 3  # instead of keeping its activations
    assert plain.keys() == checkpointed.keys() and any(k.startswith("decoder.layers.") for k in plain)
    for name in plain:
        torch.testing.assert_close(checkpointed[name], plain[name], rtol=1e-5, atol=1e-7)


def test_the_flag_needs_a_hugging_face_backbone(tmp_path):
    result = CliRunner().invoke(
        app, ["train", "--data", str(SAMPLES), "--out", str(tmp_path / "t"), "--grad-checkpointing", "--limit", "2"]
    )
    assert isinstance(result.exception, InputError) and result.exception.field == "--grad-checkpointing"
    assert "backbone tiny" in str(result.exception) and not (tmp_path / "t" / "train.json").exists()
