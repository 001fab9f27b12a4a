"""BEV rasterisation of vector maps and boxes: the segmentation ground truth BEVFusion trains and scores on.

This reproduces the ground truth of mit-han-lab/bevfusion's ``LoadBEVSegmentation``
(nuScenes-devkit ``NuScenesMap.get_map_mask``) from the toolkit's vector map schema, and the
Argoverse 2 variant the paper scores (:func:`rasterize_av2`). The BEV segmentation metric
(:mod:`cmmi_bench.metrics.bev_segmentation`) scores against these labels and the models'
data loader trains on them, so both use this one rasteriser.

The grid
--------
:class:`BevGrid` mirrors BEVFusion's ``xbound = ybound = [-50, 50, 0.5]``: a (200, 200) label
``label[c, i, j]`` in the grid frame (BEVFusion: the sample's lidar frame, its x and y axes),
where row ``i`` indexes **x** and column ``j`` indexes **y**, both increasing with the index.
Pixel ``(i, j)`` is the one whose integer raster coordinate is ``(u, v) = ((x + 50) * 2,
(y + 50) * 2)``, i.e. pixel ``i`` is centred at ``x = -50 + 0.5 i`` m (OpenCV fills the pixels
whose centres fall inside the rounded polygon). This is the devkit's ``(row = y, col = x)`` canvas
transposed, as BEVFusion transposes it.

The Argoverse 2 classes
-----------------------
The paper scores AV2 on CMGFA's six classes (Kuang et al., "CMGFA: A BEV Segmentation Model
Based on Cross-Modal Group-Mix Attention Feature Aggregator", IEEE RA-L 2024): drivable,
bicycle, vehicle, stop sign, pedestrian, bollard. Neither CMGFA's code nor an official AV2
BEV-segmentation tool is public (av2-api has none), so the label is defined here, after the
closest public precedent, BEVGen's AV2 layouts (Swerdlow et al., RA-L 2024: the log's
drivable-area polygons plus each annotation category's cuboid footprints, filled with OpenCV):

* ``drivable``: the map's :attr:`~cmmi_bench.core.schema.MapLayer.drivable_area` polygons (AV2's
  ``drivable_areas``), filled like BEVFusion's polygon layers.
* the five object classes: the ground footprints (length x width rectangle about the centre,
  turned by the yaw) of the sample's cuboids whose AV2 ``category`` (the box's
  ``source_label``) is listed in :data:`AV2_CLASS_CATEGORIES`, every annotated cuboid of the
  keyframe (no interior-point or visibility filter). ``vehicle`` is av2-api's ``VEHICLE``
  group (``av2.evaluation.detection.constants.LCA["VEHICLE"]``); the others are the AV2
  category of that name.

Both are filled on the BEVFusion grid above, in the same grid frame, with the same
clip-round-``cv2.fillPoly`` rule, so every footprint that meets the grid covers at least the
pixel of its rounded vertices (a 0.3 m bollard is not lost between pixel centres).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from cmmi_bench.core.geometry import box_corners_2d
from cmmi_bench.core.schema import Box3D, MapElement, MapLayer
from cmmi_bench.core.taxonomy import AV2_CLASSES, NUSCENES_MAP_CLASSES

#: ``cv2.polylines`` thickness (px) of divider lines in the devkit's rasteriser.
DIVIDER_THICKNESS_PX = 2


#: AV2 annotation categories whose cuboid footprints make each AV2 object class (see the module docstring).
AV2_CLASS_CATEGORIES: dict[str, tuple[str, ...]] = {
    "bicycle": ("BICYCLE",),
    "vehicle": (
        "REGULAR_VEHICLE",
        "LARGE_VEHICLE",
        "BUS",
        "BOX_TRUCK",
        "TRUCK",
        "VEHICULAR_TRAILER",
        "TRUCK_CAB",
        "SCHOOL_BUS",
        "ARTICULATED_BUS",
    ),
    "stop_sign": ("STOP_SIGN",),
    "pedestrian": ("PEDESTRIAN",),
    "bollard": ("BOLLARD",),
}


#: Map layers each nuScenes class is the union of (BEVFusion's ``mappings``).
NUSCENES_CLASS_LAYERS: dict[str, tuple[MapLayer, ...]] = {
    "drivable_area": (MapLayer.drivable_area,),
    "ped_crossing": (MapLayer.ped_crossing,),
    "walkway": (MapLayer.walkway,),
    "stop_line": (MapLayer.stop_line,),
    "carpark_area": (MapLayer.carpark,),
    "divider": (MapLayer.road_divider, MapLayer.lane_divider),
}


@dataclass(frozen=True, slots=True)
class BevGrid:
    """A BEV raster: ``(min, max, step)`` in metres along x (rows) and y (columns).

    Examples
    --------
    >>> BevGrid().shape
    (200, 200)
    """

    xbound: tuple[float, float, float] = (-50.0, 50.0, 0.5)
    ybound: tuple[float, float, float] = (-50.0, 50.0, 0.5)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows along x, columns along y), as BEVFusion's ``int(extent / step)``."""
        return int((self.xbound[1] - self.xbound[0]) / self.xbound[2]), int(
            (self.ybound[1] - self.ybound[0]) / self.ybound[2]
        )


