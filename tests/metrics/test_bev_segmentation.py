"""``cmmi_bench.metrics.bev_segmentation`` against BEVFusion's ``evaluate_map``, and its rasteriser.

The reference below restates ``evaluate_map`` sample by sample in numpy, with torch's float32
semantics: float32 thresholds, ``pred >= t``, per-sample integer sums added into float32
accumulators, ``tp / (tp + fp + fn + 1e-7)`` in float32, max over thresholds, float32 mean.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.metric_report import read_report
from cmmi_bench.metrics import bev_segmentation as bs

THRESHOLDS = np.array([0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65], dtype=np.float32)


def reference_evaluate_map(probs: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(float32 tp/fp/fn (C, T, 3), float32 ious (C, T), miou), one sample at a time."""
    num_classes = probs.shape[1]
    acc = np.zeros((num_classes, len(THRESHOLDS), 3), dtype=np.float32)
    for pred_sample, label_sample in zip(probs, gt):
        pred = pred_sample.reshape(num_classes, -1)[:, :, None] >= THRESHOLDS
        label = label_sample.reshape(num_classes, -1).astype(bool)[:, :, None]
        sums = np.stack([(pred & label).sum(1), (pred & ~label).sum(1), (~pred & label).sum(1)], axis=-1)
        acc = (acc.astype(np.float64) + sums).astype(np.float32)  # exact sum, one float32 rounding
    tp, fp, fn = acc[..., 0], acc[..., 1], acc[..., 2]
    ious = tp / (tp + fp + fn + np.float32(1e-7))
    return acc, ious, float(np.mean(ious.max(axis=1), dtype=np.float32))


def random_case(
    seed: int, n: int = 9, c: int = 6, size: int = 40, dtype: type = np.float32
) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = rng.random((n, c, size, size)) < rng.uniform(0.05, 0.6, (1, c, 1, 1))
    logits = rng.normal(0, 1.5, gt.shape) + np.where(gt, 1.0, -1.0) * rng.uniform(0, 2, (1, c, 1, 1))
    return (1 / (1 + np.exp(-logits))).astype(dtype), gt


def assert_matches_reference(probs: np.ndarray, gt: np.ndarray, batch_size: int = 4) -> bs.BevSegmentationResult:
    result = bs.evaluate_bev_segmentation(probs, gt, [f"c{i}" for i in range(gt.shape[1])], batch_size=batch_size)
    acc, ious, miou = reference_evaluate_map(probs, gt)
    counts = result.counts
    np.testing.assert_array_equal(np.stack([counts.tp32, counts.fp32, counts.fn32], -1), acc)
    np.testing.assert_array_equal(result.ious, ious)
    assert result.miou() == miou
    return result


@pytest.mark.parametrize("seed", range(5))
def test_random_inputs_match_reference(seed: int) -> None:
    probs, gt = random_case(seed)
    result = assert_matches_reference(probs, gt)
    positives = gt.sum(axis=(0, 2, 3))[:, None]
    assert (result.counts.tp + result.counts.fn == positives).all()  # each gt pixel is a tp or a fn
    assert 0.05 < result.miou() < 1


def test_float64_probabilities_compare_against_float32_thresholds() -> None:
    probs, gt = random_case(7, dtype=np.float64)
    probs[0, :, :5] = 0.35  # float64 0.35 is above float32 0.35: predicted at t = 0.35
    probs[1, :, :5] = np.float32(0.5)
    assert_matches_reference(probs, gt)
    assert bs.per_sample_counts(np.full((1, 1, 1, 1), 0.35), np.ones((1, 1, 1, 1), bool))[0, 0, 0].tolist() == [1, 0, 0]


def test_adversarial_inputs() -> None:
    probs, gt = random_case(11, n=4, size=16)
    gt[:, 0] = False
    probs[:, 0] = 0.0  # empty class, never predicted: iou 0 at every threshold, still in the mean
    gt[:, 1] = False
    probs[:, 1] = 1.0  # nothing to find, everything predicted: iou 0
    probs[:, 2] = THRESHOLDS[np.arange(16) % 7][None, :, None]  # exactly at the thresholds
    probs[0, 3, 0, :4] = np.nan  # NaN >= t is false
    gt[:, 4] = True
    probs[:, 4] = 1.0  # perfect everywhere
    result = assert_matches_reference(probs, gt)
    assert result.class_ious()[[0, 1]].tolist() == [0.0, 0.0]
    assert result.class_ious()[4] == pytest.approx(1.0, abs=1e-6)


