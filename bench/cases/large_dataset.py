"""Bounded memory on a large input: convert a 20,000-sample synthetic dataset, run a model on
every sample and evaluate it (nuScenes open-loop and NAVSIM), each step in its own process, and
report each step's peak resident memory.

Conversion streams one scene at a time (per-scene part files), ``run`` (the constant-velocity
baseline: no checkpoint, and the dataset has no sensors) streams its predictions to part files,
the nuScenes open-loop evaluator reads the dataset in chunks and the NAVSIM scorer holds one
chunk of scenes per worker, so none should hold the dataset: the target is a stated ceiling on
each step's peak RSS, and the quick run (1,000 samples) shows how little it moves with 20 times
the data. No anchor: this case measures memory, not agreement.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from cmmi_bench.bench.harness import Case, CaseResult, Timing, cmmi_bench_command, time_command

#: peak resident memory allowed for each step (the main process and its workers together), MB
RSS_CEILING_MB = 1024.0
NAVSIM_RSS_CEILING_MB = 2048.0
FULL_SCENES, QUICK_SCENES, DURATION_S = 500, 25, 20.0  # 40 keyframes a scene: 20,000 and 1,000 samples


def run(quick: bool) -> CaseResult:
    scenes = QUICK_SCENES if quick else FULL_SCENES
    root = Path(tempfile.mkdtemp(prefix="bench-large-"))
    cli = cmmi_bench_command()
    data = str(root / "ds")
    # one run per step: the case measures memory at size, and a 20,000-sample conversion takes minutes
    steps = {
        "convert": [
            *cli,
            "convert",
            "synthetic",
            data,
            "--scenes",
            str(scenes),
            "--duration",
            str(DURATION_S),
            "--no-sensors",
            "--workers",
            "2",
        ],
        "run": [*cli, "run", "--model", "constant-velocity", "--data", data, "--out", str(root / "run")],
        "eval_nuscenes_plan": [
            *cli,
            "eval",
            "nuscenes-plan",
            "--convention",
            "uniad",
            "--data",
            data,
            "--out",
            str(root / "plan"),
        ],
        "eval_navsim_v2": [
            *cli,
            "eval",
            "navsim",
            "--data",
            data,
            "--pred",
            "expert",
            "--version",
            "v2",
            "--workers",
            "2",
            "--out",
            str(root / "navsim"),
        ],
    }
    try:
        timings = {step: time_command(cmd, f"large-dataset {step}", repeat=1, warmup=0) for step, cmd in steps.items()}
        from cmmi_bench.core.metric_report import read_report
        from cmmi_bench.core.store import Dataset

        samples = len(Dataset(data))
        scored = read_report(root / "plan").inputs["samples"]
        navsim_scenes = read_report(root / "navsim").summary["scenes"]
    finally:
        shutil.rmtree(root, ignore_errors=True)
    peaks = {step: t.peak_max_mb or 0.0 for step, t in timings.items()}
    ceilings = {step: NAVSIM_RSS_CEILING_MB if step.startswith("eval_navsim") else RSS_CEILING_MB for step in steps}
    return CaseResult(
        name="large-dataset",
        description="convert synthetic (no sensors, 2 workers), run constant-velocity on every sample, "
        "eval nuscenes-plan (expert, uniad) and eval navsim v2 (expert, PDM-Closed, 2 workers) on it: "
        "wall seconds and peak RSS of each step's process tree, one run each",
        size=f"{scenes} scenes x {DURATION_S:g} s = {samples:,} samples ({scored:,} open-loop, {navsim_scenes:,} "
        "NAVSIM scenes)",
        ours=Timing((sum(t.median_s for t in timings.values()),)),
        target=f"peak RSS <= {RSS_CEILING_MB:g} MB (convert, run, nuscenes-plan) and <= {NAVSIM_RSS_CEILING_MB:g} MB "
        "(navsim) at 20,000 samples",
        met=all(peaks[step] <= ceilings[step] for step in steps),
        details={
            **{f"{step}_s": round(t.median_s, 1) for step, t in timings.items()},
            **{f"{step}_cpu_s": round(t.cpu_median_s or 0.0, 1) for step, t in timings.items()},
            **{f"{step}_peak_mb": round(peaks[step], 1) for step in steps},
            "samples": samples,
            "navsim_scenes": navsim_scenes,
        },
    )


CASE = Case(
    "large-dataset",
    "20,000-sample dataset: conversion and evaluation in bounded memory",
    f"peak RSS <= {RSS_CEILING_MB:g} MB",
    run,
)
