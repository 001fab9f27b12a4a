"""nuPlan map GeoPackage reader: GeoPackage binary, the nuPlan tables and their links, the UTM frame check.

The GeoPackage here is written with sqlite3 and shapely.to_wkb, header bytes packed by hand
from the GeoPackage specification (not by the reader under test), with the tables and columns
nuPlan's map API reads. ``build_test_map`` is shared with ``test_navsim.py``.
"""

from __future__ import annotations

import json
import math
import sqlite3
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import shapely

from cmmi_bench.adapters.nuplan_map import load_nuplan_map, parse_gpkg_geometry, resolve_map, utm_zone
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.schema import MapLayer

#: Map origin (UTM 11N, Las Vegas) and the rotation of the test road network about it.
ORIGIN = np.array([664_000.0, 3_997_000.0])
THETA = 0.4
UTM11 = "+proj=utm +zone=11 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"
LOCATION = "us-nv-las-vegas-strip"
VERSION = "9.15.1915"


def to_map(xy: Any) -> np.ndarray:
    """Local road coordinates (x along the road) to the map's UTM frame."""
    xy = np.atleast_2d(np.asarray(xy, dtype=np.float64))
    c, s = math.cos(THETA), math.sin(THETA)
    return np.column_stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]]) + ORIGIN


def _box(x0: float, x1: float, y0: float, y1: float) -> shapely.Polygon:
    return shapely.Polygon(to_map([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]))


def _line(x0: float, x1: float, y: float) -> shapely.LineString:
    return shapely.LineString(to_map([(x, y) for x in np.linspace(x0, x1, 5)]))


def gpkg_blob(
    geometry: shapely.Geometry | None, srs_id: int, *, envelope: bool = True, big_endian: bool = False
) -> bytes:
    """GeoPackage binary (spec 2.1.3): 'GP', version 0, flags, srs_id, [envelope xy], WKB."""
    order = ">" if big_endian else "<"
    if geometry is None:
        flags = (0 if big_endian else 1) | 0b0001_0000  # empty, no envelope
        return b"GP" + bytes([0, flags]) + struct.pack(order + "i", srs_id) + shapely.to_wkb(shapely.Point())
    flags = (0 if big_endian else 1) | ((1 if envelope else 0) << 1)
    x0, y0, x1, y1 = geometry.bounds
    env = struct.pack(order + "4d", x0, x1, y0, y1) if envelope else b""
    return (
        b"GP"
        + bytes([0, flags])
        + struct.pack(order + "i", srs_id)
        + env
        + shapely.to_wkb(geometry, byte_order=0 if big_endian else 1)
    )


