"""Inference: run a (trained) model over a dataset and write ``RUN/`` in the run format.

``RUN/predictions.parquet`` (through :class:`cmmi_bench.core.predictions.PredictionWriter`, batch
by batch, in memory bounded whatever the number of samples): per sample the
trajectory (8, 3), all K candidates (K, 8, 3) with their scores (POTR's exp(-Gamma), or 1 for
the last denoising state when POTR is off), the detected boxes, and the path of a float16
(C, H, W) ``.npy`` of BEV segmentation probabilities under ``RUN/bev_seg/``; ``run.json``
records the model, variant, preset, checkpoint, seed, steps, device, every option, the grid
and classes of the BEV arrays, and timings (samples/s).

The sampler's noise comes from a generator seeded by ``seed``: two runs with the same
checkpoint, data and seed write identical predictions (on CPU).
"""

from __future__ import annotations

import io
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cmmi_bench.core import atomic
from cmmi_bench.core.console import stderr
from cmmi_bench.core.predictions import Prediction, PredictionWriter, RunInfo
from cmmi_bench.core.scenes import navtest_tokens
from cmmi_bench.models.cmmi import CMMIModel
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.data import BatchPlan, DrivingDataset, make_loader, to_device
from cmmi_bench.models.heads import to_predicted_boxes
from cmmi_bench.models.registry import ModelSpec
from cmmi_bench.models.training import derived_seed, set_determinism

BEV_SEG_DIR = "bev_seg"


def bev_seg_info(config: ModelConfig) -> dict[str, Any]:
    """``run.json``'s description of the BEV arrays: classes, extent, resolution, layout."""
    r = config.bev_range
    return {
        "classes": list(config.seg_classes),
        "x_min": -r,
        "x_max": r,
        "y_min": -r,
        "y_max": r,
        "resolution": config.bev_resolution,
        "shape": [len(config.seg_classes), config.seg_cells, config.seg_cells],
        "layout": "(C, H, W): row i along +x (forward), column j along +y (left), cell i covers [x_min + i res, x_min "
        "+ (i + 1) res); ego rear-axle frame",
        "dtype": "float16",
    }


def run_model(
    spec: ModelSpec,
    config: ModelConfig,
    model: CMMIModel,
    data: str | Path,
    out: str | Path,
    *,
    checkpoint: str | Path | None = None,
    seed: int = 0,
    device: str = "cpu",
    split: str | None = None,
    batch_size: int = 8,
    limit: int | None = None,
    navtest: bool = False,
    options: dict[str, Any] | None = None,
    progress: bool = True,
    allow_missing_sensors: bool = False,
    workers: int = 0,
    cache_dir: str | Path | None = None,
) -> Path:
    """Predict every sample of ``data`` (of ``split``, or all; only NAVSIM scenes with ``navtest``;
    the first ``limit``) and write the run folder ``out``. A sample without a sensor the model
    reads is bad input unless ``allow_missing_sensors`` (zeros, counted in ``run.json``'s
    ``options.missing_sensors``). ``workers`` loader processes build the batches (in order);
    ``cache_dir``: the on-disk item cache (:class:`~cmmi_bench.models.data.ItemCache`)."""
    dev = torch.device(device)
    set_determinism(seed, dev)
    out = Path(out)
    model = model.to(dev).eval()
    dataset = DrivingDataset(
        data, config, split=split, cache_dir=cache_dir, allow_missing_sensors=allow_missing_sensors
    )
    if navtest:  # only NAVSIM scenes: 1.5 s of logged history and 4 s of logged future (what v2 scores)
        scenes = set(navtest_tokens(dataset.dataset))
        dataset.tokens = [t for t in dataset.tokens if t in scenes]
    dataset.tokens = dataset.tokens[:limit]
    missing_sensors = dataset.missing_sensors()  # before the first batch: a missing sensor fails here
    plan = BatchPlan()
    plan.set([list(range(i, min(i + batch_size, len(dataset)))) for i in range(0, len(dataset), batch_size)])
    loader = make_loader(
        dataset, plan, workers=workers, seed=derived_seed(seed, "loader"), pin_memory=dev.type == "cuda"
    )
    generator = torch.Generator(device=dev).manual_seed(derived_seed(seed, "run"))
    writer = PredictionWriter(out)
    started = time.perf_counter()
    has_seg = False
    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=stderr, disable=not progress) as bar:
        task = bar.add_task(f"run {spec.model}/{spec.variant}", total=len(dataset))
        for batch in loader:
            predictions: list[Prediction] = []
            result = model.predict(to_device(batch, dev), generator=generator)
            traj = result.trajectory.double().cpu().numpy()
            cands = result.candidates.double().cpu().numpy()
            scores = result.scores.double().cpu().numpy()
            seg = None if result.seg_probs is None else result.seg_probs.to(torch.float16).cpu().numpy()
            for i, token in enumerate(batch["token"]):
                seg_path = None
                if seg is not None:
                    has_seg = True
                    seg_path = f"{BEV_SEG_DIR}/{token}.npy"
                    buffer = io.BytesIO()
                    np.save(buffer, seg[i])
                    atomic.write_bytes(out / seg_path, buffer.getvalue())
                boxes = () if result.boxes is None else to_predicted_boxes(result.boxes, i, config)
                predictions.append(Prediction(token, traj[i], cands[i], scores[i], boxes, seg_path))
            writer.add(predictions)
            bar.update(task, advance=len(batch["token"]))
    seconds = time.perf_counter() - started
    info = RunInfo(
        model=spec.model,
        variant=spec.variant,
        preset=config.name,
        checkpoint=None if checkpoint is None else str(checkpoint),
        seed=seed,
        steps=config.steps,
        device=device,
        dataset=str(data),
        options={
            **(options or {}),
            "config": config.to_json(),
            "split": split,
            "batch_size": batch_size,
            "limit": limit,
            "navtest": navtest,
            "workers": workers,
            "cache_dir": None if cache_dir is None else str(cache_dir),
            "missing_sensors": {"allowed": allow_missing_sensors, "samples": len(dataset), **missing_sensors},
        },
        timings={
            "seconds": seconds,
            "samples": writer.rows,
            "samples_per_s": writer.rows / seconds if seconds > 0 else 0.0,
            "torch_threads": torch.get_num_threads(),
        },
        bev_seg=bev_seg_info(config) if has_seg else None,
    )
    return writer.finish(info)
