"""What the synthetic LiDAR sees of the ground: the reflectivity of the map's surfaces around the ego.

A roof LiDAR tells the road from what lies beside it by intensity: asphalt returns little of
the pulse, concrete and vegetation more, and retro-reflective paint the most, which is how
LiDAR-based planners see lane markings and road edges. The synthetic world's ground is a flat
plane, so without this every ground return would have the same intensity and the LiDAR would
show nothing of the road; only the camera would.

The map's ground surfaces are painted into a raster in the ego frame, in the order the camera
paints them (:data:`cmmi_bench.synth.markings.GROUND_AREA_LAYERS`, then zebra stripes, stop
lines and the painted lines, each later surface covering the earlier ones), so the LiDAR and
the camera agree on what lies where; ground outside every surface is off-road. The raster
holds each surface's reflectivity at normal incidence (0..255, the scale of
:data:`cmmi_bench.synth.lidar.CATEGORY_REFLECTIVITY`); the LiDAR multiplies it by the cosine of
the incidence angle.

Layout: ``(H, W)``, **row i along +x** (forward), **column j along +y** (left), pixel ``(i, j)``
covering ``x in [-half + i res, -half + (i + 1) res)`` and likewise in y: the layout of
:class:`cmmi_bench.models.refine.BevGridSpec`.

Examples
--------
>>> import shapely
>>> from cmmi_bench.core.schema import MapElement, MapLayer
>>> road = MapElement("m", "road", MapLayer.drivable_area, shapely.box(-50, -4, 50, 4))
>>> ground = rasterize_ground([road], half_extent_m=20.0, resolution_m=0.5)
>>> ground.reflectivity.shape
(80, 80)
>>> ground.at(np.array([[10.0, 0.0], [10.0, 8.0], [100.0, 0.0]])).tolist()  # road, verge, beyond the raster
[12.0, 45.0, 45.0]
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.schema import MapElement, MapLayer
from cmmi_bench.synth.markings import GROUND_AREA_LAYERS, PAINTED_LINE_LAYERS, marking_quads, zebra_stripes

#: Reflectivity (0..255 intensity at normal incidence) of ground outside every mapped surface:
#: grass and soil, which return more of a near-infrared pulse than asphalt does.
OFF_ROAD_REFLECTIVITY = 45
#: Reflectivity of each mapped ground area.
AREA_REFLECTIVITY: Mapping[MapLayer, int] = MappingProxyType(
    {
        MapLayer.walkway: 28,  # concrete
        MapLayer.carpark: 12,  # asphalt
        MapLayer.drivable_area: 12,
        MapLayer.intersection: 12,
    }
)
#: Reflectivity of road paint (lines, zebra stripes, stop lines): retro-reflective beads.
PAINT_REFLECTIVITY = 80
#: Sub-pixel bits of the polygon fill (OpenCV takes fixed-point vertices).
_SHIFT = 4


@dataclass(frozen=True)
class GroundRaster:
    """The ground's reflectivity around the ego.

    Attributes
    ----------
    reflectivity
        ``(H, W)`` uint8 reflectivity at normal incidence, row i along +x, column j along +y
        (module docstring).
    half_extent_m
        The raster covers ``[-half_extent_m, half_extent_m)`` in x and y, ego frame, metres.
    resolution_m
        Side of a pixel, metres.
    """

    reflectivity: NDArray[np.uint8]
    half_extent_m: float
    resolution_m: float

    def at(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(N,)`` reflectivity at ``(N, 2)`` ego-frame ground points (metres); off-road outside the raster."""
        index = np.floor((xy + self.half_extent_m) / self.resolution_m).astype(np.int64)
        size = self.reflectivity.shape[0]
        inside = ((index >= 0) & (index < size)).all(axis=1)
        out = np.full(len(xy), float(OFF_ROAD_REFLECTIVITY))
        out[inside] = self.reflectivity[index[inside, 0], index[inside, 1]]
        return out


def rasterize_ground(elements: Sequence[MapElement], *, half_extent_m: float, resolution_m: float) -> GroundRaster:
    """Paint the ground surfaces of ``elements`` (geometry in the **ego frame**, metres) into a :class:`GroundRaster`.

    Parameters
    ----------
    elements
        Map elements around the ego, in its frame (areas: walkway, carpark, drivable area,
        intersection, crossings, stop lines; lines: road boundary, lane and road dividers).
        Other layers are ignored.
    half_extent_m, resolution_m
        The raster's half side and pixel side, metres; ``2 half_extent_m / resolution_m``
        must be a whole number.

    Returns
    -------
    GroundRaster
    """
    size = round(2.0 * half_extent_m / resolution_m)
    if size <= 0 or abs(size * resolution_m - 2.0 * half_extent_m) > 1e-6:
        raise ValueError(
            f"2 * half_extent_m / resolution_m must be a positive whole number, got {half_extent_m}, {resolution_m}"
        )
    raster = np.full((size, size), OFF_ROAD_REFLECTIVITY, dtype=np.uint8)
    scale = (1 << _SHIFT) / resolution_m

    def to_pixels(xy: NDArray[np.float64]) -> NDArray[np.int32]:
        # OpenCV points are (column, row) = (y, x) in fixed point; pixel centres sit at (xy + half) / res - 1/2.
        return np.round((xy[..., ::-1] + half_extent_m) * scale - (1 << (_SHIFT - 1))).astype(np.int32)

    by_layer: dict[MapLayer, list[shapely.Geometry]] = {}
    for element in elements:
        by_layer.setdefault(element.layer, []).append(element.geometry)

    def polygons(layer: MapLayer) -> list[shapely.Polygon]:
        return [
            p
            for g in by_layer.get(layer, [])
            for p in shapely.get_parts(g)
            if isinstance(p, shapely.Polygon) and not p.is_empty
        ]

    def fill_polygons(items: Sequence[shapely.Polygon], value: int) -> None:
        for poly in items:  # one call per polygon: its holes are even-odd holes of its own rings only
            rings = [to_pixels(shapely.get_coordinates(r)[:-1]) for r in (poly.exterior, *poly.interiors)]
            cv2.fillPoly(raster, rings, value, cv2.LINE_8, _SHIFT)

    for layer in GROUND_AREA_LAYERS:
        fill_polygons(polygons(layer), AREA_REFLECTIVITY[layer])
    fill_polygons([s for c in polygons(MapLayer.ped_crossing) for s in zebra_stripes(c)], PAINT_REFLECTIVITY)
    fill_polygons(polygons(MapLayer.stop_line), PAINT_REFLECTIVITY)
    for layer, width_m, dash_m, gap_m in PAINTED_LINE_LAYERS:
        lines = [p for g in by_layer.get(layer, []) for p in shapely.get_parts(g) if isinstance(p, shapely.LineString)]
        quads = marking_quads(lines, width_m, dash_m=dash_m, gap_m=gap_m)
        # Each quad's centre line, stroked at the paint's width (at least a pixel): strokes that overlap at the
        # joints of a curve stay paint, where one even-odd fill of all quads would leave the overlap bare.
        centre = to_pixels(np.stack([quads[:, [0, 3]].mean(axis=1), quads[:, [1, 2]].mean(axis=1)], axis=1))
        width_px = max(1, round(width_m / resolution_m))
        cv2.polylines(raster, list(centre), False, PAINT_REFLECTIVITY, width_px, cv2.LINE_8, _SHIFT)
    return GroundRaster(raster, float(half_extent_m), float(resolution_m))
