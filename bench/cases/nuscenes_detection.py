"""nuScenes detection scoring, val-sized: ``cmmi-bench eval nuscenes-det`` next to nuscenes-devkit on the same files.

Both sides are timed whole, as a user runs them (:func:`~cmmi_bench.bench.harness.time_command`):
``cmmi-bench eval nuscenes-det --gt gt.json --pred pred.json --out DIR`` against the devkit's own
process (``tests/tools/nuscenes_devkit_runner.py``: start-up, ``load_prediction``, the ground
truth, ``add_center_dist``, ``filter_eval_boxes``, ``DetectionEval.evaluate``), the median of
:func:`~cmmi_bench.bench.harness.repeats` runs each (about a minute a devkit run at full size). The input is a
randomised split from the parity tests' generator (ties, empty classes, NaN velocities, attributes), 6,019 samples as
nuScenes val (600 with ``--quick``). The scoring alone (``evaluate``'s scope, the devkit's
``eval_time``) is reported in the details.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

from cmmi_bench.bench.harness import (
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

TARGET_SPEEDUP = 10.0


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

    samples = 600 if quick else 6019
    work = Path(tempfile.mkdtemp(prefix="bench-nuscenes-det-"))
    case = write_case(work, *make_case(0, samples, 40.0, 50.0))
    devkit_cmd = [str(ensure_venv(NUSCENES_DEVKIT)), str(tools / "nuscenes_devkit_runner.py"), str(case)]
    # the devkit's packages were byte-compiled when pip installed them: no warm-up run
    devkit_times = time_command(devkit_cmd, "nuscenes-devkit", repeats(quick), warmup=0)
    anchor_peak = round(peak_mb(children=True), 1)  # before our runs, which are children of this process too
    devkit = json.loads((case / "devkit.json").read_text())["metrics_summary"]
    ours_cmd = [
        *cmmi_bench_command(),
        "eval",
        "nuscenes-det",
        "--gt",
        str(case / "gt.json"),
        "--pred",
        str(case / "pred.json"),
        "--out",
        str(work / "ours"),
    ]
    ours_times = time_command(ours_cmd, "cmmi-bench eval nuscenes-det", repeats(quick))
    ours = json.loads((work / "ours" / "metrics_summary.json").read_text())
    ours_eval_s = ours["eval_time"]
    ours["eval_time"] = devkit["eval_time"]
    difference = _max_difference(ours, devkit)
    anchors = (
        Anchor(
            "nuscenes-devkit 1.2.0: load_prediction + filter_eval_boxes + DetectionEval.evaluate, own process",
            devkit_times,
            difference,
            anchor_peak,
        ),
    )
    ratio = speedup(ours_times, anchors)
    devkit_cpu_s, ours_cpu_s = devkit_times.cpu_median_s, ours_times.cpu_median_s
    assert ratio is not None and devkit_cpu_s is not None and ours_cpu_s is not None  # time_command measures CPU too
    gt_boxes = sum(len(boxes) for boxes in json.loads((case / "gt.json").read_text())["results"].values())
    return CaseResult(
        name="nuscenes-det",
        description="cmmi-bench eval nuscenes-det (whole command) vs the devkit's load + compute (whole process)",
        size=f"{samples} samples, {gt_boxes} GT boxes, {(case / 'pred.json').stat().st_size / 1e6:.0f} MB results JSON",
        ours=ours_times,
        target=f">= {TARGET_SPEEDUP:g}x faster, equal numbers",
        met=ratio >= TARGET_SPEEDUP and difference <= 1e-9,
        anchors=anchors,
        agree=difference <= 1e-9,
        difference=difference,
        details={
            "mean_ap": ours["mean_ap"],
            "nd_score": ours["nd_score"],
            "cpu_speedup": round(devkit_cpu_s / ours_cpu_s, 2),
            "scoring_only_s": {
                "ours": round(ours_eval_s, 3),
                "devkit": round(devkit["eval_time"], 3),
                "speedup": round(devkit["eval_time"] / ours_eval_s, 1),
            },
        },
    )


CASE = Case("nuscenes-det", "nuScenes detection eval vs nuscenes-devkit", f">= {TARGET_SPEEDUP:g}x, equal numbers", run)
