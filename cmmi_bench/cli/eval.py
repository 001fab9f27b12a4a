"""``cmmi-bench eval ...``: one subcommand per evaluation protocol."""

from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.executor_options import AddressOption, ExecutorOption, WorkersOption, executor_option
from cmmi_bench.cli.render import render_table
from cmmi_bench.core.console import stderr
from cmmi_bench.core.executors import ExecutorKind
from cmmi_bench.core.taxonomy import ClassSet
from cmmi_bench.metrics.protocols import NAVSIM_BATCH_SCENES, Convention, NavsimVersion

if TYPE_CHECKING:
    from cmmi_bench.evaluation.result import Evaluation
    from cmmi_bench.metrics.bev_segmentation import BevSegmentationResult
    from cmmi_bench.metrics.nuscenes_detection import DetectionResult
    from cmmi_bench.metrics.open_loop import OpenLoopResult

# The commands import their evaluation in their bodies: the options below name only light enums,
# so that `cmmi-bench --help` and each command start without loading the metrics they do not run.

app = typer.Typer(
    name="eval",
    help="Score predictions with a devkit-exact evaluator and write DIR/metrics.json.",
    no_args_is_help=True,
)


def _print_summary(title: str, summary: Mapping[str, float | int | None]) -> None:
    render_table(title, ["metric", "value"], list(summary.items()), OutputFormat.rich)


@app.command("nuscenes-plan")
def nuscenes_plan_command(
    convention: Annotated[
        Convention,
        typer.Option(
            "--convention",
            help="uniad (value at the step), stp3 / vad (mean up to the horizon), "
            "bev-planner / omnidrive (any hit within the horizon, yawed box, 0.1 m grid).",
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per sample).")
    ],
    arrays: Annotated[
        Path | None,
        typer.Option(
            "--arrays",
            help="FILE.npz: pred, gt (N, 6, 2) x forward / y left (m); optional gt_valid (N, 6), occupancy "
            "(N, 6, H, W) bool in the convention's layout, boundary (bev-planner) or drivable (omnidrive) (N, H, W).",
        ),
    ] = None,
    data: Annotated[
        Path | None,
        typer.Option(
            "--data",
            help="A converted dataset: GT future, agents' future boxes and the map are rasterised here "
            "(metrics/open_loop_inputs.py says how).",
        ),
    ] = None,
    pred: Annotated[
        Path | None,
        typer.Option(
            "--pred", help="A run folder or its predictions.parquet, with --data (default: the logged expert)."
        ),
    ] = None,
) -> None:
    """nuScenes open-loop L2 / collision / intersection (UniAD, ST-P3, VAD, BEV-Planner, OmniDrive conventions)."""
    if data is not None and arrays is not None:
        raise typer.BadParameter("pass --arrays or --data, not both.")
    if data is None and pred is not None:
        raise typer.BadParameter("--pred needs --data DATASET.")
    if data is None and arrays is None:
        raise typer.BadParameter("pass --arrays FILE.npz, or --data DATASET (with --pred RUN, or the logged expert).")
    from cmmi_bench.evaluation import nuscenes_open_loop

    result = nuscenes_open_loop(convention, arrays=arrays, data=data, pred=pred)
    show_open_loop(result, result.write(out))


def show_open_loop(result: "Evaluation[OpenLoopResult]", target: Path) -> None:
    """Print a written nuScenes open-loop evaluation: the summary table, then where it went."""
    report = result.report
    _print_summary(
        f"nuScenes open-loop, {report.protocol_version} ({report.inputs['samples_counted']} samples counted)",
        report.summary,
    )
    stderr.print(f"wrote {target}", highlight=False)


