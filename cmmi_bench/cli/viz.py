"""``cmmi-bench viz``: render one sample's BEV frame and camera image to a PNG file."""

from __future__ import annotations

from itertools import islice
from pathlib import Path

import polars as pl
import typer

from cmmi_bench import atomic
from cmmi_bench.cli.common import stderr, stdout
from cmmi_bench.cli.dataset import DatasetArg
from cmmi_bench.errors import InputError
from cmmi_bench.predictions import frame_to_predictions, read_predictions
from cmmi_bench.schema import Sample
from cmmi_bench.store import Dataset
from cmmi_bench.synth.camera import encode_png
from cmmi_bench.viz import render_frame


def viz(
    dataset: Path = DatasetArg,
    out: Path = typer.Option(..., "--out", "-o", help="PNG file to write.", dir_okay=False),
    token: str | None = typer.Option(None, "--token", "-t", help="The sample to draw, by token."),
    index: int | None = typer.Option(None, "--index", "-i", help="The sample to draw, by position in stored order (default 0)."),
    pred: Path | None = typer.Option(None, "--pred", help="A run's predictions.parquet (or the run folder) to overlay."),
    extent_m: float = typer.Option(32.0, "--extent", help="Half the side of the BEV view, metres.", min=1.0),
    px_per_m: float = typer.Option(8.0, "--px-per-m", help="BEV resolution, pixels per metre.", min=0.5),
) -> None:
    """Render a BEV frame (map, boxes, ego past/future) and the camera image to PNG.

    The BEV is centred on the ego with its heading up; the front camera image sits to its
    right with the expert's future (and the prediction, with --pred) drawn on the road;
    a caption gives the token, command, speed and navigation prompt.
    """
    if token is not None and index is not None:
        raise typer.BadParameter("give --token or --index, not both")
    ds = Dataset(dataset)
    sample = _pick(ds, token, 0 if index is None else index)
    prediction = None
    if pred is not None:
        rows = frame_to_predictions(read_predictions(pred).filter(pl.col("token") == sample.token))
        prediction = rows[0] if rows else None
        if prediction is None:
            stderr.print(f"[yellow]warning:[/] {pred} has no prediction for {sample.token}; drawing without one")
    img = render_frame(ds, sample, predictions=prediction, extent_m=extent_m, px_per_m=px_per_m)
    with atomic.atomic_path(out) as tmp:
        tmp.write_bytes(encode_png(img))
    stdout.print(f"[green]wrote[/] {out} ({img.shape[1]}x{img.shape[0]}, sample {sample.token})")


def _pick(ds: Dataset, token: str | None, index: int) -> Sample:
    if token is not None:
        try:
            return ds.sample(token)
        except KeyError:
            raise InputError(ds.root, "token", "the token of a sample in the dataset", got=repr(token)) from None
    if not 0 <= index < len(ds):
        raise InputError(ds.root, "index", f"0 <= index < {len(ds)} (the number of samples)", got=str(index))
    return next(islice(ds.iter_samples(), index, None))
