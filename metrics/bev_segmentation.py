"""BEV map segmentation IoU (per class, max over thresholds) and mIoU, as BEVFusion computes them.

This reproduces ``NuScenesDataset.evaluate_map`` of mit-han-lab/bevfusion. Its ground truth
(``LoadBEVSegmentation``, nuScenes-devkit ``NuScenesMap.get_map_mask``) is rasterised from the
toolkit's vector map schema by :mod:`cmmi_bench.core.rasterize`, which also defines the grid and
the Argoverse 2 variant's ground truth.

The metric
----------
For every class ``c`` and threshold ``t`` in 0.35, 0.40, ..., 0.65, a pixel is predicted when its
probability is ``>= t`` (``t`` as float32, as BEVFusion's torch tensor holds it). TP, FP and FN
are summed over all pixels of all samples (one dataset-wide count, not a per-sample mean);
``iou[c, t] = tp / (tp + fp + fn + 1e-7)``; the class IoU is the maximum over the thresholds (each
class may use its own), and mIoU the mean of those maxima. A class with no ground-truth and no
predicted pixel anywhere therefore scores 0 and still counts in the mean.

BEVFusion accumulates the counts in float32 torch tensors, one sample at a time, and divides in
float32; past 2**24 pixels a count is no longer exact. :class:`BevIouAccumulator` keeps both the
exact int64 counts and that float32 emulation: :func:`bevfusion_ious` gives the numbers
BEVFusion prints, :func:`exact_ious` the exact ones (float64). The state is a fixed number of
(C, T) arrays, whatever the number of samples.

Examples
--------
>>> rng = np.random.default_rng(0)
>>> gt = rng.random((4, 6, 200, 200)) < 0.3
>>> probs = np.where(gt, 0.7, 0.2).astype(np.float32)
>>> acc = BevIouAccumulator(num_classes=6)
>>> _ = acc.update(probs[:2], gt[:2]); _ = acc.update(probs[2:], gt[2:])
>>> from cmmi_bench.core.taxonomy import NUSCENES_MAP_CLASSES
>>> result = BevSegmentationResult.from_counts(acc.counts(), NUSCENES_MAP_CLASSES)
>>> result.summary()["miou"], result.summary()["iou_divider"]
(1.0, 1.0)
"""

from __future__ import annotations

import zipfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.taxonomy import NUSCENES_MAP_CLASSES

#: BEVFusion's thresholds (``torch.tensor([0.35, ..., 0.65])``, float32).
BEVFUSION_THRESHOLDS = np.array([0.35, 0.40, 0.45, 0.50, 0.55, 0.60, 0.65], dtype=np.float32)
#: The ``+ 1e-7`` of BEVFusion's IoU denominator.
IOU_EPSILON = 1e-7


@dataclass(frozen=True, slots=True)
class SegmentationCounts:
    """Dataset-wide TP/FP/FN per class and threshold, each (C, T).

    ``tp``/``fp``/``fn`` are exact (int64); ``tp32``/``fp32``/``fn32`` are BEVFusion's float32
    running sums (one rounding per sample added).
    """

    thresholds: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    fn: np.ndarray
    tp32: np.ndarray
    fp32: np.ndarray
    fn32: np.ndarray
    num_samples: int