@app.command("bench2drive")
def bench2drive_command(
    path: Annotated[
        Path,
        typer.Argument(
            help="A merged result JSON, one leaderboard checkpoint JSON, or a folder of per-route checkpoints."
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per route record).")
    ],
    present_only: Annotated[
        bool, typer.Option("--present-only", help="Average over the routes present instead of all 220.")
    ] = False,
    routes_xml: Annotated[
        Path | None,
        typer.Option("--routes-xml", help="Route definitions (bench2drive220.xml): enables the multi-ability rates."),
    ] = None,
) -> None:
    """Bench2Drive closed-loop DS / RC / IS / SR, per-km infractions and multi-ability rates."""
    from cmmi_bench.evaluation import bench2drive
    from cmmi_bench.metrics.bench2drive import INFRACTION_NORMALISATION

    result = bench2drive(path, routes_xml=routes_xml, present_only=present_only)
    target = result.write(out)
    scores = result.result.scores
    _print_summary(f"Bench2Drive ({scores.routes} routes, / {scores.denominator})", result.report.summary)
    stderr.print(f"infractions: {INFRACTION_NORMALISATION}", highlight=False)
    stderr.print(f"wrote {target}", highlight=False)


@app.command("navsim-scores")
def navsim_scores_command(
    csv: Annotated[Path, typer.Argument(help="A per-token score CSV written by NAVSIM's run_pdm_score*.py.")],
    out: Annotated[
        Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per token).")
    ],
    version: Annotated[
        NavsimVersion | None,
        typer.Option("--version", help="v1 (v1.1 PDMS) or v2 (EPDMS); detected from the columns if omitted."),
    ] = None,
) -> None:
    """Re-check and aggregate an official NAVSIM per-token score CSV."""
    from cmmi_bench.evaluation import navsim_score_csv

    result = navsim_score_csv(csv, version=version)
    target = result.write(out)
    check = result.result
    _print_summary(f"NAVSIM {result.report.protocol_version} score CSV ({check.rows} rows)", result.report.summary)
    if check.mismatched_rows:
        tokens = check.per_token.filter("mismatch")["token"].head(5).to_list()
        stderr.print(
            f"[yellow]warning:[/] {check.mismatched_rows} rows disagree with the file's score, e.g. {tokens}",
            highlight=False,
        )
    stderr.print(f"wrote {target}", highlight=False)


@app.command("navsim")
def navsim_command(
    pred: Annotated[
        str,
        typer.Option(
            "--pred",
            help="RUN/predictions.parquet (or the RUN folder), a JSON {token: 8 poses (x, y, heading)} "
            "(ego rear-axle frame), a NAVSIM submission .pkl, or `expert` for the logged trajectory.",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per token, fractions)."),
    ],
    data: Annotated[
        Path | None, typer.Option("--data", help="A converted dataset (with map, routes and 2 Hz samples).")
    ] = None,
    metric_cache: Annotated[
        Path | None,
        typer.Option(
            "--metric-cache",
            help="An official NAVSIM metric cache folder (metadata/*.csv, <log>/<type>/<token>/metric_cache.pkl; "
            "v1.1 caches for --version v1, v2 caches for v2), read without navsim or nuplan-devkit; scored on this "
            "machine (--executor, --workers and --chunk-scenes are for --data).",
        ),
    ] = None,
    reference: Annotated[
        Path | None,
        typer.Option(
            "--reference",
            help="Reference trajectories EP is normalised by (stored with the data or another run's predictions); "
            "default: PDM-Closed planned here.",
        ),
    ] = None,
    version: Annotated[
        NavsimVersion, typer.Option("--version", help="v1 (NAVSIM v1.1 PDMS) or v2 (EPDMS).")
    ] = NavsimVersion.V1,
    executor: ExecutorOption = ExecutorKind.local,
    workers: WorkersOption = 1,
    address: AddressOption = None,
    chunk_scenes: Annotated[
        int,
        typer.Option(
            "--chunk-scenes", min=1, help="Scenes scored per chunk (one Ray task each); the scores do not depend on it."
        ),
    ] = NAVSIM_BATCH_SCENES,
) -> None:
    # the docstring's first line is the command's line in the group's --help, where typer keeps line breaks
    """NAVSIM PDMS (v1.1) / EPDMS (v2) from a converted dataset or official metric caches: LQR + bicycle roll-out and the PDM scorer."""  # noqa: E501
    if (data is None) == (metric_cache is None):
        raise typer.BadParameter("pass --data DATASET or --metric-cache ROOT, exactly one of them.")
    from cmmi_bench.evaluation import navsim_dataset, navsim_metric_cache
    from cmmi_bench.evaluation.navsim import read_trajectories

    trajectories = None if pred == "expert" else read_trajectories(Path(pred))
    if metric_cache is not None and reference is not None:
        raise typer.BadParameter("--reference is for --data: a metric cache holds its own PDM-Closed reference.")
    if metric_cache is not None:
        result = navsim_metric_cache(metric_cache, pred, trajectories, version)
        source = ", metric cache"
    else:
        assert data is not None
        result = navsim_dataset(
            data,
            pred,
            trajectories,
            version,
            reference=reference,
            executor=executor_option(executor, address, workers),
            chunk_scenes=chunk_scenes,
        )
        source = ""
    target = result.write(out)
    _print_summary(
        f"NAVSIM {result.report.protocol_version} ({result.report.summary['scenes']} scenes{source})",
        result.report.summary,
    )
    stderr.print(f"wrote {target}", highlight=False)


