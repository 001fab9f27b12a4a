"""``cmmi-bench results``: measured learning on a curated synthetic benchmark (``make results``).

The command's options only; the job is :mod:`cmmi_bench.cli.results_job`, imported when it runs.
"""

from pathlib import Path
from typing import Annotated

import typer


def results(
    out: Annotated[
        Path, typer.Option("--out", help="Folder for the worlds, checkpoints, runs and reports (resumes).")
    ] = Path("runs/results"),
    doc: Annotated[
        Path | None, typer.Option("--doc", help="Also write results.md here (make results: docs/results.md).")
    ] = None,
    export_checkpoints: Annotated[
        Path | None,
        typer.Option(
            "--export-checkpoints",
            help="Also copy the first seed's cmmi, dfm and ego-mlp checkpoints here as <model>.pt "
            "(make checkpoints: data_samples/trained/checkpoints).",
        ),
    ] = None,
    train_scenes: Annotated[int, typer.Option("--train-scenes", min=1, help="Scenes of the training world.")] = 40,
    train_seed: Annotated[int, typer.Option("--train-seed", help="Seed of the training world.")] = 1001,
    test_scenes: Annotated[int, typer.Option("--test-scenes", min=1, help="Scenes of the test world.")] = 16,
    test_seed: Annotated[
        int, typer.Option("--test-seed", help="Seed of the test world (not the training world's).")
    ] = 2002,
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Training seeds 0..N-1 of cmmi, dfm and ego-mlp.")] = 3,
    ablation_seeds: Annotated[
        int,
        typer.Option("--ablation-seeds", min=0, help="How many of those seeds train each trained ablation (0: none)."),
    ] = 1,
    cmmi_epochs: Annotated[
        int, typer.Option("--cmmi-epochs", min=1, help="Epochs of the perception stage of cmmi and its ablations.")
    ] = 8,
    cmmi_planning_epochs: Annotated[
        int,
        typer.Option("--cmmi-planning-epochs", min=1, help="Epochs of the planning stage of cmmi and its ablations."),
    ] = 16,
    dfm_epochs: Annotated[int, typer.Option("--dfm-epochs", min=1, help="Epochs of dfm.")] = 16,
    ego_epochs: Annotated[int, typer.Option("--ego-epochs", min=1, help="Epochs of ego-mlp.")] = 30,
    lr_schedule: Annotated[
        str, typer.Option("--lr-schedule", help="Learning rate over each stage of every training: constant or cosine.")
    ] = "cosine",
    ablation: Annotated[
        list[str] | None,
        typer.Option(
            "--ablation", help="A trained ablation to include (repeatable; default: every one of the ablation tables)."
        ),
    ] = None,
) -> None:
    """Train cmmi, dfm and ego-mlp over several seeds (and the paper's ablations) on a curated synthetic
    training world, score them with constant velocity, PDM-Closed and the expert on a curated test world of
    another seed (NAVSIM v1.1 and v2), and write results.md / results.json: mean and spread over seeds, the
    targets, and each ablation's change beside the paper's."""
    from cmmi_bench.cli.results_job import ResultsPlan, run_results

    defaults = ResultsPlan()
    plan = ResultsPlan(
        train_scenes=train_scenes,
        train_seed=train_seed,
        test_scenes=test_scenes,
        test_seed=test_seed,
        seeds=tuple(range(seeds)),
        ablation_seeds=min(ablation_seeds, seeds),
        epochs={
            "cmmi perception": cmmi_epochs,
            "cmmi planning": cmmi_planning_epochs,
            "dfm": dfm_epochs,
            "ego-mlp": ego_epochs,
        },
        lr_schedule=lr_schedule,
        ablations=defaults.ablations if ablation is None else tuple(ablation),
    )
    run_results(plan, out, doc, export_checkpoints)
