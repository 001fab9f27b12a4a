"""The training loader: samples/s and peak memory at 4,000 and 20,000 samples, against what a
training step consumes.

Two synthetic datasets (``cmmi-bench convert synthetic``, 40 keyframes a scene, a 256 x 256
front camera and a roof LiDAR) are read through :func:`cmmi_bench.models.data.make_loader`
with 2 worker processes, in shuffled batches of each preset's size, at the ``tiny`` and the
``paper`` input sizes (64 px / 4,096 points / 64 x 64 rasters, and 384 px / 60,000 points /
180 x 180 rasters). Each pass runs in its own process, which builds the dataset's index,
checks its sensors (as ``train`` does before its first step) and reads the batches; the
peak is the summed resident memory of that process and its workers, sampled every 0.1 s.
Samples/s count the batches after the first (the workers' start-up is reported apart).

The consumption rate is ``batch_size / step time`` of the ``tiny`` cmmi optimiser step
(forward, backward, AdamW) on batches already in memory, per stage, measured in this
process with torch's default threads; the target compares the loader with the faster stage.
Both are measured alone on the machine: in training the workers and the step share its cores.
``--quick`` uses 200 and 1,000 samples and fewer batches. No anchor: the targets are ratios.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from cmmi_bench.bench.harness import Case, CaseResult, Timing, cmmi_bench_command, measure_command

KEYFRAMES_PER_SCENE, DURATION_S = 40, 20.0
FULL_SCENES, QUICK_SCENES = (100, 500), (5, 25)  # 4,000 and 20,000 samples; 200 and 1,000
WORKERS = 2
#: batches each loader pass reads (full, quick), per preset
BATCHES = {"tiny": (60, 12), "paper": (30, 6)}
TRAIN_STEPS = (5, 2)  # timed optimiser steps per stage (full, quick), after one untimed
#: peak memory may grow by less than this from the small dataset to the large one
RSS_GROWTH_LIMIT = 1.3
#: the loader at tiny sizes must deliver at least this multiple of what a training step consumes
SPEED_MARGIN = 2.0


def _convert(root: Path, scenes: int) -> Path:
    measure_command(
        [
            *cmmi_bench_command(),
            "convert",
            "synthetic",
            str(root),
            "--scenes",
            str(scenes),
            "--duration",
            str(DURATION_S),
            "--seed",
            "0",
            "--workers",
            "2",
        ],
        f"convert synthetic --scenes {scenes}",
    )
    return root


def _loader_pass(data: Path, preset: str, batches: int) -> dict[str, Any]:
    """Run :func:`_child` in a fresh process: its result and the peak summed RSS of its tree, MB."""
    run = measure_command(
        [sys.executable, "-m", "cmmi_bench.bench.cases.train_loader", str(data), preset, str(batches)],
        f"loader pass on {data} ({preset})",
    )
    return {**json.loads(run.stdout.strip().splitlines()[-1]), "peak_mb": round(run.peak_mb, 1)}


def _child(data: str, preset_name: str, batches: int) -> dict[str, Any]:
    """One loader pass: index, sensor check, then ``batches`` shuffled batches through 2 workers."""
    import torch

    from cmmi_bench.models.config import preset
    from cmmi_bench.models.data import BatchPlan, DrivingDataset, make_loader

    config = preset(preset_name)
    start = time.perf_counter()
    dataset = DrivingDataset(data, config)
    dataset.missing_sensors()
    indexed = time.perf_counter()
    order = torch.randperm(len(dataset), generator=torch.Generator().manual_seed(0)).tolist()
    plan = BatchPlan()
    plan.set([order[i : i + config.batch_size] for i in range(0, batches * config.batch_size, config.batch_size)])
    loader = iter(make_loader(dataset, plan, workers=WORKERS, seed=0))
    next(loader)
    first = time.perf_counter()
    samples = sum(len(batch["token"]) for batch in loader)
    seconds = time.perf_counter() - first
    return {
        "samples": len(dataset),
        "index_s": round(indexed - start, 2),
        "first_batch_s": round(first - indexed, 2),
        "seconds": round(seconds, 2),
        "samples_per_s": round(samples / seconds, 1),
    }


def _consumption(data: Path, steps: int) -> dict[str, float]:
    """Samples/s a tiny cmmi optimiser step consumes, per stage, on in-memory batches."""
    import torch

    from cmmi_bench.models.choices import Precision
    from cmmi_bench.models.cmmi import CMMIModel
    from cmmi_bench.models.data import DrivingDataset, collate
    from cmmi_bench.models.registry import resolve
    from cmmi_bench.models.training import derived_seed, optimiser_step

    config = resolve("cmmi").config("tiny")
    torch.manual_seed(0)
    model = CMMIModel(config).train()
    dataset = DrivingDataset(data, config)
    batch = collate([dataset[i] for i in range(config.batch_size)])
    rates = {}
    for stage in ("perception", "planning"):
        params = model.trainable(stage)
        optimizer = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
        scaler = torch.amp.GradScaler("cpu", enabled=False)

        def loss(b: dict[str, Any], stage: str = stage) -> Any:
            terms = model.losses(b, stage, generator=torch.Generator().manual_seed(derived_seed(0, stage)))
            return model.total_loss(terms), terms

        optimiser_step([batch], loss, params, optimizer, scaler, Precision.fp32, torch.device("cpu"))
        start = time.perf_counter()
        for _ in range(steps):
            optimiser_step([batch], loss, params, optimizer, scaler, Precision.fp32, torch.device("cpu"))
        rates[stage] = round(steps * config.batch_size / (time.perf_counter() - start), 1)
    return rates


def run(quick: bool) -> CaseResult:
    import torch

    sizes = QUICK_SCENES if quick else FULL_SCENES
    load_before = os.getloadavg()
    root = Path(tempfile.mkdtemp(prefix="bench-train-loader-"))
    details: dict[str, Any] = {"workers": WORKERS, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    try:
        datasets = [_convert(root / f"s{scenes}", scenes) for scenes in sizes]
        for preset in ("tiny", "paper"):
            for scenes, data in zip(sizes, datasets):
                details[f"{preset}_{KEYFRAMES_PER_SCENE * scenes}"] = _loader_pass(
                    data, preset, BATCHES[preset][1 if quick else 0]
                )
        consumption = _consumption(datasets[0], TRAIN_STEPS[1 if quick else 0])
    finally:
        shutil.rmtree(root, ignore_errors=True)
    details["train_step_samples_per_s_tiny"] = consumption
    small, large = (KEYFRAMES_PER_SCENE * s for s in sizes)
    growth = {
        p: round(details[f"{p}_{large}"]["peak_mb"] / details[f"{p}_{small}"]["peak_mb"], 3) for p in ("tiny", "paper")
    }
    margin = round(details[f"tiny_{large}"]["samples_per_s"] / max(consumption.values()), 2)
    details.update(
        {
            "rss_growth": growth,
            "loader_over_train_step_tiny": margin,
            "load_average_before_after": [round(load_before[0], 2), round(os.getloadavg()[0], 2)],
        }
    )
    return CaseResult(
        name="train-loader",
        description=f"training loader ({WORKERS} workers) at the tiny and paper input sizes: samples/s and peak RSS, "
        "and a tiny training step's rate",
        size=f"{small:,} and {large:,} synthetic samples ({DURATION_S:g} s scenes, camera and LiDAR)",
        ours=Timing((details[f"tiny_{large}"]["seconds"],)),  # one pass per size: the case measures memory and rates
        target=f"peak RSS growth < {RSS_GROWTH_LIMIT}x from {small:,} to {large:,} samples; tiny loader >= "
        f"{SPEED_MARGIN:g}x a training step's samples/s",
        met=all(g < RSS_GROWTH_LIMIT for g in growth.values()) and margin >= SPEED_MARGIN,
        details=details,
    )


CASE = Case(
    "train-loader",
    "streaming training loader: samples/s and peak RSS by dataset size, vs a training step",
    f"RSS growth < {RSS_GROWTH_LIMIT}x 4k -> 20k samples; loader >= {SPEED_MARGIN:g}x train step (tiny)",
    run,
)


if __name__ == "__main__":
    print(json.dumps(_child(sys.argv[1], sys.argv[2], int(sys.argv[3]))))
