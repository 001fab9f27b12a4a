"""``cmmi-bench convert mcap SRC OUT`` and ``cmmi-bench export-mcap DATASET OUT.mcap``."""

from pathlib import Path

import typer
from rich.table import Table

from cmmi_bench.cli.executor_options import AddressOption, ExecutorOption, WorkersOption, executor_option
from cmmi_bench.core.console import stderr, stdout
from cmmi_bench.core.executors import ExecutorKind


def convert_mcap(
    src: Path = typer.Argument(
        ..., help="An .mcap file, or a folder of recordings (a rosbag2 folder with metadata.yaml is one recording)."
    ),
    out: Path = typer.Argument(..., help="Dataset folder to write (an interrupted run with the same options resumes)."),
    topic: list[str] = typer.Option(
        [],
        "--topic",
        help="ROLE=TOPIC: lidar, odom, tf (repeatable), boxes, cam_<name>, calib_<name>; unmapped roles are found by "
        "schema name.",
    ),
    rate: float = typer.Option(2.0, "--rate", min=0.001, help="Keyframe rate, Hz."),
    map_frame: str = typer.Option(
        "map", "--map-frame", help="TF frame of the global pose (the ego frame's TF root when absent)."
    ),
    ego_frame: str = typer.Option(
        "base_link", "--ego-frame", help="TF frame of the ego rear axle (x forward, y left, z up)."
    ),
    split: str = typer.Option("train", "--split", help="Split of the samples (exported files keep their own)."),
    workers: WorkersOption = 1,
    executor: ExecutorOption = ExecutorKind.local,
    address: AddressOption = None,
    strict: bool = typer.Option(False, "--strict", help="Stop at the first bad recording instead of skipping it."),
) -> None:
    """Convert MCAP recordings (ROS 2 CDR, Foxglove protobuf/JSON) into the sample schema: point
    clouds, images, calibrations, TF/odometry poses and SceneUpdate boxes; other topics are listed and skipped."""
    from cmmi_bench.adapters.mcap import McapAdapter, ReadOptions, list_topics, parse_topic_mapping
    from cmmi_bench.core.conversion import convert, require_samples
    from cmmi_bench.core.errors import InputError

    try:
        mapping = parse_topic_mapping(topic)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--topic") from None
    runner = executor_option(executor, address, workers)  # before the listing: a bad --address fails at once
    adapter = McapAdapter(src, ReadOptions(mapping, rate, map_frame, ego_frame, split))
    for rid, files in adapter.recordings().items():
        table = Table(title=f"{rid} ({len(files)} file{'s' if len(files) > 1 else ''})", title_justify="left")
        for col in ("topic", "schema", "encoding", "messages", "used as"):
            table.add_column(col)
        try:
            listing = list_topics(files, mapping)
        except InputError as exc:
            stderr.print(f"[yellow]{rid}[/]: {exc}", highlight=False)
            continue
        for t in listing:
            used = f"{t.role.value} {t.channel}".strip() if t.role is not None else f"[dim]skipped: {t.reason}[/]"
            table.add_row(
                t.topic,
                t.schema_name,
                t.message_encoding,
                "?" if t.message_count is None else str(t.message_count),
                used,
            )
        stderr.print(table)
    manifest = require_samples(out, convert(adapter, out, strict=strict, executor=runner))
    c = manifest.counts
    stdout.print(
        f"[green]ok[/]: {out}: {c['scenes']} scenes, {c['samples']} samples, {c['boxes']} boxes, {c['sensors']} "
        f"sensor files, {c['skipped']} skipped"
    )


def export_mcap(
    dataset: Path = typer.Argument(..., help="A converted dataset folder."),
    out: Path = typer.Argument(..., help="The .mcap file to write."),
    pred: Path | None = typer.Option(
        None, "--pred", help="A run folder or its predictions.parquet: adds /pred/boxes and /plan."
    ),
    scene: list[str] = typer.Option([], "--scene", help="Scene token to export (repeatable; default all)."),
) -> None:
    """Write a dataset (and a run's predictions) as an MCAP file with Foxglove schemas: /tf, /lidar,
    /cam/<name>, /gt/boxes, /pred/boxes, /plan, /map; `convert mcap` reads it back."""
    from cmmi_bench.render.mcap_export import export_mcap as write

    summary = write(dataset, out, predictions=pred, scenes=scene or None)
    if summary.skipped_sensors:
        stderr.print(
            f"[yellow]{len(summary.skipped_sensors)} sensor files have no Foxglove form here and were left out[/], "
            f"e.g. {summary.skipped_sensors[0]}"
        )
    stdout.print(
        f"[green]ok[/]: {out}: {summary.scenes} scenes, {summary.samples} samples, {summary.predictions} predictions, "
        f"{summary.messages} messages"
    )
