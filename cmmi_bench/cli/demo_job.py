"""The job of ``cmmi-bench demo``: the main job, end to end on the embedded ``data_samples/``.

For each dataset: validate; train tiny CMMI and the WAM-Flow-style ``dfm`` for one epoch per
stage (a pipeline check on CPU, not trained models); run them on the NAVSIM scenes of the val
split at 1..5 denoising steps, CMMI's refinement ablations on its checkpoint, and the
constant-velocity baseline; score every run with NAVSIM v1.1 (and the main runs with v2, the
nuScenes open-loop protocol, and CMMI's boxes and BEV maps with the detection and segmentation
protocols); print the paper's ``navsim-v1``, ``abl-refine`` and ``navsim-v2`` tables with these
rows marked as measured; draw the speed figure and one sample's picture; summarise where
everything went. Then score the trained checkpoints that ``data_samples/trained/`` ships (``make
checkpoints``) beside constant velocity and the expert on its curated scenes, which they never
saw in training. Every number it prints was measured in this run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cmmi_bench import evaluation
from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.render import render_table
from cmmi_bench.cli.table import print_table
from cmmi_bench.core import atomic
from cmmi_bench.core.console import stderr, stdout
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import read_predictions
from cmmi_bench.core.store import MANIFEST_FILE, Dataset
from cmmi_bench.core.summary import dataset_summary
from cmmi_bench.core.validate import validate_dataset
from cmmi_bench.metrics.protocols import NavsimVersion
from cmmi_bench.paper.assemble import assemble_table
from cmmi_bench.paper.speed_figure import load_published_points, measured_points, speed_tradeoff_chart
from cmmi_bench.render.figures import draw_chart
from cmmi_bench.sensors.image import encode_png

#: The demo's schedule: one epoch per stage on the dataset's train split. It checks the whole
#: pipeline on CPU in seconds; the models are not trained.
DEMO_EPOCHS = 1
DEMO_SPLIT = "val"
#: Denoising steps K of the speed figure's runs (the paper's 1..5).
DEMO_STEPS = (1, 2, 3, 4, 5)
#: CMMI's refinement ablations of the ``abl-refine`` table: run-time switches on the full checkpoint.
REFINE_ABLATIONS = ("no-prior", "no-drcm", "no-srcm", "no-smooth")
#: The runs the NAVSIM tables show (and NAVSIM v2 and the open-loop protocol score), with their row labels.
MAIN_ROWS = {
    "cmmi": "CMMI tiny (demo)",
    "dfm": "WAM-Flow-style DFM tiny (demo)",
    "constant-velocity": "constant velocity",
}
#: ``data_samples/trained/``: trained checkpoints (``checkpoints/<model>.pt``, written by ``make
#: checkpoints``) and the curated scenes they are scored on (``navtest-mini/``, scenes of the
#: results' test world, never trained on).
TRAINED_DIR = "trained"
TRAINED_DATASET = "navtest-mini"
TRAINED_SPLIT = "navtest"
#: The trained runs the demo makes and scores, with their row labels.
TRAINED_ROWS = {
    "cmmi": "CMMI tiny (trained, shipped)",
    "dfm": "WAM-Flow-style DFM tiny (trained, shipped)",
    "ego-mlp": "ego-status MLP tiny (trained, shipped)",
    "constant-velocity": "constant velocity",
}


@dataclass(frozen=True)
class DemoRun:
    """One ``cmmi-bench run`` of the demo: its folder name, model, ablation and steps."""

    name: str
    model: str
    ablation: str | None = None
    steps: int | None = None


def demo_runs() -> list[DemoRun]:
    """The runs in the order they are made: the ablations first (they warm the model, data and
    POTR code paths, so that the speed runs after them are timed warm), then K = 1..5 of cmmi and dfm.

    Examples
    --------
    >>> [r.name for r in demo_runs()][:6]
    ['cmmi-no-prior', 'cmmi-no-drcm', 'cmmi-no-srcm', 'cmmi-no-smooth', 'cmmi-k1', 'cmmi-k2']
    """
    runs = [DemoRun(f"cmmi-{a}", "cmmi", a) for a in REFINE_ABLATIONS]
    for model in ("cmmi", "dfm"):
        runs += [DemoRun(model if k == DEMO_STEPS[-1] else f"{model}-k{k}", model, None, k) for k in DEMO_STEPS]
    return [*runs, DemoRun("constant-velocity", "constant-velocity")]


def find_datasets(root: Path) -> list[Path]:
    """Dataset folders (those holding a manifest) at or one level below ``root``."""
    if (root / MANIFEST_FILE).exists():
        return [root]
    return sorted(p.parent for p in root.glob(f"*/{MANIFEST_FILE}"))


def _validated(root: Path) -> None:
    report = validate_dataset(root)
    if not report.ok:
        for problem in report.problems:
            stderr.print(f"  {problem}")
        raise InputError(
            root, None, "a dataset that passes `cmmi-bench validate`", got=f"{len(report.problems)} problem(s)"
        )
    summary = dataset_summary(Dataset(root))
    stdout.print(f"[green]valid[/]: {root} ({report.checks_run} checks)")
    rows = [
        (k, summary[k]) for k in ("source", "schema_version", "scenes", "samples", "boxes", "sensors", "map_elements")
    ]
    render_table(f"Dataset {root.name}", ["field", "value"], rows, OutputFormat.rich)


def _train_and_run(root: Path, out: Path) -> dict[str, Path]:
    """Train tiny cmmi and dfm; make every run of :func:`demo_runs`. Returns run name -> folder."""
    from cmmi_bench.cli.model import show_training
    from cmmi_bench.models.jobs import RunJob, TrainJob, run_job, train_job

    for model in ("cmmi", "dfm"):
        stderr.print(
            f"[bold]train[/] tiny {model}, {DEMO_EPOCHS} epoch per stage (a pipeline check, not a trained model)"
        )
        show_training(train_job(TrainJob(root, out / "train" / model, model=model, epochs=DEMO_EPOCHS, seed=0)))
    runs: dict[str, Path] = {}
    for run in demo_runs():
        checkpoint = None if run.model == "constant-velocity" else out / "train" / run.model / "checkpoints" / "last.pt"
        job = RunJob(
            root,
            out / "runs" / run.name,
            model=run.model,
            ablation=run.ablation,
            checkpoint=checkpoint,
            steps=run.steps,
            split=DEMO_SPLIT,
            navtest=True,
        )
        runs[run.name] = run_job(job)
        stderr.print(f"wrote {runs[run.name]}", highlight=False)
    return runs


def _evaluate(root: Path, out: Path, runs: dict[str, Path]) -> dict[tuple[str, NavsimVersion], Path]:
    """NAVSIM v1.1 for the expert and every run, v2 for the expert and the main runs; the reports by (name, version)."""
    predictions = {name: read_predictions(run) for name, run in runs.items()}
    tokens = predictions["cmmi"]["token"].to_list()
    dataset = Dataset(root)
    # (name, what `inputs.pred` records: a run folder, whose run.json the tables read, or "expert")
    trajectories = {("expert", "expert"): {t: dataset.sample(t).ego_future.poses for t in tokens}}
    for name, frame in predictions.items():
        poses = frame["trajectory"].to_numpy().reshape(len(frame), -1, 3)
        trajectories[(name, str(runs[name]))] = dict(zip(frame["token"].to_list(), poses))
    jobs = [
        (key, plans, version)
        for key, plans in trajectories.items()
        for version in NavsimVersion
        if version is NavsimVersion.V1 or key[0] in ("expert", *MAIN_ROWS)
    ]
    reports: dict[tuple[str, NavsimVersion], Path] = {}
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=stderr) as bar:
        task = bar.add_task("eval navsim", total=len(jobs))
        for (name, pred), plans, version in jobs:
            reports[(name, version)] = evaluation.navsim_dataset(root, pred, plans, version).write(
                out / "eval" / f"{name}-navsim-{version.value}"
            )
            bar.update(task, advance=1)
    return reports


def _other_protocols(root: Path, out: Path, runs: dict[str, Path]) -> None:
    """nuScenes open-loop (the paper's OmniDrive convention) for the main runs; CMMI's boxes (nuScenes
    detection) and BEV maps (BEVFusion segmentation); through the evaluation library the CLI calls."""
    from cmmi_bench.cli.eval import show_bev_segmentation, show_nuscenes_detection, show_open_loop
    from cmmi_bench.core.taxonomy import ClassSet
    from cmmi_bench.metrics.protocols import Convention

    for name in MAIN_ROWS:
        plan = evaluation.nuscenes_open_loop(Convention.OMNIDRIVE, data=root, pred=runs[name])
        show_open_loop(plan, plan.write(out / "eval" / f"{name}-nuscenes-plan"))
    detection = evaluation.nuscenes_detection(root, runs["cmmi"])
    show_nuscenes_detection(detection, detection.write(out / "eval" / "cmmi-nuscenes-det"))
    segmentation = evaluation.bev_segmentation(runs["cmmi"], root, ClassSet.nuscenes)
    show_bev_segmentation(segmentation, segmentation.write(out / "eval" / "cmmi-bev-seg"))


def _trained_models(trained: Path, out: Path) -> list[tuple[str, str]]:
    """Run the shipped checkpoints and constant velocity on the curated scenes of ``trained``,
    score them and the expert (NAVSIM v1.1 and v2) and print both tables; what was written."""
    from cmmi_bench.models.jobs import RunJob, run_job

    root = trained / TRAINED_DATASET
    _validated(root)
    runs: dict[str, Path] = {}
    for model in TRAINED_ROWS:
        checkpoint = None if model == "constant-velocity" else trained / "checkpoints" / f"{model}.pt"
        job = RunJob(root, out / "runs" / model, model=model, checkpoint=checkpoint, split=TRAINED_SPLIT, navtest=True)
        runs[model] = run_job(job)
        stderr.print(f"wrote {runs[model]}", highlight=False)
    tokens = read_predictions(runs["cmmi"])["token"].to_list()
    dataset = Dataset(root)
    trajectories = {("expert", "expert"): {t: dataset.sample(t).ego_future.poses for t in tokens}}
    for name, run in runs.items():
        frame = read_predictions(run)
        poses = frame["trajectory"].to_numpy().reshape(len(frame), -1, 3)
        trajectories[(name, str(run))] = dict(zip(frame["token"].to_list(), poses))
    rows = [("expert", "logged expert"), *TRAINED_ROWS.items()]
    for version, table in ((NavsimVersion.V1, "navsim-v1"), (NavsimVersion.V2, "navsim-v2")):
        reports = [
            evaluation.navsim_dataset(root, pred, trajectories[(name, pred)], version).write(
                out / "eval" / f"{name}-navsim-{version.value}"
            )
            for name, pred in trajectories
        ]
        print_table(assemble_table(table, reports, [label for _, label in rows]), OutputFormat.rich)
    return [
        ("trained models: dataset (validated)", str(root)),
        ("trained models: runs", f"{out / 'runs'}/ ({', '.join(runs)})"),
        ("trained models: metric reports", f"{out / 'eval'}/ ({2 * len(trajectories)} NAVSIM)"),
        ("picture of one sample (trained cmmi)", str(_picture(root, out, runs["cmmi"]))),
    ]


def _tables(reports: dict[tuple[str, NavsimVersion], Path]) -> None:
    for version, name in ((NavsimVersion.V1, "navsim-v1"), (NavsimVersion.V2, "navsim-v2")):
        rows = [("expert", "logged expert"), *MAIN_ROWS.items()]
        print_table(
            assemble_table(name, [reports[(r, version)] for r, _ in rows], [label for _, label in rows]),
            OutputFormat.rich,
        )
        if version is NavsimVersion.V1:
            refine = ["cmmi", *(f"cmmi-{a}" for a in REFINE_ABLATIONS)]
            labels = [f"CMMI tiny (demo), {'full' if r == 'cmmi' else r.removeprefix('cmmi-')}" for r in refine]
            print_table(
                assemble_table("abl-refine", [reports[(r, NavsimVersion.V1)] for r in refine], labels),
                OutputFormat.rich,
            )


def _speed_figure(out: Path, reports: dict[tuple[str, NavsimVersion], Path]) -> Path:
    names = [r.name for r in demo_runs() if r.steps is not None]
    measured, _ = measured_points([reports[(n, NavsimVersion.V1)] for n in names])
    img, _ = draw_chart(speed_tradeoff_chart(load_published_points(), measured))
    target = out / "figures" / "speed-tradeoff.png"
    atomic.write_bytes(target, encode_png(img))
    return target


def _picture(root: Path, out: Path, run: Path) -> Path:
    from cmmi_bench.cli import viz as viz_cli

    target = out / "figures" / "viz-cmmi.png"
    token = read_predictions(run)["token"][0]
    viz_cli.viz(target=run, out=target, token=token, data=root)
    return target


def run_demo(data: Path, out: Path) -> None:
    """The job of ``cmmi-bench demo`` (:mod:`cmmi_bench.cli.demo` declares its options)."""
    datasets = find_datasets(data) if data.is_dir() else []
    if not datasets:
        raise InputError(
            data, None, "a folder holding converted datasets (data_samples/ of a source checkout, or pass --data)"
        )
    for root in datasets:
        started = time.perf_counter()
        _validated(root)
        out_ds = out / root.name
        runs = _train_and_run(root, out_ds)
        reports = _evaluate(root, out_ds, runs)
        _other_protocols(root, out_ds, runs)
        _tables(reports)
        figure = _speed_figure(out_ds, reports)
        picture = _picture(root, out_ds, runs["cmmi"])
        where = [
            ("dataset (validated)", str(root)),
            ("checkpoints", f"{out_ds / 'train'}/{{cmmi,dfm}}/checkpoints/last.pt"),
            ("runs (run.json, predictions.parquet)", f"{out_ds / 'runs'}/ ({len(runs)}: {', '.join(runs)})"),
            (
                "metric reports (metrics.json)",
                f"{out_ds / 'eval'}/ ({len(reports)} NAVSIM, {len(MAIN_ROWS)} open-loop, detection, BEV seg)",
            ),
            ("speed-tradeoff figure", str(figure)),
            ("picture of one sample (cmmi)", str(picture)),
        ]
        stdout.print(
            f"[bold]demo on {root.name}[/] done in {time.perf_counter() - started:.0f} s; written:", highlight=False
        )
        for what, path in where:
            stdout.print(f"  {what}: {path}", highlight=False, soft_wrap=True)
    trained = data / TRAINED_DIR
    if (trained / TRAINED_DATASET / MANIFEST_FILE).exists():
        started = time.perf_counter()
        stderr.print(f"[bold]trained models[/]: the checkpoints of {trained / 'checkpoints'} on {TRAINED_DATASET}")
        where = _trained_models(trained, out / TRAINED_DIR)
        stdout.print(
            f"[bold]demo of the trained models[/] done in {time.perf_counter() - started:.0f} s; written:",
            highlight=False,
        )
        for what, path in where:
            stdout.print(f"  {what}: {path}", highlight=False, soft_wrap=True)
