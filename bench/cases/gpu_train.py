"""Training on an accelerator: samples/s and peak memory of CMMI optimiser steps with a Hugging
Face planner backbone.

On a CUDA machine the case trains the ``paper`` preset (384 px images, 60,000 points, a 180 x 180
BEV map, 20,001 waypoint tokens, batch 4) with the ``janus-1.5b`` architecture's backbone as a
tiny random-weight model (a two-layer Llama decoder of hidden size 48 in transformers' Janus
format, ``tests/tools/tiny_hf_backbones.py``; the real weights are not in the repository, so the
figures are those of the rest of the model around a small decoder). The forward pass runs under
bf16 autocast (fp16 with a gradient scaler on a GPU without bf16), the weights and AdamW stay
float32, as ``train --precision bf16`` does. Without CUDA the same code runs the ``tiny`` preset
in float32 on the CPU (what CI exercises).

Each stage (perception, planning) builds its batches from ``data_samples/synthetic`` first (going
round its 60 samples again when the steps need more) and moves them to the device, so the timed
steps measure the model, not the loader (the ``train-loader`` case measures that); then
:data:`WARMUP` untimed and :data:`STEPS` timed calls of
:func:`cmmi_bench.models.training.optimiser_step`, each with its own DFM noise. CUDA runs kernels
asynchronously: ``torch.cuda.synchronize()`` runs before the clock starts and before it stops.
Samples/s is ``steps * batch_size / seconds``; the peak is ``torch.cuda.max_memory_allocated`` (and
``max_memory_reserved``) since the statistics were reset with the model, the optimiser and the
batches on the device, or on the CPU the process's peak resident memory. No anchor, no target: the
case records what a machine does.
"""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from cmmi_bench.bench.harness import REPO, Case, CaseResult, Timing, peak_mb, use_test_tools

DATA = REPO / "data_samples" / "synthetic"
BACKBONE = "janus-1.5b"
#: untimed and timed optimiser steps per stage (full run, --quick)
WARMUP, STEPS = (2, 1), (10, 3)
STAGES = ("perception", "planning")


@dataclass(frozen=True, slots=True)
class StageMeasurement:
    """One stage's timed optimiser steps: ``seconds`` for ``steps`` steps of ``batch_size`` samples,
    the peak memory (MB) and what it counts, and the last step's finite total loss."""

    stage: str
    steps: int
    batch_size: int
    seconds: float
    peak_memory_mb: float
    memory: str
    last_loss: float

    @property
    def samples_per_s(self) -> float:
        return self.steps * self.batch_size / self.seconds

    def to_json(self) -> dict[str, Any]:
        return {
            "steps": self.steps,
            "batch_size": self.batch_size,
            "seconds": round(self.seconds, 4),
            "samples_per_s": round(self.samples_per_s, 2),
            "peak_memory_mb": round(self.peak_memory_mb, 1),
            "memory": self.memory,
            "last_loss": self.last_loss,
        }


def default_setup(device: str) -> tuple[str, str]:
    """The preset and precision the case trains on ``device``: ``paper`` in bf16 (fp16 without
    bf16 support) on a GPU, ``tiny`` in fp32 on the CPU."""
    import torch

    if torch.device(device).type == "cuda":
        return "paper", "bf16" if torch.cuda.is_bf16_supported() else "fp16"
    return "tiny", "fp32"


def batch_indices(samples: int, batch_size: int, count: int) -> list[list[int]]:
    """The sample indices of ``count`` consecutive batches of ``batch_size`` out of ``samples``, going round
    again from 0 when they need more (a full run's 12 batches of 8 take 96 of ``data_samples``' 60: each batch
    is its own optimiser step, and the timing measures the model, whatever the samples).

    Examples
    --------
    >>> batch_indices(5, 2, 3)
    [[0, 1], [2, 3], [4, 0]]
    """
    if batch_size > samples:
        raise ValueError(f"a batch of {batch_size} needs more than the {samples} samples of {DATA}")
    return [[i % samples for i in range(b * batch_size, (b + 1) * batch_size)] for b in range(count)]


