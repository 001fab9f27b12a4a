"""The drivable-area map of a batch of scenes and the ego-area flags derived from it.

NAVSIM's ``PDMDrivableMap`` (``pdm_planner/observation/pdm_occupancy_map.py``) holds, within
100 m of the ego, the ROADBLOCK polygons, the lanes of those roadblocks (LANE), the lane
connectors of the roadblock connectors (LANE_CONNECTOR; the connector polygons themselves
are not stored), INTERSECTION and CARPARK_AREA polygons. ``PDMScorer._calculate_ego_area``
then flags, per simulated state (``pdm_scorer.py``):

* ``non_drivable``: some of the 4 corners lies in no ROADBLOCK / INTERSECTION / CARPARK
  polygon (each corner may be in a different one; lanes and connectors do not count);
* ``multiple_lanes``: more than one LANE / LANE_CONNECTOR polygon holds at least one corner,
  and none holds all four;
* ``oncoming``: the box centre is in no on-route LANE / LANE_CONNECTOR polygon.

Point tests are ``shapely.vectorized.contains`` there, so a point *on* a boundary is not in
the polygon; here :class:`~.polygon_grid.PolygonGrid` answers them for all scenes at once
with the same semantics (``shapely.contains_xy`` wherever a grid cell does not decide them),
one grid per set of layers asked for.

Examples
--------
>>> import numpy as np, shapely
>>> road = shapely.box(-10, -5, 50, 5)
>>> m = DrivableMap.from_polygons([road], [DrivableLayer.roadblock], [0], [False])
>>> pts = np.array([[[0.0, 0.0], [50.0, 0.0]]])      # (B=1, 2 points): inside, on the boundary
>>> m.contains(pts, [DrivableLayer.roadblock]).tolist()
[[True, False]]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import cast

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.metrics.navsim.footprint import Corner
from cmmi_bench.metrics.navsim.polygon_grid import PolygonGrid


class DrivableLayer(str, Enum):
    """The map layers the scorer distinguishes (nuPlan ``SemanticMapLayer`` names)."""

    roadblock = "roadblock"
    lane = "lane"
    lane_connector = "lane_connector"
    intersection = "intersection"
    carpark = "carpark"


#: Layers whose union is the drivable area (``DRIVABLE_AREA`` is queried but never filled).
DRIVABLE_AREA_LAYERS = (DrivableLayer.roadblock, DrivableLayer.intersection, DrivableLayer.carpark)
LANE_LAYERS = (DrivableLayer.lane, DrivableLayer.lane_connector)
_LAYER_CODE = {layer: code for code, layer in enumerate(DrivableLayer)}


@dataclass(frozen=True, slots=True)
class DrivableMap:
    """Map polygons of B scenes in one flat list.

    Attributes
    ----------
    polygons : (M,) shapely polygons, global frame.
    layer : (M,) int codes of :class:`DrivableLayer` (definition order).
    scene : (M,) index of the scene each polygon belongs to.
    on_route : (M,) lane / lane connector listed in the scene's ``route_lane_ids``.
    """

    polygons: NDArray[np.object_]
    layer: NDArray[np.int64]
    scene: NDArray[np.int64]
    on_route: NDArray[np.bool_]
    _grids: dict[tuple[int, ...], PolygonGrid] = field(init=False, repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_polygons(
        cls,
        polygons: Sequence[shapely.Geometry],
        layers: Sequence[DrivableLayer | str],
        scenes: Sequence[int],
        on_route: Sequence[bool],
    ) -> DrivableMap:
        return cls(
            np.asarray(list(polygons), dtype=object),
            np.asarray([_LAYER_CODE[DrivableLayer(v)] for v in layers], dtype=np.int64),
            np.asarray(scenes, dtype=np.int64),
            np.asarray(on_route, dtype=bool),
        )

    def _pairs(
        self, points: NDArray[np.float64], layers: Sequence[DrivableLayer]
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(point, polygon) index pairs with the point strictly inside, same scene, polygon of ``layers``.

        ``points`` (B, ..., 2): row b holds points of scene b; point indices are into the flattened points.
        """
        codes = tuple(sorted({_LAYER_CODE[DrivableLayer(v)] for v in layers}))
        grid = self._grids.get(codes)
        selected = np.flatnonzero(np.isin(self.layer, codes))
        if grid is None:
            grid = self._grids[codes] = PolygonGrid.build(self.polygons[selected], self.scene[selected])
        b = points.shape[0]
        flat = points.reshape(-1, 2)
        per_scene = flat.shape[0] // b if b else 0
        point_idx, poly_idx = grid.inside_pairs(flat, np.arange(len(flat)) // max(per_scene, 1))
        return point_idx, selected[poly_idx]

    def contains(self, points: NDArray[np.float64], layers: Sequence[DrivableLayer]) -> NDArray[np.bool_]:
        """Whether each point lies strictly inside some polygon of ``layers`` of its scene.

        ``points`` (B, ..., 2) global frame; returns (B, ...) bool.
        """
        points = np.asarray(points, dtype=np.float64)
        inside = np.zeros(int(np.prod(points.shape[:-1])), dtype=bool)
        point_idx, _ = self._pairs(points, layers)
        inside[point_idx] = True
        return inside.reshape(points.shape[:-1])


def _codes(layers: Sequence[DrivableLayer]) -> NDArray[np.bool_]:
    """Lookup table: which layer codes are among ``layers``."""
    table = np.zeros(len(DrivableLayer), dtype=bool)
    table[[_LAYER_CODE[v] for v in layers]] = True
    return table


@dataclass(frozen=True, slots=True)
class EgoAreas:
    """Per-state ego-area flags, each (B, P, T) bool (``EgoAreaIndex``)."""

    multiple_lanes: NDArray[np.bool_]
    non_drivable: NDArray[np.bool_]
    oncoming: NDArray[np.bool_]


def ego_areas(corners: NDArray[np.float64], drivable: DrivableMap) -> EgoAreas:
    """Ego-area flags of ego boxes.

    Parameters
    ----------
    corners : (B, P, T, 5, 2) from :func:`~cmmi_bench.metrics.navsim.footprint.ego_corners`.
    drivable : the scenes' map; scene ``b`` of the map is row ``b`` of ``corners``.
    """
    shape = corners.shape[:-2]
    n_boxes = int(np.prod(shape))
    point_idx, poly_idx = drivable._pairs(corners, list(DrivableLayer))
    is_corner = point_idx % 5 != Corner.CENTER  # points are (box, corner) in row-major order
    layer = drivable.layer[poly_idx]

    area = is_corner & _codes(DRIVABLE_AREA_LAYERS)[layer]
    covered = np.zeros(n_boxes * 5, dtype=bool)
    covered[point_idx[area]] = True
    # The stubs type a reduction over one axis as "scalar or array"; over axis 1 of (n_boxes, 4) it is (n_boxes,).
    non_drivable = ~cast(NDArray[np.bool_], covered.reshape(n_boxes, 5)[:, : Corner.CENTER].all(axis=1))

    is_lane = _codes(LANE_LAYERS)[layer]
    lane = is_corner & is_lane
    # corners per (box, lane polygon) pair
    key, corners_in_lane = np.unique(point_idx[lane] // 5 * len(drivable.layer) + poly_idx[lane], return_counts=True)
    key_box = key // max(len(drivable.layer), 1)
    lanes_touched = np.bincount(key_box, minlength=n_boxes)
    one_lane_holds_all = np.zeros(n_boxes, dtype=bool)
    one_lane_holds_all[key_box[corners_in_lane == 4]] = True
    multiple_lanes = (lanes_touched > 1) & ~one_lane_holds_all

    route = ~is_corner & is_lane & drivable.on_route[poly_idx]
    on_route = np.zeros(n_boxes, dtype=bool)
    on_route[point_idx[route] // 5] = True
    return EgoAreas(multiple_lanes.reshape(shape), non_drivable.reshape(shape), (~on_route).reshape(shape))
