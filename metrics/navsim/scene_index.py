"""A bounding-box index over the geometries of many scenes that never pairs two scenes.

The scorer and PDM-Closed test a batch of B scenes at once. Scenes of one log, or of one map,
overlap in space, so one index over every scene's geometries answers each query with the
matching geometries of *all* overlapping scenes, and a "same scene" filter afterwards throws
most of them away: the work and the memory grow with the square of the batch. Here the key
of a grid cell includes the scene, so a query meets only its own scene's geometries.

The index is a uniform grid: every geometry is listed under each cell its bounding box
touches, keys sorted once; a query box looks up the cells it touches (a point: one cell) with
``searchsorted`` and keeps the geometries whose boxes meet its own. All of it is NumPy on
integer keys, so the millions of point queries of one batch (15 proposals x 41 states x
5 corners per scene) cost no Python objects.

Exactness: the answer is every same-scene pair whose bounding boxes meet (touching counts)
and nothing else; callers decide the candidates with the exact predicate on the original
coordinates. No pair is lost to rounding: cells are ``floor((x - origin) / cell)`` of the
coordinates, and rounding is monotone, so ``xmin <= x <= xmax`` implies
``cell(xmin) <= cell(x) <= cell(xmax)``.

Examples
--------
Two scenes whose squares coincide: each point meets only its own scene's square.

>>> import numpy as np, shapely
>>> squares = [shapely.box(0, 0, 10, 10), shapely.box(0, 0, 10, 10)]
>>> index = SceneIndex.build(shapely.bounds(squares), np.array([0, 1]))
>>> points = np.array([[5.0, 5.0, 5.0, 5.0], [5.0, 5.0, 5.0, 5.0], [20.0, 5.0, 20.0, 5.0]])
>>> query, geometry = index.query(points, np.array([1, 0, 0]))
>>> query.tolist(), geometry.tolist()
([0, 1], [1, 0])
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.arrays import unique_integers

#: Smallest grid cell (m): cells follow the geometries' typical size, but not below this.
MIN_CELL_M = 1.0
#: Queries looked up at once: bounds the candidate arrays (about 20 candidates per query).
QUERY_BLOCK = 65_536

#: One block of a query: ``(rows, scene, first)`` -> (query, geometry) index pairs, where the
#: query indices count from ``first`` (the block's first row in the whole query).
QueryBlock = Callable[[NDArray[np.float64], NDArray[np.int64], int], tuple[NDArray[np.int64], NDArray[np.int64]]]


def query_in_blocks(
    block: QueryBlock, rows: NDArray[np.float64], scene: NDArray[np.int64], size: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """``block`` over ``size`` rows at a time, its index pairs concatenated in row order, so that
    a query's candidate arrays are bounded by the block and not by the query."""
    parts = [
        block(rows[start : start + size], scene[start : start + size], start) for start in range(0, len(rows), size)
    ]
    if not parts:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    return np.concatenate([q for q, _ in parts]), np.concatenate([g for _, g in parts])


