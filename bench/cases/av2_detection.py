"""Argoverse 2 detection scoring: ours next to av2-api's ``evaluate`` on the same tables.

The input is the real val log of ``../shared/real/argoverse2/`` replicated under 20 log ids
(2 with ``--quick``), each copy with its own perturbed detections (noise, misses, duplicates,
false positives; untied scores, see ``tests/tools/av2_detection_cases.py``). Both times cover
``evaluate`` on in-memory tables; av2 runs with 2 worker processes (the machine's cores).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import polars as pl

from cmmi_bench.bench.harness import REPO, Case, CaseResult, best_of, peak_mb, run_child, use_test_tools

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
    ours_s, result = best_of(2, lambda: av2.evaluate(dt_table, gt_table))

    case = Path(tempfile.mkdtemp(prefix="bench-av2-det-"))
    dt_table.write_ipc(case / "dts.feather", compression="uncompressed")
    gt_table.write_ipc(case / "gts.feather", compression="uncompressed")
    run_child([str(ensure_venv(AV2_API)), str(tools / "av2_detection_runner.py"), str(case), "2"], "av2-api evaluate")
    official = json.loads((case / "official.json").read_text())

    rows = [c.value for c in result.config.categories] + [av2.AVERAGE_ROW]
    theirs = np.array([[official["unrounded"][r][m.value] for m in av2.AV2Metric] for r in rows])
    difference = float(np.abs(result.unrounded_table() - theirs).max())
    agree = result.table() == official["rounded"] and difference <= 1e-9
    speedup = official["seconds"] / ours_s
    return CaseResult(
        name="av2-det",
        description="Argoverse 2 detection AP/ATE/ASE/AOE/CDS",
        size=f"{result.per_sweep.height} sweeps, {gt_table.height} GT cuboids, {dt_table.height} detections",
        ours_s=ours_s,
        target=f">= {TARGET_SPEEDUP:g}x faster, equal numbers",
        met=speedup >= TARGET_SPEEDUP and agree,
        anchor="av2-api 0.3.6 evaluation.detection.eval.evaluate (n_jobs=2)",
        anchor_s=official["seconds"],
        speedup=speedup,
        agree=agree,
        difference=difference,
        anchor_peak_mb=round(peak_mb(children=True), 1),
        details={"map": result.summary()["map"], "cds": result.summary()["cds"]},
    )


CASE = Case("av2-det", "AV2 detection eval vs av2-api", f">= {TARGET_SPEEDUP:g}x, equal numbers", run)