def rasterize_map(
    elements: Sequence[MapElement], grid: BevGrid = BevGrid(), grid_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """BEVFusion's (6, H, W) bool nuScenes map label from vector map elements.

    Parameters
    ----------
    elements
        Map elements in one metric frame, e.g. a sample's ego frame (``Dataset.local_map``).
    grid
        The raster; its x/y are the axes of the grid frame.
    grid_pose
        ``(x, y, yaw)`` (m, m, rad) of the grid frame in the elements' frame. BEVFusion's grid
        frame is the lidar: pass the lidar's pose in the ego frame with ego-frame elements.

    Returns
    -------
    np.ndarray
        (6, H, W) bool in :data:`NUSCENES_MAP_CLASSES` order, ``label[c, i, j]`` with ``i`` along x and
        ``j`` along y (see the module docstring). Polygons are clipped to the grid, their vertices
        rounded to pixels and filled (holes cleared) per layer in element order; invalid polygons
        are skipped, as the devkit skips them (outside ``drivable_area``, where its clipping
        raises on them instead). Dividers (road_divider, lane_divider) are the clipped lines with vertices truncated
        to pixels, drawn 2 px thick.

    Examples
    --------
    >>> square = MapElement("m", "w", MapLayer.walkway, shapely.box(0.0, 0.0, 10.0, 5.0))
    >>> label = rasterize_map([square])
    >>> int(label[2].sum()), label[2][100:121, 100:111].all()  # 21 x 11 pixel centres in [0, 10] x [0, 5] m
    (231, np.True_)
    """
    frame = _RasterFrame(grid, grid_pose)
    by_layer: dict[MapLayer, list[shapely.Geometry]] = {}
    for element in elements:
        by_layer.setdefault(element.layer, []).append(element.geometry)

    labels = np.zeros((len(NUSCENES_MAP_CLASSES), *grid.shape), dtype=bool)
    for c, name in enumerate(NUSCENES_MAP_CLASSES):
        for layer in NUSCENES_CLASS_LAYERS[name]:
            if layer in (MapLayer.road_divider, MapLayer.lane_divider):
                canvas = frame.canvas()
                for geometry in by_layer.get(layer, []):
                    local = shapely.transform(geometry, frame.to_grid)
                    _draw_lines(canvas, shapely.transform(local.intersection(frame.patch), frame.to_pixels))
                labels[c] |= canvas.T.astype(bool)
            else:
                labels[c] |= frame.fill(by_layer.get(layer, []))
    return labels


def rasterize_av2(
    elements: Sequence[MapElement],
    boxes: Sequence[Box3D],
    grid: BevGrid = BevGrid(),
    grid_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> np.ndarray:
    """The (6, H, W) bool Argoverse 2 label in :data:`AV2_CLASSES` order (module docstring).

    Parameters
    ----------
    elements
        Map elements in one metric frame (a sample's ego frame); only ``drivable_area`` is used.
    boxes
        The sample's cuboids in that frame, ``source_label`` the AV2 category.
    grid, grid_pose
        As for :func:`rasterize_map`.

    Returns
    -------
    np.ndarray
        (6, H, W) bool, ``label[c, i, j]`` with ``i`` along x and ``j`` along y of the grid frame.

    Examples
    --------
    >>> car = Box3D("b", "t", "car", "REGULAR_VEHICLE", (10.0, 0.0, 0.8), (4.0, 2.0, 1.6), 0.0, (0.0, 0.0))
    >>> label = rasterize_av2([], [car])
    >>> int(label[2].sum()), label[2][116:125, 98:103].all()  # 9 x 5 pixel centres in [8, 12] x [-1, 1] m
    (45, np.True_)
    """
    frame = _RasterFrame(grid, grid_pose)
    labels = np.zeros((len(AV2_CLASSES), *grid.shape), dtype=bool)
    labels[0] = frame.fill([e.geometry for e in elements if e.layer is MapLayer.drivable_area])
    for c, name in enumerate(AV2_CLASSES[1:], start=1):
        chosen = [b for b in boxes if b.source_label in AV2_CLASS_CATEGORIES[name]]
        if chosen:
            corners = box_corners_2d(
                np.array([b.center[:2] for b in chosen]),
                [b.size[0] for b in chosen],
                [b.size[1] for b in chosen],
                [b.yaw for b in chosen],
            )
            labels[c] = frame.fill(list(shapely.polygons(corners)))
    return labels


class _RasterFrame:
    """The grid frame of a :class:`BevGrid` placed at ``grid_pose``: frame changes and polygon filling."""

    def __init__(self, grid: BevGrid, grid_pose: tuple[float, float, float]) -> None:
        self.rows, self.cols = grid.shape
        self.x0, x1, _ = grid.xbound
        self.y0, y1, _ = grid.ybound
        self.patch = shapely.box(self.x0, self.y0, x1, y1)
        self.scale_x, self.scale_y = self.rows / (x1 - self.x0), self.cols / (y1 - self.y0)
        self.x, self.y, yaw = grid_pose
        self.cos, self.sin = np.cos(yaw), np.sin(yaw)

    def to_grid(self, points: np.ndarray) -> np.ndarray:
        dx, dy = points[:, 0] - self.x, points[:, 1] - self.y
        return np.column_stack([self.cos * dx + self.sin * dy, -self.sin * dx + self.cos * dy])

    def to_pixels(self, points: np.ndarray) -> np.ndarray:
        return np.column_stack([(points[:, 0] - self.x0) * self.scale_x, (points[:, 1] - self.y0) * self.scale_y])

    def canvas(self) -> np.ndarray:
        """An empty (W, H) uint8 canvas: the devkit's (row = y, col = x) layout."""
        return np.zeros((self.cols, self.rows), dtype=np.uint8)

    def fill(self, geometries: Sequence[shapely.Geometry]) -> np.ndarray:
        """(H, W) bool: the polygons (and polygon parts) filled in order on one canvas, invalid ones skipped."""
        canvas = self.canvas()
        for geometry in geometries:
            local = shapely.transform(geometry, self.to_grid)
            for part in getattr(local, "geoms", [local]):
                if not part.is_valid:
                    continue
                _fill_polygons(canvas, shapely.transform(part.intersection(self.patch), self.to_pixels))
        return canvas.T.astype(bool)


def _polygon_parts(geometry: shapely.Geometry) -> list[shapely.Polygon]:
    if isinstance(geometry, shapely.Polygon):
        return [] if geometry.is_empty else [geometry]
    return [p for g in getattr(geometry, "geoms", []) for p in _polygon_parts(g)]


def _fill_polygons(canvas: np.ndarray, geometry: shapely.Geometry) -> None:
    polygons = _polygon_parts(geometry)
    if not polygons:
        return
    exteriors = [np.asarray(p.exterior.coords).round().astype(np.int32) for p in polygons]
    interiors = [np.asarray(r.coords).round().astype(np.int32) for p in polygons for r in p.interiors]
    cv2.fillPoly(canvas, exteriors, 1)
    if interiors:
        cv2.fillPoly(canvas, interiors, 0)


def _line_parts(geometry: shapely.Geometry) -> list[shapely.LineString]:
    if isinstance(geometry, shapely.LineString):
        return [] if geometry.is_empty else [geometry]
    return [p for g in getattr(geometry, "geoms", []) for p in _line_parts(g)]


def _draw_lines(canvas: np.ndarray, geometry: shapely.Geometry) -> None:
    for line in _line_parts(geometry):
        cv2.polylines(
            canvas, [np.asarray(line.coords).astype(np.int32).reshape(-1, 1, 2)], False, 1, DIVIDER_THICKNESS_PX
        )