@dataclass(frozen=True, slots=True)
class SceneIndex:
    """Bounding boxes of M geometries of several scenes, listed under the grid cells they touch.

    Attributes
    ----------
    bounds : (M, 4) ``xmin, ymin, xmax, ymax`` of each geometry (m, global frame).
    origin : (2,) the grid's lower-left corner (m); ``cell`` its cell size (m).
    shape : cells along x and y.
    keys, geometry : the sorted (scene, cell) keys and, per key, the geometry listed there.
    """

    bounds: NDArray[np.float64]
    origin: NDArray[np.float64]
    cell: float
    shape: tuple[int, int]
    keys: NDArray[np.int64]
    geometry: NDArray[np.int64]

    @classmethod
    def build(cls, bounds: NDArray[np.float64], scene: NDArray[np.int64]) -> SceneIndex:
        """Index M boxes (M, 4) ``xmin, ymin, xmax, ymax`` (m, global frame) of scenes ``scene`` (M,).

        Boxes with NaN bounds (missing geometries) are left out.
        """
        bounds = np.asarray(bounds, dtype=np.float64).reshape(-1, 4)
        scene = np.asarray(scene, dtype=np.int64)
        listed = np.flatnonzero(np.isfinite(bounds).all(axis=1))
        if len(listed) == 0:
            return cls(
                bounds, np.zeros(2), MIN_CELL_M, (0, 0), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
            )
        box = bounds[listed]
        origin = box[:, :2].min(axis=0)
        # a quarter of a typical geometry: few candidates per query for a few cells per geometry
        # (drivable-area points of a synthetic navtest batch: 0.84 s at 1/4, 1.26 s at 1/2, 0.90 s at 1/8)
        cell = max(MIN_CELL_M, float(np.median(np.maximum(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]))) / 4)
        lo, hi = _cells(box[:, :2], origin, cell), _cells(box[:, 2:], origin, cell)
        shape = (int(hi[:, 0].max()) + 1, int(hi[:, 1].max()) + 1)
        owner, cx, cy = _expand(lo, hi)
        keys = _key(scene[listed][owner], cx, cy, shape)
        order = np.argsort(keys, kind="stable")
        return cls(bounds, origin, cell, shape, keys[order], listed[owner][order])

    def query(
        self, bounds: NDArray[np.float64], scene: NDArray[np.int64]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Candidate pairs of K query boxes (K, 4) of scenes ``scene`` (K,) and the index's boxes.

        Returns ``(query, geometry)`` index arrays, sorted by query then geometry: every pair of
        the same scene whose boxes meet (touching counts), and only those. A point queries as a
        box with ``xmin == xmax`` and ``ymin == ymax``.
        """
        bounds = np.asarray(bounds, dtype=np.float64).reshape(-1, 4)
        scene = np.asarray(scene, dtype=np.int64)
        return query_in_blocks(self._query_block, bounds, scene, QUERY_BLOCK)

    def _query_block(
        self, bounds: NDArray[np.float64], scene: NDArray[np.int64], first: int
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        empty = np.zeros(0, dtype=np.int64)
        if len(self.keys) == 0:
            return empty, empty
        lo, hi = _cells(bounds[:, :2], self.origin, self.cell), _cells(bounds[:, 2:], self.origin, self.cell)
        lo, hi = np.maximum(lo, 0), np.minimum(hi, np.array(self.shape) - 1)
        # boxes outside the grid (and NaN boxes) meet nothing
        inside = np.flatnonzero((lo <= hi).all(axis=1))
        owner, cx, cy = _expand(lo[inside], hi[inside])
        query = inside[owner]
        keys = _key(scene[query], cx, cy, self.shape)
        start = np.searchsorted(self.keys, keys, side="left")
        count = np.searchsorted(self.keys, keys, side="right") - start
        query = np.repeat(query, count)
        geometry = self.geometry[np.repeat(start - np.cumsum(count) + count, count) + np.arange(count.sum())]
        meets = np.ones(len(query), dtype=bool)
        for lower, upper in ((0, 2), (1, 3)):
            meets &= (bounds[query, lower] <= self.bounds[geometry, upper]) & (
                self.bounds[geometry, lower] <= bounds[query, upper]
            )
        query, geometry = query[meets], geometry[meets]
        if len(owner) > len(inside):
            # a box over several cells meets a geometry once; single cells come out sorted already
            pair = unique_integers(query * len(self.bounds) + geometry)
            query, geometry = pair // len(self.bounds), pair % len(self.bounds)
        return query + first, geometry


def _cells(xy: NDArray[np.float64], origin: NDArray[np.float64], cell: float) -> NDArray[np.int64]:
    """(K, 2) grid cells of points (K, 2); NaN gives a cell that compares false with everything but is an int."""
    with np.errstate(invalid="ignore"):
        scaled = np.floor((xy - origin) / cell)
    # NaN and far-away points: beyond any grid on either side, so clipping makes lo > hi
    return np.nan_to_num(scaled, nan=-(2**40), posinf=2**40, neginf=-(2**40)).clip(-(2**40), 2**40).astype(np.int64)


def _expand(
    lo: NDArray[np.int64], hi: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """Every cell of K cell ranges ``lo`` .. ``hi`` (K, 2), inclusive: (owner row, cell x, cell y)."""
    width = hi - lo + 1
    count = width[:, 0] * width[:, 1]
    owner = np.repeat(np.arange(len(lo)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    return owner, lo[owner, 0] + local // width[owner, 1], lo[owner, 1] + local % width[owner, 1]


def _key(
    scene: NDArray[np.int64], cx: NDArray[np.int64], cy: NDArray[np.int64], shape: tuple[int, int]
) -> NDArray[np.int64]:
    return (scene * shape[0] + cx) * shape[1] + cy