def measure_training(
    device: str, preset_name: str, precision: str, backbone_path: Path, *, steps: int, warmup: int, seed: int = 0
) -> list[StageMeasurement]:
    """Time ``steps`` optimiser steps per stage (after ``warmup``) of CMMI at ``preset_name`` with
    the Hugging Face backbone saved in ``backbone_path``, on ``device`` in ``precision``."""
    import torch

    from cmmi_bench.models.choices import Precision
    from cmmi_bench.models.cmmi import CMMIModel
    from cmmi_bench.models.config import preset
    from cmmi_bench.models.data import DrivingDataset, collate, to_device
    from cmmi_bench.models.hf_backbone import HFBackbone
    from cmmi_bench.models.training import check_precision

    dev, mode = torch.device(device), Precision(precision)
    check_precision(mode, dev)
    config = replace(preset(preset_name), backbone=BACKBONE, backbone_path=str(backbone_path))
    dataset = DrivingDataset(DATA, config)
    count = warmup + steps
    torch.manual_seed(seed)
    model = CMMIModel(config).to(dev).train()
    if not isinstance(getattr(model.planner, "backbone", None), HFBackbone):
        raise RuntimeError(f"the planner of {preset_name} with backbone {BACKBONE} has no Hugging Face backbone")
    batches = [
        to_device(collate([dataset[i] for i in indices]), dev)
        for indices in batch_indices(len(dataset), config.batch_size, count)
    ]
    return [_timed_stage(model, batches, stage, mode, dev, warmup, seed) for stage in STAGES]


def _timed_stage(
    model: Any, batches: list[dict[str, Any]], stage: str, mode: Any, dev: Any, warmup: int, seed: int
) -> StageMeasurement:
    """``batches[:warmup]`` untimed, then the others timed, one optimiser step each (AdamW on
    ``stage``'s parameters)."""
    import torch

    from cmmi_bench.models.choices import Precision
    from cmmi_bench.models.training import derived_seed, optimiser_step

    params = model.trainable(stage)
    optimizer = torch.optim.AdamW(params, lr=model.config.lr, weight_decay=model.config.weight_decay)
    scaler = torch.amp.GradScaler(dev.type, enabled=mode is Precision.fp16)
    cuda = dev.type == "cuda"

    def step(i: int) -> float:
        noise = torch.Generator(device=dev).manual_seed(derived_seed(seed, stage, i))

        def total(batch: dict[str, Any]) -> Any:
            terms = model.losses(batch, stage, generator=noise)
            return model.total_loss(terms), terms

        return optimiser_step([batches[i]], total, params, optimizer, scaler, mode, dev).losses["total"]

    for i in range(warmup):
        step(i)
    if cuda:
        torch.cuda.synchronize(dev)  # the warm-up's kernels are done before the clock starts
        torch.cuda.reset_peak_memory_stats(dev)
    start = time.perf_counter()
    losses = [step(i) for i in range(warmup, len(batches))]
    if cuda:
        torch.cuda.synchronize(dev)  # and the timed steps' kernels before it stops
    seconds = time.perf_counter() - start
    if not losses or not math.isfinite(losses[-1]):
        raise RuntimeError(f"{stage}: the last timed step's loss is {losses[-1:]}")
    if cuda:
        peak = torch.cuda.max_memory_allocated(dev) / 2**20
        memory = f"torch.cuda.max_memory_allocated (max reserved {torch.cuda.max_memory_reserved(dev) / 2**20:.0f} MB)"
    else:
        peak, memory = peak_mb(), "peak resident memory of the process"
    return StageMeasurement(stage, len(losses), model.config.batch_size, seconds, peak, memory, losses[-1])


def run(quick: bool) -> CaseResult:
    import torch
    import transformers

    use_test_tools()
    from tiny_hf_backbones import HIDDEN, save_tiny

    device = "cuda" if torch.cuda.is_available() else "cpu"
    preset_name, precision = default_setup(device)
    warmup, steps = WARMUP[1 if quick else 0], STEPS[1 if quick else 0]
    with tempfile.TemporaryDirectory(prefix="bench-gpu-train-") as folder:
        torch.manual_seed(0)
        save_tiny(BACKBONE, Path(folder))
        stages = measure_training(device, preset_name, precision, Path(folder), steps=steps, warmup=warmup)
    planning = next(s for s in stages if s.stage == "planning")
    details: dict[str, Any] = {
        "device": torch.cuda.get_device_name(0) if device == "cuda" else "cpu",
        "preset": preset_name,
        "precision": precision,
        "backbone": f"{BACKBONE} architecture, random weights, {HIDDEN} hidden, 2 layers",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "transformers": transformers.__version__,
        "torch_threads": torch.get_num_threads(),
        **{s.stage: s.to_json() for s in stages},
    }
    return CaseResult(
        name="gpu-train",
        description=f"CMMI training steps ({preset_name} preset, {precision}, "
        f"tiny random-weight {BACKBONE} backbone) on {device}",
        size=f"{steps} timed steps per stage after {warmup}, "
        f"batches of {planning.batch_size} from data_samples/synthetic",
        ours=Timing((planning.seconds,)),
        target="samples/s and peak memory reported (paper preset on CUDA; tiny on CPU)",
        met=None,
        details=details,
    )


CASE = Case(
    "gpu-train",
    "training steps with a Hugging Face backbone: samples/s and peak GPU memory (paper on CUDA, tiny on CPU)",
    "samples/s and peak memory reported",
    run,
)
