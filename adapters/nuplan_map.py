"""nuPlan map GeoPackages (``map.gpkg``) read with sqlite3 + shapely, without GDAL.

A GeoPackage is an SQLite file: every vector layer is a table with an integer primary key
(nuPlan's ``fid``, the id the map API and the NAVSIM logs use) and a geometry column whose
blobs are *GeoPackage binary*: a header (magic ``GP``, version, flags, ``srs_id``, optional
envelope) followed by standard WKB (:func:`parse_gpkg_geometry`). ``gpkg_geometry_columns``
names the geometry column of each table and ``gpkg_spatial_ref_sys`` its coordinate system.

nuPlan's map API (``nuplan/common/maps/nuplan_map/nuplan_map.py``) reads these tables:

============================================  =====================  ==================================
table                                         nuPlan layer           here (:class:`~cmmi_bench.core.schema.MapLayer`)
============================================  =====================  ==================================
``lanes_polygons``                            LANE                   ``lane``
``lane_connectors`` + polygons of              LANE_CONNECTOR         ``lane_connector``
``gen_lane_connectors_scaled_width_polygons``
``lane_groups_polygons``                      ROADBLOCK              ``roadblock``
``lane_group_connectors``                     ROADBLOCK_CONNECTOR    ``drivable_area`` (see below)
``intersections``                             INTERSECTION           ``intersection``
``carpark_areas``                             CARPARK_AREA           ``carpark``
``crosswalks``                                CROSSWALK              ``ped_crossing``
``walkways``                                  WALKWAYS               ``walkway``
``stop_polygons``                             STOP_LINE              ``stop_line`` (polygons)
``baseline_paths``                            BASELINE_PATHS         the ``centerline`` of lanes / connectors
============================================  =====================  ==================================

The links are nuPlan's: a lane's ``parent_id`` is its ``lane_group_fid`` (roadblock), a
connector's its ``lane_group_connector_fid``; a connector leaves the lane ``exit_lane_fid``
and enters ``entry_lane_fid`` (so a lane's successors are the connectors whose
``exit_lane_fid`` it is); roadblock connectors join ``from_lane_group_fid`` to
``to_lane_group_fid`` and give roadblocks their predecessors / successors. Lane and
connector speed limits are ``speed_limit_mps`` (NaN where null).

The schema has no roadblock-connector layer: their polygons are stored as
``drivable_area`` (the closest layer: nuPlan's drivable area is the union of roadblocks,
roadblock connectors, intersections and car parks). NAVSIM's drivable map does not use
roadblock-connector polygons either (only their interior lane connectors), so the NAVSIM
scorer, which reads roadblock / lane / lane_connector / intersection / carpark, is unaffected.
``boundaries`` (lane boundary lines) are not converted.

Frame: nuPlan maps are in the UTM zone of their city (metres; the ``meta`` table's
``projectedCoordSystem``), the frame the logs' ego poses are in. nuPlan's devkit reprojects
every layer to that system with GDAL (``to_crs``); this reader has no projection library and
instead checks that the layer already is in that UTM zone (or in an undefined Cartesian
system) and raises :class:`~cmmi_bench.core.errors.InputError` otherwise.

Examples
--------
>>> import struct, shapely
>>> blob = b"GP" + bytes([0, 1]) + struct.pack("<i", 32611) + shapely.to_wkb(shapely.Point(1.0, 2.0))
>>> parse_gpkg_geometry(blob).wkt
'POINT (1 2)'
"""

from __future__ import annotations

import json
import re
import sqlite3
import struct
from collections import defaultdict
from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import MapElement, MapLayer

#: nuPlan maps release folder name and its version index file.
MAPS_VERSION = "nuplan-maps-v1.0"
#: ``map_location`` values of the logs that are not the map folder's name (NAVSIM's alias).
LOCATION_ALIASES = {"las_vegas": "us-nv-las-vegas-strip"}
#: Envelope sizes in bytes by the header's envelope indicator (GeoPackage spec, table 3).
_ENVELOPE_BYTES = {0: 0, 1: 32, 2: 48, 3: 48, 4: 64}
#: Simple polygon layers: table -> layer.
_AREA_TABLES = {
    "lane_groups_polygons": MapLayer.roadblock,
    "lane_group_connectors": MapLayer.drivable_area,
    "intersections": MapLayer.intersection,
    "carpark_areas": MapLayer.carpark,
    "crosswalks": MapLayer.ped_crossing,
    "walkways": MapLayer.walkway,
    "stop_polygons": MapLayer.stop_line,
}
#: Tables every nuPlan map has and the conversion cannot do without.
REQUIRED_TABLES = (
    "lanes_polygons",
    "lane_connectors",
    "baseline_paths",
    "gen_lane_connectors_scaled_width_polygons",
    "lane_groups_polygons",
    "lane_group_connectors",
)


