"""Hugging Face planner backbones: tiny random-weight Janus, Qwen2 and LLaVA models are built with
transformers (``tests/tools/tiny_hf_backbones.py``), saved with save_pretrained, and loaded back
through our model and CLI code.

What is compared: the loaded decoder's weights against the in-memory model that was saved (not
against our loader); bidirectional attention and padding against changed inputs; gradients
reaching the pretrained weights; the CLI train -> run round trip; the errors a user can cause."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

transformers = pytest.importorskip("transformers")

from cmmi_bench.cli.app import app  # noqa: E402
from cmmi_bench.core.errors import InputError, MissingExtra  # noqa: E402
from cmmi_bench.core.predictions import read_predictions, read_run  # noqa: E402
from cmmi_bench.models.backbone import build_backbone  # noqa: E402
from cmmi_bench.models.config import preset  # noqa: E402
from cmmi_bench.models.hf_backbone import HFBackbone  # noqa: E402
from cmmi_bench.models.planner import DFMPlanner  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from tiny_hf_backbones import BUILDERS, HIDDEN  # noqa: E402

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
CFG = replace(preset("tiny"), steps=2, refine_iterations=2)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """name -> (folder, the saved model's decoder state dict, the decoder's class name)."""
    torch.manual_seed(0)
    out = {}
    for name, build in BUILDERS.items():
        model, decoder, cls = build()
        folder = tmp_path_factory.mktemp(name)
        model.save_pretrained(folder)
        out[name] = (folder, {k: v.detach().clone() for k, v in decoder.state_dict().items()}, cls)
    return out


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_each_architecture_loads_its_decoder_weights_from_the_folder(name, saved):
    folder, expected, cls = saved[name]
    net = build_backbone(replace(CFG, backbone=name, backbone_path=str(folder)))
    assert isinstance(net, HFBackbone) and type(net.decoder).__name__ == cls and net.hidden_size == HIDDEN
    got = net.decoder.state_dict()
    # the vocabulary table is dropped on purpose; every other decoder weight is the saved one
    assert set(expected) - set(got) == {"embed_tokens.weight"} and set(got) <= set(expected)
    for key, value in got.items():
        assert torch.equal(value, expected[key]), key


def test_attention_is_bidirectional_and_ignores_padded_context(saved):
    net = build_backbone(replace(CFG, backbone="janus-1.5b", backbone_path=str(saved["janus-1.5b"][0]))).eval()
    torch.manual_seed(1)
    ctx, q = torch.randn(2, 5, CFG.dim), torch.randn(2, 4, CFG.dim)
    mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
    with torch.no_grad():
        a = net(ctx, mask, q)
        later = q.clone()
        later[:, -1] += 1.0
        b = net(ctx, mask, later)
        padded = ctx.clone()
        padded[1, 3:] = 50.0
        c = net(padded, mask, q)
    assert a.shape == (2, 4, CFG.dim)
    # a causal decoder would leave the first query untouched by a change of the last one
    assert (a[:, 0] - b[:, 0]).abs().max() > 1e-4
    assert torch.allclose(a[1], c[1], atol=1e-5) and torch.equal(a[0], c[0])


def test_planner_forward_backward_reaches_the_pretrained_weights(saved):
    cfg = replace(CFG, backbone="llava-7b", backbone_path=str(saved["llava-7b"][0]))
    torch.manual_seed(2)
    planner = DFMPlanner(cfg)
    ctx, mask = torch.randn(2, 6, cfg.dim), torch.ones(2, 6, dtype=torch.bool)
    target = torch.cumsum(torch.rand(2, 8, 2), 1)
    out = planner.losses(
        ctx, mask, target, torch.ones(2, 8, dtype=torch.bool), generator=torch.Generator().manual_seed(0)
    )
    (out.dfm + out.plan).backward()
    grads = [p.grad for p in planner.backbone.decoder.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)
    samples = planner.sample(ctx, mask, steps=2, generator=torch.Generator().manual_seed(0))
    assert samples.shape == (2, 2, 8, 2) and torch.isfinite(samples).all()
    half = build_backbone(
        replace(cfg, backbone_dtype="bfloat16")
    )  # a bf16 decoder for inference; the projections stay fp32
    assert next(half.decoder.parameters()).dtype == torch.bfloat16
    with torch.no_grad():
        out = half(ctx, mask, torch.randn(2, 3, cfg.dim))
    assert out.dtype == torch.float32 and torch.isfinite(out).all()


def test_cli_trains_and_runs_with_a_hf_backbone_and_a_moved_weights_folder(saved, tmp_path):
    folder = tmp_path / "qwen"
    shutil.copytree(saved["qwen2.5-3b"][0], folder)
    out = tmp_path / "train"
    runner = CliRunner()
    small = ["--limit", "2", "--max-steps", "1", "--steps", "2", "--batch-size", "2"]
    result = runner.invoke(
        app,
        [
            "train",
            "--data",
            str(SAMPLES),
            "--out",
            str(out),
            "--backbone",
            "qwen2.5-3b",
            "--backbone-path",
            str(folder),
            "--grad-checkpointing",
            *small,
        ],
    )
    assert result.exit_code == 0, (result.output, result.exception)
    assert json.loads((out / "train.json").read_text())["grad_checkpointing"] is True
    payload = torch.load(out / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)
    assert payload["config"]["backbone"] == "qwen2.5-3b" and payload["config"]["backbone_path"] == str(folder.resolve())
    key = "layers.0.self_attn.q_proj.weight"
    assert not torch.equal(
        payload["weights"][f"planner.backbone.decoder.{key}"], saved["qwen2.5-3b"][1][key]
    )  # fine-tuned in stage 2
    moved = tmp_path / "qwen-moved"
    folder.rename(moved)
    run = [
        "run",
        "--data",
        str(SAMPLES),
        "--checkpoint",
        str(out / "checkpoints" / "last.pt"),
        "--limit",
        "2",
        "--steps",
        "2",
    ]
    gone = runner.invoke(app, [*run, "--out", str(tmp_path / "run-gone")])
    assert (
        isinstance(gone.exception, InputError) and gone.exception.field == "backbone_path"
    )  # the recorded folder is gone
    result = runner.invoke(app, [*run, "--out", str(tmp_path / "run"), "--backbone-path", str(moved)])
    assert result.exit_code == 0, (result.output, result.exception)
    frame = read_predictions(tmp_path / "run")
    assert frame.height == 2 and torch.isfinite(torch.tensor(frame["trajectory"].to_list())).all()
    assert read_run(tmp_path / "run")["options"]["config"]["backbone"] == "qwen2.5-3b"  # what matches abl-backbone rows


def test_missing_or_wrong_weights_folder_is_an_input_error(saved, tmp_path):
    with pytest.raises(InputError, match="backbone_path") as err:
        build_backbone(replace(CFG, backbone="janus-1.5b"))
    assert err.value.field == "backbone_path"
    with pytest.raises(InputError) as err:
        build_backbone(replace(CFG, backbone="qwen2.5-3b", backbone_path=str(tmp_path / "nowhere")))
    assert err.value.path == str(tmp_path / "nowhere")
    with pytest.raises(InputError, match="config.json"):
        build_backbone(replace(CFG, backbone="qwen2.5-3b", backbone_path=str(tmp_path)))
    with pytest.raises(InputError) as err:  # a Qwen2 folder given as Janus
        build_backbone(replace(CFG, backbone="janus-1.5b", backbone_path=str(saved["qwen2.5-3b"][0])))
    assert err.value.field == "model_type" and err.value.got == "'qwen2'"
    result = CliRunner().invoke(
        app,
        [
            "train",
            "--data",
            str(SAMPLES),
            "--out",
            str(tmp_path / "t"),
            "--preset",
            "paper",
            "--limit",
            "1",
            "--max-steps",
            "1",
        ],
    )
    assert isinstance(result.exception, InputError) and "--backbone-path" in str(
        result.exception
    )  # the paper preset names janus-1.5b
    result = CliRunner().invoke(
        app, ["train", "--data", str(SAMPLES), "--out", str(tmp_path / "t"), "--backbone", "gpt-9"]
    )
    assert isinstance(result.exception, InputError) and result.exception.field == "--backbone"


def test_missing_transformers_names_the_extra(saved, monkeypatch):
    monkeypatch.setitem(sys.modules, "transformers", None)  # `import transformers` now raises ImportError
    with pytest.raises(MissingExtra, match=r"cmmi-bench\[hf\]"):
        build_backbone(replace(CFG, backbone="qwen2.5-3b", backbone_path=str(saved["qwen2.5-3b"][0])))
