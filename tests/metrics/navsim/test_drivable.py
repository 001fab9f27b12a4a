"""Ego-area flags against map polygons, with 'on the boundary is not in' semantics."""

from __future__ import annotations

import numpy as np
import shapely

from cmmi_bench.metrics.navsim.drivable import DrivableLayer, DrivableMap, ego_areas
from cmmi_bench.metrics.navsim.footprint import ego_corners

L = DrivableLayer


def _areas(state_xyh, polygons, layers, on_route):
    state = np.zeros((1, 1, 1, 11))
    state[0, 0, 0, :3] = state_xyh
    drivable = DrivableMap.from_polygons(polygons, layers, [0] * len(polygons), on_route)
    areas = ego_areas(ego_corners(state), drivable)
    return bool(areas.multiple_lanes[0, 0, 0]), bool(areas.non_drivable[0, 0, 0]), bool(areas.oncoming[0, 0, 0])


def test_inside_one_lane_of_a_roadblock():
    road, lane = shapely.box(-10, -4, 20, 4), shapely.box(-10, -2, 20, 2)
    assert _areas([0, 0, 0], [road, lane], [L.roadblock, L.lane], [False, True]) == (False, False, False)


def test_corner_on_the_boundary_is_off_road():
    # front-left corner y = 1.1485: a roadblock whose edge is exactly there does not contain it
    road = shapely.box(-10, -4, 20, 1.1485)
    assert _areas([0, 0, 0], [road], [L.roadblock], [False])[1] is True
    assert _areas([0, 0, 0], [shapely.box(-10, -4, 20, 1.2)], [L.roadblock], [False])[1] is False


def test_corners_in_different_drivable_polygons_are_on_road():
    left, right = shapely.box(-10, 0, 20, 4), shapely.box(-10, -4, 20, 0.0001)
    assert _areas([0, 0, 0], [left, right], [L.roadblock, L.intersection], [False, False])[1] is False


def test_lane_connectors_are_not_drivable_area():
    connector = shapely.box(-10, -4, 20, 4)
    assert _areas([0, 0, 0], [connector], [L.lane_connector], [True]) == (False, True, False)


def test_multiple_lanes_and_oncoming():
    # straddling the line y = 0 between a route lane (left) and an oncoming lane (right)
    road = shapely.box(-10, -4, 20, 4)
    left, right = shapely.box(-10, 0, 20, 4), shapely.box(-10, -4, 20, 0)
    areas = _areas([0, 0.3, 0], [road, left, right], [L.roadblock, L.lane, L.lane], [False, True, False])
    assert areas == (True, False, False)  # centre (y = 0.3) is on the route lane
    areas = _areas([0, -0.3, 0], [road, left, right], [L.roadblock, L.lane, L.lane], [False, True, False])
    assert areas == (True, False, True)  # centre on the oncoming lane


def test_one_lane_holding_all_corners_is_not_multiple_lanes():
    road = shapely.box(-10, -4, 20, 4)
    wide, overlapping = shapely.box(-10, -3, 20, 3), shapely.box(-10, 1, 20, 4)
    assert _areas([0, 0, 0], [road, wide, overlapping], [L.roadblock, L.lane, L.lane], [True, True, False])[0] is False


def test_polygons_of_other_scenes_do_not_count():
    state = np.zeros((2, 1, 1, 11))
    drivable = DrivableMap.from_polygons([shapely.box(-10, -4, 20, 4)], [L.roadblock], [1], [False])
    assert ego_areas(ego_corners(state), drivable).non_drivable[:, 0, 0].tolist() == [True, False]