def gpkg_wkb(blob: bytes, path: str | Path | None = None, record: str | None = None) -> bytes | None:
    """The WKB inside a GeoPackage-binary blob (the header checked and skipped); ``None`` for an empty geometry.

    Raises :class:`InputError` (naming ``path`` and ``record``) for a blob that is not
    standard GeoPackage binary.
    """
    data = bytes(blob)
    if len(data) < 8 or data[:2] != b"GP":
        raise InputError(
            path, "geometry", "a GeoPackage binary geometry (magic 'GP')", record=record, got=repr(data[:4])
        )
    flags = data[3]
    if flags & 0b0010_0000:
        raise InputError(
            path, "geometry", "a standard GeoPackage geometry", record=record, got="an extended GeoPackage geometry"
        )
    envelope = _ENVELOPE_BYTES.get((flags >> 1) & 0b111)
    if envelope is None:
        raise InputError(path, "geometry", "an envelope indicator 0-4", record=record, got=str((flags >> 1) & 0b111))
    return None if flags & 0b0001_0000 else data[8 + envelope :]


def parse_gpkg_geometry(
    blob: bytes, path: str | Path | None = None, record: str | None = None
) -> shapely.Geometry | None:
    """One GeoPackage-binary geometry blob as a shapely geometry; ``None`` for an empty geometry.

    Raises :class:`InputError` (naming ``path`` and ``record``) for a blob that is not
    GeoPackage binary or whose WKB does not parse.
    """
    wkb = gpkg_wkb(blob, path, record)
    if wkb is None:
        return None
    try:
        return shapely.from_wkb(wkb)
    except shapely.errors.GEOSException as exc:
        raise InputError(
            path, "geometry", "valid WKB after the GeoPackage header", record=record, got=str(exc)
        ) from None


def gpkg_srs_id(blob: bytes) -> int:
    """The ``srs_id`` stored in a GeoPackage-binary header."""
    order = "<" if blob[3] & 1 else ">"
    return int(struct.unpack(order + "i", bytes(blob[4:8]))[0])


def utm_zone(text: str) -> tuple[int, bool] | None:
    """``(zone, southern)`` of a UTM coordinate system named by a PROJ string, WKT or ``EPSG:326xx``; else ``None``.

    Examples
    --------
    >>> utm_zone("+proj=utm +zone=19 +datum=WGS84 +units=m +no_defs"), utm_zone("EPSG:32748")
    ((19, False), (48, True))
    """
    if m := re.search(r"\+proj=utm\b.*?\+zone=(\d+)", text):
        return int(m.group(1)), "+south" in text
    if m := re.search(r"UTM[ _]zone[ _](\d+)([NS])", text, re.IGNORECASE):
        return int(m.group(1)), m.group(2).upper() == "S"
    if m := re.fullmatch(r"\s*EPSG:(32[67])(\d\d)\s*", text, re.IGNORECASE):
        return int(m.group(2)), m.group(1) == "327"
    return None


def _rows(conn: sqlite3.Connection, table: str) -> list[dict[str, Any]]:
    cursor = conn.execute(f'SELECT * FROM "{table}"')
    names = [d[0] for d in cursor.description]
    return [dict(zip(names, row)) for row in cursor]


