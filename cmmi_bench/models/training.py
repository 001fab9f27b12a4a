"""Training: perception pretraining, then planning fine-tuning (AdamW, weight decay 0.01).

Checkpoints go to ``OUT/checkpoints/`` (``last.pt`` after every epoch, ``perception.pt`` and
``planning.pt`` at the end of each stage), each written to a temporary name and renamed. A
second ``train`` with the same ``--out`` resumes from ``last.pt``: the epoch order and the
DFM noise of epoch ``e`` of stage ``s`` come from generators seeded by ``(seed, s, e)``, so a
resumed run ends with the same weights as an uninterrupted one (on CPU, where
``torch.use_deterministic_algorithms`` holds).

Under ``torchrun`` (:mod:`cmmi_bench.models.distributed`) each process trains a
:class:`~torch.nn.parallel.DistributedDataParallel` replica on its
:class:`~torch.utils.data.DistributedSampler` share of every epoch (seeded by ``(seed, s)``
and the epoch; the DFM noise also by the rank). Gradients are averaged and rank 0's
batch-norm statistics are broadcast after every epoch, so every rank ends with the same
weights; only rank 0 writes checkpoints, ``train.json`` and progress. The logged losses
are the means over the ranks.

Examples
--------
>>> stage_order("all")
('perception', 'planning')
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler

from cmmi_bench.core import atomic
from cmmi_bench.core.console import stderr
from cmmi_bench.core.errors import InputError
from cmmi_bench.models.cmmi import PERCEPTION, PLANNING, CMMIModel
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.data import DrivingDataset, collate, to_device
from cmmi_bench.models.distributed import DistributedRun, barrier, broadcast_buffers, mean_over_ranks, process_group
from cmmi_bench.models.registry import ModelSpec, resolve

CHECKPOINT_FORMAT = "cmmi-bench-checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
STAGES = (PERCEPTION, PLANNING)


def stage_order(stage: str) -> tuple[str, ...]:
    """``perception``, ``planning`` or ``all`` (both, in order) as a tuple of stages."""
    if stage == "all":
        return STAGES
    if stage in STAGES:
        return (stage,)
    raise ValueError(f"unknown stage {stage!r} (perception, planning, all)")


def derived_seed(seed: int, *parts: object) -> int:
    """A 63-bit seed from ``seed`` and labels (stable across processes and machines)."""
    return (seed * 1_000_003 + zlib.crc32(repr(parts).encode())) % (2**63)


def set_determinism(seed: int, device: torch.device) -> None:
    """Seed torch and, on CPU, insist on deterministic kernels."""
    torch.manual_seed(seed)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)


@dataclass
class TrainState:
    """Where training stands: stages finished, the current stage and epochs done in it, history."""

    done: list[str] = field(default_factory=list)
    stage: str | None = None
    epoch: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True)
class TrainResult:
    """``checkpoint``: ``last.pt``; ``model``: the trained weights of this process (every rank's are the same)."""

    checkpoint: Path
    history: list[dict[str, Any]]
    seconds: float
    model: CMMIModel


def save_checkpoint(path: Path, spec: ModelSpec, config: ModelConfig, model: CMMIModel, seed: int, state: TrainState,
                    optimizer: torch.optim.Optimizer | None = None) -> None:  # fmt: skip
    """Write a checkpoint atomically (weights on CPU, so it loads on any device)."""
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model": spec.model,
        "ablation": spec.ablation,
        "config": config.to_json(),
        "seed": seed,
        "state": {"done": list(state.done), "stage": state.stage, "epoch": state.epoch, "history": state.history},
        "weights": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer": None if optimizer is None else optimizer.state_dict(),
    }
    with atomic.atomic_path(path) as tmp:
        torch.save(payload, tmp)


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and check a checkpoint file (an :class:`InputError` naming the file otherwise)."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise InputError(path, None, "an existing checkpoint (written by `cmmi-bench train`)") from None
    except Exception as exc:  # truncated or not a torch file
        raise InputError(path, None, "a readable torch checkpoint", got=f"{type(exc).__name__}: {exc}"[:200]) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, "format", repr(CHECKPOINT_FORMAT), got=repr(payload.get("format") if isinstance(payload, dict) else type(payload)))
    return payload


def load_model(path: str | Path, device: torch.device | str = "cpu", **config_overrides: Any) -> tuple[ModelSpec, ModelConfig, CMMIModel, dict[str, Any]]:
    """The spec, config and model (weights loaded, eval mode, on ``device``) of a checkpoint.

    ``config_overrides`` change inference-only fields (``steps``, the ``refine*`` switches);
    they do not change the weights' shapes.
    """
    payload = read_checkpoint(path)
    spec = resolve(payload["model"], payload["ablation"])
    config = ModelConfig.from_json(payload["config"])
    config = ModelConfig.from_json({**config.to_json(), **{k: v for k, v in config_overrides.items() if v is not None}})
    model = CMMIModel(config)
    model.load_state_dict(payload["weights"])
    return spec, config, model.to(device).eval(), payload


