"""Dense 2-D polylines: the centrelines, paths and walking lines of the synthetic world.

Every path in the world (a lane centreline, an agent's route, the ego's route with its
lane changes baked in) is an ``(P, 2)`` array of x, y points in the map's global frame,
metres, resampled at a uniform arc-length step so that a position along it is an index
computation rather than a search.

Examples
--------
>>> import numpy as np
>>> line = resample(np.array([[0.0, 0.0], [10.0, 0.0]]), 2.5)
>>> line[:, 0].tolist()
[0.0, 2.5, 5.0, 7.5, 10.0]
>>> offset(line, 1.0)[0].tolist()  # one metre to the left of the direction of travel
[0.0, 1.0]
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: Arc-length step (metres) of every dense centreline and path.
STEP_M = 0.5


def arc_length(xy: ArrayLike) -> FloatArray:
    """``(P,)`` cumulative arc length of an ``(P, 2)`` polyline, metres, starting at 0.

    Examples
    --------
    >>> arc_length([[0, 0], [3, 4], [3, 5]]).tolist()
    [0.0, 5.0, 6.0]
    """
    pts = np.asarray(xy, dtype=np.float64)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def resample(xy: ArrayLike, step: float = STEP_M) -> FloatArray:
    """The polyline resampled at ``ceil(length / step)`` equal arc-length intervals (ends kept).

    Repeated points are dropped first. The spacing is ``length / n`` (at most ``step``).

    Examples
    --------
    >>> resample([[0, 0], [1, 0], [1, 0], [1, 1]], 0.5).tolist()
    [[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 1.0]]
    """
    pts = np.asarray(xy, dtype=np.float64)
    keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9])
    pts = pts[keep]
    s = arc_length(pts)
    n = max(int(np.ceil(s[-1] / step - 1e-9)), 1)
    target = np.linspace(0.0, s[-1], n + 1)
    return np.column_stack([np.interp(target, s, pts[:, 0]), np.interp(target, s, pts[:, 1])])


def headings(xy: ArrayLike) -> FloatArray:
    """``(P,)`` tangent heading (radians) at every point: central differences, one-sided at the ends.

    Examples
    --------
    >>> headings([[0, 0], [1, 1], [2, 2]]).round(4).tolist()
    [0.7854, 0.7854, 0.7854]
    """
    pts = np.asarray(xy, dtype=np.float64)
    d = np.empty_like(pts)
    d[1:-1] = pts[2:] - pts[:-2]
    d[0] = pts[1] - pts[0]
    d[-1] = pts[-1] - pts[-2]
    return np.arctan2(d[:, 1], d[:, 0])


def normals(xy: ArrayLike) -> FloatArray:
    """``(P, 2)`` unit normals pointing to the left of the direction of travel."""
    h = headings(xy)
    return np.column_stack([-np.sin(h), np.cos(h)])


def offset(xy: ArrayLike, distance: ArrayLike) -> FloatArray:
    """The polyline shifted ``distance`` metres to its left (negative: right), point by point.

    ``distance`` is a scalar or ``(P,)``. Exact for straight lines and circular arcs
    whose radius exceeds the offset, which is all this world builds.
    """
    pts = np.asarray(xy, dtype=np.float64)
    return pts + normals(pts) * np.asarray(distance, dtype=np.float64).reshape(-1, 1)


def curvature(xy: ArrayLike) -> FloatArray:
    """``(P,)`` signed curvature (1/m, left turns positive) from heading change per arc length."""
    pts = np.asarray(xy, dtype=np.float64)
    h = np.unwrap(headings(pts))
    s = arc_length(pts)
    return np.gradient(h, s)


def ribbon(xy: ArrayLike, left: float, right: float) -> FloatArray:
    """``(2P, 2)`` outline of the band between offsets ``right < left`` (metres, left positive).

    The outline runs along the left edge and back along the right edge; pass it to
    ``shapely.Polygon``.
    """
    pts = np.asarray(xy, dtype=np.float64)
    return np.concatenate([offset(pts, left), offset(pts, right)[::-1]])


def interpolate(xy: ArrayLike, s: ArrayLike) -> FloatArray:
    """Points at arc lengths ``s`` (clipped to the line), ``(..., 2)``."""
    pts = np.asarray(xy, dtype=np.float64)
    cum = arc_length(pts)
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, cum[-1])
    return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=-1)


def slice_by_length(xy: ArrayLike, s0: float, s1: float, step: float = STEP_M) -> FloatArray:
    """The piece of the polyline between arc lengths ``s0 < s1``, resampled at ``step``."""
    pts = np.asarray(xy, dtype=np.float64)
    cum = arc_length(pts)
    inner = pts[(cum > s0) & (cum < s1)]
    return resample(np.concatenate([interpolate(pts, [s0]), inner, interpolate(pts, [s1])]), step)


def project(xy: ArrayLike, points: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Arc length along and signed lateral offset (left positive) of ``(N, 2)`` points.

    Each point is projected onto the tangent at its nearest polyline vertex, which is exact
    to well under a centimetre for the dense lines of this world.

    Examples
    --------
    >>> s, d = project(resample([[0, 0], [10, 0]]), [[3.2, -1.0]])
    >>> s.round(6).tolist(), d.round(6).tolist()
    ([3.2], [-1.0])
    """
    pts = np.asarray(xy, dtype=np.float64)
    q = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    cum = arc_length(pts)
    h = headings(pts)
    nearest = np.argmin(((q[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2), axis=1)
    rel = q - pts[nearest]
    c, sn = np.cos(h[nearest]), np.sin(h[nearest])
    return cum[nearest] + c * rel[:, 0] + sn * rel[:, 1], -sn * rel[:, 0] + c * rel[:, 1]


def quintic_hermite(
    p0: ArrayLike, h0: float, p1: ArrayLike, h1: float, tangent_scale: float, step: float = STEP_M
) -> FloatArray:
    """A curve from ``p0`` (heading ``h0``) to ``p1`` (heading ``h1``) with zero curvature at both ends.

    Quintic Hermite interpolation with end tangents of length ``tangent_scale`` times the
    chord and zero second derivatives, so a path joining straight lanes has continuous
    curvature (no yaw-acceleration spike at the joins). Resampled at ``step``.

    Examples
    --------
    >>> c = quintic_hermite([0, 0], 0.0, [10, 10], np.pi / 2, 1.2)
    >>> c[0].tolist(), c[-1].round(9).tolist(), abs(float(curvature(c)[0])) < 0.01
    ([0.0, 0.0], [10.0, 10.0], True)
    """
    a = np.asarray(p0, dtype=np.float64)
    b = np.asarray(p1, dtype=np.float64)
    length = tangent_scale * float(np.hypot(*(b - a)))
    v0 = length * np.array([np.cos(h0), np.sin(h0)])
    v1 = length * np.array([np.cos(h1), np.sin(h1)])
    u = np.linspace(0.0, 1.0, 400)[:, None]
    basis_p0 = 1 - 10 * u**3 + 15 * u**4 - 6 * u**5
    basis_v0 = u - 6 * u**3 + 8 * u**4 - 3 * u**5
    basis_p1 = 10 * u**3 - 15 * u**4 + 6 * u**5
    basis_v1 = -4 * u**3 + 7 * u**4 - 3 * u**5
    return resample(basis_p0 * a + basis_v0 * v0 + basis_p1 * b + basis_v1 * v1, step)


def from_curvature(start: ArrayLike, heading: float, kappa: ArrayLike, step: float = STEP_M) -> FloatArray:
    """Integrate a curvature profile ``kappa`` (1/m, one value per ``step`` of arc length) into points.

    Returns ``(len(kappa) + 1, 2)`` points starting at ``start`` with initial ``heading``
    (midpoint rule, so a constant profile gives a circular arc).
    """
    k = np.asarray(kappa, dtype=np.float64)
    theta = heading + np.concatenate([[0.0], np.cumsum(k * step)])
    mid = 0.5 * (theta[:-1] + theta[1:])
    steps = np.column_stack([np.cos(mid), np.sin(mid)]) * step
    points: NDArray[np.float64] = np.asarray(start, dtype=np.float64) + np.concatenate(
        [[[0.0, 0.0]], np.cumsum(steps, axis=0)]
    )
    return points
