"""Training: perception pretraining, then planning fine-tuning (AdamW, weight decay 0.01).

The paper's schedule is one call: perception pretraining on one dataset (nuScenes), then
planning fine-tuning with auxiliary perception supervision on another (NAVSIM): ``data`` and
``planning_data`` (default: the same dataset for both stages).

Checkpoints go to ``OUT/checkpoints/`` (``last.pt`` after every epoch and every
``checkpoint_every`` optimiser steps, ``perception.pt`` and ``planning.pt`` at the end of each
stage), each written to a temporary name and renamed. ``last.pt`` holds everything a resume
needs: the weights, the optimiser, gradient-scaler and learning-rate-schedule states, the
position (stage, epoch, optimiser step in the epoch, the epoch's partial loss sums) and torch's
RNG states. A second ``train`` with the same ``OUT`` resumes from it, as does ``resume=RUN``
from another run's folder. The epoch order comes from a generator seeded by ``(seed, stage,
epoch)`` and the DFM noise of each optimiser step from one seeded by ``(seed, stage, epoch,
step)``, so a resumed run, even one stopped mid-epoch, ends with the same weights as an
uninterrupted one (on CPU, where ``torch.use_deterministic_algorithms`` holds).

Optimisation (:class:`TrainOptions`): ``precision`` bf16 or fp16 runs the forward pass and the
losses under :func:`torch.autocast` while the master weights and the optimiser stay float32
(fp16 with a :class:`torch.amp.GradScaler`); ``accumulate`` N sums the gradients of N
micro-batches, each loss scaled by 1/N, into one optimiser step (an effective batch of N x
``batch_size``); ``grad_checkpointing`` recomputes a Hugging Face backbone's activations in the
backward pass; ``lr_schedule`` and ``warmup_steps`` shape the learning rate per stage.

Data: each stage reads its dataset through one :func:`~cmmi_bench.models.data.make_loader`
with ``workers`` processes (kept for the stage) over the batches drawn in the main process,
so the batches do not depend on ``workers``; ``cache_dir`` keeps built items on disk.

Under ``torchrun`` (:mod:`cmmi_bench.models.distributed`) each process trains a
:class:`~torch.nn.parallel.DistributedDataParallel` replica on its
:class:`~torch.utils.data.DistributedSampler` share of every epoch (seeded by ``(seed, s)``
and the epoch; the DFM noise also by the rank). Gradients are averaged (once per optimiser
step when accumulating) and rank 0's batch-norm statistics are broadcast after every epoch,
so every rank ends with the same weights; only rank 0 writes checkpoints, ``train.json`` and
progress. The logged losses are the means over the ranks.

Examples
--------
>>> stage_order("all")
('perception', 'planning')
>>> [round(lr_factor(LRSchedule.cosine, 2, 10)(s), 3) for s in (0, 1, 2, 6, 9)]
[0.5, 1.0, 1.0, 0.5, 0.038]
"""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DistributedSampler

from cmmi_bench.core import atomic
from cmmi_bench.core.console import stderr
from cmmi_bench.core.errors import InputError
from cmmi_bench.models.choices import LRSchedule, Precision
from cmmi_bench.models.cmmi import PERCEPTION, PLANNING, CMMIModel
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.data import BatchPlan, DrivingDataset, collate, make_loader, to_device
from cmmi_bench.models.distributed import DistributedRun, barrier, broadcast_buffers, mean_over_ranks, process_group
from cmmi_bench.models.hf_backbone import HFBackbone
from cmmi_bench.models.options import TrainOptions
from cmmi_bench.models.registry import ModelSpec, resolve

CHECKPOINT_FORMAT = "cmmi-bench-checkpoint"
#: 2: the optimiser-step position, scaler, schedule, RNG states and training options (version 1
#: checkpoints still load, and resume at an epoch boundary as fp32 without accumulation).
CHECKPOINT_VERSION = 2
CHECKPOINT_DIR = "checkpoints"
LAST = "last.pt"
STAGES = (PERCEPTION, PLANNING)
#: Gradients are clipped to this global L2 norm before every optimiser step.
CLIP_NORM = 1.0


#: The autocast dtype of each reduced precision.
AUTOCAST_DTYPES = {Precision.bf16: torch.bfloat16, Precision.fp16: torch.float16}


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


