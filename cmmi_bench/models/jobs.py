"""Training and running a model named as the command line names it: the library under ``train`` and ``run``.

A :class:`TrainJob` or :class:`RunJob` holds what the options of ``cmmi-bench train`` or
``cmmi-bench run`` say: a model and ablation by name (:mod:`~cmmi_bench.models.registry`), a
preset, the dataset, the output folder, the checkpoint. :func:`train_job` and :func:`run_job`
resolve them into a spec, a config and a model (checking a checkpoint against the variant asked
for) and call :func:`~cmmi_bench.models.training.train` and
:func:`~cmmi_bench.models.inference.run_model`. The command line parses its options into a job,
calls one of these and prints the result. A bad value is an
:class:`~cmmi_bench.core.errors.InputError` naming the option it came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.store import Dataset
from cmmi_bench.models.backbone import BACKBONES
from cmmi_bench.models.choices import PlanLossForm, PriorSource
from cmmi_bench.models.cmmi import CMMIModel
from cmmi_bench.models.config import ModelConfig, detection_classes_for
from cmmi_bench.models.inference import run_model
from cmmi_bench.models.options import TrainOptions
from cmmi_bench.models.registry import ABLATIONS, INFERENCE_ONLY, ModelSpec, resolve, steps_row
from cmmi_bench.models.training import TrainResult, load_model, read_checkpoint, stage_order, train


@dataclass(frozen=True)
class TrainJob:
    """One training, as ``cmmi-bench train`` takes it (the defaults are the command's).

    Attributes
    ----------
    data : converted dataset; its ``split`` trains perception, and planning too unless ``planning_data``.
    out : run folder (``checkpoints/``, ``train.json``); one holding ``checkpoints/last.pt`` resumes.
    model, ablation : the model and its ablation by name (``cmmi-bench models`` lists them).
    preset : ``tiny`` (CPU) or ``paper`` (the paper's sizes).
    stage : ``perception``, ``planning`` or ``all`` (both, in order).
    epochs : epochs per stage.
    planning_epochs : epochs of the planning stage (None: ``epochs``).
    seed : seed of the weights, the batch order and the DFM noise.
    device : ``cpu`` or ``cuda[:N]``.
    steps, batch_size, lr : K (DFM steps = candidates), batch size and AdamW learning rate (None: the preset's).
    split : the split trained on (None: every sample).
    max_steps, limit : caps on optimiser steps per epoch and on samples per dataset (smoke runs).
    planning_data : dataset of the planning stage (None: ``data``).
    resume : another run folder to continue (its ``checkpoints/last.pt``), writing to ``out``.
    init : checkpoint whose weights the model starts from.
    backbone, backbone_path : planner backbone by name and the local folder of a Hugging Face one's weights.
    plan_loss : how L_plan is made differentiable (None: the preset's).
    options : how training runs (:class:`~cmmi_bench.models.options.TrainOptions`).
    allow_missing_sensors : feed zeros for a sensor a sample lacks (counted in ``train.json``).
    progress : show progress bars on stderr.
    """

    data: Path
    out: Path
    model: str = "cmmi"
    ablation: str | None = None
    preset: str = "tiny"
    stage: str = "all"
    epochs: int = 1
    planning_epochs: int | None = None
    seed: int = 0
    device: str = "cpu"
    steps: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    split: str | None = "train"
    max_steps: int | None = None
    limit: int | None = None
    planning_data: Path | None = None
    resume: Path | None = None
    init: Path | None = None
    backbone: str | None = None
    backbone_path: Path | None = None
    plan_loss: PlanLossForm | None = None
    options: TrainOptions = field(default_factory=TrainOptions)
    allow_missing_sensors: bool = False
    progress: bool = True


@dataclass(frozen=True)
class TrainedModel:
    """A finished :class:`TrainJob`: the job, the variant it trained, its config and what training returned."""

    job: TrainJob
    spec: ModelSpec
    config: ModelConfig
    result: TrainResult


@dataclass(frozen=True)
class RunJob:
    """One prediction run, as ``cmmi-bench run`` takes it (the defaults are the command's).

    Attributes
    ----------
    data : converted dataset.
    out : run folder (``run.json``, ``predictions.parquet``, ``bev_seg/``).
    model, ablation : the model and its ablation by name; an inference-only ablation (``no-prior``,
        ``no-drcm``, ``no-srcm``, ``no-smooth``, ``no-refine``) may run the full model's checkpoint.
    checkpoint : a checkpoint of :func:`train_job` (None only for ``constant-velocity``).
    steps : K, DFM steps = candidates (None: the checkpoint's).
    seed : seed of the DFM sampler's noise.
    device : ``cpu`` or ``cuda[:N]``.
    split : the split predicted (None: every sample).
    batch_size : samples per forward pass.
    preset : preset of a model without a checkpoint (``constant-velocity``).
    limit : predict the first N samples only.
    allow_missing_sensors : feed zeros for a sensor a sample lacks (counted in ``run.json``).
    navtest : predict only NAVSIM scenes (1.5 s of history, 4 s of future).
    backbone_path : where a Hugging Face backbone's weights are now (None: where the checkpoint says).
    temperature : sharpen the DFM posterior to ``p**(1/T)`` (None: the checkpoint's).
    score_prior : POTR's prior when scoring refined candidates (None: the checkpoint's).
    workers, cache_dir : loader worker processes and the on-disk item cache folder.
    progress : show a progress bar on stderr.
    """

    data: Path
    out: Path
    model: str = "cmmi"
    ablation: str | None = None
    checkpoint: Path | None = None
    steps: int | None = None
    seed: int = 0
    device: str = "cpu"
    split: str | None = None
    batch_size: int = 8
    preset: str = "tiny"
    limit: int | None = None
    allow_missing_sensors: bool = False
    navtest: bool = False
    backbone_path: Path | None = None
    temperature: float | None = None
    score_prior: PriorSource | None = None
    workers: int = 0
    cache_dir: Path | None = None
    progress: bool = True


def train_job(job: TrainJob) -> TrainedModel:
    """Train the model ``job`` names (:func:`~cmmi_bench.models.training.train` says how).

    The detection head learns the classes of the dataset it is trained on (AV2's on AV2, else
    the nuScenes ten). Paths that end up in checkpoints (``backbone_path``, the item cache) are
    made absolute, since ``run`` may start in another folder.

    Returns
    -------
    TrainedModel
        The spec and config trained, and the training's checkpoint, history and time.

    Raises
    ------
    InputError
        An unknown model, ablation, stage, preset, backbone or device (naming the option), or
        bad data, checkpoints or folders.

    Examples
    --------
    Two optimiser steps of the ego-MLP baseline on two samples of the embedded dataset:

    >>> import tempfile
    >>> import cmmi_bench
    >>> data = Path(cmmi_bench.__file__).resolve().parents[1] / "data_samples" / "synthetic"
    >>> job = TrainJob(data, Path(tempfile.mkdtemp()), model="ego-mlp", limit=2, progress=False)
    >>> trained = train_job(job)
    >>> trained.spec.variant, trained.config.name, trained.result.checkpoint.name
    ('full', 'tiny', 'last.pt')
    >>> [(h["stage"], h["steps"]) for h in trained.result.history]
    [('planning', 1)]
    """
    spec = model_spec(job.model, job.ablation)
    backbone, backbone_path = _backbone(job.backbone), _absolute(job.backbone_path)
    try:
        stage_order(job.stage)
        config = spec.config(
            job.preset,
            steps=job.steps,
            batch_size=job.batch_size,
            lr=job.lr,
            plan_loss=None if job.plan_loss is None else job.plan_loss.value,
            backbone=backbone,
            backbone_path=backbone_path,
        )
    except ValueError as exc:
        raise InputError(None, "--stage/--preset", "a known stage and preset", got=str(exc)) from None
    config = replace(config, detection_classes=detection_classes_for(Dataset(job.data).manifest.source["dataset"]))
    result = train(
        spec,
        config,
        job.data,
        job.out,
        planning_data=job.planning_data,
        stage=job.stage,
        epochs=job.epochs,
        planning_epochs=job.planning_epochs,
        seed=job.seed,
        device=checked_device(job.device),
        split=job.split,
        max_steps=job.max_steps,
        limit=job.limit,
        init=job.init,
        resume=job.resume,
        options=replace(job.options, cache_dir=_absolute(job.options.cache_dir)),
        progress=job.progress,
        allow_missing_sensors=job.allow_missing_sensors,
    )
    return TrainedModel(job, spec, config, result)


def run_job(job: RunJob) -> Path:
    """Run the model ``job`` names on its dataset and write the run folder
    (:func:`~cmmi_bench.models.inference.run_model` says what it holds).

    Without a checkpoint only ``constant-velocity`` runs (from ``preset``). A checkpoint must be
    of the model asked for and of its variant, or of the full model for an inference-only
    ablation, whose refinement switches are then applied at load time, as are ``steps``,
    ``temperature`` and ``score_prior``.

    Returns
    -------
    Path
        The run folder ``job.out``.

    Raises
    ------
    InputError
        An unknown model or ablation, a missing or mismatched checkpoint, an unusable device, or
        bad data.

    Examples
    --------
    Constant velocity (no checkpoint) on two samples of the embedded dataset:

    >>> import tempfile
    >>> import cmmi_bench
    >>> from cmmi_bench.core.predictions import read_predictions
    >>> data = Path(cmmi_bench.__file__).resolve().parents[1] / "data_samples" / "synthetic"
    >>> run = run_job(RunJob(data, Path(tempfile.mkdtemp()), model="constant-velocity", limit=2, progress=False))
    >>> read_predictions(run).height
    2
    """
    spec = model_spec(job.model, job.ablation)
    dev = checked_device(job.device)
    if job.checkpoint is None:
        if spec.model != "constant-velocity":
            raise InputError(None, "--checkpoint", f"a checkpoint of {spec.model} (from `cmmi-bench train`)")
        config = spec.config(job.preset, steps=job.steps)
        net = CMMIModel(config)
    else:
        payload = read_checkpoint(job.checkpoint)  # the variant only: building the model would load a backbone twice
        trained = resolve(payload["model"], payload["ablation"])
        if trained.model != spec.model:
            raise InputError(job.checkpoint, "model", f"a checkpoint of {spec.model}", got=trained.model)
        if trained.ablation != spec.ablation and not (trained.ablation is None and spec.ablation in INFERENCE_ONLY):
            raise InputError(
                job.checkpoint,
                "ablation",
                f"a checkpoint of variant {spec.variant} (or of the full model for {', '.join(INFERENCE_ONLY)})",
                got=trained.variant,
            )
        inference_changes: dict[str, Any] = (
            dict(ABLATIONS[spec.ablation].changes) if spec.ablation in INFERENCE_ONLY else {}
        )
        if job.score_prior is not None:
            inference_changes["refine_score_prior"] = job.score_prior.value
        if job.temperature is not None:
            inference_changes["sample_temperature"] = job.temperature
        _, config, net, _ = load_model(
            job.checkpoint, dev, steps=job.steps, backbone_path=_absolute(job.backbone_path), **inference_changes
        )
    return run_model(
        spec,
        config,
        net,
        job.data,
        job.out,
        checkpoint=job.checkpoint,
        seed=job.seed,
        device=dev,
        split=job.split,
        batch_size=job.batch_size,
        limit=job.limit,
        navtest=job.navtest,
        # run.json's options in this order; run_model sets "split" (to the split predicted) and adds its own
        options={
            "steps": job.steps,
            "split": job.split,
            "paper_rows": paper_rows(spec, config.steps),
            "sample_temperature": config.sample_temperature,
            "refine_score_prior": config.refine_score_prior,
        },
        allow_missing_sensors=job.allow_missing_sensors,
        workers=job.workers,
        cache_dir=_absolute(job.cache_dir),
        progress=job.progress,
    )


def model_spec(model: str, ablation: str | None) -> ModelSpec:
    """The spec of ``model`` and ``ablation``; an :class:`InputError` naming ``--model`` or ``--ablation`` if unknown.

    Examples
    --------
    >>> model_spec("cmmi", "no-dcmt").variant
    'no-dcmt'
    """
    try:
        return resolve(model, ablation)
    except ValueError as exc:
        raise InputError(
            None,
            "--ablation" if ablation and "ablation" in str(exc) else "--model",
            "a known model and ablation",
            got=str(exc),
        ) from None


def checked_device(device: str) -> str:
    """``device`` if torch can use it (``cpu``, or ``cuda[:N]`` with a CUDA device visible), else an
    :class:`InputError` naming ``--device``.

    Examples
    --------
    >>> checked_device("cpu")
    'cpu'
    """
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(None, "--device", "a device torch can use (no CUDA device is visible here)", got=device)
    if not (device == "cpu" or device.startswith("cuda")):
        raise InputError(None, "--device", "cpu or cuda[:N]", got=device)
    return device


def paper_rows(spec: ModelSpec, steps: int) -> list[dict[str, str]]:
    """The paper rows a run produces (its variant's, plus the speed figure's row for ``steps`` K of the full model).

    Examples
    --------
    >>> paper_rows(resolve("dfm"), 3)[-1]
    {'table': 'fig-abl-speed', 'row': 'WAM-Flow (3 steps)'}
    >>> paper_rows(resolve("cmmi", "no-dcmt"), 3)
    [{'table': 'abl-manner', 'row': 'w/o DCMT'}]
    """
    rows = [*spec.rows, *([r] if (r := steps_row(spec.model, steps)) is not None and spec.ablation is None else [])]
    return [{"table": r.table, "row": r.row} for r in rows]


def _backbone(name: str | None) -> str | None:
    if name is not None and name not in BACKBONES:
        raise InputError(None, "--backbone", f"one of {', '.join(BACKBONES)}", got=repr(name))
    return name


def _absolute(path: str | Path | None) -> str | None:
    """An absolute path (a checkpoint records it; ``run`` may start in another folder)."""
    return None if path is None else str(Path(path).expanduser().resolve())
