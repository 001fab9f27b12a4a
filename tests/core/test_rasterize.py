"""The BEV rasteriser against the devkit's pixels: polygons, divider lines, the grid frame."""

from __future__ import annotations

import numpy as np
import shapely

from cmmi_bench.core.rasterize import rasterize_map
from cmmi_bench.core.schema import MapElement, MapLayer


def test_rasterised_polygons_have_the_devkit_pixels() -> None:
    walkway = MapElement("m", "w", MapLayer.walkway, shapely.box(0.0, 0.0, 10.0, 5.0))
    ring = MapElement(
        "m", "d", MapLayer.drivable_area, shapely.box(-10, -10, 10, 10).difference(shapely.box(-5, -5, 5, 5))
    )
    beyond = MapElement("m", "x", MapLayer.ped_crossing, shapely.box(40, -60, 60, 60))
    bowtie = MapElement("m", "s", MapLayer.stop_line, shapely.Polygon([(0, 0), (10, 10), (10, 0), (0, 10)]))
    carparks = MapElement(
        "m", "c", MapLayer.carpark, shapely.MultiPolygon([shapely.box(-30, 20, -29, 21), shapely.box(20, -30, 21, -29)])
    )
    label = rasterize_map([walkway, ring, beyond, bowtie, carparks])
    assert label.shape == (6, 200, 200) and label.dtype == bool
    # Rows index x, columns y: 0..10 m in x -> rows 100..120, 0..5 m in y -> columns 100..110.
    rows, cols = np.nonzero(label[2])
    assert len(rows) == 21 * 11 and (rows.min(), rows.max(), cols.min(), cols.max()) == (100, 120, 100, 110)
    # The hole is cleared including its own boundary pixels: 41 x 41 - 21 x 21.
    assert label[0].sum() == 41 * 41 - 21 * 21 and not label[0, 100, 100]
    # Clipped to the grid: x in [40, 50] m -> rows 180..199, every column.
    assert label[1].sum() == 20 * 200 and label[1][180:].all()
    assert label[3].sum() == 0  # an invalid polygon is skipped
    assert label[4].sum() == 2 * 3 * 3 and label[4, 40, 140] and label[4, 140, 40]
    assert label[5].sum() == 0


def test_rasterised_dividers_are_two_pixel_lines_of_both_layers() -> None:
    lane = MapElement("m", "l", MapLayer.lane_divider, shapely.LineString([(-10, 0.2), (10, 0.2)]))
    road = MapElement("m", "r", MapLayer.road_divider, shapely.LineString([(30, -70), (30, 70)]))
    label = rasterize_map([lane, road])[5]
    # The lane divider: vertices truncated to (80, 100) and (120, 100); 2 px thick with round ends.
    lane_rows, lane_cols = np.nonzero(label[:150])
    assert (lane_rows.min(), lane_rows.max()) == (79, 121) and set(lane_cols) == {99, 100, 101}
    assert len(lane_rows) == 125
    # The road divider, clipped to the grid: x = 30 m -> row 160, every column.
    assert label[159:162].any(axis=0).all() and not label[155].any()


def test_rasteriser_moves_elements_into_the_grid_frame() -> None:
    # The grid frame is turned by +90 degrees: a square 10 m along the elements' +y lies at x = +10.
    square = MapElement("m", "w", MapLayer.walkway, shapely.box(-1, 9, 1, 11))
    rows, cols = np.nonzero(rasterize_map([square], grid_pose=(0.0, 0.0, np.pi / 2))[2])
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (118, 122, 98, 102)
