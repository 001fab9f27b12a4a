"""``cmmi-bench train``, ``run`` and ``models``: train CMMI / a variant / a baseline, run it, list them."""

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.render import render_table
from cmmi_bench.core.console import stderr
from cmmi_bench.models.choices import LRSchedule, PlanLossForm, Precision, PriorSource

if TYPE_CHECKING:  # torch: imported when a command runs
    from cmmi_bench.models.jobs import TrainedModel

_MODEL_HELP = "cmmi, dfm, ego-mlp or constant-velocity (`cmmi-bench models` lists them)."
_ABLATION_HELP = (
    "An ablation of cmmi (bevfusion, lidar-only, no-dcmt, no-prompts, no-reg, no-ot-loss, no-unf, no-consist, "
    "match-only, match-diversity, no-prior, no-drcm, no-srcm, no-smooth, no-refine)."
)


_MISSING_HELP = (
    "Feed zeros for a sample's front camera or reference LiDAR that the model reads but the sample lacks, counting "
    "them in the run's JSON (default: such a sample is an error naming it and the channel)."
)


_WORKERS_HELP = (
    "Loader worker processes building the batches beside the model (0: in the main process). The batches are the "
    "same for any number."
)
_CACHE_HELP = (
    "Keep built items (decoded sensors, rasterised map, targets) on disk in this folder, keyed by the dataset and the "
    "inputs the preset reads, and read them back on later epochs and runs (default: no cache)."
)