def check_precision(precision: Precision, device: torch.device) -> None:
    """An :class:`InputError` naming ``--precision`` when ``device`` cannot run ``precision``."""
    if device.type == "cuda" and precision is Precision.bf16 and not torch.cuda.is_bf16_supported():
        raise InputError(
            None,
            "--precision",
            f"a precision {torch.cuda.get_device_name(device)} supports (fp32 or fp16: it has no bfloat16)",
            got="bf16",
        )


def autocast(precision: Precision, device: torch.device) -> AbstractContextManager[Any]:
    """The forward pass's context: :func:`torch.autocast` to the precision's dtype, nothing for fp32."""
    if precision is Precision.fp32:
        return nullcontext()
    return torch.autocast(device.type, dtype=AUTOCAST_DTYPES[precision])


def lr_factor(schedule: LRSchedule, warmup_steps: int, total_steps: int) -> Callable[[int], float]:
    """The learning-rate multiplier of optimiser step ``s`` (0-based) of a stage of ``total_steps``:
    ``(s + 1) / warmup_steps`` during the warm-up, then 1 (constant) or
    ``(1 + cos(pi (s - warmup) / (total - warmup))) / 2`` (cosine)."""

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / warmup_steps
        if schedule is LRSchedule.constant:
            return 1.0
        return 0.5 * (1.0 + math.cos(math.pi * (step - warmup_steps) / max(1, total_steps - warmup_steps)))

    return factor


def optimiser_step(
    micro_batches: Sequence[Any],
    loss: Callable[[Any], tuple[Tensor, dict[str, Tensor]]],
    params: Sequence[nn.Parameter],
    optimizer: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    precision: Precision,
    device: torch.device,
    no_sync: Callable[[], AbstractContextManager[Any]] | None = None,
) -> StepResult:
    """One optimiser step from the gradients of ``micro_batches`` (gradient accumulation).

    ``loss(batch)`` gives the total loss and its named terms, under :func:`autocast`. Each
    total is divided by the number of micro-batches N before its backward pass, so the summed
    gradient is that of the mean loss: N micro-batches of B samples step like one batch of
    N B when the loss is a per-sample mean and the model has no batch statistics. The gradient
    is unscaled (fp16), clipped to :data:`CLIP_NORM` and applied; ``no_sync`` (a
    DistributedDataParallel's) skips the gradient all-reduce of all but the last micro-batch.

    Returns
    -------
    StepResult
        The losses, and whether the step was applied (fp16 skips a step whose gradient
        overflowed, and lowers the loss scale).
    """
    optimizer.zero_grad(set_to_none=True)
    n = len(micro_batches)
    sums: dict[str, Tensor] = {}
    for i, batch in enumerate(micro_batches):
        with no_sync() if no_sync is not None and i < n - 1 else nullcontext():
            with autocast(precision, device):
                total, terms = loss(batch)
            scaler.scale(total / n).backward()  # type: ignore[no-untyped-call]  # unannotated in torch
        for name, value in {"total": total, **terms}.items():
            sums[name] = sums.get(name, torch.zeros((), device=value.device)) + value.detach().float()
    scaler.unscale_(optimizer)
    torch.nn.utils.clip_grad_norm_(params, CLIP_NORM)
    scale = scaler.get_scale()
    scaler.step(optimizer)
    scaler.update()
    return StepResult({name: float(value) / n for name, value in sums.items()}, applied=scaler.get_scale() >= scale)


@dataclass(frozen=True)
class StepResult:
    """One optimiser step: ``losses`` (``total`` and each term, averaged over the micro-batches,
    unscaled) and whether the update was ``applied`` (not skipped for an fp16 overflow)."""

    losses: dict[str, float]
    applied: bool


@dataclass
class TrainState:
    """Where training stands: stages finished, the current stage, epochs done in it, optimiser
    steps done in the current epoch and their loss sums, and the finished epochs' records."""

    done: list[str] = field(default_factory=list)
    stage: str | None = None
    epoch: int = 0
    step: int = 0
    sums: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "done": list(self.done),
            "stage": self.stage,
            "epoch": self.epoch,
            "step": self.step,
            "sums": dict(self.sums),
            "history": self.history,
        }

    @classmethod
    def from_json(cls, saved: dict[str, Any]) -> TrainState:
        return cls(
            list(saved["done"]),
            saved["stage"],
            int(saved["epoch"]),
            int(saved.get("step", 0)),
            dict(saved.get("sums", {})),
            list(saved["history"]),
        )


