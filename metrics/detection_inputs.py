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
one turned by ``ego_yaw``. AV2 evaluates in the ego frame of each sweep: av2's egovehicle
frame (x forward, y left, z up, origin at the rear axle), which is the dataset's ego frame of a
converted AV2 log (:mod:`cmmi_bench.adapters.av2` passes the cuboids through). Boxes, ground truth
and detections alike, are passed through: centre, size ``(l, w, h)``, and the quaternion of a
rotation about +z by the box yaw (av2 cuboids rotate about +z only). A sweep is
``(log_id, timestamp_ns)``: the sample's log name and ``timestamp_us * 1000``, exact for AV2,
whose sweep timestamps are whole microseconds (the adapter keeps the nanoseconds in the token).

Classes
-------
nuScenes ground truth takes its detection class from the source label as the devkit's
``category_to_detection_name`` does (:data:`cmmi_bench.core.taxonomy.NUSCENES_DETECTION_CLASSES`);
for other sources and for predictions, whose labels are unified categories, the ten
detection classes are the unified categories of the same name.

AV2 ground truth keeps the source label, the AV2 category (``REGULAR_VEHICLE``, ``BOX_TRUCK``,
...). A run predicts unified categories, each of which merges one or more AV2 categories
(:data:`cmmi_bench.core.taxonomy.AV2`); a detection is scored as the one AV2 competition category
of :data:`AV2_SCORED_AS` (car as ``REGULAR_VEHICLE``, truck as ``TRUCK``, ...). The other members
(``BOX_TRUCK``, ``LARGE_VEHICLE``, ``TRUCK_CAB``, the riders ``BICYCLIST`` / ``MOTORCYCLIST``, ...)
then find no detection and score AP 0: a model with the unified classes cannot name them.

Examples
--------
>>> from cmmi_bench.core.store import Dataset
>>> gt = nuscenes_ground_truth(Dataset("data_samples/synthetic"))   # doctest: +SKIP
>>> sorted(gt)                                                      # doctest: +SKIP
['bike_racks', 'ego_positions', 'results']
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import polars as pl

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_from_yaw, quaternion_to_matrix, rotate_2d, yaw_from_quaternion
from cmmi_bench.core.schema import SourceDataset
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.taxonomy import NUSCENES_DETECTION_CLASSES, Category
from cmmi_bench.metrics.av2_detection import DTS_COLUMNS, AV2Category
from cmmi_bench.metrics.nuscenes_detection import DetectionClass

_UNIFIED_DETECTION_CLASSES = {c.value: c.value for c in DetectionClass}
#: nuScenes' bicycle racks: the devkit drops bicycle boxes inside them.
BIKE_RACK_LABEL = "static_object.bicycle_rack"
_NUSCENES_SOURCES = (SourceDataset.nuscenes.value,)

#: The AV2 competition category a detection of each unified category is scored as: the member of
#: the unified category (:data:`cmmi_bench.core.taxonomy.AV2`) that carries its general sense;
#: barrier as ``BOLLARD``, the one of its two members (with ``CONSTRUCTION_BARREL``) annotated in
#: the real AV2 log of the tests' samples (676 bollards, no barrels). Unified categories without a
#: competition member (construction_vehicle, emergency_vehicle, other_vehicle, static_object) are
#: not scored.
AV2_SCORED_AS: Mapping[Category, AV2Category] = {
    Category.car: AV2Category.REGULAR_VEHICLE,
    Category.truck: AV2Category.TRUCK,
    Category.bus: AV2Category.BUS,
    Category.trailer: AV2Category.VEHICULAR_TRAILER,
    Category.motorcycle: AV2Category.MOTORCYCLE,
    Category.bicycle: AV2Category.BICYCLE,
    Category.pedestrian: AV2Category.PEDESTRIAN,
    Category.animal: AV2Category.DOG,
    Category.traffic_cone: AV2Category.CONSTRUCTION_CONE,
    Category.barrier: AV2Category.BOLLARD,
    Category.sign: AV2Category.SIGN,
    Category.other: AV2Category.WHEELED_DEVICE,
}
_AV2_NAME_OF = {unified.value: av2.value for unified, av2 in AV2_SCORED_AS.items()}


def _samples(dataset: Dataset, tokens: Sequence[str] | None, columns: Sequence[str]) -> pl.DataFrame:
    """``token`` and ``columns`` of the samples ``tokens`` (all by default); an unknown token is an error."""
    samples = dataset.scan("samples").select("token", *columns)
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


def _ego_poses(dataset: Dataset, tokens: Sequence[str] | None) -> pl.DataFrame:
    return _samples(dataset, tokens, ("dataset", "ego_translation", "ego_rotation"))


def _score(box: dict[str, Any], token: str, source: str) -> float:
    """A predicted box's detection score; a non-finite one is refused, naming the sample."""
    if not np.isfinite(box["score"]):
        raise InputError(source, "boxes.score", "a finite detection score", record=token, got=repr(box["score"]))
    return float(box["score"])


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
            row["detection_score"] = _score(box, token, source)
            row["attribute_name"] = ""
        results[token] = rows
    return {
        "meta": {"use_camera": True, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False},
        "results": results,
    }


def _av2_sweeps(dataset: Dataset, tokens: Sequence[str] | None) -> pl.DataFrame:
    """``token``, ``log_id`` and ``timestamp_ns`` (keyframe µs * 1000) of the samples ``tokens`` (all by default)."""
    frame = _samples(dataset, tokens, ("log_name", "timestamp_us"))
    return frame.select(
        "token",
        pl.col("log_name").alias("log_id"),
        (pl.col("timestamp_us").cast(pl.Int64) * 1000).alias("timestamp_ns"),
    )