def train(
    data: Annotated[
        Path,
        typer.Option(
            "--data",
            help="A converted dataset (trains on its `train` split; with --planning-data, the perception stage's).",
        ),
    ],
    out: Annotated[Path, typer.Option("--out", help="Run folder: checkpoints/, train.json. An existing one resumes.")],
    planning_data: Annotated[
        Path | None,
        typer.Option(
            "--planning-data",
            help="Fine-tune the planning stage on this dataset "
            "(the paper: perception on nuScenes, planning on NAVSIM; default: --data).",
        ),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option(
            "--resume",
            help="Continue the run in this folder (its checkpoints/last.pt: weights, "
            "optimiser, scaler, schedule, step, RNG), writing to --out.",
        ),
    ] = None,
    model: Annotated[str, typer.Option("--model", help=_MODEL_HELP)] = "cmmi",
    ablation: Annotated[str | None, typer.Option("--ablation", help=_ABLATION_HELP)] = None,
    preset: Annotated[
        str, typer.Option("--preset", help="tiny (CPU) or paper (the paper's sizes; needs a GPU).")
    ] = "tiny",
    stage: Annotated[
        str, typer.Option("--stage", help="perception, planning or all (perception pretraining, then planning).")
    ] = "all",
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Epochs per stage.")] = 1,
    planning_epochs: Annotated[
        int | None, typer.Option("--planning-epochs", min=1, help="Epochs of the planning stage (default: --epochs).")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of weights, batch order and DFM noise.")] = 0,
    device: Annotated[str, typer.Option("--device", help="cpu or cuda[:N].")] = "cpu",
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, help="K: DFM steps = candidates (default: the preset's, 5).")
    ] = None,
    batch_size: Annotated[
        int | None, typer.Option("--batch-size", min=1, help="Batch size (default: the preset's).")
    ] = None,
    lr: Annotated[float | None, typer.Option("--lr", help="AdamW learning rate (default: the preset's).")] = None,
    split: Annotated[str, typer.Option("--split", help="Which split to train on ('all' for every sample).")] = "train",
    max_steps: Annotated[
        int | None, typer.Option("--max-steps", min=1, help="Cap on optimiser steps per epoch (smoke runs).")
    ] = None,
    limit: Annotated[
        int | None, typer.Option("--limit", min=1, help="Train on the first N samples of the split only (smoke runs).")
    ] = None,
    allow_missing_sensors: Annotated[bool, typer.Option("--allow-missing-sensors", help=_MISSING_HELP)] = False,
    init: Annotated[
        Path | None,
        typer.Option(
            "--init", help="Start from this checkpoint's weights (e.g. --stage planning from a perception.pt)."
        ),
    ] = None,
    backbone: Annotated[
        str | None,
        typer.Option(
            "--backbone", help="Planner backbone: tiny, janus-1.5b, qwen2.5-3b or llava-7b (default: the preset's)."
        ),
    ] = None,
    backbone_path: Annotated[
        Path | None,
        typer.Option(
            "--backbone-path",
            help="Local folder of the Hugging Face backbone's weights "
            "(save_pretrained format; never downloaded). Needs the extra hf.",
        ),
    ] = None,
    plan_loss: Annotated[
        PlanLossForm | None,
        typer.Option(
            "--plan-loss",
            help="How L_plan is made differentiable: each candidate posterior's "
            "expected distance (posterior, default) or the CMMI code's form (public).",
        ),
    ] = None,
    precision: Annotated[
        Precision,
        typer.Option(
            "--precision",
            help="Forward-pass precision: fp32, bf16 (autocast) or fp16 (autocast "
            "and loss scaling); weights and optimiser stay fp32.",
        ),
    ] = Precision.fp32,
    accumulate: Annotated[
        int,
        typer.Option(
            "--accumulate",
            min=1,
            help="Micro-batches per optimiser step (gradient accumulation: an effective batch of N x --batch-size).",
        ),
    ] = 1,
    workers: Annotated[int, typer.Option("--workers", min=0, help=_WORKERS_HELP)] = 0,
    cache_dir: Annotated[Path | None, typer.Option("--cache-dir", help=_CACHE_HELP)] = None,
    grad_checkpointing: Annotated[
        bool,
        typer.Option(
            "--grad-checkpointing",
            help="Recompute the Hugging Face backbone's activations "
            "in the backward pass (less memory, one more forward).",
        ),
    ] = False,
    checkpoint_every: Annotated[
        int | None,
        typer.Option(
            "--checkpoint-every",
            min=1,
            help="Also write checkpoints/last.pt every N optimiser steps (default: at the end of each epoch).",
        ),
    ] = None,
    lr_schedule: Annotated[
        LRSchedule, typer.Option("--lr-schedule", help="Learning rate per stage: constant or cosine (to 0).")
    ] = LRSchedule.constant,
    warmup_steps: Annotated[
        int, typer.Option("--warmup-steps", min=0, help="Linear learning-rate warm-up steps per stage.")
    ] = 0,
) -> None:
    """Train CMMI, an ablation variant or a baseline (perception pretraining, planning fine-tuning)."""
    from cmmi_bench.models.jobs import TrainJob, train_job
    from cmmi_bench.models.options import TrainOptions

    options = TrainOptions(
        precision=precision,
        accumulate=accumulate,
        workers=workers,
        cache_dir=None if cache_dir is None else str(cache_dir),
        grad_checkpointing=grad_checkpointing,
        checkpoint_every=checkpoint_every,
        lr_schedule=lr_schedule,
        warmup_steps=warmup_steps,
    )
    job = TrainJob(
        data,
        out,
        model=model,
        ablation=ablation,
        preset=preset,
        stage=stage,
        epochs=epochs,
        planning_epochs=planning_epochs,
        seed=seed,
        device=device,
        steps=steps,
        batch_size=batch_size,
        lr=lr,
        split=None if split == "all" else split,
        max_steps=max_steps,
        limit=limit,
        planning_data=planning_data,
        resume=resume,
        init=init,
        backbone=backbone,
        backbone_path=backbone_path,
        plan_loss=plan_loss,
        options=options,
        allow_missing_sensors=allow_missing_sensors,
    )
    show_training(train_job(job))


def show_training(trained: "TrainedModel") -> None:
    """Print a finished training: its epochs' mean losses (stdout) and its checkpoint (stderr); under
    torchrun only rank 0 reports, for all."""
    from cmmi_bench.models.distributed import DistributedRun

    if not DistributedRun.from_env().is_main:
        return
    spec, config, result = trained.spec, trained.config, trained.result
    rows = [[h["stage"], h["epoch"] + 1, h["steps"], h.get("total")] for h in result.history]
    render_table(
        f"trained {spec.model}/{spec.variant} ({config.name}, seed {trained.job.seed}) in {result.seconds:.1f} s",
        ["stage", "epoch", "steps", "mean loss"],
        rows,
        OutputFormat.rich,
    )
    stderr.print(f"wrote {result.checkpoint}", highlight=False)