def train(
    spec: ModelSpec,
    config: ModelConfig,
    data: str | Path,
    out: str | Path,
    *,
    stage: str = "all",
    epochs: int = 1,
    seed: int = 0,
    device: str = "cpu",
    split: str | None = "train",
    max_steps: int | None = None,
    limit: int | None = None,
    init: str | Path | None = None,
    progress: bool = True,
    allow_missing_sensors: bool = False,
) -> TrainResult:
    """Train ``spec`` on ``data`` into ``out`` (resuming from ``out/checkpoints/last.pt`` if present).

    ``epochs`` is per stage; ``max_steps`` caps the optimiser steps per epoch and ``limit`` the
    samples (the first ``limit`` of ``split``), for smoke runs and tests. ``init``: start from the
    weights of another checkpoint of the same architecture (e.g. ``--stage planning`` from a
    ``perception.pt``); ignored when resuming. Under ``torchrun``, ``device`` cuda means
    ``cuda:LOCAL_RANK``, ``max_steps`` caps the steps of each rank and ``limit`` the samples
    of all ranks together. A sample without a sensor the model reads is bad input unless
    ``allow_missing_sensors`` (zeros, counted in ``train.json``'s ``missing_sensors``).
    """
    run = DistributedRun.from_env()
    dev = run.device(device)
    with process_group(run, dev):
        return _train(spec, config, data, out, stage=stage, epochs=epochs, seed=seed, device=device, split=split,
                      max_steps=max_steps, limit=limit, init=init, progress=progress, run=run, dev=dev,
                      allow_missing_sensors=allow_missing_sensors)  # fmt: skip


def _train(
    spec: ModelSpec,
    config: ModelConfig,
    data: str | Path,
    out: str | Path,
    *,
    stage: str,
    epochs: int,
    seed: int,
    device: str,
    split: str | None,
    max_steps: int | None,
    limit: int | None,
    init: str | Path | None,
    progress: bool,
    run: DistributedRun,
    dev: torch.device,
    allow_missing_sensors: bool,
) -> TrainResult:
    started = time.perf_counter()
    set_determinism(seed, dev)
    out = Path(out)
    ckpt_dir = out / CHECKPOINT_DIR
    model = CMMIModel(config)
    state = TrainState()
    resume = ckpt_dir / LAST
    saved_optimizer: dict[str, Any] | None = None
    if resume.exists():
        payload = read_checkpoint(resume)
        if payload["model"] != spec.model or payload["ablation"] != spec.ablation or payload["config"] != config.to_json() or payload["seed"] != seed:
            raise InputError(resume, "config", f"a checkpoint of the same model, variant, config and seed to resume ({spec.model}/{spec.variant}, seed {seed}); "
                             "use another --out", got=f"{payload['model']}/{payload['ablation'] or 'full'}, seed {payload['seed']}")  # fmt: skip
        model.load_state_dict(payload["weights"])
        saved = payload["state"]
        state = TrainState(list(saved["done"]), saved["stage"], int(saved["epoch"]), list(saved["history"]))
        saved_optimizer = payload["optimizer"]
    elif init is not None:
        model.load_state_dict(read_checkpoint(init)["weights"])
    model.to(dev)
    # one wrapper for every stage: parameters a stage does not use get no gradient (find_unused_parameters)
    stage_losses: nn.Module = _StageLosses(model)
    if run.distributed and any(p.requires_grad for p in model.parameters()):  # constant velocity has nothing to train
        stage_losses = DistributedDataParallel(stage_losses, find_unused_parameters=True)
    dataset = DrivingDataset(data, config, split=split, limit=limit, allow_missing_sensors=allow_missing_sensors)
    if len(dataset) == 0:
        splits = sorted(set(dataset.dataset.scan("samples").select("split").collect()["split"].to_list()))
        raise InputError(data, "split", f"samples of split {split!r} to train on (--split all trains on every sample)",
                         got=f"splits {', '.join(map(repr, splits[:5]))}{' ...' if len(splits) > 5 else ''}" if splits else "no samples")  # fmt: skip
    missing_sensors = dataset.missing_sensors()  # before the first step: a missing sensor fails here
    for current in stage_order(stage):
        if current in state.done:
            continue
        if state.stage != current:
            state.stage, state.epoch = current, 0
        params = model.trainable(current)
        optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay) if params else None
        if optimizer is not None and saved_optimizer is not None:
            optimizer.load_state_dict(saved_optimizer)
        saved_optimizer = None  # it belongs to the stage that was interrupted
        has_loss = _has_losses(model, dataset, current, dev)
        while has_loss and state.epoch < epochs:
            record = _run_epoch(model, stage_losses, optimizer, dataset, current, state.epoch, epochs, seed, dev, config, max_steps,
                                progress and run.is_main, run)  # fmt: skip
            broadcast_buffers(model, run)
            state.history.append(record)
            state.epoch += 1
            if run.is_main:
                save_checkpoint(resume, spec, config, model, seed, state, optimizer)
        state.done.append(current)
        if run.is_main:
            save_checkpoint(ckpt_dir / f"{current}.pt", spec, config, model, seed, state)
            save_checkpoint(resume, spec, config, model, seed, state)
    seconds = time.perf_counter() - started
    if run.is_main:
        atomic.write_json(out / "train.json", {"model": spec.model, "variant": spec.variant, "preset": config.name, "seed": seed, "device": device,
                                               "world_size": run.world_size, "stages": list(state.done), "epochs": epochs, "history": state.history,
                                               "seconds": seconds, "config": config.to_json(),
                                               "missing_sensors": {"allowed": allow_missing_sensors, "samples": len(dataset), **missing_sensors}})  # fmt: skip
    barrier(run)  # no rank returns before rank 0's files are in place
    return TrainResult(resume, state.history, seconds, model)


