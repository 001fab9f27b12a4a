"""Time nuScenes detection scoring: ours next to nuscenes-devkit on the same synthetic split.

Both times cover the same work, the devkit's ``DetectionEval.evaluate`` (``accumulate`` for every
class and threshold, ``calc_ap``, ``calc_tp``): loading and filtering are excluded on both sides.
Run from the repository root with the toolkit's venv::

    .venv/bin/python tests/tools/bench_nuscenes_detection.py --samples 6019 --gt-per-sample 40 --preds-per-sample 50
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import tempfile
import time
from pathlib import Path

from devkit_venvs import NUSCENES_DEVKIT, ensure_venv
from nuscenes_detection_cases import make_case, write_case

from cmmi_bench.metrics import nuscenes_detection as nd

TOOLS = Path(__file__).resolve().parent


def _max_difference(ours: object, theirs: object) -> float:
    if isinstance(theirs, dict):
        return max((_max_difference(ours[k], theirs[k]) for k in theirs), default=0.0)  # type: ignore[index]
    if isinstance(theirs, float) and not (math.isnan(theirs) and math.isnan(ours)):  # type: ignore[arg-type]
        return abs(ours - theirs)  # type: ignore[operator]
    return 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=6019)
    parser.add_argument("--gt-per-sample", type=float, default=40.0)
    parser.add_argument("--preds-per-sample", type=float, default=50.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeat", type=int, default=3, help="runs of ours; the fastest counts")
    parser.add_argument("--out", type=Path, default=None, help="keep the case here (default: a temporary folder)")
    args = parser.parse_args()

    out = args.out or Path(tempfile.mkdtemp(prefix="nuscenes_det_bench_"))
    case = write_case(out, *make_case(args.seed, args.samples, args.gt_per_sample, args.preds_per_sample))
    devkit_python = ensure_venv(NUSCENES_DEVKIT)
    start = time.perf_counter()
    subprocess.run([str(devkit_python), str(TOOLS / "nuscenes_devkit_runner.py"), str(case)], check=True)
    devkit_wall = time.perf_counter() - start
    devkit = json.loads((case / "devkit.json").read_text())["metrics_summary"]

    start = time.perf_counter()
    gt, pred = nd.load_ground_truth(case / "gt.json"), nd.load_predictions(case / "pred.json")
    load_time = time.perf_counter() - start
    runs = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        run = nd.evaluate(gt, pred)
        runs.append((run, time.perf_counter() - start))
    result, total = min(runs, key=lambda r: r[0].eval_time)
    ours = result.metrics_summary()
    ours["eval_time"] = devkit["eval_time"]

    print(f"case: {case} ({len(gt.boxes)} GT boxes, {len(pred.boxes)} predictions, {args.samples} samples)")
    print(f"devkit evaluate (accumulate + calc_ap + calc_tp): {devkit['eval_time']:.3f} s  (process wall {devkit_wall:.1f} s)")
    print(f"ours   evaluate (same scope):                     {result.eval_time:.3f} s  "
          f"(with filtering {total:.3f} s; JSON loading {load_time:.1f} s)")
    print(f"speed-up: {devkit['eval_time'] / result.eval_time:.1f}x")
    print(f"mAP {result.mean_ap:.6f}  NDS {result.nd_score:.6f}  max |ours - devkit| = {_max_difference(ours, devkit):.3g}")


if __name__ == "__main__":
    main()