def per_sample_counts(probs: np.ndarray, gt: np.ndarray, thresholds: np.ndarray = BEVFUSION_THRESHOLDS) -> np.ndarray:
    """(B, C, T, 3) int64 TP, FP, FN of each sample, class and threshold.

    Parameters
    ----------
    probs
        (B, C, H, W) probabilities (any float dtype); NaN is never predicted, as ``NaN >= t`` is false.
    gt
        (B, C, H, W) bool (or 0/1) ground truth.
    thresholds
        (T,) ascending, float32.

    Examples
    --------
    >>> p = np.array([[[[0.3, 0.5], [0.7, 0.9]]]], dtype=np.float32)
    >>> g = np.array([[[[0, 1], [1, 0]]]], dtype=bool)
    >>> per_sample_counts(p, g, np.array([0.5], np.float32))[0, 0, 0].tolist()  # tp, fp, fn
    [2, 1, 0]
    """
    if probs.ndim != 4 or probs.shape != gt.shape:
        raise ValueError(f"probs and gt must both be (B, C, H, W), got {probs.shape} and {gt.shape}")
    b, c = probs.shape[:2]
    t = len(thresholds)
    # Level = how many thresholds the pixel reaches: it is predicted at threshold k iff level > k.
    level = np.searchsorted(thresholds.astype(probs.dtype), probs.reshape(b, c, -1), side="right")
    level[np.isnan(probs.reshape(b, c, -1))] = 0
    positive = gt.reshape(b, c, -1).astype(bool)
    cell = (np.arange(b * c).reshape(b, c, 1) * 2 + positive) * (t + 1) + level
    hist = np.bincount(cell.ravel(), minlength=b * c * 2 * (t + 1)).reshape(b, c, 2, t + 1)
    # Pixels at level > k, for every k: a reversed cumulative sum over the levels.
    at_least = np.cumsum(hist[..., ::-1], axis=-1)[..., ::-1][..., 1:]
    tp = at_least[:, :, 1]
    fp = at_least[:, :, 0]
    fn = hist[:, :, 1].sum(axis=-1, keepdims=True) - tp
    return np.stack([tp, fp, fn], axis=-1)


class BevIouAccumulator:
    """Streams samples into fixed-size TP/FP/FN counts; the IoUs come from :func:`bevfusion_ious`.

    Parameters
    ----------
    num_classes
        C of the (B, C, H, W) batches.
    thresholds
        (T,) ascending float32 thresholds.

    Examples
    --------
    >>> acc = BevIouAccumulator(num_classes=1, thresholds=np.array([0.5], np.float32))
    >>> acc.update(np.full((3, 1, 2, 2), 0.9, np.float32), np.ones((3, 1, 2, 2), bool)).shape
    (3, 1, 1, 3)
    >>> acc.counts().tp.tolist(), acc.counts().num_samples
    ([[12]], 3)
    """

    __slots__ = ("thresholds", "_exact", "_float32", "_num_samples")

    def __init__(self, num_classes: int, thresholds: np.ndarray = BEVFUSION_THRESHOLDS) -> None:
        self.thresholds = np.asarray(thresholds, dtype=np.float32)
        shape = (num_classes, len(self.thresholds), 3)
        self._exact = np.zeros(shape, dtype=np.int64)
        self._float32 = np.zeros(shape, dtype=np.float32)
        self._num_samples = 0

    def update(self, probs: np.ndarray, gt: np.ndarray) -> np.ndarray:
        """Add a (B, C, H, W) batch; returns its (B, C, T, 3) per-sample TP, FP, FN."""
        counts = per_sample_counts(probs, gt, self.thresholds)
        self._exact += counts.sum(axis=0)
        # One float32 rounding per sample, in sample order, as BEVFusion's `tp += ...`.
        running = np.concatenate([self._float32[None], counts.astype(np.float32)])
        self._float32 = np.add.accumulate(running, axis=0, dtype=np.float32)[-1]
        self._num_samples += len(counts)
        return counts

    def counts(self) -> SegmentationCounts:
        """A snapshot of the accumulated counts."""
        e, f = self._exact.copy(), self._float32.copy()
        return SegmentationCounts(
            self.thresholds.copy(), e[..., 0], e[..., 1], e[..., 2], f[..., 0], f[..., 1], f[..., 2], self._num_samples
        )


def bevfusion_ious(counts: SegmentationCounts) -> NDArray[np.float32]:
    """(C, T) float32 IoUs from BEVFusion's float32 counts, with its float32 arithmetic.

    Examples
    --------
    >>> acc = BevIouAccumulator(1, np.array([0.5], np.float32))
    >>> _ = acc.update(np.array([[[[0.9, 0.1]]]], np.float32), np.array([[[[True, True]]]]))
    >>> bevfusion_ious(acc.counts()).tolist()
    [[0.5]]
    """
    denominator = counts.tp32 + counts.fp32 + counts.fn32 + np.float32(IOU_EPSILON)
    ious: NDArray[np.float32] = (counts.tp32 / denominator).astype(np.float32)
    return ious


