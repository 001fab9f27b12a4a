"""``cmmi-bench convert SOURCE ...``: one subcommand per source dataset adapter."""

from __future__ import annotations

from pathlib import Path

import typer

from cmmi_bench.cli.common import register_pending, stdout

app = typer.Typer(
    name="convert",
    help="Convert a source dataset into the cmmi-bench sample schema (a folder of Parquet tables).",
    no_args_is_help=True,
)

_PENDING = {
    "nuscenes": ("nuScenes / Lyft Level 5 devkit tables (v1.0-mini, -trainval, -test)", 4),
    "nuscenes-infos": ("mmdetection3d nuScenes info pickles (v1.1 and legacy layouts)", 4),
    "av2": ("Argoverse 2 sensor dataset logs", 4),
    "navsim": ("NAVSIM / OpenScene log pickles with nuPlan map GeoPackages", 4),
    "bench2drive": ("Bench2Drive clips and CARLA leaderboard result files", 4),
    "mcap": ("MCAP recordings (ROS 2 CDR, Foxglove schemas)", 4),
}
for _name, (_summary, _issue) in _PENDING.items():
    register_pending(app, _name, _summary, _issue)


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


@app.command("synthetic")
def synthetic(
    out: Path = typer.Argument(..., help="Dataset folder to write (created; an interrupted run with the same options resumes)."),
    scenes: int = typer.Option(10, "--scenes", min=1, help="Number of scenes."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed: the same seed and options give byte-identical tables."),
    duration: float = typer.Option(20.0, "--duration", min=0.5, help="Scene length in seconds (keyframes every 0.5 s)."),
    event_share: float = typer.Option(0.3, "--event-share", min=0.0, max=1.0, help="Share of scenes with a long-tail event."),
    image_size: str = typer.Option("256x256", "--image-size", help="Front camera image size, WIDTHxHEIGHT pixels (or one number)."),
    workers: int = typer.Option(1, "--workers", min=1, help="Worker processes."),
    no_sensors: bool = typer.Option(False, "--no-sensors", help="Skip the camera images and LiDAR sweeps."),
) -> None:
    """Generate a synthetic driving world straight into the schema: roads, junctions, traffic,
    an expert ego, long-tail events, a front camera and a roof LiDAR (issue #3)."""
    from cmmi_bench.adapters.synthetic import generate_dataset
    from cmmi_bench.synth.world import SynthConfig

    width, height = _image_size(image_size)
    config = SynthConfig(duration_s=duration, event_share=event_share, image_width=width, image_height=height, sensors=not no_sensors)
    manifest = generate_dataset(out, scenes, seed, config, workers)
    counts = manifest.counts
    stdout.print(f"[green]ok[/]: {out}: {counts['scenes']} scenes, {counts['samples']} samples, {counts['boxes']} boxes, {counts['sensors']} sensor files")
