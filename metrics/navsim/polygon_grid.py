"""Strict point-in-polygon tests of millions of points against polygons that many scenes share.

The scorer asks, for every corner of every simulated ego box, which of its scene's map
polygons hold it strictly (``shapely.contains_xy``: a point on the boundary is outside).
Scenes of one map share most polygons, and most points lie well inside or well outside
each polygon, so here every distinct polygon is rasterised once on a grid of
:data:`CELL_M` cells and each cell is classified:

* **boundary**: some edge of the polygon may pass through the cell; its points are decided
  by GEOS (``shapely.contains_xy`` on the prepared polygon), as before;
* **inside**: no edge meets the cell, and its centre is strictly inside, so every point of
  the cell is (the cell lies in one connected piece of the plane minus the boundary); a run of
  such cells side by side in a row is one such piece too, so only its first cell's centre is tested;
* cells that are neither are outside and not listed.

A point then meets only the polygons listed under its own cell, and only those of its own
scene: polygons are keyed by *group*, the scenes that share polygons (connected components
of the scene--polygon relation), and each candidate is kept only if its scene lists that
polygon.

Exactness: the answers are those of ``shapely.contains_xy`` for every point. A cell's test
box is the cell widened by :data:`_MARGIN_M` on every side, far more than the rounding of
``floor((x - origin) / cell)`` that assigns a point to a cell (about 1e-13 m for map
coordinates of kilometres), so every point assigned to a cell lies in its test box. An edge's
piece within a row of cells is found by intersecting the edge with the row's (widened) lines
and is widened by the margin again, so that rounding can only make more cells boundary
cells; an edge within 1e-6 rad of the row direction counts with its whole x-range.

Examples
--------
Two scenes share a square; the second also has a triangle.

>>> import numpy as np, shapely
>>> square, triangle = shapely.box(0, 0, 10, 10), shapely.Polygon([(0, 0), (10, 0), (0, 10)])
>>> grid = PolygonGrid.build(np.array([square, square, triangle]), np.array([0, 1, 1]))
>>> points = np.array([[5.0, 5.0], [2.0, 2.0], [10.0, 5.0], [2.0, 2.0]])
>>> point, polygon = grid.inside_pairs(points, np.array([0, 0, 0, 1]))
>>> point.tolist(), polygon.tolist()
([0, 1, 3, 3], [0, 0, 1, 2])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.arrays import unique_integers
from cmmi_bench.metrics.navsim.scene_index import query_in_blocks

#: Side of a grid cell (m): a quarter of a lane's width or so, so that most points of a
#: lane are a cell away from its edges.
CELL_M = 1.0
#: How far a cell's test box reaches beyond the cell (m), at least; more for coordinates
#: far from the origin (:data:`_MARGIN_PER_M` of the largest), as their rounding grows.
_MARGIN_M = 1e-6
_MARGIN_PER_M = 1e-8
#: Edges flatter than this (|dy| / |dx|) count with their whole x-range in every row they reach.
_FLAT_SLOPE = 1e-6
#: Candidate pairs looked up at once: bounds the temporary arrays.
QUERY_BLOCK = 262_144


@dataclass(frozen=True, slots=True)
class PolygonGrid:
    """M polygons of several scenes, the distinct ones rasterised on one grid.

    Attributes
    ----------
    polygons : (E,) the distinct polygons (equal WKB), prepared.
    origin : (2,) the grid's lower-left corner (m); cells are :data:`CELL_M` wide.
    shape : cells along x and y.
    scene_group : (S,) group of each scene (-1 for scenes without polygons).
    keys, start : sorted distinct (group, cell) keys and, per key, where its entries start
        in ``element`` / ``inside`` (``start`` has one more entry, the total).
    element, inside : per entry, the distinct polygon and whether the cell is wholly inside it.
    local : (E,) each distinct polygon's rank within its group.
    scene_base, member : where each scene's row starts in ``member``, one entry per polygon of
        its group (in group order): the (scene, distinct polygon) pair it stands for, -1 if
        the scene does not list that polygon.
    pair_start, pair_polygon : per pair, the indices of the M input polygons it stands for
        (several where a scene lists equal polygons twice).
    """

    polygons: NDArray[np.object_]
    origin: NDArray[np.float64]
    shape: tuple[int, int]
    scene_group: NDArray[np.int64]
    keys: NDArray[np.int64]
    start: NDArray[np.int64]
    element: NDArray[np.int64]
    inside: NDArray[np.bool_]
    local: NDArray[np.int64]
    scene_base: NDArray[np.int64]
    member: NDArray[np.int64]
    pair_start: NDArray[np.int64]
    pair_polygon: NDArray[np.int64]

    @classmethod
    def build(cls, polygons: NDArray[np.object_], scene: NDArray[np.int64]) -> PolygonGrid:
        """Index polygons (M,) of scenes ``scene`` (M,); missing geometries are left out."""
        polygons = np.asarray(polygons, dtype=object)
        scene = np.asarray(scene, dtype=np.int64)
        listed = np.flatnonzero(~shapely.is_missing(polygons) & ~shapely.is_empty(polygons))
        # scenes of one map list the same geometry objects: equal WKB is looked up once per object
        same: dict[int, int] = {}
        object_of = np.array([same.setdefault(id(g), len(same)) for g in polygons[listed]], dtype=np.int64)
        shown = np.zeros(len(same), dtype=np.int64)
        shown[object_of[::-1]] = listed[::-1]  # each object's first listing
        distinct: dict[bytes, int] = {}
        element_of = np.array(
            [distinct.setdefault(wkb, len(distinct)) for wkb in shapely.to_wkb(polygons[shown])], dtype=np.int64
        )[object_of]
        first = np.zeros(len(distinct), dtype=np.int64)
        first[element_of[::-1]] = listed[::-1]
        elements = polygons[first]
        shapely.prepare(elements)
        num_scenes = int(scene.max()) + 1 if len(scene) else 0
        num_elements = len(elements)

        pair = scene[listed] * max(num_elements, 1) + element_of
        order = np.argsort(pair, kind="stable")
        pair_keys, pair_first = np.unique(pair[order], return_index=True)
        pair_start = np.append(pair_first, len(order)).astype(np.int64)
        pair_polygon = listed[order]

        pair_scene, pair_element = np.divmod(pair_keys, max(num_elements, 1))
        scene_group, element_group = _groups(pair_scene, pair_element, num_scenes, num_elements)
        # each polygon's rank within its group, and one row of its group's width per scene
        by_group = np.argsort(element_group, kind="stable")
        group_size = np.bincount(element_group, minlength=int(scene_group.max()) + 1 if num_scenes else 0)
        local = np.empty(num_elements, dtype=np.int64)
        local[by_group] = np.arange(num_elements) - np.repeat(np.cumsum(group_size) - group_size, group_size)
        width = np.where(scene_group >= 0, group_size[np.maximum(scene_group, 0)] if len(group_size) else 0, 0)
        scene_base = np.cumsum(width) - width
        member = np.full(int(width.sum()), -1, dtype=np.int64)
        member[scene_base[pair_scene] + local[pair_element]] = np.arange(len(pair_keys))

        origin, shape, cell_key, cell_element, cell_inside = _rasterise(elements, element_group)
        order = np.lexsort((cell_element, cell_key))
        keys, key_first = np.unique(cell_key[order], return_index=True)
        return cls(
            elements,
            origin,
            shape,
            scene_group,
            keys,
            np.append(key_first, len(order)).astype(np.int64),
            cell_element[order],
            cell_inside[order],
            local,
            scene_base,
            member,
            pair_start,
            pair_polygon,
        )

    def inside_pairs(
        self, points: NDArray[np.float64], point_scene: NDArray[np.int64]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Every (point, polygon) pair of the same scene with the point strictly inside.

        ``points`` (K, 2) global frame, ``point_scene`` (K,). Returns index arrays into the
        points and into the M polygons the grid was built from, sorted by point.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        point_scene = np.asarray(point_scene, dtype=np.int64)
        return query_in_blocks(self._block, points, point_scene, QUERY_BLOCK)

    def _block(
        self, points: NDArray[np.float64], point_scene: NDArray[np.int64], first: int
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        empty = np.zeros(0, dtype=np.int64)
        if len(self.keys) == 0 or len(points) == 0:
            return empty, empty
        known = (point_scene >= 0) & (point_scene < len(self.scene_group))
        group = np.where(known, self.scene_group[np.where(known, point_scene, 0)], -1)
        with np.errstate(invalid="ignore"):
            col = np.floor((points[:, 0] - self.origin[0]) / CELL_M)
            row = np.floor((points[:, 1] - self.origin[1]) / CELL_M)
            # NaN compares false: off the grid
            on_grid = np.flatnonzero(
                (col >= 0) & (col < self.shape[0]) & (row >= 0) & (row < self.shape[1]) & (group >= 0)
            )
        key = _key(group[on_grid], col[on_grid].astype(np.int64), row[on_grid].astype(np.int64), self.shape)
        slot = np.minimum(np.searchsorted(self.keys, key), len(self.keys) - 1)
        found = self.keys[slot] == key
        point, slot = on_grid[found], slot[found]
        point, entry = _expand(point, self.start[slot], self.start[slot + 1])
        element, inside = self.element[entry], self.inside[entry]

        # keep the polygons the point's own scene lists
        pair = self.member[self.scene_base[point_scene[point]] + self.local[element]]
        listed = pair >= 0
        if not listed.all():
            point, element, inside, pair = point[listed], element[listed], inside[listed], pair[listed]

        # the exact test where an edge may pass through the cell
        test = np.flatnonzero(~inside)
        inside[test] = shapely.contains_xy(self.polygons[element[test]], points[point[test], 0], points[point[test], 1])
        point, pair = point[inside], pair[inside]
        if len(self.pair_polygon) == len(self.pair_start) - 1:  # every pair stands for one polygon
            return point + first, self.pair_polygon[pair]
        point, position = _expand(point, self.pair_start[pair], self.pair_start[pair + 1])
        return point + first, self.pair_polygon[position]


def _groups(
    pair_scene: NDArray[np.int64], pair_element: NDArray[np.int64], num_scenes: int, num_elements: int
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Connected components of the scene--polygon pairs: (S,) group per scene (-1: none), (E,) per polygon.

    Labels spread as minima over the pairs until they settle (a few rounds for scenes along a road).
    """
    big = np.iinfo(np.int64).max
    scene_label = np.full(num_scenes, big)
    scene_label[pair_scene] = pair_scene
    while True:
        element_label = np.full(num_elements, big)
        np.minimum.at(element_label, pair_element, scene_label[pair_scene])
        updated = scene_label.copy()
        np.minimum.at(updated, pair_scene, element_label[pair_element])
        if np.array_equal(updated, scene_label):
            break
        scene_label = updated
    used = scene_label != big
    dense = np.full(num_scenes, -1, dtype=np.int64)
    labels, dense[used] = np.unique(scene_label[used], return_inverse=True)
    element_group = np.zeros(num_elements, dtype=np.int64)
    element_group[pair_element] = dense[pair_scene]
    return dense, element_group


