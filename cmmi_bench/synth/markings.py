"""Road-marking geometry on the ground plane: painted lines as quads, zebra stripes.

Both pictures of the world, the camera render (:mod:`cmmi_bench.synth.camera`) and the
BEV frame (:mod:`cmmi_bench.render.viz`), paint markings from the same geometry, so a dash or a
stripe sits at the same place in both. Everything here is 2-D, in whatever ground frame
the input is in (the ego frame of a sample, in practice), metres.

Examples
--------
>>> import shapely
>>> quads = marking_quads([shapely.LineString([(0, 0), (20, 0)])], 0.2, dash_m=3.0, gap_m=6.0)
>>> quads.shape  # dashes start at 0, 9 and 18 m; the last one is cut at the line's end
(3, 4, 2)
>>> len(zebra_stripes(shapely.box(0, 0, 3, 8)))  # 8 m crossing, 0.5 m stripes and gaps
8
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.schema import MapLayer

#: Lane divider dash and gap lengths (metres): a short urban pattern.
LANE_DASH_M = 3.0
LANE_GAP_M = 6.0
#: Painted line widths (metres).
LANE_MARKING_WIDTH_M = 0.15
ROAD_DIVIDER_WIDTH_M = 0.2
ROAD_BOUNDARY_WIDTH_M = 0.25
#: Zebra stripe width and the gap between stripes, along the crossing's long axis (metres).
ZEBRA_STRIPE_M = 0.5
ZEBRA_GAP_M = 0.5
#: Solid lines are cut into straight pieces at most this long, so curves stay smooth.
_SOLID_PIECE_M = 2.0

#: Ground surfaces in painting order (later ones cover earlier ones where they overlap).
GROUND_AREA_LAYERS = (MapLayer.walkway, MapLayer.carpark, MapLayer.drivable_area, MapLayer.intersection)
#: Painted lines in painting order: layer, width (m), dash length (m, None for solid), gap (m).
PAINTED_LINE_LAYERS: tuple[tuple[MapLayer, float, float | None, float], ...] = (
    (MapLayer.road_boundary, ROAD_BOUNDARY_WIDTH_M, None, 0.0),
    (MapLayer.lane_divider, LANE_MARKING_WIDTH_M, LANE_DASH_M, LANE_GAP_M),
    (MapLayer.road_divider, ROAD_DIVIDER_WIDTH_M, None, 0.0),
)


def marking_quads(
    lines: Sequence[shapely.LineString], width_m: float, *, dash_m: float | None = None, gap_m: float = 0.0
) -> NDArray[np.float64]:
    """Painted lines as ground quads, ``(Q, 4, 2)`` x, y in the lines' frame (metres).

    Each quad is a straight piece of paint ``width_m`` wide, corners in order left-start,
    left-end, right-end, right-start (left of the line's direction). With ``dash_m`` the
    line is dashed: dashes of ``dash_m`` every ``dash_m + gap_m`` metres of arc length,
    starting at the line's first vertex (so the pattern is fixed to the line, not to the
    viewer); without it the line is solid, cut into pieces of at most 2 m. A dash on a
    curve is its straight chord.

    Examples
    --------
    >>> q = marking_quads([shapely.LineString([(0, 0), (1, 0)])], 0.2)
    >>> q.round(3).tolist()
    [[[0.0, 0.1], [1.0, 0.1], [1.0, -0.1], [0.0, -0.1]]]
    """
    starts: list[NDArray[np.float64]] = []
    ends: list[NDArray[np.float64]] = []
    for line in lines:
        if line.is_empty or line.length <= 0.0:
            continue
        if dash_m is None:
            xy = shapely.get_coordinates(shapely.segmentize(line, _SOLID_PIECE_M))
            starts.append(xy[:-1])
            ends.append(xy[1:])
        else:
            s0 = np.arange(0.0, line.length, dash_m + gap_m)
            s1 = np.minimum(s0 + dash_m, line.length)
            starts.append(shapely.get_coordinates(shapely.line_interpolate_point(line, s0)))
            ends.append(shapely.get_coordinates(shapely.line_interpolate_point(line, s1)))
    if not starts:
        return np.zeros((0, 4, 2))
    a = np.concatenate(starts)
    b = np.concatenate(ends)
    along = b - a
    length = np.hypot(along[:, 0], along[:, 1])
    keep = length > 1e-9  # repeated vertices give no paint
    a, b, along, length = a[keep], b[keep], along[keep], length[keep]
    left = np.stack([-along[:, 1], along[:, 0]], axis=1) / length[:, None] * (0.5 * width_m)
    return np.stack([a + left, b + left, b - left, a - left], axis=1)


def zebra_stripes(
    crossing: shapely.Polygon | shapely.MultiPolygon, stripe_m: float = ZEBRA_STRIPE_M, gap_m: float = ZEBRA_GAP_M
) -> list[shapely.Polygon]:
    """The painted stripes of a pedestrian crossing, as polygons in the crossing's frame.

    Stripes run across the crossing's short axis (the direction traffic drives through
    it) and repeat along its long axis (the direction people walk), ``stripe_m`` wide with
    ``gap_m`` between them, starting at one end of the crossing's minimum rotated
    rectangle; each is cut to the crossing's outline.

    Examples
    --------
    >>> [round(s.area, 6) for s in zebra_stripes(shapely.box(0, 0, 2, 3))]
    [1.0, 1.0, 1.0]
    """
    if crossing.is_empty or crossing.area <= 0.0:
        return []
    corners = shapely.get_coordinates(crossing.minimum_rotated_rectangle)[:4]
    edge_a, edge_b = corners[1] - corners[0], corners[2] - corners[1]
    if np.hypot(*edge_a) >= np.hypot(*edge_b):
        origin, long_axis, short_axis = corners[0], edge_a, edge_b
    else:
        origin, long_axis, short_axis = corners[1], edge_b, corners[0] - corners[1]
    long_len = float(np.hypot(*long_axis))
    u = long_axis / long_len
    s0 = np.arange(0.0, long_len, stripe_m + gap_m)
    s1 = np.minimum(s0 + stripe_m, long_len)
    base0 = origin + s0[:, None] * u
    base1 = origin + s1[:, None] * u
    rects = shapely.polygons(np.stack([base0, base1, base1 + short_axis, base0 + short_axis], axis=1))
    parts = shapely.get_parts(shapely.intersection(rects, crossing))
    return [p for p in parts if isinstance(p, shapely.Polygon) and p.area > 1e-6]
