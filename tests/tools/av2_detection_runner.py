"""Score a case with the official av2-api detection evaluation; runs inside ``.venv-av2``.

Usage::

    .venv-av2/bin/python tests/tools/av2_detection_runner.py CASE_DIR [N_JOBS [DATASET_DIR]]

CASE_DIR holds ``dts.feather`` and ``gts.feather`` in av2's column layout. The runner calls
``av2.evaluation.detection.eval.evaluate`` with the default ``DetectionCfg``: with DATASET_DIR
(an av2 split folder with the logs' maps and poses) the ROI filter is on, as av2's default,
without it ``eval_only_roi_instances=False``. It then runs ``summarize_metrics`` once more on
the annotated tables to get the same numbers before av2 rounds them.

It writes ``CASE_DIR/official.json``: ``{"rounded": {row: {metric: value}}, "unrounded": ...,
"seconds": evaluate's wall time, "summarize_seconds": the second summary's}``
(the benchmark times the runner's process whole and takes that second summary off).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pandas as pd
from av2.evaluation.detection.eval import evaluate, summarize_metrics
from av2.evaluation.detection.utils import DetectionCfg


def main(case: Path, n_jobs: int, dataset_dir: Path | None) -> None:
    dts = pd.read_feather(case / "dts.feather")
    gts = pd.read_feather(case / "gts.feather")
    cfg = DetectionCfg(dataset_dir=dataset_dir) if dataset_dir else DetectionCfg(eval_only_roi_instances=False)
    start = time.perf_counter()
    dts_out, gts_out, metrics = evaluate(dts, gts, cfg, n_jobs=n_jobs)
    seconds = time.perf_counter() - start
    unrounded = summarize_metrics(dts_out, gts_out, cfg)
    unrounded.loc["AVERAGE_METRICS"] = unrounded.mean()
    summarize_seconds = time.perf_counter() - start - seconds
    out = {
        "rounded": {row: {k: float(v) for k, v in metrics.loc[row].items()} for row in metrics.index},
        "unrounded": {row: {k: float(v) for k, v in unrounded.loc[row].items()} for row in unrounded.index},
        "seconds": seconds,
        "summarize_seconds": summarize_seconds,
    }
    (case / "official.json").write_text(json.dumps(out))


if __name__ == "__main__":
    main(
        Path(sys.argv[1]),
        int(sys.argv[2]) if len(sys.argv) > 2 else 2,
        Path(sys.argv[3]) if len(sys.argv) > 3 else None,
    )