def run(
    data: Annotated[Path, typer.Option("--data", help="A converted dataset.")],
    out: Annotated[Path, typer.Option("--out", help="Run folder for run.json, predictions.parquet and bev_seg/.")],
    model: Annotated[str, typer.Option("--model", help=_MODEL_HELP)] = "cmmi",
    ablation: Annotated[
        str | None,
        typer.Option(
            "--ablation",
            help=_ABLATION_HELP + " Inference-only ablations "
            "(no-prior, no-drcm, no-srcm, no-smooth, no-refine) may run a full model's checkpoint.",
        ),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option("--checkpoint", help="A checkpoint from `cmmi-bench train` (not needed for constant-velocity)."),
    ] = None,
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, help="K: DFM steps = candidates (default: the checkpoint's).")
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the DFM sampler's noise.")] = 0,
    device: Annotated[str, typer.Option("--device", help="cpu or cuda[:N].")] = "cpu",
    split: Annotated[str, typer.Option("--split", help="Which split to predict ('all' for every sample).")] = "all",
    batch_size: Annotated[int, typer.Option("--batch-size", min=1)] = 8,
    preset: Annotated[
        str, typer.Option("--preset", help="Preset of checkpoint-free models (constant-velocity).")
    ] = "tiny",
    limit: Annotated[
        int | None, typer.Option("--limit", min=1, help="Predict the first N samples only (smoke runs).")
    ] = None,
    allow_missing_sensors: Annotated[bool, typer.Option("--allow-missing-sensors", help=_MISSING_HELP)] = False,
    navtest: Annotated[
        bool,
        typer.Option(
            "--navtest", help="Predict only NAVSIM scenes (1.5 s history, 4 s future): what eval navsim v2 scores."
        ),
    ] = False,
    backbone_path: Annotated[
        Path | None,
        typer.Option(
            "--backbone-path",
            help="Where the Hugging Face backbone's weights are now (default: the folder recorded in the checkpoint).",
        ),
    ] = None,
    temperature: Annotated[
        float | None,
        typer.Option(
            "--temperature",
            min=1e-3,
            help="Sharpen the DFM sampler's posterior to p**(1/T), T >= 0.001 "
            "(the public CMMI solver's option; default: the checkpoint's, 1).",
        ),
    ] = None,
    score_prior: Annotated[
        PriorSource | None,
        typer.Option(
            "--score-prior",
            help="POTR's prior when scoring the refined candidates: the final "
            "DFM state for all (given) or each its own (candidate); default: the checkpoint's.",
        ),
    ] = None,
    workers: Annotated[int, typer.Option("--workers", min=0, help=_WORKERS_HELP)] = 0,
    cache_dir: Annotated[Path | None, typer.Option("--cache-dir", help=_CACHE_HELP)] = None,
) -> None:
    """Run a trained model on a dataset and write RUN/predictions.parquet."""
    from cmmi_bench.models.jobs import RunJob, run_job

    job = RunJob(
        data,
        out,
        model=model,
        ablation=ablation,
        checkpoint=checkpoint,
        steps=steps,
        seed=seed,
        device=device,
        split=None if split == "all" else split,
        batch_size=batch_size,
        preset=preset,
        limit=limit,
        allow_missing_sensors=allow_missing_sensors,
        navtest=navtest,
        backbone_path=backbone_path,
        temperature=temperature,
        score_prior=score_prior,
        workers=workers,
        cache_dir=cache_dir,
    )
    stderr.print(f"wrote {run_job(job)}", highlight=False)


def models(
    output: Annotated[OutputFormat, typer.Option("--format", help="Table format.")] = OutputFormat.rich,
) -> None:
    """List every model and ablation variant with the paper table row it produces."""
    from cmmi_bench.models.registry import all_specs

    rows = []
    for spec in all_specs():
        produced = "; ".join(f"{r.table}: {r.row}" for r in spec.rows) or "(not in the paper: extra NAVSIM row)"
        rows.append([spec.model, spec.ablation or "", produced, spec.summary])
    render_table("models and variants", ["model", "ablation", "paper rows", "what"], rows, output)