@dataclass(frozen=True)
class TrainResult:
    """``checkpoint``: ``last.pt``; ``model``: the trained weights of this process (every rank's are the same)."""

    checkpoint: Path
    history: list[dict[str, Any]]
    seconds: float
    model: CMMIModel


@dataclass
class _Optimisation:
    """The stage's optimiser, gradient scaler and learning-rate schedule (``None`` where nothing trains)."""

    optimizer: torch.optim.Optimizer | None = None
    scaler: torch.amp.GradScaler | None = None
    scheduler: torch.optim.lr_scheduler.LambdaLR | None = None

    def state_dict(self) -> dict[str, Any] | None:
        if self.optimizer is None or self.scaler is None or self.scheduler is None:
            return None
        return {
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict(),
            "scheduler": self.scheduler.state_dict(),
        }

    def load_state_dict(self, saved: dict[str, Any]) -> None:
        if self.optimizer is None or self.scaler is None or self.scheduler is None:
            return
        self.optimizer.load_state_dict(saved["optimizer"])
        if saved.get("scaler"):
            self.scaler.load_state_dict(saved["scaler"])
        if saved.get("scheduler"):
            self.scheduler.load_state_dict(saved["scheduler"])


def _rng_state() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def _set_rng_state(saved: dict[str, Any] | None) -> None:
    if saved is None:
        return
    torch.set_rng_state(saved["torch"])
    if saved.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(saved["cuda"])


def save_checkpoint(
    path: Path,
    spec: ModelSpec,
    config: ModelConfig,
    model: CMMIModel,
    seed: int,
    state: TrainState,
    optimisation: dict[str, Any] | None = None,
    options: TrainOptions = TrainOptions(),
) -> None:
    """Write a checkpoint atomically (weights on CPU, so it loads on any device).

    ``optimisation``: the stage's optimiser, scaler and schedule states (:class:`_Optimisation`),
    for a checkpoint a run resumes from; torch's RNG states are saved with it.
    """
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model": spec.model,
        "ablation": spec.ablation,
        "config": config.to_json(),
        "seed": seed,
        "training": options.trajectory(),
        "state": state.to_json(),
        "weights": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimisation": optimisation,
        "rng": _rng_state() if optimisation is not None else None,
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
        raise InputError(
            path,
            "format",
            repr(CHECKPOINT_FORMAT),
            got=repr(payload.get("format") if isinstance(payload, dict) else type(payload)),
        )
    if payload.get("version", 1) == 1:  # the optimiser state alone, at an epoch boundary
        optimizer = payload.pop("optimizer", None)
        payload["optimisation"] = None if optimizer is None else {"optimizer": optimizer}
        payload.setdefault("training", TrainOptions().trajectory())
    return payload


def load_model(
    path: str | Path, device: torch.device | str = "cpu", **config_overrides: Any
) -> tuple[ModelSpec, ModelConfig, CMMIModel, dict[str, Any]]:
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
    planning_data: str | Path | None = None,
    stage: str = "all",
    epochs: int = 1,
    planning_epochs: int | None = None,
    seed: int = 0,
    device: str = "cpu",
    split: str | None = "train",
    max_steps: int | None = None,
    limit: int | None = None,
    init: str | Path | None = None,
    resume: str | Path | None = None,
    options: TrainOptions = TrainOptions(),
    progress: bool = True,
    allow_missing_sensors: bool = False,
) -> TrainResult:
    """Train ``spec`` into ``out``: perception on ``data``, planning on ``planning_data`` (default ``data``).

    Resumes from ``out/checkpoints/last.pt`` if present, or from ``resume/checkpoints/last.pt``
    (another run's folder; ``out`` must then hold no run of its own). ``epochs`` is per stage,
    the planning stage's ``planning_epochs`` where given; ``max_steps`` caps the optimiser steps
    per epoch and ``limit`` the samples (the first ``limit`` of ``split`` of each dataset), for
    smoke runs and tests. ``init``: start from the weights of another checkpoint of the same
    architecture (e.g. ``stage="planning"`` from a ``perception.pt``); ignored when resuming.
    Under ``torchrun``, ``device`` cuda means ``cuda:LOCAL_RANK``, ``max_steps`` caps the steps of
    each rank and ``limit`` the samples of all ranks together. A sample without a sensor the model
    reads is bad input unless ``allow_missing_sensors`` (zeros, counted in ``train.json``'s
    ``missing_sensors``).
    """
    if planning_data is not None and PLANNING not in stage_order(stage):
        raise InputError(
            planning_data,
            "--planning-data",
            "a stage that plans (--stage planning or all) to train on it",
            got=f"--stage {stage}",
        )
    run = DistributedRun.from_env()
    dev = run.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(None, "--device", "a device torch can use (no CUDA device is visible here)", got=device)
    check_precision(options.precision, dev)
    with process_group(run, dev):
        return _train(
            spec,
            config,
            {PERCEPTION: Path(data), PLANNING: Path(planning_data if planning_data is not None else data)},
            Path(out),
            stage=stage,
            epochs={PERCEPTION: epochs, PLANNING: epochs if planning_epochs is None else planning_epochs},
            seed=seed,
            device=device,
            split=split,
            max_steps=max_steps,
            limit=limit,
            init=init,
            resume=None if resume is None else Path(resume),
            options=options,
            progress=progress,
            run=run,
            dev=dev,
            allow_missing_sensors=allow_missing_sensors,
        )


