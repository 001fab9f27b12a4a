"""nuScenes detection scoring, val-sized: ours next to nuscenes-devkit on the same split.

Both times cover the devkit's ``DetectionEval.evaluate`` scope (``accumulate`` for every class
and threshold, ``calc_ap``, ``calc_tp``); loading and filtering are excluded on both sides.
The input is a randomised split from the parity tests' generator (ties, empty classes,
velocities and attributes included), 6,019 samples as nuScenes val (600 with ``--quick``).
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

from cmmi_bench.bench.harness import Case, CaseResult, best_of, peak_mb, run_child, use_test_tools

TARGET_SPEEDUP = 20.0


def _max_difference(ours: object, theirs: object) -> float:
    if isinstance(theirs, dict):
        return max((_max_difference(ours[k], theirs[k]) for k in theirs), default=0.0)  # type: ignore[index]
    if isinstance(theirs, float) and not (math.isnan(theirs) and math.isnan(ours)):  # type: ignore[arg-type]
        return abs(ours - theirs)  # type: ignore[operator]
    return 0.0


def run(quick: bool) -> CaseResult:
    tools = use_test_tools()
    from devkit_venvs import NUSCENES_DEVKIT, ensure_venv
    from nuscenes_detection_cases import make_case, write_case

    from cmmi_bench.metrics import nuscenes_detection as nd

    samples = 600 if quick else 6019
    case = write_case(Path(tempfile.mkdtemp(prefix="bench-nuscenes-det-")), *make_case(0, samples, 40.0, 50.0))
    run_child([str(ensure_venv(NUSCENES_DEVKIT)), str(tools / "nuscenes_devkit_runner.py"), str(case)], "nuscenes-devkit")
    devkit = json.loads((case / "devkit.json").read_text())["metrics_summary"]

    gt, pred = nd.load_ground_truth(case / "gt.json"), nd.load_predictions(case / "pred.json")
    _, result = best_of(3, lambda: nd.evaluate(gt, pred))
    ours = result.metrics_summary()
    ours["eval_time"] = devkit["eval_time"]
    difference = _max_difference(ours, devkit)
    speedup = devkit["eval_time"] / result.eval_time
    return CaseResult(
        name="nuscenes-det",
        description="nuScenes detection mAP/NDS (accumulate + calc_ap + calc_tp)",
        size=f"{samples} samples, {len(gt.boxes)} GT boxes, {len(pred.boxes)} predictions",
        ours_s=result.eval_time,
        target=f">= {TARGET_SPEEDUP:g}x faster, equal numbers",
        met=speedup >= TARGET_SPEEDUP and difference <= 1e-9,
        anchor="nuscenes-devkit 1.2.0 DetectionEval.evaluate",
        anchor_s=devkit["eval_time"],
        speedup=speedup,
        agree=difference <= 1e-9,
        difference=difference,
        anchor_peak_mb=round(peak_mb(children=True), 1),
        details={"mean_ap": result.mean_ap, "nd_score": result.nd_score},
    )


CASE = Case("nuscenes-det", "nuScenes detection eval vs nuscenes-devkit", f">= {TARGET_SPEEDUP:g}x, equal numbers", run)