def _av2_boxes(
    log_id: pl.Series,
    timestamp_ns: pl.Series,
    category: pl.Series,
    centre: np.ndarray,
    size: np.ndarray,
    yaw: np.ndarray,
) -> pl.DataFrame:
    """av2's sweep, category and box columns of N boxes: ``log_id``, ``timestamp_ns`` and
    ``category`` (N,), ``centre`` and ``size`` (N, 3) metres (size l, w, h), ``yaw`` (N,) radians."""
    q = quaternion_from_yaw(yaw).reshape(-1, 4)
    return pl.DataFrame(
        {
            "log_id": log_id.cast(pl.String),
            "timestamp_ns": timestamp_ns.cast(pl.Int64),
            "category": category.cast(pl.String),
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
        }
    )


def av2_ground_truth(dataset: Dataset, tokens: Sequence[str] | None = None) -> pl.DataFrame:
    """The dataset's boxes as an av2 ground-truth cuboid table (ego frame, av2 columns).

    Parameters
    ----------
    dataset
        A converted dataset.
    tokens
        The samples to evaluate (all by default); a token the dataset lacks is an error.

    Returns
    -------
    polars.DataFrame
        av2's ``GTS_COLUMNS``, one row per box: ``log_id`` the sample's log name,
        ``timestamp_ns`` its keyframe time, ``category`` the source label (the AV2 category for
        converted AV2 logs), centre and size passed through, the quaternion rebuilt from the yaw,
        ``num_interior_pts`` the box's lidar point count.
    """
    sweeps = _av2_sweeps(dataset, tokens)
    frame = (
        dataset.scan("boxes")
        .select("sample_token", "box_index", "source_label", "center", "size", "yaw", "num_lidar_points")
        .join(sweeps.lazy().rename({"token": "sample_token"}), on="sample_token", how="inner")
        .sort("sample_token", "box_index")
        .collect()
    )
    table = _av2_boxes(
        frame["log_id"],
        frame["timestamp_ns"],
        frame["source_label"],
        frame["center"].to_numpy().reshape(-1, 3),
        frame["size"].to_numpy().reshape(-1, 3),
        frame["yaw"].to_numpy(),
    )
    return table.with_columns(num_interior_pts=frame["num_lidar_points"].cast(pl.Int64))


def av2_detections(dataset: Dataset, predictions: pl.DataFrame, *, source: str = "predictions.parquet") -> pl.DataFrame:
    """A run's predicted boxes as an av2 detection table (``DTS_COLUMNS``), ego frame of each sweep.

    Parameters
    ----------
    dataset
        The converted dataset the run predicted (its samples name the sweeps).
    predictions
        The run's ``predictions.parquet`` table (``token``, ``boxes``); a token the dataset lacks
        is an error.
    source
        The file named in errors.

    Returns
    -------
    polars.DataFrame
        One row per box of a unified category in :data:`AV2_SCORED_AS`, named by its AV2
        category, with the box's centre, size and yaw passed through and its detection
        ``score``; the others are dropped. Empty (with av2's columns and dtypes) when no box
        is left.

    Examples
    --------
    A car and a construction vehicle (which no AV2 competition category stands for):

    >>> from pathlib import Path
    >>> import cmmi_bench
    >>> data = Dataset(Path(cmmi_bench.__file__).resolve().parents[1] / "data_samples" / "synthetic")
    >>> token = data.scan("samples").select("token").first().collect().item()
    >>> car = dict(center=[10.0, 2.0, 0.8], size=[4.5, 1.9, 1.6], yaw=0.0, velocity=[0.0, 0.0])
    >>> car.update(category="car", score=0.9)
    >>> run = pl.DataFrame({"token": [token], "boxes": [[car, car | {"category": "construction_vehicle"}]]})
    >>> dts = av2_detections(data, run)
    >>> dts["category"].to_list(), dts["tx_m"].to_list(), dts["qw"].to_list()
    (['REGULAR_VEHICLE'], [10.0], [1.0])
    """
    sweeps = _av2_sweeps(dataset, predictions["token"].to_list())
    sweep_of = dict(zip(sweeps["token"].to_list(), zip(sweeps["log_id"].to_list(), sweeps["timestamp_ns"].to_list())))
    columns: dict[str, list[Any]] = {k: [] for k in ("log_id", "timestamp_ns", "category", "center", "size", "yaw")}
    score: list[float] = []
    for token, boxes in zip(predictions["token"].to_list(), predictions["boxes"].to_list()):
        log_id, timestamp_ns = sweep_of[token]
        for box in boxes or []:
            scored_as = _AV2_NAME_OF.get(box["category"])
            if scored_as is None:
                continue
            for key, value in (("log_id", log_id), ("timestamp_ns", timestamp_ns), ("category", scored_as)):
                columns[key].append(value)
            for key in ("center", "size", "yaw"):
                columns[key].append(box[key])
            score.append(_score(box, token, source))
    table = _av2_boxes(
        pl.Series(columns["log_id"], dtype=pl.String),
        pl.Series(columns["timestamp_ns"], dtype=pl.Int64),
        pl.Series(columns["category"], dtype=pl.String),
        np.asarray(columns["center"], np.float64).reshape(-1, 3),
        np.asarray(columns["size"], np.float64).reshape(-1, 3),
        np.asarray(columns["yaw"], np.float64),
    )
    return table.with_columns(score=pl.Series(score, dtype=pl.Float64)).select(DTS_COLUMNS)


__all__ = [
    "AV2_SCORED_AS",
    "BIKE_RACK_LABEL",
    "av2_detections",
    "av2_ground_truth",
    "nuscenes_ground_truth",
    "nuscenes_results",
]
