"""BEV segmentation inputs from a converted dataset and a run's BEV probability arrays.

Ground truth follows BEVFusion's protocol on the dataset's own vector map:
:func:`~cmmi_bench.core.rasterize.rasterize_map` of the sample's local map on the
200 x 200, 0.5 m grid in the sample's lidar frame (its LiDAR sensor's pose in the ego frame,
as BEVFusion's lidar-aligned patch; the ego frame when there is no such sensor). With the
Argoverse 2 classes (``ClassSet.av2``, an AV2 dataset only) it is
:func:`~cmmi_bench.core.rasterize.rasterize_av2` of the local map's drivable area and
the sample's boxes on that same grid (AV2 sweeps are in the egovehicle frame, so the grid is the
ego frame there); the definition and its sources are in
:mod:`cmmi_bench.metrics.bev_segmentation`.

A run stores one ``(C, H, W)`` array per sample on its own grid (``run.json``'s ``bev_seg``:
extent, resolution, ``row i along +x, column j along +y`` in the ego frame, cell ``i``
covering ``[x_min + i res, x_min + (i + 1) res)``). Each ground-truth pixel centre is moved into
the ego frame and the run's probabilities are sampled there bilinearly (between cell centres,
clamped at the border cells); pixels outside the run's extent get probability 0, so a model
that predicts a smaller area than BEVFusion's loses recall there rather than being excused.
The run must predict every class of the evaluated set (by name, in any order).

Examples
--------
>>> from cmmi_bench.core.store import Dataset
>>> pairs = iter_run_batches(Dataset("data_samples/synthetic"), "runs/demo/synthetic/runs/cmmi")  # doctest: +SKIP
>>> probs, gt = next(pairs)                                                                        # doctest: +SKIP
>>> probs.shape, gt.shape                                                                          # doctest: +SKIP
((32, 6, 200, 200), (32, 6, 200, 200))
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import yaw_from_quaternion
from cmmi_bench.core.predictions import read_predictions, read_run
from cmmi_bench.core.rasterize import BevGrid, rasterize_av2, rasterize_map
from cmmi_bench.core.schema import Sample, SourceDataset
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.taxonomy import CLASS_NAMES, ClassSet


def grid_pose(sample: Sample) -> tuple[float, float, float]:
    """``(x, y, yaw)`` of the ground-truth grid frame in the ego frame: the lidar's, else the ego's."""
    lidar = sample.lidar
    if lidar is None:
        return 0.0, 0.0, 0.0
    t = lidar.sensor_to_ego.translation
    return float(t[0]), float(t[1]), float(yaw_from_quaternion(lidar.sensor_to_ego.rotation))


def ground_truth(
    dataset: Dataset, sample: Sample, grid: BevGrid = BevGrid(), classes: ClassSet = ClassSet.nuscenes
) -> np.ndarray:
    """(6, H, W) bool label of ``sample`` in ``CLASS_NAMES[classes]`` order.

    ``nuscenes``: BEVFusion's map label; ``av2``: the Argoverse 2 label (drivable area and cuboid
    footprints), for Argoverse 2 samples only (:class:`InputError` otherwise).
    """
    if classes is ClassSet.av2 and sample.dataset is not SourceDataset.av2:
        raise InputError(
            dataset.root,
            "samples.dataset",
            "an Argoverse 2 dataset for the av2 classes",
            record=sample.token,
            got=sample.dataset.value,
        )
    half = max(abs(v) for v in (*grid.xbound[:2], *grid.ybound[:2]))
    elements = dataset.local_map(sample, radius=half * 1.5 + 5.0) if sample.map_id is not None else []
    if classes is ClassSet.av2:
        return rasterize_av2(elements, sample.boxes, grid, grid_pose(sample))
    return rasterize_map(elements, grid, grid_pose(sample))


def resample(probs: np.ndarray, info: Mapping[str, Any], grid: BevGrid, pose: tuple[float, float, float]) -> np.ndarray:
    """(C, h, w) run probabilities -> (C, H, W) float32 on ``grid`` placed at ``pose`` (ego frame)."""
    rows, cols = grid.shape
    x = grid.xbound[0] + grid.xbound[2] * np.arange(rows)  # pixel centres in the grid frame
    y = grid.ybound[0] + grid.ybound[2] * np.arange(cols)
    gx, gy = np.meshgrid(x, y, indexing="ij")
    px, py, yaw = pose
    c, s = np.cos(yaw), np.sin(yaw)
    ex, ey = px + c * gx - s * gy, py + s * gx + c * gy  # into the ego frame
    res = float(info["resolution"])
    fi = (ex - float(info["x_min"])) / res - 0.5  # fractional cell index, 0 at the first cell centre
    fj = (ey - float(info["y_min"])) / res - 0.5
    h, w = probs.shape[1:]
    inside = (ex >= info["x_min"]) & (ex < info["x_max"]) & (ey >= info["y_min"]) & (ey < info["y_max"])
    fi, fj = np.clip(fi, 0, h - 1), np.clip(fj, 0, w - 1)
    i0, j0 = np.floor(fi).astype(np.int64), np.floor(fj).astype(np.int64)
    i1, j1 = np.minimum(i0 + 1, h - 1), np.minimum(j0 + 1, w - 1)
    di, dj = (fi - i0)[None], (fj - j0)[None]
    p = probs.astype(np.float32)
    out = (
        p[:, i0, j0] * (1 - di) * (1 - dj)
        + p[:, i1, j0] * di * (1 - dj)
        + p[:, i0, j1] * (1 - di) * dj
        + p[:, i1, j1] * di * dj
    )
    return np.where(inside[None], out, 0.0).astype(np.float32)


def _class_order(info: Mapping[str, Any], classes: Sequence[str], path: Path) -> list[int]:
    names = list(info.get("classes", []))
    missing = [c for c in classes if c not in names]
    if missing:
        raise InputError(path, "bev_seg.classes", f"BEV probabilities for {', '.join(classes)}", got=f"classes {names}")
    return [names.index(c) for c in classes]


def iter_run_batches(
    dataset: Dataset, run: str | Path, grid: BevGrid = BevGrid(), batch: int = 32, classes: ClassSet = ClassSet.nuscenes
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(probs, gt)`` batches, each (B, 6, H, W) in ``CLASS_NAMES[classes]`` order, for every predicted sample with a
    BEV array."""
    run_dir = Path(run)
    run_dir = run_dir.parent if run_dir.is_file() else run_dir
    info = read_run(run_dir).get("bev_seg")
    if not info:
        raise InputError(run_dir / "run.json", "bev_seg", "the grid and classes of the run's BEV segmentation arrays")
    order = _class_order(info, CLASS_NAMES[classes], run_dir / "run.json")
    frame = read_predictions(run_dir).filter(pl.col("bev_seg_path").is_not_null())
    if frame.height == 0:
        raise InputError(
            run_dir / "predictions.parquet", "bev_seg_path", "at least one sample with a BEV segmentation array"
        )
    tokens, paths = frame["token"].to_list(), frame["bev_seg_path"].to_list()
    for start in range(0, len(tokens), batch):
        probs, labels = [], []
        for sample, rel in zip(dataset.samples(tokens[start : start + batch]), paths[start : start + batch]):
            path = run_dir / rel
            try:
                array = np.load(path)
            except (OSError, ValueError) as exc:
                raise InputError(path, None, "a (C, H, W) .npy array", record=sample.token, got=str(exc)) from None
            if array.ndim != 3 or list(array.shape) != list(info.get("shape", array.shape)):
                raise InputError(path, None, f"shape {info.get('shape')}", record=sample.token, got=str(array.shape))
            probs.append(resample(array[order], info, grid, grid_pose(sample)))
            labels.append(ground_truth(dataset, sample, grid, classes))
        yield np.stack(probs), np.stack(labels)