def _resume_source(out: Path, resume: Path | None) -> Path | None:
    """The ``last.pt`` a run continues from: ``resume``'s, or ``out``'s own, or None (a fresh run)."""
    own = out / CHECKPOINT_DIR / LAST
    if resume is None:
        return own if own.exists() else None
    source = resume / CHECKPOINT_DIR / LAST
    if not source.exists():
        raise InputError(
            resume,
            "--resume",
            f"a run folder with {CHECKPOINT_DIR}/{LAST} (the --out of an earlier `cmmi-bench train`)",
        )
    if own.exists() and source.resolve() != own.resolve():
        raise InputError(
            out,
            "--out",
            f"a run folder without {CHECKPOINT_DIR}/{LAST} to resume {resume} into (or --out {resume})",
            got="it holds a run of its own",
        )
    return source


def _train(
    spec: ModelSpec,
    config: ModelConfig,
    data: dict[str, Path],
    out: Path,
    *,
    stage: str,
    epochs: dict[str, int],
    seed: int,
    device: str,
    split: str | None,
    max_steps: int | None,
    limit: int | None,
    init: str | Path | None,
    resume: Path | None,
    options: TrainOptions,
    progress: bool,
    run: DistributedRun,
    dev: torch.device,
    allow_missing_sensors: bool,
) -> TrainResult:
    started = time.perf_counter()
    set_determinism(seed, dev)
    ckpt_dir = out / CHECKPOINT_DIR
    model = CMMIModel(config)
    state = TrainState()
    source = _resume_source(out, resume)
    saved: dict[str, Any] | None = None
    if source is not None:
        saved = read_checkpoint(source)
        if (
            saved["model"] != spec.model
            or saved["ablation"] != spec.ablation
            or saved["config"] != config.to_json()
            or saved["seed"] != seed
        ):
            raise InputError(
                source,
                "config",
                f"a checkpoint of the same model, variant, config and seed to resume ({spec.model}/{spec.variant}, "
                f"seed {seed}); use another --out",
                got=f"{saved['model']}/{saved['ablation'] or 'full'}, seed {saved['seed']}",
            )
        if saved["training"] != options.trajectory():
            raise InputError(
                source,
                "training",
                f"a checkpoint trained with the same options to resume ({options.trajectory()})",
                got=str(saved["training"]),
            )
        model.load_state_dict(saved["weights"])
        state = TrainState.from_json(saved["state"])
    elif init is not None:
        model.load_state_dict(read_checkpoint(init)["weights"])
    if options.grad_checkpointing:
        backbone = getattr(model.planner, "backbone", None)
        if not isinstance(backbone, HFBackbone):
            raise InputError(
                None,
                "--grad-checkpointing",
                "a Hugging Face planner backbone (--backbone janus-1.5b, qwen2.5-3b or llava-7b)",
                got=f"backbone {config.backbone}"
                if model.planner is not None
                else f"{spec.model}, which has no planner backbone",
            )
        backbone.enable_gradient_checkpointing()
    model.to(dev)
    # one wrapper for every stage: parameters a stage does not use get no gradient (find_unused_parameters)
    stage_losses: nn.Module = _StageLosses(model)
    if run.distributed and any(p.requires_grad for p in model.parameters()):  # constant velocity has nothing to train
        stage_losses = DistributedDataParallel(stage_losses, find_unused_parameters=True)
    stages = stage_order(stage)
    datasets: dict[Path, DrivingDataset] = {}
    for path in dict.fromkeys(data[s] for s in stages):
        datasets[path] = DrivingDataset(
            path,
            config,
            split=split,
            limit=limit,
            cache_dir=options.cache_dir,
            allow_missing_sensors=allow_missing_sensors,
        )
        _check_not_empty(datasets[path], split)
    missing = {
        path: ds.missing_sensors() for path, ds in datasets.items()
    }  # before the first step: a missing sensor fails here
    if saved is not None:
        _set_rng_state(saved.get("rng"))
    for current in stages:
        if current in state.done:
            continue
        if state.stage != current:
            state.stage, state.epoch, state.step, state.sums = current, 0, 0, {}
            saved = None  # its optimiser belongs to the stage that was interrupted
        _run_stage(
            model,
            stage_losses,
            datasets[data[current]],
            current,
            state,
            spec=spec,
            config=config,
            seed=seed,
            epochs=epochs[current],
            max_steps=max_steps,
            options=options,
            saved=None if saved is None else saved["optimisation"],
            progress=progress,
            run=run,
            dev=dev,
            last=ckpt_dir / LAST,
        )
        saved = None
        state.done.append(current)
        if run.is_main:
            save_checkpoint(ckpt_dir / f"{current}.pt", spec, config, model, seed, state, options=options)
            save_checkpoint(ckpt_dir / LAST, spec, config, model, seed, state, options=options)
    seconds = time.perf_counter() - started
    if run.is_main:
        atomic.write_json(
            out / "train.json",
            {
                "model": spec.model,
                "variant": spec.variant,
                "preset": config.name,
                "seed": seed,
                "device": device,
                "world_size": run.world_size,
                **options.to_json(),
                "resumed_from": None if source is None else str(source),
                "stages": [
                    {
                        "stage": s,
                        "data": str(data[s].resolve()),
                        "samples": len(datasets[data[s]]),
                        "done": s in state.done,
                    }
                    for s in stages
                ],
                "epochs": epochs[PERCEPTION],
                "planning_epochs": epochs[PLANNING],
                "history": state.history,
                "seconds": seconds,
                "config": config.to_json(),
                "missing_sensors": {
                    "allowed": allow_missing_sensors,
                    "samples": sum(len(ds) for ds in datasets.values()),
                    **{role: sum(m[role] for m in missing.values()) for role in next(iter(missing.values()))},
                },
            },
        )
    barrier(run)  # no rank returns before rank 0's files are in place
    return TrainResult(ckpt_dir / LAST, state.history, seconds, model)