@app.command("nuscenes-det")
def nuscenes_det_command(
    gt: Annotated[
        Path,
        typer.Option(
            "--gt",
            help="Ground truth: a converted dataset folder, or an EvalBoxes-style JSON (results + ego_positions + "
            "bike_racks; see the metric's docs).",
        ),
    ],
    pred: Annotated[
        Path,
        typer.Option(
            "--pred",
            help="An official nuScenes detection results JSON ({'meta', 'results'}), or a run folder / its "
            "predictions.parquet (with --gt DATASET).",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out", help="Folder for metrics.json, metrics_summary.json, metrics_details.json and per_sample.parquet."
        ),
    ],
    config: Annotated[
        str, typer.Option("--config", help="detection_cvpr_2019, or a devkit detection config JSON.")
    ] = "detection_cvpr_2019",
) -> None:
    """nuScenes detection mAP / NDS, exactly as nuscenes-devkit computes them."""
    from cmmi_bench.evaluation import nuscenes_detection
    from cmmi_bench.evaluation.run_input import run_predictions_file

    if not gt.is_dir() and run_predictions_file(pred) is not None:
        raise typer.BadParameter("a run's predictions.parquet needs --gt DATASET (its ego poses place the boxes).")
    result = nuscenes_detection(gt, pred, config)
    show_nuscenes_detection(result, result.write(out))


def show_nuscenes_detection(result: "Evaluation[DetectionResult]", target: Path) -> None:
    """Print a written nuScenes detection evaluation: summary, per-class table, eval time and where it went."""
    report = result.report
    _print_summary(
        f"nuScenes detection, {report.protocol_version} ({len(result.result.sample_tokens)} samples)", report.summary
    )
    metrics = ("ap", "ate", "ase", "aoe", "ave", "aae")
    rows = [(name, *(row[m] for m in metrics)) for name, row in report.per_class.items()]
    render_table("per class", ["class", *(m.upper() for m in metrics)], rows, OutputFormat.rich)
    stderr.print(f"eval time {result.result.eval_time:.2f}s; wrote {target}", highlight=False)


