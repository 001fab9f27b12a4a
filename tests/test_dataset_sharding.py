"""A converted dataset is sharded Parquet that other engines read straight from the files.

The README's recipe: glob ``DATASET/<table>/part-g<G>-*.parquet`` with ``G`` the manifest's
``generation`` (the files a committed manifest points at; an in-place rewrite writes the
next generation beside them). Read here with plain polars and DuckDB, without the store,
and compared with what :class:`cmmi_bench.core.store.Dataset` returns for the same files.
"""

from __future__ import annotations

import json
from pathlib import Path

import duckdb
import polars as pl
import pytest

from cmmi_bench.core.schema import TABLE_SCHEMAS
from cmmi_bench.core.store import Dataset

DATA = Path(__file__).resolve().parents[1] / "data_samples" / "synthetic"
KEYS = {
    "samples": ["token"],
    "boxes": ["sample_token", "box_index"],
    "sensors": ["sample_token", "sensor_index"],
    "map": ["map_id", "element_id"],
}


def shards(root: Path, table: str) -> str:
    """The glob of a table's part files, from the raw manifest JSON."""
    generation = json.loads((root / "manifest.json").read_text())["generation"]
    return f"{root}/{table}/part-g{generation}-*.parquet"


def test_the_glob_is_the_manifests_part_list():
    dataset = Dataset(DATA)
    for table in TABLE_SCHEMAS:
        listed = sorted(str(p) for p in dataset.part_paths(table))
        assert listed and sorted(str(p) for p in DATA.glob(shards(DATA, table).removeprefix(f"{DATA}/"))) == listed


@pytest.mark.parametrize("table", list(TABLE_SCHEMAS))
def test_polars_reads_the_shards_as_the_store_does(table):
    direct = pl.read_parquet(shards(DATA, table))  # no schema given: what the files say
    stored = Dataset(DATA).scan(table).collect()
    assert direct.height == stored.height > 0
    assert direct.sort(KEYS[table]).equals(stored.sort(KEYS[table]))


def test_duckdb_joins_the_shards_like_the_store_api():
    con = duckdb.connect()
    rows = con.sql(f"""
        SELECT s.token, s.timestamp_us, s.ego_translation, s.map_id, count(b.token) AS boxes
        FROM read_parquet('{shards(DATA, "samples")}') AS s
        LEFT JOIN read_parquet('{shards(DATA, "boxes")}') AS b ON b.sample_token = s.token
        GROUP BY ALL ORDER BY s.token
    """).fetchall()
    samples = sorted(Dataset(DATA).iter_samples(), key=lambda s: s.token)
    expected = [
        (s.token, s.timestamp_us, [float(v) for v in s.ego.pose.translation], s.map_id, len(s.boxes)) for s in samples
    ]
    assert [(t, ts, [float(v) for v in xyz], m, n) for t, ts, xyz, m, n in rows] == expected
    # the map's bounding-box columns filter in SQL as Dataset.map_elements filters them
    map_id = samples[0].map_id
    x, y = samples[0].ego.pose.translation[:2]
    box = (x - 30.0, y - 30.0, x + 30.0, y + 30.0)
    near = con.sql(
        f"""
        SELECT element_id FROM read_parquet('{shards(DATA, "map")}')
        WHERE map_id = $map_id AND max_x >= $x0 AND min_x <= $x1 AND max_y >= $y0 AND min_y <= $y1 ORDER BY element_id
    """,
        params={"map_id": map_id, "x0": box[0], "y0": box[1], "x1": box[2], "y1": box[3]},
    ).fetchall()
    assert [r[0] for r in near] == sorted(e.element_id for e in Dataset(DATA).map_elements(map_id, box))
    assert 0 < len(near) < Dataset(DATA).manifest.counts["map"]