def _rasterise(
    elements: NDArray[np.object_], element_group: NDArray[np.int64]
) -> tuple[NDArray[np.float64], tuple[int, int], NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """Boundary and inside cells of every distinct polygon: origin, grid shape and per cell
    entry its (group, cell) key, polygon and whether it is inside."""
    bounds = shapely.bounds(elements).reshape(-1, 4)
    if len(elements) == 0:
        none = np.zeros(0, dtype=np.int64)
        return np.zeros(2), (0, 0), none, none, np.zeros(0, dtype=bool)
    margin = max(_MARGIN_M, _MARGIN_PER_M * float(np.abs(bounds).max()))
    origin = bounds[:, :2].min(axis=0) - CELL_M
    shape = (
        int(np.floor((bounds[:, 2].max() - origin[0]) / CELL_M)) + 2,
        int(np.floor((bounds[:, 3].max() - origin[1]) / CELL_M)) + 2,
    )
    # every edge of every ring (holes included) of every part
    parts, part_of = shapely.get_parts(elements, return_index=True)
    rings, ring_of = shapely.get_rings(parts, return_index=True)
    coords, vertex_of = shapely.get_coordinates(rings, return_index=True)
    same_ring = vertex_of[1:] == vertex_of[:-1]
    a, b = coords[:-1][same_ring], coords[1:][same_ring]
    edge_element = part_of[ring_of[vertex_of[:-1][same_ring]]]

    # each edge's pieces in the rows of cells it reaches
    reach = 2 * margin
    low, high = np.minimum(a, b), np.maximum(a, b)
    row_lo = _cell_index(low[:, 1] - reach, origin[1])
    row_hi = _cell_index(high[:, 1] + reach, origin[1])
    edge, row = _expand(np.arange(len(a)), row_lo, row_hi + 1)
    slab_lo = origin[1] + row * CELL_M - margin
    slab_hi = origin[1] + (row + 1) * CELL_M + margin
    ax, ay, bx, by = a[edge, 0], a[edge, 1], b[edge, 0], b[edge, 1]
    dx, dy = bx - ax, by - ay
    flat = np.abs(dy) <= _FLAT_SLOPE * np.abs(dx)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = np.clip((slab_lo - ay) / dy, 0.0, 1.0)
        t_hi = np.clip((slab_hi - ay) / dy, 0.0, 1.0)
    x_lo = np.where(
        flat, low[edge, 0], np.clip(np.minimum(ax + t_lo * dx, ax + t_hi * dx), low[edge, 0], high[edge, 0])
    )
    x_hi = np.where(
        flat, high[edge, 0], np.clip(np.maximum(ax + t_lo * dx, ax + t_hi * dx), low[edge, 0], high[edge, 0])
    )
    col_lo = _cell_index(x_lo - reach, origin[0])
    col_hi = _cell_index(x_hi + reach, origin[0])

    # boundary cells, as distinct (element, column, row) keys
    piece, col = _expand(np.arange(len(edge)), col_lo, col_hi + 1)
    piece_element, piece_row = edge_element[edge[piece]], row[piece]
    boundary = unique_integers(_key(piece_element, col, piece_row, shape))

    # the other cells between a row's leftmost and rightmost boundary cells: inside or outside
    row_key = edge_element[edge] * shape[1] + row
    span_key, span_at = np.unique(row_key, return_inverse=True)
    span_lo = np.full(len(span_key), np.iinfo(np.int64).max)
    span_hi = np.full(len(span_key), np.iinfo(np.int64).min)
    np.minimum.at(span_lo, span_at, col_lo)
    np.maximum.at(span_hi, span_at, col_hi)
    span, col = _expand(np.arange(len(span_key)), span_lo, span_hi + 1)
    span_element, span_row = np.divmod(span_key[span], shape[1])
    cell = _key(span_element, col, span_row, shape)
    at = np.minimum(np.searchsorted(boundary, cell), len(boundary) - 1)
    free = boundary[at] != cell
    span, span_element, col, span_row = span[free], span_element[free], col[free], span_row[free]
    # a run of free cells side by side in a row is one piece of the plane minus the boundary:
    # all inside or all outside, as its first cell's centre is
    run_start = np.ones(len(col), dtype=bool)
    run_start[1:] = (span[1:] != span[:-1]) | (col[1:] != col[:-1] + 1)
    first = np.flatnonzero(run_start)
    centre_x = origin[0] + (col[first] + 0.5) * CELL_M
    centre_y = origin[1] + (span_row[first] + 0.5) * CELL_M
    held = np.repeat(
        shapely.contains_xy(elements[span_element[first]], centre_x, centre_y), np.diff(np.append(first, len(col)))
    )

    boundary_element, boundary_col, boundary_row = _unkey(boundary, shape)
    cell_element = np.concatenate([boundary_element, span_element[held]])
    cell_col = np.concatenate([boundary_col, col[held]])
    cell_row = np.concatenate([boundary_row, span_row[held]])
    cell_inside = np.concatenate([np.zeros(len(boundary), dtype=bool), np.ones(int(held.sum()), dtype=bool)])
    cell_key = _key(element_group[cell_element], cell_col, cell_row, shape)
    return origin, shape, cell_key, cell_element, cell_inside


def _cell_index(value: NDArray[np.float64], origin: float) -> NDArray[np.int64]:
    return np.floor((value - origin) / CELL_M).astype(np.int64)


def _key(
    first: NDArray[np.int64], col: NDArray[np.int64], row: NDArray[np.int64], shape: tuple[int, int]
) -> NDArray[np.int64]:
    return (first * shape[0] + col) * shape[1] + row


def _unkey(
    key: NDArray[np.int64], shape: tuple[int, int]
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    rest, row = np.divmod(key, shape[1])
    first, col = np.divmod(rest, shape[0])
    return first, col, row


def _expand(
    owner: NDArray[np.int64], start: NDArray[np.int64], stop: NDArray[np.int64]
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Every index of the ranges ``start[i] .. stop[i] - 1``, with its owner ``owner[i]``."""
    count = np.maximum(stop - start, 0)
    shift = start - (np.cumsum(count) - count)
    return np.repeat(owner, count), np.arange(int(count.sum())) + np.repeat(shift, count)