@app.command("av2-det")
def av2_det_command(
    gt: Annotated[
        Path,
        typer.Option(
            "--gt",
            help="Ground-truth cuboids (feather or parquet, av2 columns with num_interior_pts), or a converted "
            "dataset folder (its boxes, source labels as categories).",
        ),
    ],
    pred: Annotated[
        Path,
        typer.Option(
            "--pred",
            help="Detections (feather or parquet, av2 columns with score), or a run folder / its "
            "predictions.parquet (with --gt DATASET; unified categories scored as AV2 ones, "
            "e.g. car as REGULAR_VEHICLE).",
        ),
    ],
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Folder for metrics.json and per_sample.parquet (one row per sweep); with --gt DATASET also "
            "gts.feather and dts.feather, the tables scored, for av2-api's own evaluate.",
        ),
    ],
    no_roi: Annotated[
        bool,
        typer.Option(
            "--no-roi", help="Score without av2's drivable-area ROI filter (av2's eval_only_roi_instances=False)."
        ),
    ] = False,
    dataset_dir: Annotated[
        Path | None,
        typer.Option(
            "--dataset-dir",
            help="av2 split folder (e.g. av2/sensor/val) with each log's map/ and city_SE3_egovehicle.feather: "
            "enables av2's ROI filter.",
        ),
    ] = None,
) -> None:
    """Argoverse 2 detection AP / ATE / ASE / AOE / CDS, exactly as av2-api computes them."""
    if (dataset_dir is None) == (not no_roi):
        raise typer.BadParameter("pass --dataset-dir (av2's default ROI filter) or --no-roi, exactly one of them.")
    from cmmi_bench.evaluation import av2_detection
    from cmmi_bench.evaluation.run_input import run_predictions_file

    if not gt.is_dir() and run_predictions_file(pred) is not None:
        raise typer.BadParameter("a run's predictions.parquet needs --gt DATASET (its samples name the sweeps).")
    from cmmi_bench.metrics.av2_detection import AV2Metric

    result = av2_detection(gt, pred, dataset_dir=dataset_dir)
    target = result.write(out)
    report = result.report
    roi = "roi on" if report.inputs["roi"] else "roi off"
    _print_summary(f"Argoverse 2 detection ({report.inputs['sweeps']} sweeps, {roi})", report.summary)
    rows = [(name, *(row[m.value] for m in AV2Metric)) for name, row in report.extra["av2_table"].items()]
    render_table(
        "per category (av2 table)", ["category", *(m.value.upper() for m in AV2Metric)], rows, OutputFormat.rich
    )
    stderr.print(f"wrote {target}", highlight=False)


@app.command("bev-seg")
def bev_seg_command(
    pred: Annotated[
        Path,
        typer.Option(
            "--pred",
            help="PRED.npz holding `pred` (N, C, H, W) float probabilities, or a run folder (with --gt DATASET).",
        ),
    ],
    gt: Annotated[
        Path,
        typer.Option(
            "--gt",
            help="GT.npz holding `gt` (N, C, H, W) bool, classes in the same order; or a converted dataset, "
            "rasterised as BEVFusion does (--classes av2: drivable area and AV2 cuboid footprints; "
            "metrics/bev_seg_inputs.py).",
        ),
    ],
    out: Annotated[
        Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per sample).")
    ],
    classes: Annotated[
        ClassSet,
        typer.Option(
            "--classes",
            help="nuscenes: drivable_area, ped_crossing, walkway, stop_line, carpark_area, divider; "
            "av2: drivable, bicycle, vehicle, stop_sign, pedestrian, bollard.",
        ),
    ] = ClassSet.nuscenes,
) -> None:
    """BEV map segmentation IoU per class and mIoU, exactly as BEVFusion's evaluate_map computes them."""
    from cmmi_bench.evaluation import bev_segmentation

    result = bev_segmentation(pred, gt, classes)
    show_bev_segmentation(result, result.write(out))


def show_bev_segmentation(result: "Evaluation[BevSegmentationResult]", target: Path) -> None:
    """Print a written BEV segmentation evaluation: the summary table, then where it went."""
    classes = result.report.inputs["classes"]
    _print_summary(
        f"BEV segmentation, {classes} classes ({result.result.counts.num_samples} samples)", result.report.summary
    )
    stderr.print(f"wrote {target}", highlight=False)