def test_float32_counts_drift_past_2_pow_24_like_bevfusion() -> None:
    # 600 samples with ~38,000 true positives each: 22.8M, beyond float32's exact integers.
    rng = np.random.default_rng(3)
    gt = np.zeros((600, 1, 200, 200), bool)
    gt[:, 0, :, :190] = True
    probs = np.where(gt, 0.9, 0.1).astype(np.float32)
    probs[:, 0, :7, 150:157] = rng.random((600, 7, 7))  # odd, varying per-sample counts
    result = assert_matches_reference(probs, gt, batch_size=64)
    assert (result.counts.tp32.astype(np.int64) != result.counts.tp).any()
    assert bs.exact_ious(result.counts)[0].max() != result.ious[0].max()


def test_streaming_equals_batch() -> None:
    probs, gt = random_case(5, n=20)
    whole = bs.evaluate_bev_segmentation(probs, gt, batch_size=len(gt))
    acc = bs.BevIouAccumulator(6)
    for start, stop in [(0, 1), (1, 8), (8, 9), (9, 20)]:
        acc.update(probs[start:stop], gt[start:stop])
    streamed = bs.BevSegmentationResult.from_counts(acc.counts(), bs.NUSCENES_MAP_CLASSES)
    for name in ("tp", "fp", "fn", "tp32", "fp32", "fn32"):
        np.testing.assert_array_equal(getattr(streamed.counts, name), getattr(whole.counts, name))
    assert streamed.summary() == whole.summary()


def test_accumulator_state_is_flat_in_the_number_of_samples() -> None:
    probs, gt = random_case(1, n=4, size=64)

    def state_bytes(acc: bs.BevIouAccumulator) -> int:
        return sum(np.asarray(getattr(acc, name)).nbytes for name in bs.BevIouAccumulator.__slots__)

    acc = bs.BevIouAccumulator(6)
    acc.update(probs, gt)
    after_one_batch = state_bytes(acc)
    tracemalloc.start()
    acc.update(probs, gt)
    baseline = tracemalloc.get_traced_memory()[0]
    for _ in range(50):
        acc.update(probs, gt)
    grown = tracemalloc.get_traced_memory()[0] - baseline
    tracemalloc.stop()
    assert state_bytes(acc) == after_one_batch
    assert grown < 4096
    assert acc.counts().num_samples == 4 * 52


def test_cli_streams_npz_files(tmp_path: Path) -> None:
    probs, gt = random_case(2, n=5, size=24)
    np.savez_compressed(tmp_path / "pred.npz", pred=probs)
    np.savez(tmp_path / "gt.npz", gt=gt)
    out = tmp_path / "out"
    res = CliRunner().invoke(
        eval_app, ["bev-seg", "--pred", str(tmp_path / "pred.npz"), "--gt", str(tmp_path / "gt.npz"), "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    report = read_report(out)
    _, ious, miou = reference_evaluate_map(probs, gt)
    assert report.summary["miou"] == miou
    assert [report.summary[f"iou_{n}"] for n in bs.NUSCENES_MAP_CLASSES] == ious.max(axis=1).tolist()
    assert pl.read_parquet(out / "per_sample.parquet").height == 5
    res = CliRunner().invoke(
        eval_app,
        [
            "bev-seg",
            "--pred",
            str(tmp_path / "pred.npz"),
            "--gt",
            str(tmp_path / "gt.npz"),
            "--out",
            str(out),
            "--classes",
            "av2",
        ],
    )
    assert res.exit_code == 0 and "iou_bollard" in read_report(out).summary


def test_cli_rejects_mismatched_arrays(tmp_path: Path) -> None:
    np.savez(tmp_path / "pred.npz", pred=np.zeros((2, 6, 4, 4), np.float32))
    np.savez(tmp_path / "gt.npz", gt=np.zeros((2, 5, 4, 4), bool))
    res = CliRunner().invoke(
        eval_app,
        [
            "bev-seg",
            "--pred",
            str(tmp_path / "pred.npz"),
            "--gt",
            str(tmp_path / "gt.npz"),
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert res.exit_code != 0
