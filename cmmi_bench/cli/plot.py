"""``cmmi-bench plot``: the paper's figures as PNG files, measured runs beside the published points."""

from pathlib import Path
from typing import Annotated

import typer

from cmmi_bench.core.console import stderr, stdout

app = typer.Typer(name="plot", help="Plot the paper's figures from measured runs (PNG).", no_args_is_help=True)


@app.command("speed-tradeoff")
def speed_tradeoff(
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG file to write.", dir_okay=False)],
    results: Annotated[
        list[Path] | None,
        typer.Option(
            "--results",
            help="A NAVSIM v1.1 metrics.json, a folder holding one, a run folder or a folder of runs "
            "(repeatable); each run needs run.json (steps, timings.samples_per_s).",
        ),
    ] = None,
    width: Annotated[int, typer.Option("--width", min=480, help="Image width, pixels.")] = 1100,
    height: Annotated[int, typer.Option("--height", min=360, help="Image height, pixels.")] = 640,
) -> None:
    """PDMS against samples/s for denoising steps K (Fig. "FIG_abl_speed"): the paper's CMMI and
    WAM-Flow points and, with --results, measured runs (one series per model, variant and machine)."""
    # here, not at module level: the chart's points name the models' rows (the model registry)
    from cmmi_bench.core import atomic
    from cmmi_bench.paper.speed_figure import load_published_points, measured_points, speed_tradeoff_chart
    from cmmi_bench.render.figures import draw_chart
    from cmmi_bench.sensors.image import encode_png

    measured, notes = measured_points(results or [])
    for note in notes:
        stderr.print(f"[yellow]note:[/] {note}", highlight=False)
    img, _ = draw_chart(speed_tradeoff_chart(load_published_points(), measured), width=width, height=height)
    atomic.write_bytes(out, encode_png(img))
    for p in sorted(measured, key=lambda p: (p.model, p.variant, p.machine, p.steps)):
        stdout.print(
            f"  {p.model}/{p.variant} K={p.steps} ({p.machine}): {p.samples_per_s:.2f} samples/s, PDMS {p.pdms:.2f}",
            highlight=False,
        )
    stdout.print(
        f"[green]wrote[/] {out} ({img.shape[1]}x{img.shape[0]}, {len(measured)} measured point(s))", highlight=False
    )
