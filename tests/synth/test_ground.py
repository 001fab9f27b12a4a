"""The LiDAR's ground raster: each surface's reflectivity where shapely says that surface lies.

The reference is a point-in-polygon test with shapely on the pixel centres, in the painting
order the module documents (walkway, carpark, drivable area, intersection, then paint), not
OpenCV's fill. Pixels whose centre lies within a pixel of an outline are left out: which side
of an edge a rasteriser puts them on is its own convention.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from cmmi_bench.core.schema import MapElement, MapLayer
from cmmi_bench.synth.ground import (
    AREA_REFLECTIVITY,
    OFF_ROAD_REFLECTIVITY,
    PAINT_REFLECTIVITY,
    GroundRaster,
    rasterize_ground,
)
from cmmi_bench.synth.markings import LANE_DASH_M, LANE_GAP_M

HALF, RES = 30.0, 0.2


def _element(layer: MapLayer, geometry: shapely.Geometry, name: str) -> MapElement:
    return MapElement("m", name, layer, geometry)


def _pixel_centres() -> np.ndarray:
    """(H * W, 2) ego-frame x, y of every pixel centre, row-major (row along x)."""
    axis = -HALF + (np.arange(round(2 * HALF / RES)) + 0.5) * RES
    x, y = np.meshgrid(axis, axis, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel()])


def test_areas_are_painted_in_order_with_holes_where_shapely_puts_them() -> None:
    # A curved road (a buffered arc) with a hole, a walkway beside it, an intersection over it.
    arc = shapely.LineString([(-40 + t, 8 * np.sin(t / 12)) for t in np.linspace(0, 80, 161)])
    road = arc.buffer(4.0).difference(shapely.Point(5.0, 8 * np.sin(45 / 12)).buffer(1.5))
    walkway = arc.offset_curve(7.0).buffer(2.0)
    junction = shapely.box(-6.0, -10.0, 6.0, 10.0)
    elements = [
        _element(MapLayer.drivable_area, road, "road"),
        _element(MapLayer.walkway, walkway, "walk"),
        _element(MapLayer.intersection, junction, "junction"),
    ]
    raster = rasterize_ground(elements, half_extent_m=HALF, resolution_m=RES)
    centres = _pixel_centres()
    points = shapely.points(centres)
    expected = np.full(len(centres), OFF_ROAD_REFLECTIVITY)
    boundary = np.zeros(len(centres), dtype=bool)
    for layer, geometry in (
        (MapLayer.walkway, walkway),
        (MapLayer.drivable_area, road),
        (MapLayer.intersection, junction),
    ):
        expected[shapely.contains(geometry, points)] = AREA_REFLECTIVITY[layer]
        boundary |= shapely.distance(geometry.boundary, points) < RES
    got = raster.reflectivity.ravel()
    assert (got[~boundary] == expected[~boundary]).all()
    assert (~boundary).sum() > 0.9 * len(centres)
    assert {OFF_ROAD_REFLECTIVITY, *AREA_REFLECTIVITY.values()} == set(np.unique(got[~boundary]).tolist())


def test_painted_lines_mark_their_dashes_and_nothing_between_them() -> None:
    road = _element(MapLayer.drivable_area, shapely.box(-40, -5, 40, 5), "road")
    divider = _element(MapLayer.lane_divider, shapely.LineString([(-20.0, 0.0), (20.0, 0.0)]), "divider")
    raster = rasterize_ground([road, divider], half_extent_m=HALF, resolution_m=RES)
    period = LANE_DASH_M + LANE_GAP_M
    mid_dash = -20.0 + np.arange(4) * period + LANE_DASH_M / 2
    mid_gap = -20.0 + np.arange(4) * period + LANE_DASH_M + LANE_GAP_M / 2
    along = np.zeros(4)
    assert raster.at(np.column_stack([mid_dash, along])).tolist() == [PAINT_REFLECTIVITY] * 4
    assert raster.at(np.column_stack([mid_gap, along])).tolist() == [AREA_REFLECTIVITY[MapLayer.drivable_area]] * 4
    # The paint is one pixel wide (0.15 m < 0.2 m): a point a metre to the side is asphalt.
    assert (
        raster.at(np.column_stack([mid_dash, along + 1.0])).tolist() == [AREA_REFLECTIVITY[MapLayer.drivable_area]] * 4
    )


def test_at_reads_the_pixel_under_each_point_and_off_road_outside() -> None:
    values = np.arange(16, dtype=np.uint8).reshape(4, 4)
    raster = GroundRaster(values, half_extent_m=2.0, resolution_m=1.0)
    # (x, y) = (-1.5, 1.5) is row 0 (x in [-2, -1)), column 3 (y in [1, 2)).
    points = np.array([[-1.5, 1.5], [0.0, 0.0], [1.99, -2.0], [2.0, 0.0], [0.0, -2.01]])
    assert raster.at(points).tolist() == [3.0, 10.0, 12.0, OFF_ROAD_REFLECTIVITY, OFF_ROAD_REFLECTIVITY]


def test_an_extent_that_is_not_whole_pixels_is_refused() -> None:
    with pytest.raises(ValueError, match="whole number"):
        rasterize_ground([], half_extent_m=1.0, resolution_m=0.3)
