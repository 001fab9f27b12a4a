"""SceneIndex against the brute-force answer: every same-scene pair of meeting bounding boxes."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from cmmi_bench.metrics.navsim.scene_index import SceneIndex


def _brute_force(index_bounds, index_scene, query_bounds, query_scene):
    a, b = query_bounds[:, None], index_bounds[None]
    meets = (a[..., 0] <= b[..., 2]) & (b[..., 0] <= a[..., 2]) & (a[..., 1] <= b[..., 3]) & (b[..., 1] <= a[..., 3])
    meets &= query_scene[:, None] == index_scene[None]
    return np.nonzero(meets)  # sorted by query, then geometry


def _boxes(rng, n, size):
    corner = rng.uniform(-200, 200, (n, 2))
    extent = rng.uniform(0, size, (n, 2))
    return np.concatenate([corner, corner + extent], axis=1)


@pytest.mark.parametrize("seed", range(5))
def test_boxes_and_points_match_brute_force(seed):
    rng = np.random.default_rng(seed)
    scenes = 7
    index_bounds = _boxes(rng, 300, 60.0)
    index_scene = rng.integers(0, scenes, 300)
    # boxes of every size, points, points exactly on index box edges, and boxes far outside
    queries = np.concatenate(
        [
            _boxes(rng, 200, 30.0),
            np.repeat(rng.uniform(-250, 250, (200, 2)), 2, axis=0).reshape(200, 4)[:, [0, 1, 0, 1]],
            index_bounds[:50][:, [2, 3, 2, 3]],
            _boxes(rng, 10, 5.0) + 1e4,
        ]
    )
    query_scene = rng.integers(0, scenes, len(queries))
    got = SceneIndex.build(index_bounds, index_scene).query(queries, query_scene)
    want = _brute_force(index_bounds, index_scene, queries, query_scene)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_missing_geometries_and_nan_queries_meet_nothing():
    bounds = shapely.bounds(np.array([shapely.box(0, 0, 1, 1), None, shapely.box(0, 0, 2, 2)], dtype=object))
    index = SceneIndex.build(bounds, np.array([0, 0, 0]))
    query, geometry = index.query(np.array([[0.5, 0.5, 0.5, 0.5], [np.nan] * 4]), np.array([0, 0]))
    assert query.tolist() == [0, 0] and geometry.tolist() == [0, 2]


def test_empty_index_and_empty_query():
    empty = SceneIndex.build(np.zeros((0, 4)), np.zeros(0, dtype=np.int64))
    assert [a.tolist() for a in empty.query(np.array([[0.0, 0, 1, 1]]), np.array([0]))] == [[], []]
    index = SceneIndex.build(np.array([[0.0, 0, 1, 1]]), np.array([0]))
    assert [a.tolist() for a in index.query(np.zeros((0, 4)), np.zeros(0, dtype=np.int64))] == [[], []]
