"""``cmmi-bench convert SOURCE ...``: one subcommand per source dataset adapter."""

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from cmmi_bench.cli import mcap as mcap_cli
from cmmi_bench.cli.executor_options import AddressOption, ExecutorOption, WorkersOption, executor_option
from cmmi_bench.core.console import stdout
from cmmi_bench.core.executors import ExecutorKind

if TYPE_CHECKING:
    from cmmi_bench.core.store import Manifest

app = typer.Typer(
    name="convert",
    help="Convert a source dataset into the cmmi-bench sample schema (a folder of Parquet tables).",
    no_args_is_help=True,
)

app.command("mcap")(mcap_cli.convert_mcap)


def _image_size(text: str) -> tuple[int, int]:
    """``"256"`` or ``"384x256"`` (width x height) as ``(width, height)`` pixels."""
    parts = text.lower().split("x")
    try:
        width, height = (int(parts[0]), int(parts[0])) if len(parts) == 1 else (int(parts[0]), int(parts[1]))
    except ValueError:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT or one number, got {text!r}") from None
    if len(parts) > 2 or width <= 0 or height <= 0:
        raise typer.BadParameter(f"expected WIDTHxHEIGHT with positive numbers, got {text!r}")
    return width, height


def _converted(out: Path, manifest: "Manifest") -> None:
    """One result line for a finished conversion (skipped scenes and absent sensors are in the manifest);
    exit 2 with the reasons on stderr when it wrote no samples."""
    from cmmi_bench.core.conversion import require_samples

    counts = require_samples(out, manifest).counts
    notes = [f"[yellow]{counts['skipped']} scenes skipped[/]"] if counts["skipped"] else []
    if counts["absent_sensors"]:
        notes.append(f"[yellow]{counts['absent_sensors']} sensor files absent[/] (keyframes kept without them)")
    noted = f", {', '.join(notes)} (see manifest.json)" if notes else ""
    stdout.print(
        f"[green]ok[/]: {out}: {counts['scenes']} scenes, {counts['samples']} samples, {counts['boxes']} boxes, "
        f"{counts['sensors']} sensor refs{noted}"
    )


@app.command("nuscenes")
def nuscenes(
    root: Path = typer.Argument(
        ..., exists=True, file_okay=False, help="Data root (samples/, sweeps/, maps/, the table folder)."
    ),
    out: Path = typer.Argument(..., help="Dataset folder to write (an interrupted run with the same options resumes)."),
    version: str | None = typer.Option(
        None,
        "--version",
        help="Table folder under ROOT (v1.0-mini, v1.0-trainval, v1.01-train ...); found when there is one.",
    ),
    flavour: str = typer.Option("nuscenes", "--flavour", help="nuscenes, or lyft for Lyft Level 5 tables."),
    tables: Path | None = typer.Option(
        None, "--tables", exists=True, file_okay=False, help="Table folder outside ROOT."
    ),
    split: str | None = typer.Option(
        None, "--split", help="Split name written into the samples (default: the table folder's name)."
    ),
    scene_list: Path | None = typer.Option(
        None, "--scenes", exists=True, dir_okay=False, help="Text file of scene names to convert, one a line."
    ),
    no_check_files: bool = typer.Option(
        False,
        "--no-check-files",
        help="Do not look the sensor files up (tables only): every reference is kept unchecked.",
    ),
    sweeps: int = typer.Option(
        0, "--sweeps", min=0, help="Also reference this many LiDAR sweeps before each keyframe (LIDAR_TOP_SWEEP_1 ...)."
    ),
    require_sensors: bool = typer.Option(
        False,
        "--require-sensors",
        help="A keyframe without one of its sensor files is bad input (default: kept without it, counted in the "
        "manifest).",
    ),
    workers: WorkersOption = 1,
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    strict: bool = typer.Option(False, "--strict", help="Stop at the first bad scene instead of skipping it."),
) -> None:
    """nuScenes / Lyft Level 5 devkit tables, read without the devkit: keyframes, boxes with
    devkit velocities, ego and agent futures, sensor references, the map expansion."""
    from cmmi_bench.adapters.nuscenes import NuScenesAdapter
    from cmmi_bench.adapters.nuscenes_common import Flavour
    from cmmi_bench.core.conversion import convert

    if flavour not in {f.value for f in Flavour}:
        raise typer.BadParameter(
            f"expected one of {', '.join(f.value for f in Flavour)}, got {flavour!r}", param_hint="--flavour"
        )
    names = _lines(scene_list)
    adapter = NuScenesAdapter(
        root,
        version,
        flavour=flavour,
        split=split,
        scene_names=names,
        check_files=not no_check_files,
        tables=tables,
        sweeps=sweeps,
        require_sensors=require_sensors,
    )
    _converted(out, convert(adapter, out, strict=strict, executor=executor_option(executor, address, workers)))


