"""NAVSIM PDMS / EPDMS as a user runs it: the whole ``cmmi-bench eval navsim`` command.

From a dataset: a synthetic dataset of 330 scenes (12,210 NAVSIM scenes, the size of navtest's
12,146; 10 scenes and 370 NAVSIM scenes with ``--quick``) converted once without sensors and
kept in the bench cache (``CMMI_BENCH_CACHE``, default ``~/.cache/cmmi-bench``; generation is
not timed), scored for the logged expert against PDM-Closed planned per scene, with 2 worker
processes (the machine's 2 cores), v1.1 and v2 (v2 with its 1.5 s history, red lights and the
previous frame's trajectory for EC). Every run loads the dataset, crops the maps, plans,
simulates and scores: the command's start-up, reading and writing included. Peak memory is
the command's process tree (main process and workers).

No anchor is run: the official scorer reads metric caches built from nuPlan logs, not this
dataset. ``eval navsim --metric-cache`` is timed against navsim's own scorer by the
``navsim-cache-v1`` and ``navsim-cache-v2`` cases (``navsim_metric_cache.py``).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from cmmi_bench.bench.harness import (
    Case,
    CaseResult,
    Timing,
    cmmi_bench_command,
    measure_command,
    repeats,
    time_command,
)

TARGET_SCENES_PER_S = 200.0
RSS_CEILING_MB = 2048.0
FULL_SCENES, QUICK_SCENES, SEED = 330, 10, 7
WORKERS = 2


def _cache_root() -> Path:
    return Path(os.environ.get("CMMI_BENCH_CACHE", Path.home() / ".cache" / "cmmi-bench"))


def _dataset(scenes: int) -> Path:
    """The synthetic dataset of ``scenes`` scenes, converted once per generator version (written
    to a temporary folder, then renamed, so an interrupted conversion is never reused)."""
    from cmmi_bench.synth.world import GENERATOR_VERSION

    target = _cache_root() / f"navsim-synthetic-{GENERATOR_VERSION}-{scenes}-seed{SEED}"
    if (target / "manifest.json").is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=target.name + ".", dir=target.parent))
    try:
        measure_command(
            [
                *cmmi_bench_command(),
                "convert",
                "synthetic",
                str(partial / "ds"),
                "--scenes",
                str(scenes),
                "--seed",
                str(SEED),
                "--no-sensors",
                "--workers",
                str(WORKERS),
            ],
            "convert synthetic for bench navsim",
        )
        (partial / "ds").rename(target)
    finally:
        shutil.rmtree(partial, ignore_errors=True)
    return target


def _scenes(out: Path) -> int:
    from cmmi_bench.core.metric_report import read_report

    scenes = read_report(out).summary["scenes"]
    assert scenes is not None  # a NAVSIM report always counts its scenes
    return int(scenes)


def run(quick: bool) -> CaseResult:
    data = _dataset(QUICK_SCENES if quick else FULL_SCENES)
    cli = cmmi_bench_command()
    timings: dict[str, Timing] = {}
    scenes: dict[str, int] = {}
    work = Path(tempfile.mkdtemp(prefix="bench-navsim-"))
    try:
        for version in ("v1", "v2"):
            out = work / f"data-{version}"
            cmd = [
                *cli,
                "eval",
                "navsim",
                "--data",
                str(data),
                "--pred",
                "expert",
                "--version",
                version,
                "--workers",
                str(WORKERS),
                "--out",
                str(out),
            ]
            timings[f"data_{version}"] = time_command(
                cmd, f"eval navsim --data --version {version}", repeat=repeats(quick), warmup=0
            )
            scenes[f"data_{version}"] = _scenes(out)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    rates = {name: scenes[name] / t.median_s for name, t in timings.items()}
    peak = max(t.peak_max_mb or 0.0 for t in timings.values())
    return CaseResult(
        name="navsim",
        description=f"eval navsim --data --pred expert, whole command (PDM-Closed planned here, {WORKERS} workers), "
        "v1.1 and v2",
        size=f"{scenes['data_v1']:,} NAVSIM scenes of a synthetic dataset",
        ours=timings["data_v1"],
        target=f">= {TARGET_SCENES_PER_S:g} scenes/s and peak RSS <= {RSS_CEILING_MB:g} MB with --data, v1.1 and v2, "
        "on 2 cores",
        met=min(rates.values()) >= TARGET_SCENES_PER_S and peak <= RSS_CEILING_MB,
        details={
            **{f"{name}_scenes_per_s": round(rate, 1) for name, rate in rates.items()},
            **{f"{name}_timing": t.summary() for name, t in timings.items()},
            **{f"{name}_scenes": n for name, n in scenes.items()},
            "workers": WORKERS,
        },
    )


CASE = Case(
    "navsim",
    "NAVSIM PDMS/EPDMS, whole eval navsim command",
    f">= {TARGET_SCENES_PER_S:g} scenes/s, <= {RSS_CEILING_MB:g} MB",
    run,
)
