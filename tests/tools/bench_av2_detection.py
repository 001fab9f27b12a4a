"""Time Argoverse 2 detection scoring: ours next to av2-api's ``evaluate`` on the same input.

The input is the real val log of ``../shared/real/argoverse2/`` replicated under ``--copies`` log
ids, each copy with its own perturbed detections. Both times cover ``evaluate`` on in-memory
tables (reading the files is excluded on both sides); av2 runs with ``--jobs`` processes.
Run from the repository root with the toolkit's venv::

    .venv/bin/python tests/tools/bench_av2_detection.py --copies 20 --jobs 2
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
from av2_detection_cases import LOG_ID, perturbed_detections, real_ground_truth
from devkit_venvs import AV2_API, ensure_venv

from cmmi_bench.metrics import av2_detection as av2

TOOLS = Path(__file__).resolve().parent
REAL = TOOLS.parents[2] / "shared" / "real"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=20)
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument(
        "--tied-scores", action="store_true",
        help="Quantise scores (ties inside sweeps of 65+ detections then follow numpy's build-specific sort order).",
    )
    args = parser.parse_args()

    base = real_ground_truth(REAL)
    gts, dts = [], []
    for copy in range(args.copies):
        log_id = f"{copy:04d}-{LOG_ID}"
        gts.append(base.with_columns(pl.lit(log_id).alias("log_id")))
        dts.append(perturbed_detections(base, seed=copy, tied_scores=args.tied_scores).with_columns(pl.lit(log_id).alias("log_id")))
    gt_table, dt_table = pl.concat(gts), pl.concat(dts)

    start = time.perf_counter()
    result = av2.evaluate(dt_table, gt_table)
    ours = time.perf_counter() - start

    with tempfile.TemporaryDirectory() as tmp:
        case = Path(tmp)
        dt_table.write_ipc(case / "dts.feather", compression="uncompressed")
        gt_table.write_ipc(case / "gts.feather", compression="uncompressed")
        subprocess.run([str(ensure_venv(AV2_API)), str(TOOLS / "av2_detection_runner.py"), str(case), str(args.jobs)], check=True)
        official = json.loads((case / "official.json").read_text())

    rows = [c.value for c in result.config.categories] + [av2.AVERAGE_ROW]
    theirs = np.array([[official["unrounded"][r][m.value] for m in av2.AV2Metric] for r in rows])
    print(json.dumps({
        "sweeps": result.per_sweep.height,
        "gt_boxes": gt_table.height,
        "detections": dt_table.height,
        "ours_s": round(ours, 3),
        "official_s": round(official["seconds"], 3),
        "speedup": round(official["seconds"] / ours, 1),
        "rounded_table_equal": result.table() == official["rounded"],
        "max_unrounded_difference": float(np.abs(result.unrounded_table() - theirs).max()),
    }, indent=2))


if __name__ == "__main__":
    main()
