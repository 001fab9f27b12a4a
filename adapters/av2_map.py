"""Argoverse 2 vector maps (``map/log_map_archive_*.json``) as :class:`MapElement`s.

Each AV2 sensor log ships its own local vector map in the **city frame** (metres, the same
frame as ``city_SE3_egovehicle.feather``). It holds three tables, all turned into map
elements here, in the city frame, with z dropped (elements are 2-D; the ground height lives
in the log's ground-height raster, which no map layer needs):

* ``lane_segments`` -> :attr:`MapLayer.lane` (or :attr:`MapLayer.lane_connector` when
  ``is_intersection``): the polygon closed by the left boundary and the reversed right
  boundary, the centreline as the mean of the two boundaries resampled to the same number of
  points by arc length (the way av2's ``compute_midpoint_line`` builds it), and the lane graph
  (``predecessors``, ``successors``). A painted boundary (``*_lane_mark_type`` other than
  ``NONE``) also becomes one :attr:`MapLayer.lane_divider` line; a boundary shared by two
  neighbouring lanes is emitted once.
* ``drivable_areas`` -> :attr:`MapLayer.drivable_area` polygons (``area_boundary``).
* ``pedestrian_crossings`` -> :attr:`MapLayer.ped_crossing` polygons: ``edge1`` followed by
  ``edge2`` reversed, as av2's ``PedestrianCrossing.polygon``.

Element ids are the AV2 ids as strings (lane dividers: ``<lane id>:left`` / ``:right``).

Examples
--------
>>> archive = {"lane_segments": {"1": {"id": 1, "is_intersection": False,
...     "left_lane_boundary": [{"x": 0, "y": 2, "z": 0}, {"x": 10, "y": 2, "z": 0}],
...     "right_lane_boundary": [{"x": 0, "y": -2, "z": 0}, {"x": 10, "y": -2, "z": 0}],
...     "left_lane_mark_type": "DASHED_WHITE", "right_lane_mark_type": "NONE",
...     "predecessors": [], "successors": [2]}},
...     "drivable_areas": {}, "pedestrian_crossings": {}}
>>> elements = map_elements_from_archive(archive, "m")
>>> [(e.layer.value, e.element_id) for e in elements]
[('lane', '1'), ('lane_divider', '1:left')]
>>> list(elements[0].centerline.coords), elements[0].successors
([(0.0, 0.0), (10.0, 0.0)], ('2',))
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import MapElement, MapLayer

#: The glob of a log's vector map inside ``<log>/map/``.
MAP_ARCHIVE_GLOB = "log_map_archive_*.json"
_NO_MARKING = "NONE"


def map_archive_path(log_dir: Path) -> Path:
    """The one ``map/log_map_archive_*.json`` of a log folder (:class:`InputError` unless exactly one)."""
    found = sorted((log_dir / "map").glob(MAP_ARCHIVE_GLOB))
    if len(found) != 1:
        raise InputError(log_dir / "map", None, f"exactly one {MAP_ARCHIVE_GLOB}", got=f"{len(found)} files")
    return found[0]


def map_id_of(archive: Path) -> str:
    """The map id of an archive: its file name without ``log_map_archive_`` and ``.json``.

    >>> map_id_of(Path("log_map_archive_7fab____PIT_city_47896.json"))
    '7fab____PIT_city_47896'
    """
    return archive.name.removeprefix("log_map_archive_").removesuffix(".json")


def city_of(archive: Path) -> str:
    """The city code in an archive's name (``PIT``, ``MIA``, ...), ``""`` when absent.

    >>> city_of(Path("log_map_archive_7fab____PIT_city_47896.json"))
    'PIT'
    """
    stem = map_id_of(archive)
    return stem.split("____", 1)[1].split("_city_", 1)[0] if "____" in stem else ""


def _xy(points: Any, path: Path, record: str, field: str) -> NDArray[np.float64]:
    try:
        xy = np.array([[float(p["x"]), float(p["y"])] for p in points], dtype=np.float64)
    except (TypeError, KeyError, ValueError):
        raise InputError(path, field, "a list of {x, y, z} points", record=record, got=repr(points)[:80]) from None
    if xy.shape[0] < 2 or not np.isfinite(xy).all():
        raise InputError(path, field, "at least 2 finite points", record=record, got=f"{xy.shape[0]} points")
    return xy


def resample_polyline(points: NDArray[np.float64], count: int) -> NDArray[np.float64]:
    """``count`` points spaced evenly by arc length along an ``(N, 2)`` polyline (ends kept).

    >>> resample_polyline(np.array([[0.0, 0.0], [4.0, 0.0]]), 3).tolist()
    [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]
    """
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    if arc[-1] == 0.0:
        return np.repeat(points[:1], count, axis=0)
    targets = np.linspace(0.0, arc[-1], count)
    return np.stack([np.interp(targets, arc, points[:, k]) for k in range(points.shape[1])], axis=1)


def lane_centerline(left: NDArray[np.float64], right: NDArray[np.float64]) -> NDArray[np.float64]:
    """The midline of two ``(N, 2)``/``(M, 2)`` lane boundaries, both running in driving direction."""
    count = max(len(left), len(right))
    return 0.5 * (resample_polyline(left, count) + resample_polyline(right, count))


def _polygon(ring: NDArray[np.float64]) -> shapely.Geometry:
    polygon = shapely.Polygon(ring)
    # Hand-drawn boundaries sometimes self-touch; make_valid keeps the area as a (Multi)Polygon.
    return polygon if polygon.is_valid else shapely.make_valid(polygon)


def _ids(values: Any) -> tuple[str, ...]:
    return tuple(str(v) for v in (values or ()))


def _divider_key(line: NDArray[np.float64]) -> tuple[float, ...]:
    ends = np.round(line, 3)
    if tuple(ends[0]) > tuple(ends[-1]):
        ends = ends[::-1]
    return tuple(ends.ravel().tolist())


def map_elements_from_archive(
    archive: Mapping[str, Any], map_id: str, *, path: Path = Path("<memory>")
) -> list[MapElement]:
    """Map elements (city frame) of a parsed ``log_map_archive_*.json``; see the module docstring.

    Raises :class:`InputError` naming ``path``, the element id and the field for malformed entries.
    """
    for table in ("lane_segments", "drivable_areas", "pedestrian_crossings"):
        if not isinstance(archive.get(table), Mapping):
            raise InputError(path, table, "an object of map entries keyed by id", got=type(archive.get(table)).__name__)
    elements: list[MapElement] = []
    dividers: set[tuple[float, ...]] = set()
    for key, lane in archive["lane_segments"].items():
        record = str(lane.get("id", key)) if isinstance(lane, Mapping) else str(key)
        if not isinstance(lane, Mapping):
            raise InputError(path, "lane_segments", "lane segment objects", record=record, got=type(lane).__name__)
        left = _xy(lane.get("left_lane_boundary"), path, record, "left_lane_boundary")
        right = _xy(lane.get("right_lane_boundary"), path, record, "right_lane_boundary")
        layer = MapLayer.lane_connector if lane.get("is_intersection") else MapLayer.lane
        elements.append(
            MapElement(
                map_id,
                record,
                layer,
                _polygon(np.concatenate([left, right[::-1]])),
                centerline=shapely.LineString(lane_centerline(left, right)),
                predecessors=_ids(lane.get("predecessors")),
                successors=_ids(lane.get("successors")),
            )
        )
        for side, line in (("left", left), ("right", right)):
            if str(lane.get(f"{side}_lane_mark_type", _NO_MARKING)) == _NO_MARKING:
                continue
            key_ = _divider_key(line)
            if key_ not in dividers:
                dividers.add(key_)
                elements.append(MapElement(map_id, f"{record}:{side}", MapLayer.lane_divider, shapely.LineString(line)))
    for key, area in archive["drivable_areas"].items():
        record = str(area.get("id", key)) if isinstance(area, Mapping) else str(key)
        ring = _xy(area.get("area_boundary") if isinstance(area, Mapping) else None, path, record, "area_boundary")
        elements.append(MapElement(map_id, record, MapLayer.drivable_area, _polygon(ring)))
    for key, crossing in archive["pedestrian_crossings"].items():
        record = str(crossing.get("id", key)) if isinstance(crossing, Mapping) else str(key)
        edges = [
            _xy(crossing.get(e) if isinstance(crossing, Mapping) else None, path, record, e) for e in ("edge1", "edge2")
        ]
        elements.append(
            MapElement(map_id, record, MapLayer.ped_crossing, _polygon(np.concatenate([edges[0], edges[1][::-1]])))
        )
    return elements


def read_map_archive(path: str | Path) -> tuple[str, list[MapElement]]:
    """Read a ``log_map_archive_*.json``: its map id (:func:`map_id_of`) and its elements.

    Raises
    ------
    InputError
        Unreadable or invalid JSON, or a malformed entry.
    """
    path = Path(path)
    try:
        archive = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(path, None, "a readable AV2 vector map JSON", got=str(exc)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)) from None
    if not isinstance(archive, Mapping):
        raise InputError(
            path,
            None,
            "a JSON object with lane_segments, drivable_areas, pedestrian_crossings",
            got=type(archive).__name__,
        )
    map_id = map_id_of(path)
    return map_id, map_elements_from_archive(archive, map_id, path=path)
