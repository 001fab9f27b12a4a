"""BEV map segmentation mIoU, streaming: memory stays flat as the split grows.

Ours streams ``PRED.npz`` / ``GT.npz`` in batches of 32 samples through
:class:`~cmmi_bench.metrics.bev_segmentation.BevIouAccumulator`; the anchor is the
straightforward reference, which loads both arrays whole (``np.load(...)["pred"]``) and
computes the per-threshold TP/FP/FN with numpy over the full (N, C, H, W) stack. Both run on
the same files at N and 4N samples (BEVFusion's 6 classes on the 200 x 200 grid); the case
reports the peak traced allocation of each (``tracemalloc``) and checks the IoUs agree.
"""

from __future__ import annotations

import tempfile
import tracemalloc
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import numpy as np

from cmmi_bench.bench.harness import Anchor, Case, CaseResult, repeats, time_call
from cmmi_bench.core.taxonomy import NUSCENES_MAP_CLASSES
from cmmi_bench.metrics import bev_segmentation as bev

CLASSES = NUSCENES_MAP_CLASSES


def write_split(folder: Path, n: int, seed: int = 0) -> tuple[Path, Path]:
    """Random blobs as ground truth and noisy probabilities as predictions, (n, 6, 200, 200)."""
    rng = np.random.default_rng(seed)
    gt = np.zeros((n, len(CLASSES), 200, 200), bool)
    yy, xx = np.mgrid[:200, :200]
    for i in range(n):
        for c in range(len(CLASSES)):
            cy, cx, r = rng.uniform(0, 200), rng.uniform(0, 200), rng.uniform(10, 60)
            gt[i, c] = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
    pred = np.clip(gt * 0.7 + rng.normal(0.15, 0.2, gt.shape), 0, 1).astype(np.float32)
    pred_path, gt_path = folder / f"pred-{n}.npz", folder / f"gt-{n}.npz"
    np.savez(pred_path, pred=pred)
    np.savez(gt_path, gt=gt)
    return pred_path, gt_path


def reference_ious(pred_path: Path, gt_path: Path) -> np.ndarray:
    """(C,) max-over-thresholds IoU with everything in memory at once."""
    pred, gt = np.load(pred_path)["pred"], np.load(gt_path)["gt"]
    ious = []
    for threshold in bev.BEVFUSION_THRESHOLDS:
        hit = pred >= threshold
        tp = (hit & gt).sum(axis=(0, 2, 3))
        fp = (hit & ~gt).sum(axis=(0, 2, 3))
        fn = (~hit & gt).sum(axis=(0, 2, 3))
        ious.append(tp / (tp + fp + fn + bev.IOU_EPSILON))
    best: np.ndarray = np.max(np.stack(ious, axis=1), axis=1)
    return best


T = TypeVar("T")


def _traced(fn: Callable[[], T]) -> tuple[T, float]:
    """``fn()`` and the peak of the memory Python allocated while it ran, MB."""
    tracemalloc.start()
    try:
        result = fn()
        return result, tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()


def run(quick: bool) -> CaseResult:
    n = 32 if quick else 96  # at least one full batch of 32, so that N only changes the batch count
    repeat = repeats(quick)
    folder = Path(tempfile.mkdtemp(prefix="bench-bev-seg-"))
    rows = {}
    for size in (n, 4 * n):
        pred_path, gt_path = write_split(folder, size, seed=size)
        (ours_result, ours_mb) = _traced(lambda: bev.evaluate_npz(pred_path, gt_path, CLASSES)[0])
        (ref_ious, ref_mb) = _traced(lambda: reference_ious(pred_path, gt_path))
        rows[size] = dict(
            ours_mb=ours_mb, ref_mb=ref_mb, difference=float(np.abs(ours_result.class_ious() - ref_ious).max())
        )
    # times at 4N, on the files just read: the traced runs were the warm-up
    ours_timing, _ = time_call(lambda: bev.evaluate_npz(pred_path, gt_path, CLASSES), repeat, warmup=0)
    ref_timing, _ = time_call(lambda: reference_ious(pred_path, gt_path), repeat, warmup=0)
    small, large = rows[n], rows[4 * n]
    growth = large["ours_mb"] / small["ours_mb"]
    difference = max(r["difference"] for r in rows.values())
    return CaseResult(
        name="bev-seg-memory",
        description="BEV segmentation mIoU, streaming accumulation",
        size=f"{n} and {4 * n} samples x 6 classes x 200 x 200",
        ours=ours_timing,
        target="peak memory flat in N (growth < 1.5x from N to 4N)",
        met=growth < 1.5 and difference <= 1e-6,
        anchors=(Anchor("all-in-memory numpy reference", ref_timing, large["difference"]),),
        agree=difference <= 1e-6,
        difference=difference,
        details={f"ours_peak_traced_mb_n{size}": round(r["ours_mb"], 1) for size, r in rows.items()}
        | {f"reference_peak_traced_mb_n{size}": round(r["ref_mb"], 1) for size, r in rows.items()}
        | {"ours_growth_n_to_4n": round(growth, 3)},
    )


CASE = Case("bev-seg-memory", "BEV seg streaming vs all-in-memory reference", "memory flat in N", run)