class _GeoPackage:
    """One open ``map.gpkg``: tables by name, with ``fid`` and a parsed ``geometry`` per row."""

    def __init__(self, path: Path) -> None:
        self.path = path
        if not path.is_file():
            raise InputError(path, None, "an existing nuPlan map GeoPackage", got="no such file")
        self.conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            contents = {r["table_name"] for r in _rows(self.conn, "gpkg_contents")}
            self.geometry_columns = {r["table_name"]: r for r in _rows(self.conn, "gpkg_geometry_columns")}
            self.srs = {int(r["srs_id"]): r for r in _rows(self.conn, "gpkg_spatial_ref_sys")}
        except sqlite3.Error as exc:
            self.conn.close()
            raise InputError(
                path,
                None,
                "a GeoPackage (SQLite with gpkg_contents, gpkg_geometry_columns, gpkg_spatial_ref_sys)",
                got=str(exc),
            ) from None
        self.tables = contents
        self.projection = self._projection()

    def _projection(self) -> str | None:
        if "meta" not in self.tables:
            return None
        rows = [r for r in _rows(self.conn, "meta") if r.get("key") == "projectedCoordSystem"]
        return str(rows[0]["value"]) if rows else None

    def _check_frame(self, table: str, srs_id: int) -> None:
        if srs_id in (0, -1):
            return  # undefined Cartesian / geographic: taken as the map's own frame
        srs = self.srs.get(srs_id)
        if srs is None:
            raise InputError(
                self.path, "srs_id", "a coordinate system listed in gpkg_spatial_ref_sys", record=table, got=str(srs_id)
            )
        named = f"{srs.get('organization', '')}:{srs.get('organization_coordsys_id', '')}"
        zone = utm_zone(named) or utm_zone(str(srs.get("definition") or ""))
        wanted = utm_zone(self.projection) if self.projection else None
        if zone is None or (wanted is not None and zone != wanted):
            raise InputError(
                self.path,
                "srs_id",
                f"geometries in the map's UTM frame ({self.projection or 'a UTM zone'}); "
                "reprojection needs GDAL/PROJ, which this reader does not use",
                record=table,
                got=f"{named} {str(srs.get('srs_name') or '')}".strip(),
            )

    def table(self, table: str) -> list[dict[str, Any]]:
        """Rows of ``table``; ``fid`` is the primary key as ``str`` and ``geometry`` a shapely geometry (or None)."""
        if table not in self.tables:
            raise InputError(self.path, table, f"the nuPlan map table {table!r} (listed in gpkg_contents)")
        pk = [r[1] for r in self.conn.execute(f'PRAGMA table_info("{table}")') if r[5]]
        column = self.geometry_columns.get(table, {}).get("column_name")
        if not pk or column is None:
            raise InputError(self.path, table, "a feature table with an integer primary key and a geometry column")
        rows = _rows(self.conn, table)
        checked: set[int] = set()
        wkbs: list[bytes | None] = []
        for row in rows:
            row["fid"] = str(row[pk[0]])
            blob = row.pop(column)
            if blob is not None and (srs_id := gpkg_srs_id(blob)) not in checked:
                self._check_frame(table, srs_id)
                checked.add(srs_id)
            wkbs.append(None if blob is None else gpkg_wkb(blob, self.path, f"{table}/{row['fid']}"))
        try:
            geometries = shapely.force_2d(
                shapely.from_wkb(np.array(wkbs, dtype=object))
            )  # one vectorised call per table
        except shapely.errors.GEOSException as exc:
            bad = next((row["fid"] for row, wkb in zip(rows, wkbs) if wkb is not None and not _parses(wkb)), None)
            raise InputError(
                self.path, "geometry", "valid WKB after the GeoPackage header", record=f"{table}/{bad}", got=str(exc)
            ) from None
        for row, geometry in zip(rows, geometries):
            row["geometry"] = geometry
        return rows


def _parses(wkb: bytes) -> bool:
    try:
        shapely.from_wkb(wkb)
    except shapely.errors.GEOSException:
        return False
    return True


def _id(value: Any) -> str | None:
    """A map id as nuPlan spells it: the integer's decimal string."""
    if value is None or value == "":
        return None
    return str(int(value)) if isinstance(value, (int, float)) or str(value).lstrip("-").isdigit() else str(value)


