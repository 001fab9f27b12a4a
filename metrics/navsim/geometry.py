"""Vectorised planar predicates used by the scorer, with shapely's semantics.

* :func:`convex_intersects` (convex polygons and segments) and :func:`rectangles_intersect`
  (oriented boxes) are shapely/GEOS ``intersects``: touching counts as intersecting. Both
  are the separating-axis test: two convex sets are disjoint exactly when their projections
  onto some edge normal of either are disjoint.
* :func:`farther_than` is ``shapely.distance(line, point) > limit``, decided in NumPy where
  the distance is clearly on one side of the limit and by GEOS where it is not.
* :func:`relative_angle` is nuPlan ``get_agent_relative_angle``
  (``nuplan/planning/simulation/observation/idm/utils.py``): ``arccos`` of the dot product of
  the ego heading and the unit vector to the agent, *unclipped*, so a coincident point gives
  NaN and is then neither ahead nor behind, as in the original.

Examples
--------
>>> import numpy as np
>>> square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
>>> convex_intersects(np.stack([square, square]), np.stack([square + [1.0, 0.0], square + [1.5, 0.0]])).tolist()
[True, False]
>>> round(float(np.degrees(relative_angle(np.array([0.0, 0.0, 0.0]), np.array([0.0, 1.0])))), 6)
90.0
>>> import shapely
>>> line = np.array([shapely.LineString([(0, 0), (10, 0)])])
>>> farther_than(line, np.array([[[5.0, 0.4], [5.0, 0.5], [5.0, 0.6], [10.5, 0.0]]]), 0.5).tolist()
[[False, False, True, False]]
"""

from __future__ import annotations

import numpy as np
import shapely
from numpy.typing import NDArray

#: Where NumPy's point-to-line distance is this close to the limit (m, at least; more for
#: coordinates far from the origin, :data:`_UNSURE_PER_M` of the largest), GEOS decides.
_UNSURE_M = 1e-6
_UNSURE_PER_M = 1e-9
#: Segments farther than the limit plus this (m) from the box of a scene's points are not measured.
_PRUNE_REACH_M = 1.0


def _edge_normals(polygon: NDArray[np.float64]) -> NDArray[np.float64]:
    edges = np.roll(polygon, -1, axis=-2) - polygon
    return np.stack([-edges[..., 1], edges[..., 0]], axis=-1)


