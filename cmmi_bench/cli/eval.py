"""``cmmi-bench eval ...``: one subcommand per evaluation protocol."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Annotated

import numpy as np
import polars as pl
import typer

from cmmi_bench.cli.common import OutputFormat, stderr
from cmmi_bench.cli.executor_options import AddressOption, ExecutorOption, executor_option
from cmmi_bench.cli.render import render_table
from cmmi_bench.errors import InputError
from cmmi_bench.executors import Executor, ExecutorKind
from cmmi_bench.metric_report import MetricReport, write_report
from cmmi_bench.predictions import PREDICTIONS_FILE, read_predictions
from cmmi_bench.metrics import (
    av2_detection,
    bench2drive,
    bev_seg_inputs,
    bev_segmentation,
    detection_inputs,
    navsim_scores,
    nuscenes_detection,
    open_loop,
    open_loop_inputs,
)
from cmmi_bench.store import Dataset
from cmmi_bench.metrics.navsim import dataset as navsim_dataset
from cmmi_bench.metrics.navsim import metric_cache as navsim_metric_cache
from cmmi_bench.metrics.navsim import rules as navsim_rules
from cmmi_bench.metrics.navsim import trajectory_inputs as navsim_trajectory_inputs

app = typer.Typer(
    name="eval",
    help="Score predictions with a devkit-exact evaluator and write DIR/metrics.json.",
    no_args_is_help=True,
)


def _print_summary(title: str, summary: dict[str, float | int | None]) -> None:
    render_table(title, ["metric", "value"], list(summary.items()), OutputFormat.rich)


_OPEN_LOOP_ROAD_KEY = {open_loop.RoadTest.BOUNDARY_BOX_HIT: "boundary", open_loop.RoadTest.OFF_DRIVABLE: "drivable"}


def _npz_array(arrays: np.lib.npyio.NpzFile, key: str, dtype: type | None = None) -> np.ndarray | None:
    if key not in arrays.files:
        return None
    return arrays[key] if dtype is None else arrays[key].astype(dtype)


def _open_loop_from_arrays(arrays: Path, convention: open_loop.Convention, road_key: str | None) -> tuple[open_loop.OpenLoopResult, dict]:
    try:
        npz = np.load(arrays)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(arrays, None, "an .npz archive", got=str(exc)) from None
    with npz:
        for key in ("pred", "gt"):
            if key not in npz.files:
                raise InputError(arrays, key, "an (N, 6, 2) array")
        try:  # members are read lazily: a damaged member surfaces here
            valid, occupancy = _npz_array(npz, "gt_valid", bool), _npz_array(npz, "occupancy", bool)
            road = None if road_key is None else _npz_array(npz, road_key, bool)
            pred, gt = npz["pred"].astype(np.float64), npz["gt"].astype(np.float64)
        except (OSError, ValueError, TypeError, EOFError, zipfile.BadZipFile) as exc:
            raise InputError(arrays, None, "an .npz archive of numeric arrays", got=str(exc)) from None
    try:
        result = open_loop.evaluate_open_loop(pred, gt, valid, occupancy=occupancy, road=road, convention=convention)
    except ValueError as exc:
        raise InputError(arrays, None, "arrays shaped as `cmmi-bench eval nuscenes-plan --help` describes", got=str(exc)) from None
    inputs = {"arrays": str(arrays), "gt_valid": valid is not None, "occupancy": occupancy is not None,
              "road_mask": road_key if road is not None else None}
    return result, inputs


def _open_loop_from_dataset(data: Path, pred: Path | None, convention: open_loop.Convention) -> tuple[open_loop.OpenLoopResult, dict]:
    dataset = Dataset(data)
    predictions_path = None if pred is None else (pred / PREDICTIONS_FILE if pred.is_dir() else pred)
    predictions = None if predictions_path is None else read_predictions(predictions_path)
    parts = [
        open_loop.evaluate_open_loop(chunk.pred, chunk.gt, chunk.gt_valid, occupancy=chunk.occupancy, road=chunk.road,
                                     convention=convention)
        for chunk in open_loop_inputs.iter_open_loop_arrays(dataset, predictions, convention, source=str(predictions_path))
    ]
    if not parts:
        raise InputError(data if predictions_path is None else predictions_path, "token", "at least one sample")
    spec = open_loop.convention_spec(convention)
    inputs = {"data": str(data), "pred": "expert (logged ego future)" if predictions_path is None else str(predictions_path),
              "gt_valid": True, "occupancy": "agents' future boxes, rasterised here",
              "road_mask": _OPEN_LOOP_ROAD_KEY.get(spec.road_test)}
    return open_loop.OpenLoopResult.concatenate(parts), inputs


@app.command("nuscenes-plan")
def nuscenes_plan_command(
    convention: Annotated[
        open_loop.Convention,
        typer.Option("--convention", help="uniad (value at the step), stp3 / vad (mean up to the horizon), "
                     "bev-planner / omnidrive (any hit within the horizon, yawed box, 0.1 m grid)."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per sample).")],
    arrays: Annotated[
        Path | None,
        typer.Option("--arrays", help="FILE.npz: pred, gt (N, 6, 2) x forward / y left (m); optional gt_valid (N, 6), occupancy "
                     "(N, 6, H, W) bool in the convention's layout, boundary (bev-planner) or drivable (omnidrive) (N, H, W)."),
    ] = None,
    data: Annotated[
        Path | None,
        typer.Option("--data", help="A converted dataset: GT future, agents' future boxes and the map are rasterised here "
                     "(metrics/open_loop_inputs.py says how)."),
    ] = None,
    pred: Annotated[
        Path | None, typer.Option("--pred", help="A run folder or its predictions.parquet, with --data (default: the logged expert).")
    ] = None,
) -> None:
    """nuScenes open-loop L2 / collision / intersection (UniAD, ST-P3, VAD, BEV-Planner, OmniDrive conventions)."""
    spec = open_loop.convention_spec(convention)
    road_key = _OPEN_LOOP_ROAD_KEY.get(spec.road_test)
    if data is not None:
        if arrays is not None:
            raise typer.BadParameter("pass --arrays or --data, not both.")
        result, inputs = _open_loop_from_dataset(data, pred, convention)
    else:
        if pred is not None:
            raise typer.BadParameter("--pred needs --data DATASET.")
        if arrays is None:
            raise typer.BadParameter("pass --arrays FILE.npz, or --data DATASET (with --pred RUN, or the logged expert).")
        result, inputs = _open_loop_from_arrays(arrays, convention, road_key)
    report = MetricReport(
        protocol="nuscenes-open-loop",
        protocol_version=convention.value,
        inputs=inputs | {"samples": len(result.counted), "samples_counted": int(result.counted.sum())},
        summary=result.summary(),
        extra={
            "units": "l2 in metres; collision and intersection in percent",
            "grid": {"size": spec.grid_size, "resolution_m": spec.resolution_m, "layout": spec.layout.value},
            "aggregation": spec.aggregation.value,
            "ego_box_m": {"length": spec.ego_length_m, "width": spec.ego_width_m, "offset": spec.ego_offset_m, "yawed": spec.yawed},
        },
    )
    target = write_report(out, report, pl.DataFrame(result.per_sample()))
    _print_summary(f"nuScenes open-loop, {convention.value} ({report.inputs['samples_counted']} samples counted)", report.summary)
    stderr.print(f"wrote {target}", highlight=False)


@app.command("bench2drive")
def bench2drive_command(
    path: Annotated[Path, typer.Argument(help="A merged result JSON, one leaderboard checkpoint JSON, or a folder of per-route checkpoints.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per route record).")],
    present_only: Annotated[bool, typer.Option("--present-only", help="Average over the routes present instead of all 220.")] = False,
    routes_xml: Annotated[
        Path | None, typer.Option("--routes-xml", help="Route definitions (bench2drive220.xml): enables the multi-ability rates.")
    ] = None,
) -> None:
    """Bench2Drive closed-loop DS / RC / IS / SR, per-km infractions and multi-ability rates."""
    results = bench2drive.read_leaderboard_results(path)
    evaluation = bench2drive.evaluate_bench2drive(results, routes_xml=routes_xml, present_only=present_only)
    report = MetricReport(
        protocol="bench2drive",
        protocol_version="v0.0.3",
        inputs={"path": str(path), "layout": results.layout.value, "routes_xml": evaluation.routes_xml, "present_only": present_only},
        summary=evaluation.summary(),
        per_class=evaluation.per_ability(),
        extra=evaluation.extra(),
    )
    target = write_report(out, report, results.records)
    _print_summary(f"Bench2Drive ({evaluation.scores.routes} routes, / {evaluation.scores.denominator})", report.summary)
    stderr.print(f"infractions: {bench2drive.INFRACTION_NORMALISATION}", highlight=False)
    stderr.print(f"wrote {target}", highlight=False)


@app.command("navsim-scores")
def navsim_scores_command(
    csv: Annotated[Path, typer.Argument(help="A per-token score CSV written by NAVSIM's run_pdm_score*.py.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per token).")],
    version: Annotated[
        navsim_scores.NavsimVersion | None, typer.Option("--version", help="v1 (v1.1 PDMS) or v2 (EPDMS); detected from the columns if omitted.")
    ] = None,
) -> None:
    """Re-check and aggregate an official NAVSIM per-token score CSV."""
    check = navsim_scores.check_score_csv(csv, version=version)
    report = MetricReport(
        protocol="navsim",
        protocol_version="v1.1" if check.version is navsim_scores.NavsimVersion.V1 else "v2",
        inputs={"csv": str(csv), "version": check.version.value},
        summary=check.summary(),
        extra={
            "valid_rows": check.valid_rows,
            "tolerance": check.tolerance,
            "file_score_mean": check.file_score_mean,
            "sub_score_means": dict(check.sub_score_means),
            "summary_rows": {token: dict(row) for token, row in check.summary_rows.items()},
            "summary_row_deviation": check.summary_row_deviation,
        },
    )
    target = write_report(out, report, check.per_token)
    _print_summary(f"NAVSIM {report.protocol_version} score CSV ({check.rows} rows)", report.summary)
    if check.mismatched_rows:
        tokens = check.per_token.filter("mismatch")["token"].head(5).to_list()
        stderr.print(f"[yellow]warning:[/] {check.mismatched_rows} rows disagree with the file's score, e.g. {tokens}", highlight=False)
    stderr.print(f"wrote {target}", highlight=False)


def _trajectories(path: Path) -> dict[str, np.ndarray]:
    return navsim_trajectory_inputs.read_trajectories(path)


@app.command("navsim")
def navsim_command(
    pred: Annotated[str, typer.Option("--pred", help="RUN/predictions.parquet (or the RUN folder), a JSON {token: 8 poses (x, y, heading)} "
                                      "(ego rear-axle frame), a NAVSIM submission .pkl, or `expert` for the logged trajectory.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per token, fractions).")],
    data: Annotated[Path | None, typer.Option("--data", help="A converted dataset (with map, routes and 2 Hz samples).")] = None,
    metric_cache: Annotated[
        Path | None,
        typer.Option("--metric-cache", help="An official NAVSIM metric cache folder (metadata/*.csv, <log>/<type>/<token>/metric_cache.pkl; "
                     "v1.1 caches for --version v1, v2 caches for v2), read without navsim or nuplan-devkit; scored on this machine "
                     "(--executor and --chunk-scenes are for --data)."),
    ] = None,
    reference: Annotated[
        Path | None,
        typer.Option("--reference", help="Reference trajectories EP is normalised by (stored with the data or another run's predictions); "
                     "default: PDM-Closed planned here."),
    ] = None,
    version: Annotated[navsim_scores.NavsimVersion, typer.Option("--version", help="v1 (NAVSIM v1.1 PDMS) or v2 (EPDMS).")] = navsim_scores.NavsimVersion.V1,
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    chunk_scenes: Annotated[
        int, typer.Option("--chunk-scenes", min=1, help="Scenes scored per chunk (one Ray task each); the scores do not depend on it.")
    ] = navsim_dataset.BATCH_SCENES,
) -> None:
    """NAVSIM PDMS (v1.1) / EPDMS (v2) from a converted dataset or official metric caches: LQR + bicycle roll-out and the PDM scorer."""
    if (data is None) == (metric_cache is None):
        raise typer.BadParameter("pass --data DATASET or --metric-cache ROOT, exactly one of them.")
    trajectories = None if pred == "expert" else _trajectories(Path(pred))
    if metric_cache is not None:
        if reference is not None:
            raise typer.BadParameter("--reference is for --data: a metric cache holds its own PDM-Closed reference.")
        report, per_scene = navsim_metric_cache_report(metric_cache, pred, trajectories, version)
        target = write_report(out, report, per_scene)
        _print_summary(f"NAVSIM {report.protocol_version} ({report.summary['scenes']} scenes, metric cache)", report.summary)
        stderr.print(f"wrote {target}", highlight=False)
        return
    report, per_scene = navsim_report(data, pred, trajectories, reference, version, executor=executor_option(executor, address), chunk_scenes=chunk_scenes)
    target = write_report(out, report, per_scene)
    _print_summary(f"NAVSIM {report.protocol_version} ({report.summary['scenes']} scenes)", report.summary)
    stderr.print(f"wrote {target}", highlight=False)


def navsim_report(
    data: Path,
    pred: str,
    trajectories: dict[str, np.ndarray] | None,
    reference: Path | None,
    version: navsim_scores.NavsimVersion,
    *,
    executor: Executor | None = None,
    chunk_scenes: int = navsim_dataset.BATCH_SCENES,
) -> tuple[MetricReport, pl.DataFrame]:
    """Score ``trajectories`` (None: the logged expert) on ``data``; the report and per-scene table.

    ``executor`` and ``chunk_scenes``: where and in what chunks the scenes are scored (the scores do not depend on them).
    """
    accumulator = navsim_dataset.evaluate(data, trajectories, None if reference is None else _trajectories(reference), version,
                                          executor=executor, chunk_scenes=chunk_scenes)  # fmt: skip
    per_scene = accumulator.per_scene()
    # the splits of the scenes scored (not of the whole dataset), for the tables' "measured on"
    splits = (Dataset(data).scan("samples").filter(pl.col("token").is_in(per_scene["token"].implode()))
              .select("split").unique().collect()["split"].sort().to_list())  # fmt: skip
    report = MetricReport(
        protocol="navsim",
        protocol_version="v1.1" if version is navsim_scores.NavsimVersion.V1 else "v2",
        inputs={"data": str(data), "pred": pred, "reference": "pdm-closed" if reference is None else str(reference), "version": version.value,
                "scenes": accumulator.summary()["scenes"], "splits": splits},  # fmt: skip
        summary=accumulator.summary(),
        extra={"official_rules": navsim_rules.official_rules(version, navsim_rules.InputPath.DATA,
                                                             reference="pdm-closed" if reference is None else str(reference))},  # fmt: skip
    )
    return report, per_scene


def navsim_metric_cache_report(
    root: Path, pred: str, trajectories: dict[str, np.ndarray] | None, version: navsim_scores.NavsimVersion
) -> tuple[MetricReport, pl.DataFrame]:
    """Score ``trajectories`` (None: the cached human trajectories) against the metric caches under ``root``."""
    accumulator = navsim_metric_cache.evaluate_metric_cache(root, trajectories, version)
    report = MetricReport(
        protocol="navsim",
        protocol_version="v1.1" if version is navsim_scores.NavsimVersion.V1 else "v2",
        inputs={"metric_cache": str(root), "pred": pred, "reference": "metric cache (PDM-Closed)", "version": version.value,
                "scenes": accumulator.summary()["scenes"]},  # fmt: skip
        summary=accumulator.summary(),
        extra={"official_rules": navsim_rules.official_rules(version, navsim_rules.InputPath.METRIC_CACHE)},
    )
    return report, accumulator.per_scene()


def _nuscenes_detection_inputs(gt: Path, pred: Path, config: nuscenes_detection.DetectionConfig) -> tuple[
    nuscenes_detection.GroundTruth, nuscenes_detection.Predictions
]:
    """Ground truth from an EvalBoxes JSON or a converted dataset; predictions from a results
    JSON or a run's predictions.parquet (boxes brought into the dataset's global frame)."""
    dataset = Dataset(gt) if gt.is_dir() else None
    run_predictions = pred / PREDICTIONS_FILE if pred.is_dir() else pred if pred.suffix == ".parquet" else None
    if dataset is None:
        if run_predictions is not None:
            raise typer.BadParameter("a run's predictions.parquet needs --gt DATASET (its ego poses place the boxes).")
        return nuscenes_detection.load_ground_truth(gt), nuscenes_detection.load_predictions(pred, config)
    if run_predictions is not None:
        frame = read_predictions(run_predictions)
        results = detection_inputs.nuscenes_results(dataset, frame, source=str(run_predictions))
        predictions = nuscenes_detection.Predictions.from_json(results, source=run_predictions)
    else:
        predictions = nuscenes_detection.load_predictions(pred, config)
    # A converted dataset is scored on the samples predicted (a run of its val split, say); an
    # unknown token is an error, as the devkit's every-sample rule is for a split file's samples.
    tokens = list(predictions.boxes.sample_tokens)
    truth = nuscenes_detection.GroundTruth.from_json(detection_inputs.nuscenes_ground_truth(dataset, tokens), source=gt)
    return truth, predictions


@app.command("nuscenes-det")
def nuscenes_det_command(
    gt: Annotated[
        Path,
        typer.Option("--gt", help="Ground truth: a converted dataset folder, or an EvalBoxes-style JSON (results + ego_positions + "
                     "bike_racks; see the metric's docs)."),
    ],
    pred: Annotated[
        Path,
        typer.Option("--pred", help="An official nuScenes detection results JSON ({'meta', 'results'}), or a run folder / its "
                     "predictions.parquet (with --gt DATASET)."),
    ],
    out: Annotated[
        Path,
        typer.Option("--out", help="Folder for metrics.json, metrics_summary.json, metrics_details.json and per_sample.parquet."),
    ],
    config: Annotated[str, typer.Option("--config", help="detection_cvpr_2019, or a devkit detection config JSON.")] = "detection_cvpr_2019",
) -> None:
    """nuScenes detection mAP / NDS, exactly as nuscenes-devkit computes them."""
    cfg = nuscenes_detection.load_config(config)
    truth, predictions = _nuscenes_detection_inputs(gt, pred, cfg)
    result = nuscenes_detection.evaluate(truth, predictions, cfg)
    metrics_summary = result.metrics_summary()
    report = MetricReport(
        protocol="nuscenes-detection",
        protocol_version=config if config == "detection_cvpr_2019" else f"custom:{Path(config).name}",
        inputs={
            "gt": str(gt),
            "pred": str(pred),
            "config": config,
            "samples": len(result.sample_tokens),
            "gt_boxes_evaluated": int(result.num_gt.sum()),
            "pred_boxes_evaluated": int(result.num_pred.sum()),
        },
        summary=result.summary(),
        per_class=result.per_class(),
        # eval_time is a timing, not a result: kept out so that the same inputs give the same metrics.json
        extra={"metrics_summary": {k: v for k, v in metrics_summary.items() if k != "eval_time"}},
    )
    # The devkit's own files (NaN written as NaN as the devkit does, for tools that read them), before metrics.json commits them.
    sidecars = {"metrics_summary.json": json.dumps(metrics_summary, indent=2), "metrics_details.json": json.dumps(result.metrics_details())}
    target = write_report(out, report, pl.DataFrame(result.per_sample()), sidecars=sidecars)

    _print_summary(f"nuScenes detection, {report.protocol_version} ({len(result.sample_tokens)} samples)", report.summary)
    metrics = ("ap", "ate", "ase", "aoe", "ave", "aae")
    rows = [(name, *(row[m] for m in metrics)) for name, row in report.per_class.items()]
    render_table("per class", ["class", *(m.upper() for m in metrics)], rows, OutputFormat.rich)
    stderr.print(f"eval time {result.eval_time:.2f}s; wrote {target}", highlight=False)


@app.command("av2-det")
def av2_det_command(
    gt: Annotated[
        Path,
        typer.Option("--gt", help="Ground-truth cuboids (feather or parquet, av2 columns with num_interior_pts), or a converted "
                     "dataset folder (its boxes, source labels as categories)."),
    ],
    pred: Annotated[Path, typer.Option("--pred", help="Detections (feather or parquet, av2 columns with score).")],
    out: Annotated[Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per sweep).")],
    no_roi: Annotated[
        bool, typer.Option("--no-roi", help="Score without av2's drivable-area ROI filter (av2's eval_only_roi_instances=False).")
    ] = False,
    dataset_dir: Annotated[
        Path | None,
        typer.Option("--dataset-dir", help="av2 split folder (e.g. av2/sensor/val) with each log's map/ and city_SE3_egovehicle.feather: "
                     "enables av2's ROI filter."),
    ] = None,
) -> None:
    """Argoverse 2 detection AP / ATE / ASE / AOE / CDS, exactly as av2-api computes them."""
    if (dataset_dir is None) == (not no_roi):
        raise typer.BadParameter("pass --dataset-dir (av2's default ROI filter) or --no-roi, exactly one of them.")
    gts = detection_inputs.av2_ground_truth(Dataset(gt)) if gt.is_dir() else av2_detection.read_boxes(gt, detections=False)
    rois = None if dataset_dir is None else av2_detection.load_rois(dataset_dir, gts["log_id"].unique().sort().to_list())
    result = av2_detection.evaluate(av2_detection.read_boxes(pred, detections=True), gts, rois=rois)
    roi = "roi on" if rois is not None else "roi off"
    table = result.table()
    report = MetricReport(
        protocol="av2-detection",
        protocol_version=f"av2-api {av2_detection.AV2_API_VERSION}, {roi}",
        inputs={
            "gt": str(gt),
            "pred": str(pred),
            "roi": rois is not None,
            "dataset_dir": None if dataset_dir is None else str(dataset_dir),
            "sweeps": result.per_sweep.height,
            "gt_boxes_evaluated": int(result.num_gts.sum()),
            "pred_boxes_evaluated": int(result.num_dts.sum()),
        },
        summary=result.summary(),
        per_class=result.per_class(),
        extra={"av2_table": table, "units": "av2_table: fractions rounded to 3 decimals; summary/per_class ap and cds in percent"},
    )
    target = write_report(out, report, result.per_sweep)
    _print_summary(f"Argoverse 2 detection ({result.per_sweep.height} sweeps, {roi})", report.summary)
    rows = [(name, *(row[m.value] for m in av2_detection.AV2Metric)) for name, row in table.items()]
    render_table("per category (av2 table)", ["category", *(m.value.upper() for m in av2_detection.AV2Metric)], rows, OutputFormat.rich)
    stderr.print(f"wrote {target}", highlight=False)


@app.command("bev-seg")
def bev_seg_command(
    pred: Annotated[
        Path, typer.Option("--pred", help="PRED.npz holding `pred` (N, C, H, W) float probabilities, or a run folder (with --gt DATASET).")
    ],
    gt: Annotated[
        Path,
        typer.Option("--gt", help="GT.npz holding `gt` (N, C, H, W) bool, classes in the same order; or a converted dataset, "
                     "rasterised as BEVFusion does (--classes av2: drivable area and AV2 cuboid footprints; metrics/bev_seg_inputs.py)."),
    ],
    out: Annotated[Path, typer.Option("--out", help="Folder for metrics.json and per_sample.parquet (one row per sample).")],
    classes: Annotated[
        bev_segmentation.ClassSet,
        typer.Option("--classes", help="nuscenes: drivable_area, ped_crossing, walkway, stop_line, carpark_area, divider; "
                     "av2: drivable, bicycle, vehicle, stop_sign, pedestrian, bollard."),
    ] = bev_segmentation.ClassSet.nuscenes,
) -> None:
    """BEV map segmentation IoU per class and mIoU, exactly as BEVFusion's evaluate_map computes them."""
    names = bev_segmentation.CLASS_NAMES[classes]
    if gt.is_dir():
        batches = bev_seg_inputs.iter_run_batches(Dataset(gt), pred, classes=classes)
        result, per_sample_counts = bev_segmentation.evaluate_batches(batches, names, pred)
    else:
        result, per_sample_counts = bev_segmentation.evaluate_npz(pred, gt, names)
    per_sample_iou = per_sample_counts[..., 0] / (per_sample_counts.sum(axis=-1) + bev_segmentation.IOU_EPSILON)
    best = result.ious.argmax(axis=1)
    per_sample = pl.DataFrame(
        {"sample_index": np.arange(len(per_sample_counts))}
        | {f"iou_{name}": per_sample_iou[:, c, best[c]] for c, name in enumerate(names)}
    )
    report = MetricReport(
        protocol="bev-segmentation",
        protocol_version="bevfusion-evaluate_map",
        inputs={"pred": str(pred), "gt": str(gt), "classes": classes.value, "samples": result.counts.num_samples},
        summary=result.summary(),
        per_class=result.per_class(),
        extra={
            "thresholds": [float(t) for t in result.counts.thresholds],
            "per_sample": "iou of each sample at its class's dataset-wide best threshold (exact counts)",
        },
    )
    target = write_report(out, report, per_sample)
    _print_summary(f"BEV segmentation, {classes.value} classes ({result.counts.num_samples} samples)", report.summary)
    stderr.print(f"wrote {target}", highlight=False)