def _check_not_empty(dataset: DrivingDataset, split: str | None) -> None:
    if len(dataset) == 0:
        splits = sorted(set(dataset.dataset.scan("samples").select("split").collect()["split"].to_list()))
        raise InputError(
            dataset.dataset.root,
            "split",
            f"samples of split {split!r} to train on (--split all trains on every sample)",
            got=f"splits {', '.join(map(repr, splits[:5]))}{' ...' if len(splits) > 5 else ''}"
            if splits
            else "no samples",
        )


class _StageLosses(nn.Module):
    """``model.losses`` as a module's forward, so that DistributedDataParallel sees the calls."""

    def __init__(self, model: CMMIModel) -> None:
        super().__init__()
        self.model = model

    def forward(
        self, batch: dict[str, Any], stage: str, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        return self.model.losses(batch, stage, generator=generator)


def _has_losses(model: CMMIModel, dataset: DrivingDataset, stage: str, device: torch.device) -> bool:
    """Whether ``stage`` trains anything for this model (the dfm baseline has no perception stage,
    constant velocity trains nothing)."""
    if not model.trainable(stage):
        return False
    model.eval()
    with torch.no_grad():  # its own noise: the check leaves torch's global generator where a resumed run expects it
        return bool(
            model.losses(
                to_device(collate([dataset[0]]), device), stage, generator=torch.Generator(device=device).manual_seed(0)
            )
        )


def _epoch_batches(n: int, batch_size: int, seed: int, stage: str, epoch: int, run: DistributedRun) -> list[list[int]]:
    """The batches of one epoch of this process: a permutation seeded by ``(seed, stage, epoch)``,
    or under torchrun this rank's :class:`DistributedSampler` share (padded to equal steps on every rank)."""
    if run.distributed:
        # the sampler reads only len() of its dataset, which torch's stub types as a Dataset
        sampler: DistributedSampler[int] = DistributedSampler(
            range(n),  # type: ignore[arg-type]
            num_replicas=run.world_size,
            rank=run.rank,
            shuffle=True,
            seed=derived_seed(seed, stage, "order"),
        )
        sampler.set_epoch(epoch)
        order = list(sampler)
    else:
        order = torch.randperm(
            n, generator=torch.Generator().manual_seed(derived_seed(seed, stage, epoch, "order"))
        ).tolist()
    return [order[i : i + batch_size] for i in range(0, len(order), batch_size)]


def _run_stage(
    model: CMMIModel,
    stage_losses: nn.Module,
    dataset: DrivingDataset,
    stage: str,
    state: TrainState,
    *,
    spec: ModelSpec,
    config: ModelConfig,
    seed: int,
    epochs: int,
    max_steps: int | None,
    options: TrainOptions,
    saved: dict[str, Any] | None,
    progress: bool,
    run: DistributedRun,
    dev: torch.device,
    last: Path,
) -> None:
    """Train ``stage`` from ``state``'s position to its last epoch, writing ``last`` as it goes."""
    params = model.trainable(stage)
    if not _has_losses(model, dataset, stage, dev):
        return
    # every epoch has ceil(ceil(samples of this rank / batch) / accumulate) optimiser steps
    per_epoch = math.ceil(math.ceil(math.ceil(len(dataset) / run.world_size) / config.batch_size) / options.accumulate)
    steps = per_epoch if max_steps is None else min(max_steps, per_epoch)
    optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    scaler = torch.amp.GradScaler(dev.type, enabled=options.precision is Precision.fp16)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lr_factor(options.lr_schedule, options.warmup_steps, epochs * steps)
    )
    opt = _Optimisation(optimizer, scaler, scheduler)
    if saved is not None:
        opt.load_state_dict(saved)
    plan = BatchPlan()
    loader = make_loader(
        dataset, plan, workers=options.workers, seed=derived_seed(seed, stage, "loader"), pin_memory=dev.type == "cuda"
    )
    no_sync = stage_losses.no_sync if isinstance(stage_losses, DistributedDataParallel) else None
    while state.epoch < epochs:
        groups = _groups(
            _epoch_batches(len(dataset), config.batch_size, seed, stage, state.epoch, run), options.accumulate
        )[:steps]
        plan.set([b for g in groups[state.step :] for b in g])
        batches: Iterator[dict[str, Any]] = iter(loader) if plan.batches else iter(())
        model.train()
        with _progress(progress and run.is_main) as bar:
            task = bar.add_task(f"{stage} {state.epoch + 1}/{epochs}", total=steps, completed=state.step, losses="")
            while state.step < steps:
                micro = [to_device(next(batches), dev) for _ in groups[state.step]]
                noise = torch.Generator(device=dev).manual_seed(
                    derived_seed(
                        seed, stage, state.epoch, state.step, "noise", *((run.rank,) if run.distributed else ())
                    )
                )

                def loss(batch: dict[str, Any], noise: torch.Generator = noise) -> tuple[Tensor, dict[str, Tensor]]:
                    terms = stage_losses(batch, stage, generator=noise)
                    return model.total_loss(terms), terms

                result = optimiser_step(micro, loss, params, optimizer, scaler, options.precision, dev, no_sync)
                values = mean_over_ranks(result.losses, run, dev)
                if result.applied:  # a skipped fp16 step does not advance the schedule
                    scheduler.step()
                state.step += 1
                for k, v in values.items():
                    state.sums[k] = state.sums.get(k, 0.0) + v
                bar.update(task, advance=1, losses=" ".join(f"{k} {v:.3f}" for k, v in values.items()))
                if (
                    options.checkpoint_every is not None
                    and state.step % options.checkpoint_every == 0
                    and state.step < steps
                    and run.is_main
                ):
                    save_checkpoint(last, spec, config, model, seed, state, opt.state_dict(), options)
        broadcast_buffers(model, run)
        state.history.append(
            {
                "stage": stage,
                "epoch": state.epoch,
                "steps": steps,
                **{k: v / max(steps, 1) for k, v in state.sums.items()},
            }
        )
        state.epoch, state.step, state.sums = state.epoch + 1, 0, {}
        if run.is_main:
            save_checkpoint(last, spec, config, model, seed, state, opt.state_dict(), options)


def _groups(batches: list[list[int]], accumulate: int) -> list[list[list[int]]]:
    """The batches of an epoch in groups of ``accumulate``, one group per optimiser step (the last may be short)."""
    return [batches[i : i + accumulate] for i in range(0, len(batches), accumulate)]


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
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[losses]}"),
        console=stderr,
        transient=False,
    )
