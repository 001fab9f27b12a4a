"""The vectorised predicates answer as shapely does."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from cmmi_bench.metrics.navsim.geometry import farther_than


@pytest.mark.parametrize("offset", [0.0, 1e3, 5e6])
def test_farther_than_is_shapely_distance_above_the_limit(offset):
    rng = np.random.default_rng(11)
    lines = []
    for vertices in (2, 3, 7, 40, 2):
        xy = np.cumsum(rng.normal(0, 5, (vertices, 2)), axis=0) + offset
        lines.append(shapely.LineString(xy))
    lines.append(
        shapely.LineString([(offset, offset), (offset, offset), (offset + 3, offset)])
    )  # a zero-length segment
    lines = np.array(lines, dtype=object)
    limit = 0.5
    points = []
    for line in lines:
        coords = shapely.get_coordinates(line)
        start, end = coords[:-1], coords[1:]
        along = start + (end - start) * rng.uniform(0, 1, (len(start), 1))
        normal = np.stack([-(end - start)[:, 1], (end - start)[:, 0]], axis=-1)
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-12)
        candidates = np.concatenate(
            [
                along + limit * normal,  # at the limit (up to rounding)
                along + np.nextafter(limit, 1) * normal,
                coords + [limit, 0.0],  # at the limit from a vertex
                along + rng.uniform(-2, 2, (len(along), 1)) * normal,
                rng.uniform(-20, 20, (30, 2)) + coords.mean(axis=0),
            ]
        )
        points.append(candidates[rng.choice(len(candidates), 64)])
    points = np.stack(points)
    points[0, 0] = np.nan
    with np.errstate(invalid="ignore"):  # GEOS's distance to a NaN point is NaN
        expected = shapely.distance(lines[:, None], shapely.points(points)) > limit
        np.testing.assert_array_equal(farther_than(lines, points, limit), expected)


def test_farther_than_far_from_every_segment_and_points_that_are_not_finite():
    """Scenes whose points are all far from the line (no segment measured), next to one with a
    point on it, a point at infinity and a NaN point: still shapely's answers."""
    lines = np.array(
        [shapely.LineString([(0, 0), (10, 0), (10, 10)]), shapely.LineString([(0, 0), (10, 0)]), None], dtype=object
    )
    points = np.array(
        [
            [[100.0, 100.0], [-50.0, 3.0], [10.4, 5.0]],
            [[5.0, 0.0], [np.inf, 0.0], [np.nan, 1.0]],
            [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]],
        ]
    )
    with np.errstate(invalid="ignore"):  # GEOS's distance to a NaN point is NaN
        expected = shapely.distance(lines[:, None], shapely.points(points)) > 0.5
        np.testing.assert_array_equal(farther_than(lines, points, 0.5), expected)
    assert expected[0].tolist() == [True, True, False]
