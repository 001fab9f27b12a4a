"""Detection-evaluator inputs from a converted dataset and from a model run.

The nuScenes and Argoverse 2 evaluators read their official file formats. This module
builds the same inputs from what this toolkit writes instead: ground truth from a converted
dataset's ``boxes`` table, and detections from a run's ``predictions.parquet``, so that
``cmmi-bench eval nuscenes-det --gt DATASET --pred RUN/predictions.parquet`` works on any
converted source.

Frames
------
A dataset stores boxes in each keyframe's ego frame (rear axle, yaw counter-clockwise);
nuScenes evaluates in the global frame. Centres go back through the full ego pose
(the inverse of :func:`cmmi_bench.core.geometry.points_to_frame`). Headings and velocities go back through
the ego *yaw* only, the inverse of how the adapters bring them into the ego frame: nuScenes
annotations rotate about +z only, so a global box quaternion is rebuilt as
``quaternion_from_yaw(ego_yaw + box_yaw)`` exactly, and a global (vx, vy) as the ego-frame
one turned by ``ego_yaw``. AV2 boxes are natively in the ego frame and are passed through.

Classes
-------
nuScenes ground truth takes its detection class from the source label as the devkit's
``category_to_detection_name`` does (:data:`cmmi_bench.core.taxonomy.NUSCENES_DETECTION_CLASSES`);
for other sources and for predictions, whose labels are unified categories, the ten
detection classes are the unified categories of the same name.

Examples
--------
>>> from cmmi_bench.core.store import Dataset
>>> gt = nuscenes_ground_truth(Dataset("data_samples/synthetic"))   # doctest: +SKIP
>>> sorted(gt)                                                      # doctest: +SKIP
['bike_racks', 'ego_positions', 'results']
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import polars as pl

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_from_yaw, quaternion_to_matrix, rotate_2d, yaw_from_quaternion
from cmmi_bench.core.schema import SourceDataset
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.taxonomy import NUSCENES_DETECTION_CLASSES
from cmmi_bench.metrics.nuscenes_detection import DetectionClass

_UNIFIED_DETECTION_CLASSES = {c.value: c.value for c in DetectionClass}
#: nuScenes' bicycle racks: the devkit drops bicycle boxes inside them.
BIKE_RACK_LABEL = "static_object.bicycle_rack"
_NUSCENES_SOURCES = (SourceDataset.nuscenes.value,)


def _ego_poses(dataset: Dataset, tokens: Sequence[str] | None) -> pl.DataFrame:
    samples = dataset.scan("samples").select("token", "dataset", "ego_translation", "ego_rotation")
    if tokens is not None:
        samples = samples.filter(pl.col("token").is_in(pl.Series(list(tokens)).implode()))
    frame = samples.collect()
    if tokens is not None and frame.height != len(set(tokens)):
        missing = sorted(set(tokens) - set(frame["token"].to_list()))
        raise InputError(
            dataset.root,
            "token",
            "sample tokens of this dataset",
            record=missing[0],
            got=f"{len(missing)} unknown tokens",
        )
    return frame


def _to_global(
    translation: np.ndarray, rotation: np.ndarray, center: np.ndarray, yaw: np.ndarray, velocity: np.ndarray
) -> tuple[np.ndarray, ...]:
    """Per-box ego poses (N, 3)/(N, 4) and ego-frame centres, yaws, velocities -> global ones."""
    rot = quaternion_to_matrix(rotation).reshape(-1, 3, 3)
    centre_global = np.einsum("nij,nj->ni", rot, center) + translation
    ego_yaw = yaw_from_quaternion(rotation)
    return centre_global, quaternion_from_yaw(ego_yaw + yaw), rotate_2d(velocity, ego_yaw)


def _box_rows(
    sample_token: str,
    translation: np.ndarray,
    size_lwh: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    names: list[str],
) -> list[dict[str, Any]]:
    return [
        {
            "sample_token": sample_token,
            "translation": translation[i].tolist(),
            "size": [float(size_lwh[i, 1]), float(size_lwh[i, 0]), float(size_lwh[i, 2])],  # nuScenes: w, l, h
            "rotation": rotation[i].tolist(),
            "velocity": velocity[i].tolist(),
            "detection_name": names[i],
        }
        for i in range(len(names))
    ]


def nuscenes_ground_truth(dataset: Dataset, tokens: Sequence[str] | None = None) -> dict[str, Any]:
    """The dataset's boxes as a nuScenes EvalBoxes-style ground-truth object.

    Parameters
    ----------
    dataset
        A converted dataset.
    tokens
        The samples to evaluate (all by default); a token the dataset lacks is an error.

    Returns
    -------
    dict
        ``{"results": {token: [box, ...]}, "ego_positions": {token: [x, y, z]},
        "bike_racks": {token: [rack, ...]}}`` in the global frame, each box with
        ``ego_translation``, ``num_pts`` (lidar + radar, -1 when unknown),
        ``attribute_name`` and ``detection_name``: what
        :meth:`cmmi_bench.metrics.nuscenes_detection.GroundTruth.from_json` reads.
    """
    poses = _ego_poses(dataset, tokens)
    boxes = (
        dataset.scan("boxes")
        .select(
            "sample_token",
            "box_index",
            "source_label",
            "category",
            "center",
            "size",
            "yaw",
            "velocity",
            "num_lidar_points",
            "num_radar_points",
            "attribute",
        )
        .join(poses.lazy().rename({"token": "sample_token"}), on="sample_token", how="inner")
        .sort("sample_token", "box_index")
        .collect()
    )
    translation = boxes["ego_translation"].to_numpy().reshape(-1, 3)
    centre, rotation, velocity = _to_global(
        translation,
        boxes["ego_rotation"].to_numpy().reshape(-1, 4),
        boxes["center"].to_numpy().reshape(-1, 3),
        boxes["yaw"].to_numpy(),
        boxes["velocity"].to_numpy().reshape(-1, 2),
    )
    size = boxes["size"].to_numpy().reshape(-1, 3)
    lidar, radar = boxes["num_lidar_points"].to_numpy(), boxes["num_radar_points"].to_numpy()
    num_pts = np.where((lidar < 0) | (radar < 0), -1, lidar + radar)
    is_nuscenes = np.isin(boxes["dataset"].to_numpy(), _NUSCENES_SOURCES)
    labels, categories = boxes["source_label"].to_list(), boxes["category"].to_list()
    names = [
        NUSCENES_DETECTION_CLASSES.get(label) if nus else _UNIFIED_DETECTION_CLASSES.get(cat)
        for label, cat, nus in zip(labels, categories, is_nuscenes)
    ]
    rack = np.array([label == BIKE_RACK_LABEL for label in labels], bool) & is_nuscenes

    results: dict[str, list[dict[str, Any]]] = {t: [] for t in poses["token"].to_list()}
    racks: dict[str, list[dict[str, Any]]] = {}
    sample_tokens = boxes["sample_token"].to_list()
    attributes = boxes["attribute"].to_list()
    for i, token in enumerate(sample_tokens):
        if rack[i]:
            racks.setdefault(token, []).append(
                {
                    "translation": centre[i].tolist(),
                    "size": [float(size[i, 1]), float(size[i, 0]), float(size[i, 2])],
                    "rotation": rotation[i].tolist(),
                }
            )
        name = names[i]
        if name is None:
            continue
        (row,) = _box_rows(token, centre[i : i + 1], size[i : i + 1], rotation[i : i + 1], velocity[i : i + 1], [name])
        row["ego_translation"] = (centre[i] - translation[i]).tolist()
        row["num_pts"] = int(num_pts[i])
        row["attribute_name"] = attributes[i]
        row["detection_score"] = -1.0
        results[token].append(row)
    ego_positions = dict(zip(poses["token"].to_list(), poses["ego_translation"].to_numpy().reshape(-1, 3).tolist()))
    return {"results": results, "ego_positions": ego_positions, "bike_racks": racks}


def nuscenes_results(
    dataset: Dataset, predictions: pl.DataFrame, *, source: str = "predictions.parquet"
) -> dict[str, Any]:
    """A run's predicted boxes (ego frame) as an official nuScenes results object (global frame).

    Boxes of unified categories outside the ten detection classes are dropped; the attribute
    is left empty (the toolkit's models predict none, so AAE is computed against '' as the
    devkit would for a results file without attributes).
    """
    poses = _ego_poses(dataset, predictions["token"].to_list())
    pose_of = {t: i for i, t in enumerate(poses["token"].to_list())}
    all_t = poses["ego_translation"].to_numpy().reshape(-1, 3)
    all_q = poses["ego_rotation"].to_numpy().reshape(-1, 4)
    results: dict[str, list[dict[str, Any]]] = {}
    for token, boxes in zip(predictions["token"].to_list(), predictions["boxes"].to_list()):
        boxes = [b for b in (boxes or []) if b["category"] in _UNIFIED_DETECTION_CLASSES]
        if not boxes:
            results[token] = []
            continue
        n = len(boxes)
        i = pose_of[token]
        centre, rotation, velocity = _to_global(
            np.repeat(all_t[i : i + 1], n, axis=0),
            np.repeat(all_q[i : i + 1], n, axis=0),
            np.array([b["center"] for b in boxes], np.float64),
            np.array([b["yaw"] for b in boxes], np.float64),
            np.array([b["velocity"] for b in boxes], np.float64),
        )
        rows = _box_rows(
            token,
            centre,
            np.array([b["size"] for b in boxes], np.float64),
            rotation,
            velocity,
            [b["category"] for b in boxes],
        )
        for row, box in zip(rows, boxes):
            if not np.isfinite(box["score"]):
                raise InputError(
                    source, "boxes.score", "a finite detection score", record=token, got=repr(box["score"])
                )
            row["detection_score"] = float(box["score"])
            row["attribute_name"] = ""
        results[token] = rows
    return {
        "meta": {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False},
        "results": results,
    }


def av2_ground_truth(dataset: Dataset) -> pl.DataFrame:
    """The dataset's boxes as an av2 ground-truth cuboid table (ego frame, av2 columns).

    ``log_id`` is the sample's log name, ``timestamp_ns`` its keyframe time, ``category`` the
    source label (the AV2 category for converted AV2 logs), the quaternion rebuilt from the
    yaw (AV2 cuboids rotate about +z only).
    """
    frame = (
        dataset.scan("boxes")
        .select("sample_token", "source_label", "center", "size", "yaw", "num_lidar_points")
        .join(
            dataset.scan("samples").select(pl.col("token").alias("sample_token"), "log_name", "timestamp_us"),
            on="sample_token",
        )
        .collect()
    )
    centre, size = frame["center"].to_numpy().reshape(-1, 3), frame["size"].to_numpy().reshape(-1, 3)
    q = quaternion_from_yaw(frame["yaw"].to_numpy())
    return pl.DataFrame(
        {
            "log_id": frame["log_name"],
            "timestamp_ns": frame["timestamp_us"] * 1000,
            "category": frame["source_label"],
            "tx_m": centre[:, 0],
            "ty_m": centre[:, 1],
            "tz_m": centre[:, 2],
            "length_m": size[:, 0],
            "width_m": size[:, 1],
            "height_m": size[:, 2],
            "qw": q[:, 0],
            "qx": q[:, 1],
            "qy": q[:, 2],
            "qz": q[:, 3],
            "num_interior_pts": frame["num_lidar_points"].cast(pl.Int64),
        }
    )


__all__ = ["BIKE_RACK_LABEL", "av2_ground_truth", "nuscenes_ground_truth", "nuscenes_results"]
