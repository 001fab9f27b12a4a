"""``cmmi-bench viz``: render one sample's BEV frame and camera image to a PNG file.

``viz DATASET`` draws a sample of a converted dataset; ``viz RUN`` (a folder holding
``run.json``) draws a sample with that run's prediction on the dataset its ``run.json`` names
(or ``--data``): every candidate, the refined (chosen) trajectory beside the GT future, the
predicted boxes, and POTR's risk cost map as a heat layer, computed from the run's stored BEV
segmentation and boxes by :func:`cmmi_bench.models.risk_map.risk_cost_map`.
"""

from itertools import islice
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from cmmi_bench.core.console import stderr, stdout
from cmmi_bench.core.errors import InputError

if TYPE_CHECKING:
    from cmmi_bench.core.predictions import Prediction
    from cmmi_bench.core.schema import Sample
    from cmmi_bench.core.store import Dataset
    from cmmi_bench.render.viz import HeatLayer

# The readers and the renderer (polars, shapely, OpenCV) are imported where they run, not at
# module level: every command of the CLI imports this module at start-up.


def viz(
    target: Annotated[
        Path,
        typer.Argument(
            help="A converted dataset folder, or a run folder (holds run.json).", exists=True, file_okay=False
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="PNG file to write.", dir_okay=False)],
    token: Annotated[str | None, typer.Option("--token", "-t", help="The sample to draw, by token.")] = None,
    index: Annotated[
        int | None,
        typer.Option(
            "--index",
            "-i",
            help="The sample to draw, by position in the dataset's stored order "
            "(default: the run's first prediction, or sample 0).",
        ),
    ] = None,
    pred: Annotated[
        Path | None,
        typer.Option("--pred", help="With a DATASET: a run's predictions.parquet (or the run folder) to overlay."),
    ] = None,
    data: Annotated[
        Path | None,
        typer.Option("--data", help="With a RUN: its dataset, where run.json's path does not hold it here."),
    ] = None,
    risk: Annotated[
        bool, typer.Option("--risk/--no-risk", help="Draw POTR's risk cost map (runs with BEV segmentation).")
    ] = True,
    extent_m: Annotated[float, typer.Option("--extent", help="Half the side of the BEV view, metres.", min=1.0)] = 32.0,
    px_per_m: Annotated[float, typer.Option("--px-per-m", help="BEV resolution, pixels per metre.", min=0.5)] = 8.0,
) -> None:
    # the docstring's first line is the command's line in the group's --help, where typer keeps line breaks
    """Render a BEV frame (map, boxes, ego past/future; a run's candidates, plan, boxes, risk map) and the camera image to PNG.

    The BEV is centred on the ego with its heading up; the front camera image sits to its
    right with the expert's future (and the prediction) drawn on the road; a caption gives
    the token, command, speed and navigation prompt, and a key of the trajectory colours.
    """  # noqa: E501
    import polars as pl

    from cmmi_bench.core import atomic
    from cmmi_bench.core.predictions import RUN_FILE, frame_to_predictions, read_predictions, read_run
    from cmmi_bench.core.store import Dataset
    from cmmi_bench.render.viz import render_frame
    from cmmi_bench.sensors.image import encode_png

    if token is not None and index is not None:
        raise typer.BadParameter("give --token or --index, not both")
    run_dir = target if (target / RUN_FILE).is_file() else None
    if run_dir is not None and pred is not None:
        raise typer.BadParameter("--pred is for a DATASET argument; a RUN argument is its own prediction")
    if run_dir is None and data is not None:
        raise typer.BadParameter("--data is for a RUN argument")
    info = read_run(run_dir) if run_dir is not None else None
    ds = Dataset(target if run_dir is None or info is None else _run_dataset(run_dir, info, data))
    predicted = run_dir or pred
    frame = None if predicted is None else read_predictions(predicted)
    if token is None and index is None and frame is not None and len(frame):
        token = frame["token"][0]
    sample = _pick(ds, token, 0 if index is None else index)
    prediction = None
    if frame is not None:
        rows = frame_to_predictions(frame.filter(pl.col("token") == sample.token))
        prediction = rows[0] if rows else None
        if prediction is None:
            stderr.print(
                f"[yellow]warning:[/] {run_dir or pred} has no prediction for {sample.token}; drawing without one"
            )
    heat, notes = None, []
    if info is not None:
        notes.append(f"run {run_dir}: model {info.get('model')}/{info.get('variant')}, K={info.get('steps')} steps")
    if risk and prediction is not None and predicted is not None:
        source = predicted.parent if run_dir is None and predicted.is_file() else predicted
        heat, note = _risk_layer(source, prediction)
        notes.append(note)
    img = render_frame(ds, sample, predictions=prediction, extent_m=extent_m, px_per_m=px_per_m, heat=heat, notes=notes)
    atomic.write_bytes(out, encode_png(img))
    stdout.print(f"[green]wrote[/] {out} ({img.shape[1]}x{img.shape[0]}, sample {sample.token})")


