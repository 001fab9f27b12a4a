"""Mixed precision: bf16 and fp16 run the forward pass under autocast while the master weights
and the optimiser stay float32 (fp16 with a GradScaler whose state is checkpointed); a CUDA
request without a CUDA device, or bf16 on a GPU without it, is a clear input error."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.models.choices import Precision
from cmmi_bench.models.config import preset
from cmmi_bench.models.registry import resolve
from cmmi_bench.models.training import autocast, check_precision, train

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
SMALL = ["--limit", "4", "--max-steps", "1", "--steps", "2", "--batch-size", "2", "--checkpoint-every", "1"]


def test_autocast_lowers_the_matmuls_only_in_reduced_precision():
    layer, x = nn.Linear(4, 4), torch.randn(2, 4)
    cpu = torch.device("cpu")
    for precision, dtype in (
        (Precision.fp32, torch.float32),
        (Precision.bf16, torch.bfloat16),
        (Precision.fp16, torch.float16),
    ):
        with autocast(precision, cpu):
            assert layer(x).dtype == dtype
    assert layer.weight.dtype == torch.float32


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_reduced_precision_training_keeps_float32_master_weights(tmp_path, precision):
    out = tmp_path / precision
    # a perception stage of 2 steps (one mid-epoch checkpoint) so that last.pt holds the optimiser state
    result = CliRunner().invoke(
        app,
        [
            "train",
            "--data",
            SAMPLES,
            "--out",
            out,
            "--precision",
            precision,
            "--stage",
            "perception",
            *SMALL[:2],
            "--max-steps",
            "2",
            *SMALL[4:],
        ],
    )
    assert result.exit_code == 0, (result.output, result.exception)
    log = json.loads((out / "train.json").read_text())
    assert log["precision"] == precision and all(torch.isfinite(torch.tensor(h["total"])) for h in log["history"])
    checkpoint = torch.load(out / "checkpoints" / "perception.pt", map_location="cpu", weights_only=False)
    assert {v.dtype for v in checkpoint["weights"].values() if v.is_floating_point()} == {torch.float32}
    assert checkpoint["training"]["precision"] == precision


def test_fp16_checkpoints_its_loss_scale(tmp_path, monkeypatch):
    import cmmi_bench.models.training as training

    saved = []
    monkeypatch.setattr(
        training,
        "save_checkpoint",
        lambda *args, **kwargs: saved.append(args[6] if len(args) > 6 else kwargs.get("optimisation")),
    )
    spec = resolve("cmmi")
    train(
        spec,
        spec.config("tiny", steps=2, batch_size=2),
        SAMPLES,
        tmp_path / "r",
        stage="perception",
        limit=4,
        progress=False,
        options=training.TrainOptions(precision="fp16", checkpoint_every=1),
    )
    mid = next(s for s in saved if s is not None)
    assert mid["scaler"]["scale"] > 1 and {"optimizer", "scheduler"} <= set(
        mid
    )  # dynamic loss scaling, resumed with the run


def test_the_paper_preset_keeps_float32_weights():
    assert preset("paper").backbone_dtype == "float32"  # reduced precision is --precision's, through autocast


def test_cuda_requests_fail_clearly_without_a_gpu(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    result = CliRunner().invoke(app, ["train", "--data", SAMPLES, "--out", tmp_path / "c", "--device", "cuda", *SMALL])
    assert isinstance(result.exception, InputError) and result.exception.field == "--device"
    spec = resolve("cmmi")
    with pytest.raises(InputError, match="no CUDA device"):
        train(spec, spec.config("tiny"), SAMPLES, tmp_path / "d", device="cuda", progress=False)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: False)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "an old GPU")
    with pytest.raises(InputError, match="an old GPU") as err:
        check_precision(Precision.bf16, torch.device("cuda", 0))
    assert err.value.field == "--precision"
    check_precision(Precision.fp16, torch.device("cuda", 0))  # fp16 needs no bf16 support
