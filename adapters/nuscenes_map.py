"""The nuScenes map expansion (``maps/expansion/<location>.json``) as :class:`MapElement` s.

The expansion stores geometry as shared ``node`` records (x, y in the global frame of the
location), ``polygon`` records (exterior node ring plus holes) and ``line`` records (node
chains); each layer's records point at them. Lanes and lane connectors have no stored
centreline: it is the ``arcline_path_3`` of the lane, a chain of arcline paths (three
segments each, every segment a left arc, a straight or a right arc), discretised here at
:data:`CENTERLINE_RESOLUTION_M`. Their successors and predecessors come from ``connectivity``.

Layers kept: drivable_area, road_segment (intersection ones as ``intersection``),
road_block (``roadblock``), lane, lane_connector (those with a polygon), ped_crossing,
walkway, stop_line, carpark_area (``carpark``), road_divider, lane_divider.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from cmmi_bench.adapters.nuscenes_common import file_signature
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import MapElement, MapLayer

#: Spacing of the discretised lane centrelines, metres.
CENTERLINE_RESOLUTION_M = 0.5

#: expansion layer -> (schema layer, geometry kind)
_POLYGON_LAYERS: Mapping[str, MapLayer] = {
    "road_block": MapLayer.roadblock,
    "ped_crossing": MapLayer.ped_crossing,
    "walkway": MapLayer.walkway,
    "stop_line": MapLayer.stop_line,
    "carpark_area": MapLayer.carpark,
}
_LINE_LAYERS: Mapping[str, MapLayer] = {"road_divider": MapLayer.road_divider, "lane_divider": MapLayer.lane_divider}


def expansion_path(root: Path, location: str) -> Path:
    """Where the devkit layout keeps the map expansion of ``location`` under the data root."""
    return root / "maps" / "expansion" / f"{location}.json"


def arcline_points(
    start_pose: Sequence[float], shape: str, radius: float, segment_lengths: Sequence[float], resolution: float
) -> np.ndarray:
    """(K, 2) points along one arcline path: ``shape`` is three of ``L`` / ``S`` / ``R``.

    Starts at ``start_pose`` (x, y, heading) and follows each segment for its length: ``L``
    turns counter-clockwise and ``R`` clockwise on a circle of ``radius`` metres, ``S`` goes
    straight. Points are spaced at most ``resolution`` metres apart along the path.

    Examples
    --------
    >>> pts = arcline_points([0.0, 0.0, 0.0], "LSR", 10.0, [np.pi * 5, 2.0, 0.0], 0.5)
    >>> np.round(pts[-1], 6).tolist()  # a quarter circle left, then 2 m straight up
    [10.0, 12.0]
    """
    x, y, heading = (float(v) for v in start_pose)
    points = [(x, y)]
    for kind, length in zip(shape, segment_lengths):
        length = float(length)
        if length <= 0:
            continue
        steps = max(1, int(np.ceil(length / resolution)))
        s = np.linspace(0.0, length, steps + 1)[1:]
        if kind == "S" or radius <= 0:
            xs, ys, hs = x + s * np.cos(heading), y + s * np.sin(heading), np.full_like(s, heading)
        else:
            turn = 1.0 if kind == "L" else -1.0
            hs = heading + turn * s / radius
            xs = x + turn * radius * (np.sin(hs) - np.sin(heading))
            ys = y - turn * radius * (np.cos(hs) - np.cos(heading))
        points.extend(zip(xs.tolist(), ys.tolist()))
        x, y, heading = float(xs[-1]), float(ys[-1]), float(hs[-1])
    return np.array(points)


def load_expansion(path: Path, map_id: str) -> tuple[MapElement, ...]:
    """Every element of the expansion file ``path`` kept by this adapter, global frame (cached per process while
    unchanged)."""
    return _load_expansion(path, map_id, file_signature(path))


@lru_cache(maxsize=4)
def _load_expansion(path: Path, map_id: str, signature: tuple[tuple[int, int], ...]) -> tuple[MapElement, ...]:
    try:
        with open(path, "rb") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise InputError(path, None, "a nuScenes map expansion JSON file", got="no such file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)) from None
    if not isinstance(data, dict):
        raise InputError(path, None, "a JSON object with the expansion layers", got=type(data).__name__)
    return tuple(_Expansion(path, map_id, data).elements())


class _Expansion:
    """Resolves node, line and polygon tokens of one expansion file."""

    def __init__(self, path: Path, map_id: str, data: Mapping[str, Any]) -> None:
        self.path, self.map_id, self.data = path, map_id, data
        self.nodes = {n["token"]: (float(n["x"]), float(n["y"])) for n in self._layer("node")}
        self.lines = {r["token"]: r for r in self._layer("line")}
        self.polygons = {r["token"]: r for r in self._layer("polygon")}

    def _layer(self, name: str) -> list[dict[str, Any]]:
        records = self.data.get(name, [])
        if not isinstance(records, list) or not all(isinstance(r, dict) and "token" in r for r in records):
            raise InputError(self.path, name, "a list of records with tokens")
        return records

    def _coords(self, tokens: Sequence[str], record: str, field: str) -> list[tuple[float, float]]:
        try:
            return [self.nodes[t] for t in tokens]
        except KeyError as exc:
            raise InputError(
                self.path, field, "node tokens of the expansion", record=record, got=repr(exc.args[0])
            ) from None

    def polygon(self, token: str, record: str, field: str = "polygon_token") -> shapely.Polygon:
        poly = self.polygons.get(token)
        if poly is None:
            raise InputError(self.path, field, "a polygon token of the expansion", record=record, got=repr(token))
        shell = self._coords(poly.get("exterior_node_tokens", ()), token, "exterior_node_tokens")
        holes = [self._coords(h.get("node_tokens", ()), token, "holes") for h in poly.get("holes", ())]
        return (
            shapely.make_valid(shapely.Polygon(shell, [h for h in holes if len(h) >= 3]))
            if len(shell) >= 3
            else shapely.Polygon()
        )

    def line(self, token: str, record: str) -> shapely.LineString:
        line = self.lines.get(token)
        if line is None:
            raise InputError(self.path, "line_token", "a line token of the expansion", record=record, got=repr(token))
        return shapely.LineString(self._coords(line.get("node_tokens", ()), token, "node_tokens"))

    def centerline(self, lane: str) -> shapely.LineString | None:
        paths = self.data.get("arcline_path_3", {}).get(lane)
        if not paths:
            return None
        parts = [
            arcline_points(
                p["start_pose"], p["shape"], float(p["radius"]), p["segment_length"], CENTERLINE_RESOLUTION_M
            )
            for p in paths
        ]
        points = np.concatenate([parts[0], *(part[1:] for part in parts[1:])])
        return shapely.LineString(points) if len(points) >= 2 else None

    def elements(self) -> list[MapElement]:
        out: list[MapElement] = []

        def add(layer: MapLayer, token: str, geometry: shapely.Geometry, **extra: Any) -> None:
            if not geometry.is_empty:
                out.append(MapElement(self.map_id, token, layer, geometry, **extra))

        for record in self._layer("drivable_area"):
            tokens = record.get("polygon_tokens") or ([record["polygon_token"]] if record.get("polygon_token") else [])
            parts = [self.polygon(t, record["token"], "polygon_tokens") for t in tokens]
            add(MapLayer.drivable_area, record["token"], shapely.union_all(parts) if parts else shapely.Polygon())
        for record in self._layer("road_segment"):
            if record.get("is_intersection"):
                add(MapLayer.intersection, record["token"], self.polygon(record["polygon_token"], record["token"]))
        for name, layer in _POLYGON_LAYERS.items():
            for record in self._layer(name):
                parent = record.get("road_segment_token") or record.get("road_block_token")
                add(
                    layer,
                    record["token"],
                    self.polygon(record["polygon_token"], record["token"]),
                    parent_id=parent or None,
                )
        for name, layer in _LINE_LAYERS.items():
            for record in self._layer(name):
                add(layer, record["token"], self.line(record["line_token"], record["token"]))
        connectivity = self.data.get("connectivity", {})
        for name, layer in (("lane", MapLayer.lane), ("lane_connector", MapLayer.lane_connector)):
            for record in self._layer(name):
                if not record.get("polygon_token"):
                    continue  # some lane connectors have only a centreline; the schema needs an area
                links = connectivity.get(record["token"], {})
                add(
                    layer,
                    record["token"],
                    self.polygon(record["polygon_token"], record["token"]),
                    centerline=self.centerline(record["token"]),
                    predecessors=tuple(links.get("incoming", ())),
                    successors=tuple(links.get("outgoing", ())),
                )
        return out