def write_gpkg(
    path: Path, tables: dict[str, list[dict[str, Any]]], *, srs_id: int = 32611, projection: str | None = UTM11
) -> Path:
    """A GeoPackage with one feature table per entry (rows: ``fid``, ``geometry``, other columns) and a ``meta``
    table."""
    path.parent.mkdir(parents=True, exist_ok=True)
    conn = sqlite3.connect(path)
    conn.execute(
        "CREATE TABLE gpkg_spatial_ref_sys (srs_name TEXT NOT NULL, srs_id INTEGER PRIMARY KEY, organization TEXT NOT "
        "NULL, organization_coordsys_id INTEGER NOT NULL, definition TEXT NOT NULL, description TEXT)"
    )
    zone = srs_id % 100
    conn.executemany(
        "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
        [
            ("Undefined cartesian SRS", -1, "NONE", -1, "undefined", None),
            ("Undefined geographic SRS", 0, "NONE", 0, "undefined", None),
            ("WGS 84 geodetic", 4326, "EPSG", 4326, 'GEOGCS["WGS 84",DATUM["WGS_1984"]]', None),
            (f"WGS 84 / UTM zone {zone}N", srs_id, "EPSG", srs_id, f'PROJCS["WGS 84 / UTM zone {zone}N"]', None),
        ]
        if srs_id != 4326
        else [("WGS 84 geodetic", 4326, "EPSG", 4326, 'GEOGCS["WGS 84",DATUM["WGS_1984"]]', None)],
    )
    conn.execute(
        "CREATE TABLE gpkg_contents (table_name TEXT PRIMARY KEY, data_type TEXT NOT NULL, identifier TEXT, "
        "description TEXT, "
        "last_change DATETIME, min_x DOUBLE, min_y DOUBLE, max_x DOUBLE, max_y DOUBLE, srs_id INTEGER)"
    )
    conn.execute(
        "CREATE TABLE gpkg_geometry_columns (table_name TEXT NOT NULL, column_name TEXT NOT NULL, geometry_type_name "
        "TEXT NOT NULL, srs_id INTEGER NOT NULL, z TINYINT NOT NULL, m TINYINT NOT NULL)"
    )
    for table, rows in tables.items():
        columns = sorted({k for row in rows for k in row} - {"fid", "geometry"})
        spec = "".join(f', "{c}" {"TEXT" if any(isinstance(r.get(c), str) for r in rows) else "REAL"}' for c in columns)
        conn.execute(f'CREATE TABLE "{table}" (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, geom BLOB{spec})')
        conn.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier, srs_id) VALUES (?, 'features', ?, ?)",
            (table, table, srs_id),
        )
        conn.execute("INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', 'GEOMETRY', ?, 0, 0)", (table, srs_id))
        for row in rows:
            blob = gpkg_blob(row["geometry"], srs_id)
            names = "".join(f', "{c}"' for c in columns)
            marks = ", ".join("?" * (len(columns) + 2))
            conn.execute(
                f'INSERT INTO "{table}" (fid, geom{names}) VALUES ({marks})',
                (int(row["fid"]), blob, *(row.get(c) for c in columns)),
            )
    if projection is not None:
        conn.execute("CREATE TABLE meta (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, key TEXT, value TEXT)")
        conn.execute(
            "INSERT INTO gpkg_contents (table_name, data_type, identifier) VALUES ('meta', 'attributes', 'meta')"
        )
        conn.execute("INSERT INTO meta (key, value) VALUES ('projectedCoordSystem', ?)", (projection,))
    conn.commit()
    conn.close()
    return path


def road_tables() -> dict[str, list[dict[str, Any]]]:
    """The test road, in local coordinates before :func:`to_map`: x along the road, y left.

    Roadblock 100 (x 0..100) with lanes 11 (y -3.5..0) and 12 (y 0..3.5); roadblock connector
    200 (x 100..120) with lane connectors 21 (11 -> 31, a traffic light) and 22 (12 -> 32), under
    intersection 300; roadblock 400 (x 120..250) with lanes 31 and 32. A crosswalk, a walkway,
    a stop line and a car park beside the road.
    """
    lane = lambda fid, block, x0, x1, y0, y1, limit: {  # noqa: E731
        "fid": fid,
        "geometry": _box(x0, x1, y0, y1),
        "lane_fid": fid,
        "lane_group_fid": block,
        "speed_limit_mps": limit,
        "lane_index": 0 if y0 < 0 else 1,
    }
    return {
        "lanes_polygons": [
            lane(11, 100, 0, 100, -3.5, 0, 15.0),
            lane(12, 100, 0, 100, 0, 3.5, 15.0),
            lane(31, 400, 120, 250, -3.5, 0, 15.0),
            lane(32, 400, 120, 250, 0, 3.5, None),
        ],
        "lane_connectors": [
            {
                "fid": 21,
                "geometry": _line(100, 120, -1.75),
                "exit_lane_fid": 11,
                "entry_lane_fid": 31,
                "lane_group_connector_fid": 200,
                "speed_limit_mps": 12.0,
                "traffic_light_stop_line_fids": "800",
            },
            {
                "fid": 22,
                "geometry": _line(100, 120, 1.75),
                "exit_lane_fid": 12,
                "entry_lane_fid": 32,
                "lane_group_connector_fid": 200,
                "speed_limit_mps": 12.0,
                "traffic_light_stop_line_fids": "",
            },
        ],
        "gen_lane_connectors_scaled_width_polygons": [
            {"fid": 1, "geometry": _box(100, 120, -3.5, 0), "lane_connector_fid": 21},
            {"fid": 2, "geometry": _box(100, 120, 0, 3.5), "lane_connector_fid": 22},
        ],
        "baseline_paths": [
            {"fid": 1, "geometry": _line(0, 100, -1.75), "lane_fid": 11},
            {"fid": 2, "geometry": _line(0, 100, 1.75), "lane_fid": 12},
            {"fid": 3, "geometry": _line(100, 120, -1.75), "lane_connector_fid": 21},
            {"fid": 4, "geometry": _line(100, 120, 1.75), "lane_connector_fid": 22},
            {"fid": 5, "geometry": _line(120, 250, -1.75), "lane_fid": 31},
            {"fid": 6, "geometry": _line(120, 250, 1.75), "lane_fid": 32},
        ],
        "lane_groups_polygons": [
            {"fid": 100, "geometry": _box(0, 100, -3.5, 3.5)},
            {"fid": 400, "geometry": _box(120, 250, -3.5, 3.5)},
        ],
        "lane_group_connectors": [
            {"fid": 200, "geometry": _box(100, 120, -3.5, 3.5), "from_lane_group_fid": 100, "to_lane_group_fid": 400}
        ],
        "intersections": [{"fid": 300, "geometry": _box(100, 120, -3.5, 3.5), "intersection_type_fid": 2}],
        "carpark_areas": [{"fid": 500, "geometry": _box(20, 60, -30, -12)}],
        "crosswalks": [{"fid": 600, "geometry": _box(150, 154, -3.5, 3.5)}],
        "walkways": [{"fid": 700, "geometry": _box(0, 250, 3.5, 6.5)}],
        "stop_polygons": [{"fid": 800, "geometry": _box(98, 100, -3.5, 0), "stop_polygon_type_fid": 1}],
        "boundaries": [{"fid": 900, "geometry": _line(0, 100, -3.5), "boundary_type_fid": 2}],
    }