@app.command("nuscenes-infos")
def nuscenes_infos(
    info: Path = typer.Argument(
        ..., exists=True, dir_okay=False, help="mmdetection3d info pickle (v1.1 or legacy layout)."
    ),
    out: Path = typer.Argument(..., help="Dataset folder to write (an interrupted run with the same options resumes)."),
    data_root: Path | None = typer.Option(
        None,
        "--data-root",
        exists=True,
        file_okay=False,
        help="Folder the sensor files are under (default: the pickle's folder).",
    ),
    flavour: str | None = typer.Option(
        None, "--flavour", help="nuscenes or lyft (default: from the pickle's version)."
    ),
    legacy_boxes: str = typer.Option(
        "v1",
        "--legacy-boxes",
        help="Box convention of a legacy file: v1 (mmdetection3d >= 1.0) or v0 (0.x, BEVFusion/UniAD/VAD converters).",
    ),
    split: str | None = typer.Option(
        None, "--split", help="Split name written into the samples (default: the pickle's file name)."
    ),
    no_check_files: bool = typer.Option(
        False, "--no-check-files", help="Do not look the sensor files up: every reference is kept unchecked."
    ),
    sweeps: int = typer.Option(
        0,
        "--sweeps",
        min=0,
        help="Also reference up to this many earlier LiDAR sweeps the pickle lists (LIDAR_TOP_SWEEP_1 ...).",
    ),
    require_sensors: bool = typer.Option(
        False,
        "--require-sensors",
        help="A keyframe without one of its sensor files is bad input (default: kept without it, counted in the "
        "manifest).",
    ),
    workers: WorkersOption = 1,
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    strict: bool = typer.Option(False, "--strict", help="Stop at the first bad scene instead of skipping it."),
) -> None:
    """mmdetection3d nuScenes / Lyft info pickles (v1.1 and legacy layouts), loaded without
    running code from the file, with the camera and LiDAR files they reference."""
    from cmmi_bench.adapters.nuscenes_common import Flavour
    from cmmi_bench.adapters.nuscenes_infos import NuScenesInfosAdapter
    from cmmi_bench.core.conversion import convert

    if flavour is not None and flavour not in {f.value for f in Flavour}:
        raise typer.BadParameter(
            f"expected one of {', '.join(f.value for f in Flavour)}, got {flavour!r}", param_hint="--flavour"
        )
    if legacy_boxes not in ("v0", "v1"):
        raise typer.BadParameter(f"expected v0 or v1, got {legacy_boxes!r}", param_hint="--legacy-boxes")
    adapter = NuScenesInfosAdapter(
        info,
        data_root,
        flavour=flavour,
        legacy_boxes=legacy_boxes,
        split=split,
        check_files=not no_check_files,
        sweeps=sweeps,
        require_sensors=require_sensors,
    )
    _converted(out, convert(adapter, out, strict=strict, executor=executor_option(executor, address, workers)))


def _lines(path: Path | None) -> frozenset[str] | None:
    return None if path is None else frozenset(line.strip() for line in path.read_text().splitlines() if line.strip())


