"""The polygon grid answers exactly as ``shapely.contains_xy`` per (point, polygon of the point's scene)."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from cmmi_bench.metrics.navsim.polygon_grid import CELL_M, PolygonGrid


def _reference(polygons, scene, points, point_scene):
    """Every (point, polygon) pair of the same scene that shapely says holds the point strictly."""
    pairs = set()
    for i, polygon in enumerate(polygons):
        same = np.flatnonzero(point_scene == scene[i])
        inside = shapely.contains_xy(polygon, points[same, 0], points[same, 1])
        pairs.update((int(p), i) for p in same[inside])
    return pairs


def _answer(polygons, scene, points, point_scene):
    grid = PolygonGrid.build(np.array(polygons, dtype=object), np.asarray(scene))
    point, polygon = grid.inside_pairs(points, np.asarray(point_scene))
    assert np.all(np.diff(point) >= 0)  # sorted by point
    answer = set(zip(point.tolist(), polygon.tolist()))
    assert len(answer) == len(point)  # no pair twice
    return answer


def _probe_points(polygons, rng, offset=np.zeros(2)):
    """Vertices, points on edges, points a hair off vertices, cell corners and random points."""
    coords = np.concatenate([shapely.get_coordinates(p) for p in polygons])
    along = coords[:-1] + (coords[1:] - coords[:-1]) * rng.uniform(0, 1, (len(coords) - 1, 1))
    lo, hi = coords.min(axis=0) - 3, coords.max(axis=0) + 3
    lattice = np.stack(np.meshgrid(np.arange(lo[0], hi[0], CELL_M), np.arange(lo[1], hi[1], CELL_M)), -1).reshape(-1, 2)
    return np.concatenate(
        [
            coords,
            along,
            coords + rng.normal(0, 1e-9, coords.shape) * np.maximum(1, np.abs(offset).max()) * 1e-3,
            np.nextafter(coords, coords + 1),
            np.nextafter(coords, coords - 1),
            np.floor(lattice) + 0.0,
            rng.uniform(lo, hi, (2000, 2)),
        ]
    )


def _shapes(offset=np.zeros(2)):
    ox, oy = offset
    square = shapely.box(ox, oy, ox + 10, oy + 10)
    thin = shapely.Polygon([(ox, oy), (ox + 40, oy + 37), (ox + 42.5, oy + 34.6), (ox + 2.5, oy - 2.4)])
    u_shape = shapely.Polygon(
        [
            (ox, oy),
            (ox + 9, oy),
            (ox + 9, oy + 9),
            (ox + 6, oy + 9),
            (ox + 6, oy + 3),
            (ox + 3, oy + 3),
            (ox + 3, oy + 9),
            (ox, oy + 9),
        ]
    )
    holed = shapely.Polygon(
        [(ox - 5, oy - 5), (ox + 15, oy - 5), (ox + 15, oy + 15), (ox - 5, oy + 15)],
        [[(ox, oy), (ox + 4, oy), (ox + 4, oy + 4), (ox, oy + 4)]],
    )
    multi = shapely.MultiPolygon(
        [shapely.box(ox + 20, oy, ox + 21, oy + 1), shapely.box(ox + 22.5, oy, ox + 30, oy + 0.5)]
    )
    flat = shapely.Polygon([(ox, oy), (ox + 50, oy + 1e-8), (ox + 50, oy + 2), (ox, oy + 2)])
    curved = shapely.Point(ox + 5, oy + 5).buffer(4.3).difference(shapely.Point(ox + 5, oy + 5).buffer(2.1))
    return [square, thin, u_shape, holed, multi, flat, curved]


@pytest.mark.parametrize("offset", [(0.0, 0.0), (-412.37, 388.1), (664_281.7, 3_997_420.3)])
def test_agrees_with_shapely_on_awkward_shapes(offset):
    rng = np.random.default_rng(3)
    shapes = _shapes(np.array(offset))
    polygons = shapes + shapes[:4]  # scene 1 shares four polygons with scene 0 (equal geometries)
    scene = [0] * len(shapes) + [1] * 4
    points = _probe_points(shapes, rng, np.array(offset))
    point_scene = rng.integers(0, 3, len(points))  # scene 2 has no polygons
    assert _answer(polygons, scene, points, point_scene) == _reference(polygons, scene, points, point_scene)


def test_equal_polygons_listed_twice_by_one_scene_answer_twice():
    road = shapely.box(-20, -5, 100, 5)
    point, polygon = PolygonGrid.build(np.array([road, road], dtype=object), np.array([0, 0])).inside_pairs(
        np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([0, 0])
    )
    assert point.tolist() == [0, 0] and sorted(polygon.tolist()) == [0, 1]


def test_nan_points_and_missing_polygons_meet_nothing():
    polygons = np.array([shapely.box(0, 0, 5, 5), None], dtype=object)
    point, polygon = PolygonGrid.build(polygons, np.array([0, 0])).inside_pairs(
        np.array([[np.nan, 1.0], [1.0, 1.0], [1e300, 1.0]]), np.array([0, 0, 0])
    )
    assert point.tolist() == [1] and polygon.tolist() == [0]


def test_no_polygons():
    point, polygon = PolygonGrid.build(np.zeros(0, dtype=object), np.zeros(0, dtype=np.int64)).inside_pairs(
        np.zeros((3, 2)), np.zeros(3, dtype=np.int64)
    )
    assert len(point) == len(polygon) == 0


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    vertices=st.integers(3, 12),
    scale=st.sampled_from([0.3, 3.0, 40.0]),
    offset=st.sampled_from([0.0, 1e3, 5e6]),
)
def test_random_polygons_agree_with_shapely(seed, vertices, scale, offset):
    rng = np.random.default_rng(seed)
    polygons, scene = [], []
    for s in range(3):
        for _ in range(3):
            angles = np.sort(rng.uniform(0, 2 * np.pi, vertices))
            radii = rng.uniform(0.2, 1.0, vertices) * scale
            ring = np.column_stack([np.cos(angles) * radii, np.sin(angles) * radii]) + offset + rng.uniform(0, scale, 2)
            polygon = shapely.Polygon(ring)  # star-shaped around its centre: simple
            polygons.append(polygon)
            scene.append(s)
    points = _probe_points(polygons, rng, np.array([offset, offset]))
    point_scene = rng.integers(0, 3, len(points))
    assert _answer(polygons, scene, points, point_scene) == _reference(polygons, scene, points, point_scene)
