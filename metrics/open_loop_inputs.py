"""nuScenes open-loop inputs from a converted dataset and a run's predictions.

:func:`cmmi_bench.metrics.open_loop.evaluate_open_loop` takes arrays in each convention's own
planning frame and grid layout. This module builds them from what the toolkit stores: the
run's 2 Hz trajectory and the dataset's logged ego future (the first 6 poses, 0.5 ... 3.0 s),
the agents' future boxes (``Box3D.future``) rasterised per future step, and the map's
boundary lines or drivable area.

Frames
------
Dataset trajectories are in the keyframe's ego frame (rear axle, x forward, y left).
``uniad``, ``stp3`` and ``vad`` plan from the LIDAR_TOP origin: waypoints and boxes are
shifted by the lidar's position in the ego frame (its ``sensor_to_ego`` translation, from
the sample's LiDAR sensor, ``LIDAR_TOP`` on nuScenes; 0 when there is none) and keep the ego's axes; the small
rotation between a real lidar's axes and the ego's, beyond the axis swap
:func:`~cmmi_bench.metrics.open_loop.to_reference_axes` makes, is ignored. ``bev-planner``
and ``omnidrive`` plan from the ego origin.

What the occupancy holds follows each reference (see :mod:`cmmi_bench.metrics.open_loop`):
vehicles (car, truck, bus, trailer, construction vehicle, motorcycle, bicycle), and for
``stp3`` / ``vad`` pedestrians too. Boxes are filled as rotated rectangles with
``cv2.fillPoly`` in the convention's (row, column) layout. The rasterisation of each
reference's own GT pipeline (UniAD's occupancy-flow labels, VAD's range filter) is not
reproduced, so numbers on converted nuScenes data follow these rules, not a copy of each
repository's cached labels.

Examples
--------
>>> from cmmi_bench.core.store import Dataset
>>> chunks = iter_open_loop_arrays(Dataset("data_samples/synthetic"), None, "uniad")   # doctest: +SKIP
>>> next(chunks).gt.shape                                                              # doctest: +SKIP
(60, 6, 2)
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np
import polars as pl
import shapely

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import LINE_LAYERS, MapLayer, Sample
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.metrics.open_loop import NUM_STEPS, ConventionSpec, GridLayout, RoadTest, convention_spec
from cmmi_bench.metrics.protocols import Convention

_VEHICLES = frozenset(
    {
        Category.car,
        Category.truck,
        Category.bus,
        Category.trailer,
        Category.construction_vehicle,
        Category.motorcycle,
        Category.bicycle,
    }
)
#: the agents each convention's occupancy holds
OCCUPANCY_CATEGORIES: dict[Convention, frozenset[Category]] = {
    Convention.UNIAD: _VEHICLES,
    Convention.STP3: _VEHICLES | {Category.pedestrian},
    Convention.VAD: _VEHICLES | {Category.pedestrian},
    Convention.BEV_PLANNER: _VEHICLES,
    Convention.OMNIDRIVE: _VEHICLES,
}
_LIDAR_ORIGIN = frozenset({Convention.UNIAD, Convention.STP3, Convention.VAD})


@dataclass(frozen=True, slots=True, eq=False)
class OpenLoopArrays:
    """The inputs of one convention for N samples.

    Attributes
    ----------
    tokens : the N sample tokens.
    pred, gt : (N, 6, 2) x forward / y left, metres, the convention's planning frame.
    gt_valid : (N, 6) bool.
    occupancy : (N, 6, H, W) bool in the convention's layout.
    road : (N, H, W) bool boundary (bev-planner) or drivable (omnidrive) mask, else ``None``.
    """

    tokens: tuple[str, ...]
    pred: np.ndarray
    gt: np.ndarray
    gt_valid: np.ndarray
    occupancy: np.ndarray
    road: np.ndarray | None


def _planning_origin(sample: Sample, convention: Convention) -> np.ndarray:
    lidar = sample.lidar
    if convention not in _LIDAR_ORIGIN or lidar is None:
        return np.zeros(2)
    return lidar.sensor_to_ego.translation[:2].copy()


def to_pixels(xy: np.ndarray, spec: ConventionSpec) -> np.ndarray:
    """(..., 2) x forward / y left (m) -> (..., 2) cv2 (x = column, y = row) pixel coordinates, float."""
    half = spec.grid_size * spec.resolution_m / 2.0
    forward, left = xy[..., 0], xy[..., 1]
    if spec.layout is GridLayout.ROWS_LEFT:  # row along +y (left), column along +x (forward)
        row, col = (left + half) / spec.resolution_m, (forward + half) / spec.resolution_m
    else:  # column along lidar +x (right); rows forward, or flipped (row 0 ahead) for VAD
        col = (-left + half) / spec.resolution_m
        row = (
            (forward + half) / spec.resolution_m
            if spec.layout is GridLayout.ROWS_FORWARD
            else (half - forward) / spec.resolution_m
        )
    return np.stack([col, row], axis=-1)


def _box_polygons(centres: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(K, 4, 2) corners of rotated rectangles: centres (K, 2), yaw (K,), size (K, 2) length, width."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[0.5, 0.5], [0.5, -0.5], [-0.5, -0.5], [-0.5, 0.5]])[None] * size[:, None, :]
    corners: np.ndarray = (
        np.stack(
            [
                c[:, None] * local[..., 0] - s[:, None] * local[..., 1],
                s[:, None] * local[..., 0] + c[:, None] * local[..., 1],
            ],
            axis=-1,
        )
        + centres[:, None, :]
    )
    return corners


def occupancy_grid(sample: Sample, spec: ConventionSpec, origin: np.ndarray) -> np.ndarray:
    """(6, H, W) bool: the sample's agents of the convention's categories at each future step."""
    grid = np.zeros((NUM_STEPS, spec.grid_size, spec.grid_size), np.uint8)
    keep = [b for b in sample.boxes if b.category in OCCUPANCY_CATEGORIES[spec.convention]]
    for step in range(NUM_STEPS):
        boxes = [b for b in keep if b.future.valid[step]]
        if not boxes:
            continue
        centres = np.array([b.future.poses[step, :2] for b in boxes]) - origin
        corners = _box_polygons(
            centres, np.array([b.future.poses[step, 2] for b in boxes]), np.array([b.size[:2] for b in boxes])
        )
        cv2.fillPoly(grid[step], list(np.round(to_pixels(corners, spec)).astype(np.int32)), 1)
    return grid.astype(bool)


def road_mask(dataset: Dataset, sample: Sample, spec: ConventionSpec, origin: np.ndarray) -> np.ndarray | None:
    """(H, W) bool boundary lines (bev-planner, 1 px) or drivable area (omnidrive), ``None`` otherwise."""
    if spec.road_test is RoadTest.NONE:
        return None
    half = spec.grid_size * spec.resolution_m / 2.0
    canvas = np.zeros((spec.grid_size, spec.grid_size), np.uint8)
    if sample.map_id is None:
        return canvas.astype(bool)
    layers = [MapLayer.road_boundary] if spec.road_test is RoadTest.BOUNDARY_BOX_HIT else [MapLayer.drivable_area]
    patch = shapely.box(-half, -half, half, half)
    for element in dataset.local_map(sample, radius=half * 1.5, layers=layers):
        geometry = shapely.transform(element.geometry, lambda xy: xy - origin).intersection(patch)
        parts = getattr(geometry, "geoms", [geometry])
        for part in parts:
            if part.is_empty:
                continue
            if element.layer in LINE_LAYERS:
                cv2.polylines(
                    canvas, [np.round(to_pixels(np.asarray(part.coords)[:, :2], spec)).astype(np.int32)], False, 1, 1
                )
            elif isinstance(part, shapely.Polygon):
                cv2.fillPoly(
                    canvas, [np.round(to_pixels(np.asarray(part.exterior.coords)[:, :2], spec)).astype(np.int32)], 1
                )
                for ring in part.interiors:
                    cv2.fillPoly(
                        canvas, [np.round(to_pixels(np.asarray(ring.coords)[:, :2], spec)).astype(np.int32)], 0
                    )
    return canvas.astype(bool)


def iter_open_loop_arrays(
    dataset: Dataset,
    predictions: pl.DataFrame | None,
    convention: Convention | str,
    *,
    chunk: int = 64,
    source: str = "predictions.parquet",
) -> Iterator[OpenLoopArrays]:
    """Every input of ``convention`` for the predicted samples, ``chunk`` samples at a time (the
    0.1 m grids of ``bev-planner`` / ``omnidrive`` hold 6 MB per sample).

    With ``predictions`` ``None`` the logged ego future is scored as the prediction (the
    expert's own score) on every sample of the dataset.
    """
    spec = convention_spec(convention)
    if predictions is None:
        tokens = dataset.scan("samples").select("token").collect()["token"].to_list()
        planned = None
    else:
        tokens = predictions["token"].to_list()
        trajectories = predictions["trajectory"].to_numpy()
        planned = {t: np.asarray(trajectories[i], dtype=np.float64).reshape(-1, 3)[:, :2] for i, t in enumerate(tokens)}
    for start in range(0, len(tokens), chunk):
        try:
            samples = dataset.samples(tokens[start : start + chunk])
        except KeyError as exc:
            raise InputError(source, "token", f"sample tokens of the dataset {dataset.root}", got=str(exc)) from None
        pred, gt, valid, occupancy, roads = [], [], [], [], []
        for sample in samples:
            origin = _planning_origin(sample, spec.convention)
            trajectory = sample.ego_future.poses[:, :2] if planned is None else planned[sample.token]
            pred.append(trajectory[:NUM_STEPS] - origin)
            gt.append(sample.ego_future.poses[:NUM_STEPS, :2] - origin)
            valid.append(sample.ego_future.valid[:NUM_STEPS])
            occupancy.append(occupancy_grid(sample, spec, origin))
            roads.append(road_mask(dataset, sample, spec, origin))
        yield OpenLoopArrays(
            tuple(s.token for s in samples),
            np.array(pred),
            np.array(gt),
            np.array(valid, bool),
            np.array(occupancy, bool),
            None if spec.road_test is RoadTest.NONE else np.array(roads, bool),
        )