def exact_ious(counts: SegmentationCounts) -> np.ndarray:
    """(C, T) float64 IoUs from the exact counts: ``tp / (tp + fp + fn + 1e-7)``."""
    ious: np.ndarray = counts.tp / (counts.tp + counts.fp + counts.fn + IOU_EPSILON)
    return ious


@dataclass(frozen=True, slots=True)
class BevSegmentationResult:
    """Per-class IoU at the best threshold and mIoU, as BEVFusion reports them (fractions).

    Attributes
    ----------
    classes
        The C class names.
    counts
        The accumulated counts.
    ious
        (C, T) BEVFusion's float32 IoUs.
    """

    classes: tuple[str, ...]
    counts: SegmentationCounts
    ious: np.ndarray

    @classmethod
    def from_counts(cls, counts: SegmentationCounts, classes: Sequence[str]) -> BevSegmentationResult:
        if len(classes) != counts.tp.shape[0]:
            raise ValueError(f"{len(classes)} class names for {counts.tp.shape[0]} classes")
        return cls(tuple(classes), counts, bevfusion_ious(counts))

    def class_ious(self) -> np.ndarray:
        """(C,) float32 max over thresholds (``map/<class>/iou@max``)."""
        best: np.ndarray = self.ious.max(axis=1)
        return best

    def miou(self) -> float:
        """``map/mean/iou@max``: the float32 mean of the per-class maxima."""
        return float(np.mean(self.class_ious(), dtype=np.float32))

    def summary(self) -> dict[str, float]:
        """``miou`` and ``iou_<class>``, fractions (BEVFusion's float32 values)."""
        return {
            "miou": self.miou(),
            **{f"iou_{name}": float(v) for name, v in zip(self.classes, self.class_ious(), strict=True)},
        }

    def per_class(self) -> dict[str, dict[str, float]]:
        """Per class: ``iou@max``, the best threshold, each ``iou@0.35`` ... and the exact IoU."""
        exact = exact_ious(self.counts)
        out: dict[str, dict[str, float]] = {}
        for c, name in enumerate(self.classes):
            best = int(np.argmax(self.ious[c]))
            row = {
                "iou_max": float(self.ious[c, best]),
                "best_threshold": float(self.counts.thresholds[best]),
                "exact_iou_max": float(exact[c].max()),
            }
            row |= {
                f"iou_{t:.2f}".replace(".", "_"): float(v)
                for t, v in zip(self.counts.thresholds, self.ious[c], strict=True)
            }
            out[name] = row
        return out


def evaluate_bev_segmentation(
    probs: np.ndarray, gt: np.ndarray, classes: Sequence[str] = NUSCENES_MAP_CLASSES, batch_size: int = 64
) -> BevSegmentationResult:
    """Score (N, C, H, W) probabilities against (N, C, H, W) bool ground truth, in batches.

    Examples
    --------
    >>> gt = np.zeros((2, 6, 4, 4), bool); gt[:, 0, :2] = True
    >>> result = evaluate_bev_segmentation(np.where(gt, 0.6, 0.1).astype(np.float32), gt)
    >>> round(result.summary()["iou_drivable_area"], 6), round(result.miou(), 6)  # 5 empty classes score 0
    (1.0, 0.166667)
    """
    accumulator = BevIouAccumulator(gt.shape[1])
    for start in range(0, len(gt), batch_size):
        accumulator.update(probs[start : start + batch_size], gt[start : start + batch_size])
    return BevSegmentationResult.from_counts(accumulator.counts(), classes)