class _StageLosses(nn.Module):
    """``model.losses`` as a module's forward, so that DistributedDataParallel sees the calls."""

    def __init__(self, model: CMMIModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: dict[str, Any], stage: str, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        return self.model.losses(batch, stage, generator=generator)


def _has_losses(model: CMMIModel, dataset: DrivingDataset, stage: str, device: torch.device) -> bool:
    """Whether ``stage`` trains anything for this model (the dfm baseline has no perception stage,
    constant velocity trains nothing)."""
    if not model.trainable(stage):
        return False
    model.eval()
    with torch.no_grad():
        return bool(model.losses(to_device(collate([dataset[0]]), device), stage))


def _run_epoch(
    model: CMMIModel,
    stage_losses: nn.Module,
    optimizer: torch.optim.Optimizer,
    dataset: DrivingDataset,
    stage: str,
    epoch: int,
    epochs: int,
    seed: int,
    device: torch.device,
    config: ModelConfig,
    max_steps: int | None,
    progress: bool,
    run: DistributedRun,
) -> dict[str, Any]:
    noise = torch.Generator(device=device).manual_seed(derived_seed(seed, stage, epoch, "noise", *((run.rank,) if run.distributed else ())))
    if run.distributed:
        # every rank draws the same permutation and takes its share (padded to equal steps on every rank)
        sampler = DistributedSampler(dataset, num_replicas=run.world_size, rank=run.rank, shuffle=True, seed=derived_seed(seed, stage, "order"))
        sampler.set_epoch(epoch)
        loader = DataLoader(dataset, batch_size=config.batch_size, sampler=sampler, collate_fn=collate, num_workers=0)
    else:
        order = torch.Generator().manual_seed(derived_seed(seed, stage, epoch, "order"))
        loader = DataLoader(dataset, batch_size=config.batch_size, shuffle=True, generator=order, collate_fn=collate, num_workers=0)
    steps = len(loader) if max_steps is None else min(max_steps, len(loader))
    model.train()
    sums: dict[str, float] = {}
    with _progress(progress) as bar:
        task = bar.add_task(f"{stage} {epoch + 1}/{epochs}", total=steps, losses="")
        for i, batch in enumerate(loader):
            if i >= steps:
                break
            losses = stage_losses(to_device(batch, device), stage, generator=noise)
            total = model.total_loss(losses)
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(model.trainable(stage), 1.0)
            optimizer.step()
            values = mean_over_ranks({"total": float(total.detach()), **{k: float(v.detach()) for k, v in losses.items()}}, run, device)
            for k, v in values.items():
                sums[k] = sums.get(k, 0.0) + v
            bar.update(task, advance=1, losses=" ".join(f"{k} {v:.3f}" for k, v in values.items()))
    return {"stage": stage, "epoch": epoch, "steps": steps, **{k: v / max(steps, 1) for k, v in sums.items()}}


class _NoProgress:
    def __enter__(self) -> _NoProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def add_task(self, *args: Any, **kwargs: Any) -> int:
        return 0

    def update(self, *args: Any, **kwargs: Any) -> None:
        return None


def _progress(enabled: bool) -> Any:
    if not enabled:
        return _NoProgress()
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.fields[losses]}"),
                    console=stderr, transient=False)  # fmt: skip