def _speed(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _line(geometry: shapely.Geometry | None) -> shapely.LineString | None:
    if geometry is None:
        return None
    if isinstance(geometry, shapely.MultiLineString):
        geometry = shapely.line_merge(geometry)
    return geometry if isinstance(geometry, shapely.LineString) else None


@lru_cache(maxsize=4)
def load_nuplan_map(path: str | Path, map_id: str) -> tuple[MapElement, ...]:
    """Every element of one nuPlan ``map.gpkg`` as :class:`MapElement`\\ s (global UTM frame, metres).

    Cached per process (a city map serves every log recorded there).

    Raises
    ------
    InputError
        When the file is not a GeoPackage, a required table is missing, a geometry does not
        parse, or a layer is not in the map's UTM frame.
    """
    gpkg = _GeoPackage(Path(path))
    try:
        return _elements(gpkg, map_id)
    finally:
        gpkg.conn.close()


def _elements(gpkg: _GeoPackage, map_id: str) -> tuple[MapElement, ...]:
    """The elements of an open map (see the module notes for the tables and links)."""
    path = gpkg.path
    missing = [t for t in REQUIRED_TABLES if t not in gpkg.tables]
    if missing:
        raise InputError(
            path,
            missing[0],
            "a nuPlan map table (see cmmi_bench.adapters.nuplan_map)",
            got=f"{len(missing)} required table(s) missing",
        )
    baselines_by_lane: dict[str, shapely.LineString] = {}
    baselines_by_connector: dict[str, shapely.LineString] = {}
    for row in gpkg.table("baseline_paths"):
        line = _line(row["geometry"])
        if line is None:
            continue
        if (lane := _id(row.get("lane_fid"))) is not None:
            baselines_by_lane[lane] = line
        if (connector := _id(row.get("lane_connector_fid"))) is not None:
            baselines_by_connector[connector] = line
    connector_polygons = {
        _id(r["lane_connector_fid"]): r["geometry"] for r in gpkg.table("gen_lane_connectors_scaled_width_polygons")
    }

    connectors = gpkg.table("lane_connectors")
    lane_out: dict[str, list[str]] = defaultdict(list)
    lane_in: dict[str, list[str]] = defaultdict(list)
    for row in connectors:
        if (src := _id(row.get("exit_lane_fid"))) is not None:
            lane_out[src].append(row["fid"])
        if (dst := _id(row.get("entry_lane_fid"))) is not None:
            lane_in[dst].append(row["fid"])
    block_connectors = gpkg.table("lane_group_connectors")
    block_out: dict[str, list[str]] = defaultdict(list)
    block_in: dict[str, list[str]] = defaultdict(list)
    for row in block_connectors:
        if (src := _id(row.get("from_lane_group_fid"))) is not None:
            block_out[src].append(row["fid"])
        if (dst := _id(row.get("to_lane_group_fid"))) is not None:
            block_in[dst].append(row["fid"])

    elements: list[MapElement] = []
    for row in gpkg.table("lanes_polygons"):
        fid = row["fid"]
        if row["geometry"] is None:
            raise InputError(path, "geometry", "a lane polygon", record=f"lanes_polygons/{fid}")
        elements.append(
            MapElement(
                map_id,
                fid,
                MapLayer.lane,
                row["geometry"],
                baselines_by_lane.get(fid),
                tuple(lane_in[fid]),
                tuple(lane_out[fid]),
                _id(row.get("lane_group_fid")),
                _speed(row.get("speed_limit_mps")),
            )
        )
    for row in connectors:
        fid = row["fid"]
        polygon = connector_polygons.get(fid)
        if polygon is None:
            raise InputError(
                path,
                "geometry",
                "a polygon in gen_lane_connectors_scaled_width_polygons",
                record=f"lane_connectors/{fid}",
            )
        links = (
            tuple(x for x in (_id(row.get("exit_lane_fid")),) if x),
            tuple(x for x in (_id(row.get("entry_lane_fid")),) if x),
        )
        elements.append(
            MapElement(
                map_id,
                fid,
                MapLayer.lane_connector,
                polygon,
                baselines_by_connector.get(fid),
                links[0],
                links[1],
                _id(row.get("lane_group_connector_fid")),
                _speed(row.get("speed_limit_mps")),
            )
        )
    for table, layer in _AREA_TABLES.items():
        if table not in gpkg.tables:
            continue  # optional layers (every released map has them)
        for row in gpkg.table(table):
            if row["geometry"] is None or row["geometry"].is_empty:
                continue
            fid = row["fid"]
            if table == "lane_groups_polygons":
                links = tuple(block_in[fid]), tuple(block_out[fid])
            elif table == "lane_group_connectors":
                links = (
                    tuple(x for x in (_id(row.get("from_lane_group_fid")),) if x),
                    tuple(x for x in (_id(row.get("to_lane_group_fid")),) if x),
                )
            else:
                links = (), ()
            elements.append(MapElement(map_id, fid, layer, row["geometry"], None, links[0], links[1]))
    return tuple(elements)


def resolve_map(maps_root: str | Path, location: str) -> tuple[Path, str]:
    """The ``map.gpkg`` of a log's ``map_location`` under ``maps_root`` and its ``map_id`` (``location/version``).

    The layout is nuPlan's: ``maps_root/LOCATION/VERSION/map.gpkg``, the version read from
    ``maps_root/nuplan-maps-v1.0.json`` (``{location: {"version": ...}}``) when present, else
    the single version folder of that location.
    """
    root = Path(maps_root)
    location = LOCATION_ALIASES.get(location, location)
    index = root / f"{MAPS_VERSION}.json"
    if index.is_file():
        try:
            version = str(json.loads(index.read_text())[location]["version"])
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise InputError(index, location, "a map version entry for this location", got=type(exc).__name__) from None
        candidates: Sequence[Path] = [root / location / version / "map.gpkg"]
    else:
        candidates = sorted((root / location).glob("*/map.gpkg"))
    if len(candidates) != 1 or not candidates[0].is_file():
        raise InputError(
            root / location,
            "map.gpkg",
            "exactly one nuPlan map GeoPackage LOCATION/VERSION/map.gpkg",
            got=f"{len([c for c in candidates if c.is_file()])} found",
        )
    return candidates[0], f"{location}/{candidates[0].parent.name}"