def iter_npz_batches(path: str | PathLike[str], key: str, batch_size: int = 32) -> Iterator[np.ndarray]:
    """Read ``key`` (an (N, ...) array) of an ``.npz`` in batches of samples, without loading it whole.

    Works for compressed and uncompressed archives (the member is streamed from the zip).

    Examples
    --------
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "a.npz"
    >>> np.savez_compressed(path, pred=np.arange(10.0).reshape(5, 2))
    >>> [b.shape for b in iter_npz_batches(path, "pred", batch_size=2)]
    [(2, 2), (2, 2), (1, 2)]
    """
    path = Path(path)
    try:
        archive = zipfile.ZipFile(path)
    except (FileNotFoundError, zipfile.BadZipFile) as exc:
        raise InputError(path, None, "an existing .npz archive", got=str(exc)) from None
    with archive, _open_member(archive, path, key) as member:
        try:  # a damaged member shows as a bad header, a CRC mismatch or a short read
            version = np.lib.format.read_magic(member)
            read_header = (
                np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            )
            shape, fortran_order, dtype = read_header(member)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise InputError(
                path, key, "a readable .npy array member", got=f"{type(exc).__name__}: {exc}"[:160]
            ) from None
        if fortran_order or dtype.hasobject or len(shape) < 1:
            raise InputError(path, key, "a C-ordered numeric (N, ...) array")
        per_sample = int(np.prod(shape[1:], dtype=np.int64))
        for start in range(0, shape[0], batch_size):
            n = min(batch_size, shape[0] - start)
            try:
                data = member.read(n * per_sample * dtype.itemsize)
                batch = np.frombuffer(data, dtype=dtype).reshape((n, *shape[1:]))
            except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
                raise InputError(
                    path, key, "a whole .npy array member", record=start, got=f"{type(exc).__name__}: {exc}"[:160]
                ) from None
            yield batch


def _open_member(archive: zipfile.ZipFile, path: Path, key: str) -> IO[bytes]:
    try:
        return archive.open(f"{key}.npy")
    except KeyError:
        raise InputError(path, key, f"an array named {key!r}", got=f"members {archive.namelist()}") from None


def evaluate_batches(
    batches: Iterable[tuple[np.ndarray, np.ndarray]], classes: Sequence[str], source: str | PathLike[str] | None = None
) -> tuple[BevSegmentationResult, np.ndarray]:
    """Stream ``(probs, gt)`` batches, each (B, C, H, W), through one accumulator.

    Returns the result and the (N, C, T, 3) per-sample counts; ``source`` names the input in errors.
    """
    accumulator: BevIouAccumulator | None = None
    per_sample = []
    for pred, gt in batches:
        if pred.ndim != 4 or pred.shape != gt.shape or pred.shape[1] != len(classes):
            raise InputError(
                source, "pred", f"(N, {len(classes)}, H, W) matching gt's shape", got=f"{pred.shape} vs gt {gt.shape}"
            )
        if (
            np.issubdtype(pred.dtype, np.floating) and not np.isfinite(pred).all()
        ):  # NaN fails every threshold: a silent miss
            raise InputError(
                source, "pred", "finite probabilities", got=f"{int((~np.isfinite(pred)).sum())} NaN or inf values"
            )
        accumulator = accumulator or BevIouAccumulator(len(classes))
        per_sample.append(accumulator.update(pred, gt))
    if accumulator is None:
        raise InputError(source, "gt", "at least one sample")
    return BevSegmentationResult.from_counts(accumulator.counts(), classes), np.concatenate(per_sample)


def evaluate_npz(
    pred_path: str | PathLike[str], gt_path: str | PathLike[str], classes: Sequence[str], batch_size: int = 32
) -> tuple[BevSegmentationResult, np.ndarray]:
    """Stream ``PRED.npz`` (``pred`` (N, C, H, W) float) against ``GT.npz`` (``gt`` (N, C, H, W) bool).

    Returns the result and the (N, C, T, 3) per-sample counts.
    """
    pairs = zip(
        iter_npz_batches(pred_path, "pred", batch_size), iter_npz_batches(gt_path, "gt", batch_size), strict=True
    )
    return evaluate_batches(pairs, classes, pred_path)