def _run_dataset(run_dir: Path, info: dict[str, Any], data: Path | None) -> Path:
    from cmmi_bench.core.predictions import RUN_FILE

    if data is not None:
        return data
    named = info.get("dataset")
    if not isinstance(named, str) or not (Path(named) / "manifest.json").is_file():
        raise InputError(
            run_dir / RUN_FILE, "dataset", "the path of the run's dataset (or pass --data DATASET)", got=repr(named)
        )
    return Path(named)


def _risk_layer(run_dir: Path, prediction: "Prediction") -> "tuple[HeatLayer | None, str]":
    """POTR's risk cost map of ``prediction`` from the run's stored BEV segmentation and boxes, and a caption line."""
    import numpy as np

    from cmmi_bench.core.predictions import RUN_FILE, read_run
    from cmmi_bench.render.viz import HeatLayer

    info = read_run(run_dir)
    grid_info, config_json = info.get("bev_seg"), (info.get("options") or {}).get("config")
    if prediction.bev_seg_path is None or not isinstance(grid_info, dict) or not isinstance(config_json, dict):
        return None, "risk map: none (the run stores no BEV segmentation)"
    from cmmi_bench.models.config import ModelConfig
    from cmmi_bench.models.refine import BevGridSpec
    from cmmi_bench.models.risk_map import risk_config, risk_cost_map

    path = run_dir / prediction.bev_seg_path
    try:
        seg = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise InputError(path, None, f"the BEV segmentation array of sample {prediction.token}") from None
    except ValueError as exc:
        raise InputError(path, None, "a .npy array", record=prediction.token, got=str(exc)) from None
    try:
        grid = BevGridSpec(
            grid_info["x_min"], grid_info["x_max"], grid_info["y_min"], grid_info["y_max"], grid_info["resolution"]
        )
        config = risk_config(ModelConfig.from_json(config_json))
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            run_dir / RUN_FILE,
            "bev_seg / options.config",
            "the BEV grid and model config `cmmi-bench run` writes",
            got=str(exc),
        ) from None
    if seg.shape != (len(config.seg_classes), *grid.shape):
        raise InputError(
            path,
            None,
            f"a {(len(config.seg_classes), *grid.shape)} array (classes x grid of run.json)",
            record=prediction.token,
            got=str(seg.shape),
        )
    risk = risk_cost_map(seg, prediction.boxes, grid, config)
    label = " + ".join(t.upper() for t in risk.terms)
    layer = HeatLayer(risk.values, grid.x_min, grid.y_min, grid.resolution, grid.pixel_centre, label="risk")
    return (
        layer,
        f"heat: POTR risk cost map ({label}) from the run's BEV segmentation and boxes, max "
        f"{float(risk.values.max()):.3g}",
    )


def _pick(ds: "Dataset", token: str | None, index: int) -> "Sample":
    if token is not None:
        try:
            return ds.sample(token)
        except KeyError:
            raise InputError(ds.root, "token", "the token of a sample in the dataset", got=repr(token)) from None
    if not 0 <= index < len(ds):
        raise InputError(ds.root, "index", f"0 <= index < {len(ds)} (the number of samples)", got=str(index))
    return next(islice(ds.iter_samples(), index, None))