def build_test_map(root: Path, *, index: bool = True) -> Path:
    """``root/LOCATION/VERSION/map.gpkg`` (and the version index) of :func:`road_tables`; returns ``root``."""
    write_gpkg(root / LOCATION / VERSION / "map.gpkg", road_tables())
    if index:
        (root / "nuplan-maps-v1.0.json").write_text(json.dumps({LOCATION: {"version": VERSION}}))
    return root


@pytest.fixture(scope="module")
def elements(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    root = build_test_map(tmp_path_factory.mktemp("maps"))
    path, map_id = resolve_map(root, LOCATION)
    return {e.element_id: e for e in load_nuplan_map(str(path), map_id)}


def test_gpkg_geometry_header_variants() -> None:
    poly = _box(0, 10, -2, 2)
    for envelope in (True, False):
        for big_endian in (True, False):
            assert shapely.equals_exact(
                parse_gpkg_geometry(gpkg_blob(poly, 32611, envelope=envelope, big_endian=big_endian)), poly, 0.0
            )
    # a 6-double (xyz) envelope, indicator 2, little-endian header
    line = shapely.LineString([(0, 0, 1), (3, 4, 2)])
    blob = (
        b"GP"
        + bytes([0, 1 | (2 << 1)])
        + struct.pack("<i", 32611)
        + struct.pack("<6d", 0, 3, 0, 4, 1, 2)
        + shapely.to_wkb(line)
    )
    assert shapely.equals_exact(parse_gpkg_geometry(blob), line, 0.0)
    assert parse_gpkg_geometry(gpkg_blob(None, 32611)) is None
    with pytest.raises(InputError, match="magic"):
        parse_gpkg_geometry(b"XX" + blob[2:], "m.gpkg", "lanes_polygons/1")
    with pytest.raises(InputError, match="envelope indicator"):
        parse_gpkg_geometry(b"GP" + bytes([0, 1 | (6 << 1)]) + blob[4:])


def test_utm_zone_names() -> None:
    assert utm_zone(UTM11) == (11, False)
    assert utm_zone('PROJCS["WGS 84 / UTM zone 48N",GEOGCS["WGS 84"]]') == (48, False)
    assert utm_zone("EPSG:32719") == (19, True)
    assert utm_zone('GEOGCS["WGS 84"]') is None


def test_layers_and_ids(elements: dict[str, Any]) -> None:
    layers = {k: e.layer for k, e in elements.items()}
    assert layers == {
        "11": MapLayer.lane,
        "12": MapLayer.lane,
        "31": MapLayer.lane,
        "32": MapLayer.lane,
        "21": MapLayer.lane_connector,
        "22": MapLayer.lane_connector,
        "100": MapLayer.roadblock,
        "400": MapLayer.roadblock,
        "200": MapLayer.drivable_area,
        "300": MapLayer.intersection,
        "500": MapLayer.carpark,
        "600": MapLayer.ped_crossing,
        "700": MapLayer.walkway,
        "800": MapLayer.stop_line,
    }  # (boundaries are not converted)
    assert {e.map_id for e in elements.values()} == {f"{LOCATION}/{VERSION}"}


def test_lane_graph_centrelines_and_speed_limits(elements: dict[str, Any]) -> None:
    tables = road_tables()
    lane, connector = elements["11"], elements["21"]
    assert lane.successors == ("21",) and lane.predecessors == () and lane.parent_id == "100"
    assert connector.predecessors == ("11",) and connector.successors == ("31",) and connector.parent_id == "200"
    assert elements["31"].predecessors == ("21",) and elements["32"].predecessors == ("22",)
    assert elements["100"].successors == ("200",) and elements["400"].predecessors == ("200",)
    assert elements["200"].predecessors == ("100",) and elements["200"].successors == ("400",)
    by_lane = {
        row.get("lane_fid") or row.get("lane_connector_fid"): row["geometry"] for row in tables["baseline_paths"]
    }
    for fid in (11, 12, 21, 22, 31, 32):
        assert shapely.equals_exact(elements[str(fid)].centerline, by_lane[fid], 1e-9)
    # a connector's polygon comes from gen_lane_connectors_scaled_width_polygons, not from its own (line) geometry
    assert shapely.equals_exact(
        connector.geometry, tables["gen_lane_connectors_scaled_width_polygons"][0]["geometry"], 1e-9
    )
    assert (
        lane.speed_limit_mps == 15.0
        and connector.speed_limit_mps == 12.0
        and math.isnan(elements["32"].speed_limit_mps)
    )
    # geometry stays in the UTM frame: the lane's first centreline point is to_map((0, -1.75))
    np.testing.assert_allclose(np.asarray(lane.centerline.coords)[0], to_map([(0.0, -1.75)])[0], atol=1e-9)


def test_frame_check_refuses_other_systems(tmp_path: Path) -> None:
    tables = road_tables()
    path = write_gpkg(tmp_path / "zone19" / "map.gpkg", tables, srs_id=32619)
    with pytest.raises(InputError, match="UTM frame"):
        load_nuplan_map(str(path), "zone19")
    path = write_gpkg(tmp_path / "geographic" / "map.gpkg", tables, srs_id=4326)
    with pytest.raises(InputError, match="reprojection"):
        load_nuplan_map(str(path), "geographic")
    del tables["lane_group_connectors"]
    path = write_gpkg(tmp_path / "incomplete" / "map.gpkg", tables)
    with pytest.raises(InputError, match="lane_group_connectors"):
        load_nuplan_map(str(path), "incomplete")
    path = write_gpkg(tmp_path / "corrupt" / "map.gpkg", road_tables())
    with sqlite3.connect(path) as conn:  # a GeoPackage header followed by truncated WKB in lane 12
        conn.execute(
            "UPDATE lanes_polygons SET geom = ? WHERE fid = 12",
            (b"GP" + bytes([0, 1]) + struct.pack("<i", 32611) + b"\x01\x03\x00",),
        )
    with pytest.raises(InputError, match="lanes_polygons/12"):
        load_nuplan_map(str(path), "corrupt")
    (tmp_path / "junk.gpkg").write_bytes(b"not sqlite at all" * 10)
    with pytest.raises(InputError, match="GeoPackage"):
        load_nuplan_map(str(tmp_path / "junk.gpkg"), "junk")


def test_resolve_map_layouts(tmp_path: Path) -> None:
    root = build_test_map(tmp_path / "indexed")
    assert resolve_map(root, "las_vegas") == (root / LOCATION / VERSION / "map.gpkg", f"{LOCATION}/{VERSION}")
    bare = build_test_map(tmp_path / "bare", index=False)
    assert resolve_map(bare, LOCATION)[1] == f"{LOCATION}/{VERSION}"
    with pytest.raises(InputError, match="map.gpkg"):
        resolve_map(bare, "us-ma-boston")