def convex_intersects(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether convex polygons (or segments) ``a`` (K, Na, 2) and ``b`` (K, Nb, 2) meet, pairwise.

    Vertices in either orientation, rings not closed; a 2-vertex "polygon" is a segment.
    Returns (K,) bool.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    axes = np.concatenate([_edge_normals(a), _edge_normals(b)], axis=-2)  # (K, Na + Nb, 2)
    axes_t = np.swapaxes(axes, -1, -2)
    proj_a = a @ axes_t  # (K, Na, axes)
    proj_b = b @ axes_t
    separated = (proj_a.max(axis=-2) < proj_b.min(axis=-2)) | (proj_b.max(axis=-2) < proj_a.min(axis=-2))
    meets: NDArray[np.bool_] = ~separated.any(axis=-1)
    return meets


def rectangles_intersect(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether oriented rectangles ``a`` and ``b`` (K, 5: centre x, y, heading, length, width) meet, pairwise.

    The separating-axis test with each rectangle's two axes; touching counts as meeting.
    Returns (K,) bool.
    """
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    ca, sa, cb, sb = np.cos(a[:, 2]), np.sin(a[:, 2]), np.cos(b[:, 2]), np.sin(b[:, 2])
    la, wa, lb, wb = a[:, 3] / 2, a[:, 4] / 2, b[:, 3] / 2, b[:, 4] / 2
    cos_d = np.abs(ca * cb + sa * sb)
    sin_d = np.abs(sa * cb - ca * sb)
    separated = (
        (np.abs(dx * ca + dy * sa) > la + lb * cos_d + wb * sin_d)
        | (np.abs(dy * ca - dx * sa) > wa + lb * sin_d + wb * cos_d)
        | (np.abs(dx * cb + dy * sb) > lb + la * cos_d + wa * sin_d)
        | (np.abs(dy * cb - dx * sb) > wb + la * sin_d + wa * cos_d)
    )
    meets: NDArray[np.bool_] = ~separated
    return meets


def relative_angle(pose: NDArray[np.float64], point: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle (rad, [0, pi] or NaN) between ``pose`` (..., 3) heading and the direction to ``point`` (..., 2)."""
    vector = point - pose[..., :2]
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = vector / np.linalg.norm(vector, axis=-1, keepdims=True)
        dot = np.cos(pose[..., 2]) * unit[..., 0] + np.sin(pose[..., 2]) * unit[..., 1]
        angle: NDArray[np.float64] = np.arccos(dot)
        return angle


def farther_than(lines: NDArray[np.object_], points: NDArray[np.float64], limit: float) -> NDArray[np.bool_]:
    """Whether each point is farther than ``limit`` from its scene's line: ``shapely.distance(line, point) > limit``.

    ``lines`` (B,) LineStrings, ``points`` (B, ..., 2); returns (B, ...) bool. The distance to each
    segment near the scene's points is computed here for all points at once; where it is within
    rounding of ``limit`` (or not a number: points that are not finite, missing lines) GEOS
    answers, so the result is GEOS's whatever the rounding here.
    """
    points = np.asarray(points, dtype=np.float64)
    b = len(lines)
    if points.size == 0:
        return np.zeros(points.shape[:-1], dtype=bool)
    flat = points.reshape(b, -1, 2)
    coords, owner = shapely.get_coordinates(lines, return_index=True)
    same = owner[1:] == owner[:-1]
    start, end, segment_line = coords[:-1][same], coords[1:][same], owner[:-1][same]
    # A segment outside the box of its scene's points widened by limit + _PRUNE_REACH_M is that far from
    # every point along x or y: it cannot be the one within the limit, nor near enough to make a point
    # unsure, so only the others are measured; a point no segment is left for is farther than the limit.
    finite = np.isfinite(flat[..., 0]) & np.isfinite(flat[..., 1])
    reach = limit + _PRUNE_REACH_M
    low = np.where(finite[..., None], flat, np.inf).min(axis=1) - reach
    high = np.where(finite[..., None], flat, -np.inf).max(axis=1) + reach
    near = (np.minimum(start, end) <= high[segment_line]).all(axis=-1) & (
        np.maximum(start, end) >= low[segment_line]
    ).all(axis=-1)
    has_segment = np.bincount(segment_line, minlength=b) > 0
    start, end, segment_line = start[near], end[near], segment_line[near]
    count = np.bincount(segment_line, minlength=b)
    first = np.cumsum(count) - count
    nearest = np.where(has_segment[:, None] & finite, np.inf, np.nan)
    for k in range(int(count.max()) if len(count) else 0):  # the k-th segment of every line that has one
        rows = np.flatnonzero(count > k)
        a, edge = start[first[rows] + k], end[first[rows] + k] - start[first[rows] + k]
        offset = flat[rows] - a[:, None]
        length2 = (edge * edge).sum(axis=-1)[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            along = np.clip((offset * edge[:, None]).sum(axis=-1) / length2, 0.0, 1.0)
        along = np.where(length2 > 0, along, 0.0)
        gap = offset - along[..., None] * edge[:, None]
        nearest[rows] = np.fmin(nearest[rows], np.hypot(gap[..., 0], gap[..., 1]))
    scale = max(1.0, float(np.abs(coords).max()) if len(coords) else 1.0, float(np.nanmax(np.abs(flat), initial=1.0)))
    unsure = ~(np.abs(nearest - limit) > max(_UNSURE_M, _UNSURE_PER_M * scale))
    out = nearest > limit
    scene, point = np.nonzero(unsure)
    if len(scene):
        out[scene, point] = shapely.distance(lines[scene], shapely.points(flat[scene, point])) > limit
    return out.reshape(points.shape[:-1])