@app.command("navsim")
def navsim(
    logs: Path = typer.Argument(
        ..., exists=True, file_okay=False, help="Folder of NAVSIM/OpenScene log pickles (navsim_logs/<split>/*.pkl)."
    ),
    out: Path = typer.Argument(..., help="Dataset folder to write (an interrupted run with the same options resumes)."),
    maps: Path = typer.Option(
        ...,
        "--maps",
        exists=True,
        file_okay=False,
        help="nuPlan maps root (LOCATION/VERSION/map.gpkg, nuplan-maps-v1.0.json).",
    ),
    scene_filter: str = typer.Option(
        "all",
        "--scene-filter",
        help="all (every frame), navtest (4 history + 10 future frames, every frame a "
        "scene start) or navsim (NAVSIM's SceneFilter defaults: non-overlapping 14-frame windows).",
    ),
    tokens: Path | None = typer.Option(
        None, "--tokens", exists=True, dir_okay=False, help="Scene tokens to keep, one a line (e.g. navtest's list)."
    ),
    log_names: Path | None = typer.Option(
        None, "--log-names", exists=True, dir_okay=False, help="Log names to convert, one a line."
    ),
    sensor_blobs: Path | None = typer.Option(
        None,
        "--sensor-blobs",
        exists=True,
        file_okay=False,
        help="sensor_blobs/<split> root: reference cameras and LiDAR.",
    ),
    require_sensors: bool = typer.Option(
        False,
        "--require-sensors",
        help="With --sensor-blobs: a frame without one of its sensor files is bad input (default: kept without it, "
        "counted in the manifest).",
    ),
    split: str | None = typer.Option(
        None, "--split", help="Split name of the scene frames (default: the LOGS folder's name)."
    ),
    workers: WorkersOption = 1,
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    strict: bool = typer.Option(False, "--strict", help="Stop at the first bad log instead of skipping it."),
) -> None:
    """NAVSIM / OpenScene log pickles with the nuPlan map GeoPackages (read with sqlite3, no GDAL),
    NAVSIM scene filters, routes and traffic lights for the NAVSIM scorer."""
    from cmmi_bench.adapters.navsim import NAVTEST, NavsimAdapter, SceneFilter
    from cmmi_bench.core.conversion import convert

    presets = {"all": None, "navtest": NAVTEST, "navsim": SceneFilter()}
    if scene_filter not in presets:
        raise typer.BadParameter(
            f"expected one of {', '.join(presets)}, got {scene_filter!r}", param_hint="--scene-filter"
        )
    chosen = presets[scene_filter]
    if chosen is None and (tokens is not None or log_names is not None):
        raise typer.BadParameter(
            "--tokens and --log-names select NAVSIM scenes: pass --scene-filter navtest or navsim too",
            param_hint="--scene-filter",
        )
    if chosen is not None:
        chosen = SceneFilter(
            chosen.num_history_frames,
            chosen.num_future_frames,
            chosen.frame_interval,
            chosen.has_route,
            _lines(log_names),
            _lines(tokens),
        )
    adapter = NavsimAdapter(
        logs, maps, split=split, scene_filter=chosen, sensor_blobs=sensor_blobs, require_sensors=require_sensors
    )
    _converted(out, convert(adapter, out, strict=strict, executor=executor_option(executor, address, workers)))


@app.command("av2")
def av2(
    root: Path = typer.Argument(
        ...,
        exists=True,
        file_okay=False,
        help="The AV2 dataset root (sensor/<split>/), a folder of splits, a split folder (val/), or one log folder.",
    ),
    out: Path = typer.Argument(..., help="Dataset folder to write (an interrupted run with the same options resumes)."),
    split: str | None = typer.Option(
        None, "--split", help="Split name written into the samples (default: each log's parent folder, train/val/test)."
    ),
    camera_tolerance_ms: float = typer.Option(
        50.0, "--camera-tolerance-ms", min=0.0, help="Attach a camera image only this close to the keyframe."
    ),
    require_sensors: bool = typer.Option(
        False,
        "--require-sensors",
        help="A keyframe without its lidar sweep or a camera image is bad input (default: kept without it, counted in "
        "the manifest).",
    ),
    workers: WorkersOption = 1,
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    strict: bool = typer.Option(False, "--strict", help="Stop at the first bad log instead of skipping it."),
) -> None:
    """Argoverse 2 sensor-dataset logs read with polars (no av2 package): keyframes at the
    annotation timestamps, interpolated ego poses, boxes with track velocities and futures,
    lidar and camera references, the vector map."""
    from cmmi_bench.adapters.av2 import AV2Adapter
    from cmmi_bench.core.conversion import convert

    adapter = AV2Adapter(root, split=split, camera_tolerance_ms=camera_tolerance_ms, require_sensors=require_sensors)
    _converted(out, convert(adapter, out, strict=strict, executor=executor_option(executor, address, workers)))


