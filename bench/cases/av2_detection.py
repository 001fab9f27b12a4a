"""Argoverse 2 detection scoring: ``cmmi-bench eval av2-det`` next to av2-api's ``evaluate``, both whole.

The input is the real val log of ``../shared/real/argoverse2/`` replicated under 20 log ids
(2 with ``--quick``), each copy with its own perturbed detections (noise, misses, duplicates,
false positives; untied scores, see ``tests/tools/av2_detection_cases.py``), written as feather
files. Both sides run as their own process, start-up and reading included
(:func:`~cmmi_bench.bench.harness.time_command`, the median of
:func:`~cmmi_bench.bench.harness.repeats` runs): ``cmmi-bench eval av2-det --no-roi`` against
``tests/tools/av2_detection_runner.py`` (pandas ``read_feather`` and ``evaluate`` with 2 worker
processes, the machine's cores, which the thread pins do not limit;
``eval_only_roi_instances=False``), minus the second ``summarize_metrics`` the runner makes for
the unrounded numbers (the last run's time, taken off every run). ``evaluate`` alone is
reported in the details.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

from cmmi_bench.bench.harness import (
    REPO,
    Anchor,
    Case,
    CaseResult,
    cmmi_bench_command,
    peak_mb,
    repeats,
    speedup,
    time_command,
    use_test_tools,
)

TARGET_SPEEDUP = 5.0
REAL = REPO.parent / "shared" / "real"


def run(quick: bool) -> CaseResult:
    tools = use_test_tools()
    from av2_detection_cases import LOG_ID, perturbed_detections, real_ground_truth
    from devkit_venvs import AV2_API, ensure_venv

    from cmmi_bench.metrics import av2_detection as av2

    copies = 2 if quick else 20
    base = real_ground_truth(REAL)
    gts, dts = [], []
    for copy in range(copies):
        log_id = pl.lit(f"{copy:04d}-{LOG_ID}").alias("log_id")
        gts.append(base.with_columns(log_id))
        dts.append(perturbed_detections(base, seed=copy, tied_scores=False).with_columns(log_id))
    gt_table, dt_table = pl.concat(gts), pl.concat(dts)
    case = Path(tempfile.mkdtemp(prefix="bench-av2-det-"))
    dt_table.write_ipc(case / "dts.feather", compression="uncompressed")
    gt_table.write_ipc(case / "gts.feather", compression="uncompressed")
    official_cmd = [str(ensure_venv(AV2_API)), str(tools / "av2_detection_runner.py"), str(case), "2"]
    # av2's packages were byte-compiled when pip installed them: no warm-up run
    official_times = time_command(official_cmd, "av2-api evaluate", repeats(quick), warmup=0)
    anchor_peak = round(peak_mb(children=True), 1)  # before our runs, which are children of this process too
    official = json.loads((case / "official.json").read_text())
    official_timing = official_times.minus(official["summarize_seconds"])
    ours_cmd = [
        *cmmi_bench_command(),
        "eval",
        "av2-det",
        "--gt",
        str(case / "gts.feather"),
        "--pred",
        str(case / "dts.feather"),
        "--out",
        str(case / "ours"),
        "--no-roi",
    ]
    ours_times = time_command(ours_cmd, "cmmi-bench eval av2-det", repeats(quick))
    report = json.loads((case / "ours" / "metrics.json").read_text())

    rows = [c.value for c in av2.AV2DetectionConfig().categories] + [av2.AVERAGE_ROW]
    # metrics.json holds av2's rounded table; the unrounded numbers come from the library on the same tables
    result = av2.evaluate(dt_table, gt_table)
    theirs = np.array([[official["unrounded"][r][m.value] for m in av2.AV2Metric] for r in rows])
    difference = float(np.abs(result.unrounded_table() - theirs).max())
    agree = report["extra"]["av2_table"] == official["rounded"] and difference <= 1e-9
    anchors = (
        Anchor(
            "av2-api 0.3.6: read_feather + evaluation.detection.eval.evaluate (n_jobs=2), own process",
            official_timing,
            difference,
            anchor_peak,
        ),
    )
    ratio = speedup(ours_times, anchors)
    assert ratio is not None
    return CaseResult(
        name="av2-det",
        description="cmmi-bench eval av2-det (whole command) vs av2-api evaluate (whole process)",
        size=f"{report['inputs']['sweeps']} sweeps, {gt_table.height} GT cuboids, {dt_table.height} detections",
        ours=ours_times,
        target=f">= {TARGET_SPEEDUP:g}x faster, equal numbers",
        met=ratio >= TARGET_SPEEDUP and agree,
        anchors=anchors,
        agree=agree,
        difference=difference,
        details={
            "map": report["summary"]["map"],
            "cds": report["summary"]["cds"],
            "av2 (runner process, second summary included)": official_times.summary(),
            "av2 second summarize_metrics s": round(official["summarize_seconds"], 3),
            "av2 evaluate alone s": round(official["seconds"], 3),
        },
    )


CASE = Case("av2-det", "AV2 detection eval vs av2-api", f">= {TARGET_SPEEDUP:g}x, equal numbers", run)