@app.command("bench2drive")
def bench2drive(
    src: Path = typer.Argument(
        ...,
        exists=True,
        help="A folder of Bench2Drive clips (<clip>/anno/*.json.gz), or leaderboard results: "
        "a merged *.json or a folder of per-route checkpoint JSON files.",
    ),
    out: Path = typer.Argument(
        ..., help="Dataset folder to write (clips), or the folder for routes.parquet and routes.json (results)."
    ),
    kind: str = typer.Option("auto", "--kind", help="clips, results, or auto (clips when SRC holds an anno/ folder)."),
    stride: int = typer.Option(5, "--stride", min=1, help="Clips: a keyframe every STRIDE 10 Hz frames (5: 2 Hz)."),
    split: str = typer.Option("", "--split", help="Clips: split name written into the samples."),
    require_sensors: bool = typer.Option(
        False,
        "--require-sensors",
        help="Clips: a keyframe without its six images and LiDAR is bad input (default: kept without them, counted in "
        "the manifest).",
    ),
    workers: int = typer.Option(1, "--workers", min=1, help="Clips: worker processes."),
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    strict: bool = typer.Option(False, "--strict", help="Clips: stop at the first bad clip instead of skipping it."),
) -> None:
    """Bench2Drive base-dataset clips into the sample schema (CARLA's left-handed frames made
    right-handed), or CARLA leaderboard result files into a routes table."""
    from cmmi_bench.adapters.bench2drive import ROUTES_FILE, Bench2DriveAdapter, looks_like_clips, write_routes_table
    from cmmi_bench.core.conversion import convert

    if kind not in ("auto", "clips", "results"):
        raise typer.BadParameter(f"expected auto, clips or results, got {kind!r}", param_hint="--kind")
    if kind == "clips" or (kind == "auto" and looks_like_clips(src)):
        adapter = Bench2DriveAdapter(src, stride=stride, split=split, require_sensors=require_sensors)
        _converted(out, convert(adapter, out, strict=strict, executor=executor_option(executor, address, workers)))
        return
    table = write_routes_table(src, out)
    stdout.print(
        f"[green]ok[/]: {out / ROUTES_FILE}: {table.height} route records, {int(table['success'].sum())} successful"
    )


@app.command("synthetic")
def synthetic(
    out: Path = typer.Argument(
        ..., help="Dataset folder to write (created; an interrupted run with the same options resumes)."
    ),
    scenes: int = typer.Option(
        10, "--scenes", min=1, help="Number of scenes (20 s each by default: 37 NAVSIM scenes)."
    ),
    seed: int = typer.Option(0, "--seed", help="Dataset seed: the same seed and options give byte-identical tables."),
    duration: float = typer.Option(
        20.0, "--duration", min=0.5, help="Scene length in seconds (keyframes every 0.5 s)."
    ),
    event_share: float = typer.Option(
        0.5, "--event-share", min=0.0, max=1.0, help="Share of scenes with a long-tail event."
    ),
    image_size: str = typer.Option(
        "256x256", "--image-size", help="Front camera image size, WIDTHxHEIGHT pixels (or one number)."
    ),
    val_fraction: float = typer.Option(
        0.2,
        "--val-fraction",
        min=0.0,
        max=1.0,
        help="Share of scenes in the val split (spread evenly), the rest train.",
    ),
    workers: int = typer.Option(
        1, "--workers", min=1, help="Worker processes (generation, and scoring with --curate)."
    ),
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    no_sensors: bool = typer.Option(False, "--no-sensors", help="Skip the camera images and LiDAR sweeps."),
    curate: str | None = typer.Option(
        None,
        "--curate",
        help="navsim: then curate the NAVSIM scenes as NAVSIM curates navtrain/navtest: keep those where constant "
        "velocity scores PDMS < 0.8 and the logged expert >= 0.8 (v1.1, this toolkit's scorer) as splits navtrain "
        "(from train) and navtest (from val), the others become <split>-context; the rule and its counts go into the "
        "manifest's curation.",
    ),
) -> None:
    """Generate a synthetic driving world straight into the schema: roads, junctions, traffic,
    an expert ego, long-tail events, a front camera and a roof LiDAR; optionally curated like NAVSIM."""
    from cmmi_bench.core.conversion import convert
    from cmmi_bench.synth.adapter import SyntheticAdapter
    from cmmi_bench.synth.world import SynthConfig

    if curate not in (None, "navsim"):
        raise typer.BadParameter(f"expected navsim, got {curate!r}", param_hint="--curate")
    width, height = _image_size(image_size)
    config = SynthConfig(
        duration_s=duration,
        event_share=event_share,
        image_width=width,
        image_height=height,
        val_fraction=val_fraction,
        sensors=not no_sensors,
    )
    chosen = executor_option(executor, address, workers)
    _converted(out, convert(SyntheticAdapter(scenes, seed, config), out, executor=chosen))
    if curate is not None:
        from cmmi_bench.synth.curation import curate_navsim, curation_summary

        stdout.print(
            f"[green]ok[/]: {out}: {curation_summary(curate_navsim(out, executor=chosen, progress=True))}",
            highlight=False,
        )
