"""``cmmi-bench validate``: schema, checksums and invariants of a converted dataset.

Each check reads one part file at a time (memory bounded by a scene); only the token
sets needed for cross-table links are held for the whole dataset.

Examples
--------
>>> import tempfile
>>> from cmmi_bench.core.store import DatasetWriter, SourceInfo
>>> from cmmi_bench.core.schema import Sample, EgoState, Pose
>>> root = tempfile.mkdtemp()
>>> s = Sample("t0", "synthetic", "train", "scene0", "log0", "town", 0, 0,
...            EgoState(Pose.identity(), (1.0, 0.0), (0.0, 0.0), 0.0))
>>> with DatasetWriter(root, SourceInfo("synthetic", "1")) as w:
...     w.write_scene("scene0", [s])
>>> validate_dataset(root).ok
True
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import shapely

from cmmi_bench.core.atomic import sha256_file
from cmmi_bench.core.schema import (
    LINE_LAYERS,
    DrivingCommand,
    MapLayer,
    SensorModality,
    SensorRole,
    SourceDataset,
    TrafficLightState,
    table_schema,
)
from cmmi_bench.core.store import Dataset, PartFile
from cmmi_bench.core.taxonomy import Category

#: Boxes farther than this from the ego (metres), or larger than ``MAX_BOX_SIZE_M``, are flagged.
MAX_BOX_RANGE_M = 1000.0
MAX_BOX_SIZE_M = 60.0
QUATERNION_NORM_TOL = 1e-6
MAX_EXAMPLES = 5


@dataclass(frozen=True, slots=True)
class Problem:
    """One failed check: where (table, file), which check, how many records, a few examples."""

    table: str
    check: str
    count: int
    examples: tuple[str, ...]
    file: str | None = None

    def __str__(self) -> str:
        where = self.file or self.table
        more = f" (+{self.count - len(self.examples)} more)" if self.count > len(self.examples) else ""
        return f"{where}: {self.check}: {self.count} record(s): {', '.join(self.examples)}{more}"


@dataclass(slots=True)
class ValidationReport:
    """All problems found; ``ok`` when there are none."""

    root: str
    checks_run: int = 0
    problems: list[Problem] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_json(self) -> dict[str, object]:
        return {
            "root": self.root,
            "ok": self.ok,
            "checks_run": self.checks_run,
            "problems": [
                {"table": p.table, "file": p.file, "check": p.check, "count": p.count, "examples": list(p.examples)}
                for p in self.problems
            ],
        }


class _Checker:
    def __init__(self, report: ValidationReport) -> None:
        self.report = report

    def check(self, table: str, name: str, bad: np.ndarray, ids: list[str] | np.ndarray, file: str | None) -> None:
        """Record a problem for the rows where ``bad`` is true (``ids`` names the rows)."""
        self.report.checks_run += 1
        bad = np.asarray(bad, dtype=bool)
        if bad.any():
            idx = np.flatnonzero(bad)
            examples = tuple(str(ids[i]) for i in idx[:MAX_EXAMPLES])
            self.report.problems.append(Problem(table, name, int(idx.size), examples, file))

    def fail(self, table: str, name: str, detail: str, file: str | None) -> None:
        self.report.checks_run += 1
        self.report.problems.append(Problem(table, name, 1, (detail,), file))


def _not_finite(arr: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Per-row flag: any non-finite value (only where ``valid``, broadcast over the last axis)."""
    arr = np.asarray(arr, dtype=np.float64)
    if valid is not None:
        arr = np.where(valid[..., None], arr, 0.0)
    flags: np.ndarray = ~np.isfinite(arr.reshape(len(arr), int(np.prod(arr.shape[1:])))).all(axis=1)
    return flags


def _not_in(values: pl.Series, allowed: set[str]) -> np.ndarray:
    return ~values.is_in(sorted(allowed)).to_numpy()


def _bad_quaternion(q: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(q, axis=-1)
    flags: np.ndarray = ~(np.abs(norm - 1.0) <= QUATERNION_NORM_TOL)
    return flags


def _check_samples(df: pl.DataFrame, c: _Checker, file: str | None) -> None:
    ids = df["token"].to_list()
    c.check("samples", "empty token", (df["token"].str.len_chars() == 0).to_numpy(), ids, file)
    c.check(
        "samples",
        "dataset not a known SourceDataset",
        _not_in(df["dataset"], {v.value for v in SourceDataset}),
        ids,
        file,
    )
    c.check(
        "samples",
        "command not left/straight/right/unknown",
        _not_in(df["command"], {v.value for v in DrivingCommand}),
        ids,
        file,
    )
    rot = df["ego_rotation"].to_numpy()
    c.check(
        "samples", "ego pose not finite", _not_finite(df["ego_translation"].to_numpy()) | _not_finite(rot), ids, file
    )
    c.check("samples", "ego_rotation not a unit quaternion", _bad_quaternion(rot), ids, file)
    dyn = np.column_stack(
        [df["ego_velocity"].to_numpy(), df["ego_acceleration"].to_numpy(), df["ego_yaw_rate"].to_numpy()]
    )
    c.check("samples", "ego velocity/acceleration/yaw rate not finite", _not_finite(dyn), ids, file)
    for name in ("ego_past", "ego_future"):
        c.check(
            "samples",
            f"{name} not finite where valid",
            _not_finite(df[name].to_numpy(), df[f"{name}_valid"].to_numpy()),
            ids,
            file,
        )
    states = df.select(
        pl.col("token"), pl.col("traffic_lights").list.eval(pl.element().struct.field("state")).alias("s")
    ).explode("s")
    states = states.filter(pl.col("s").is_not_null())
    c.check(
        "samples",
        "traffic light state unknown to TrafficLightState",
        _not_in(states["s"], {v.value for v in TrafficLightState}),
        states["token"].to_list(),
        file,
    )


def _check_boxes(df: pl.DataFrame, c: _Checker, file: str | None) -> None:
    ids = (df["sample_token"] + "#" + df["box_index"].cast(pl.String)).to_list()
    c.check(
        "boxes", "category not in the unified taxonomy", _not_in(df["category"], {v.value for v in Category}), ids, file
    )
    center, size = df["center"].to_numpy(), df["size"].to_numpy()
    c.check("boxes", "centre or yaw not finite", _not_finite(center) | ~np.isfinite(df["yaw"].to_numpy()), ids, file)
    c.check(
        "boxes",
        f"centre farther than {MAX_BOX_RANGE_M:g} m from the ego",
        np.asarray(np.linalg.norm(np.nan_to_num(center[:, :2]), axis=1) > MAX_BOX_RANGE_M),
        ids,
        file,
    )
    c.check(
        "boxes",
        f"size not in (0, {MAX_BOX_SIZE_M:g}] m",
        np.asarray(~((size > 0) & (size <= MAX_BOX_SIZE_M)).all(axis=1)),
        ids,
        file,
    )
    c.check(
        "boxes", "velocity infinite (NaN marks unknown)", np.isinf(df["velocity"].to_numpy()).any(axis=1), ids, file
    )
    c.check(
        "boxes",
        "future not finite where valid",
        _not_finite(df["future"].to_numpy(), df["future_valid"].to_numpy()),
        ids,
        file,
    )


def _check_sensors(df: pl.DataFrame, c: _Checker, file: str | None) -> None:
    ids = (df["sample_token"] + "#" + df["channel"]).to_list()
    c.check(
        "sensors",
        "modality not camera/lidar/radar",
        _not_in(df["modality"], {v.value for v in SensorModality}),
        ids,
        file,
    )
    c.check("sensors", "empty path", (df["path"].str.len_chars() == 0).to_numpy(), ids, file)
    c.check(
        "sensors", "sensor_to_ego rotation not a unit quaternion", _bad_quaternion(df["rotation"].to_numpy()), ids, file
    )
    camera = (df["modality"] == SensorModality.camera.value).to_numpy()
    no_k = df["intrinsics"].is_null().to_numpy()
    bad_size = ((df["width"] <= 0) | (df["height"] <= 0)).to_numpy()
    c.check("sensors", "camera without intrinsics or image size", camera & (no_k | bad_size), ids, file)
    if "role" in df.columns:  # schema 1.1 on
        c.check("sensors", "role not a SensorRole", _not_in(df["role"], {v.value for v in SensorRole}), ids, file)
        wrong = ((df["role"] == SensorRole.front_camera.value) & (df["modality"] != SensorModality.camera.value)) | (
            (df["role"] == SensorRole.reference_lidar.value) & (df["modality"] != SensorModality.lidar.value)
        )
        c.check(
            "sensors",
            "front_camera not a camera or reference_lidar not a LiDAR",
            wrong.fill_null(False).to_numpy(),
            ids,
            file,
        )
        twice = df.select(
            pl.struct("sample_token", "role").is_duplicated() & (pl.col("role") != SensorRole.other.value)
        ).to_series()
        c.check("sensors", "two sensors of one sample with the same role", twice.fill_null(False).to_numpy(), ids, file)


def _check_map(df: pl.DataFrame, c: _Checker, file: str | None) -> None:
    ids = (df["map_id"] + "/" + df["element_id"]).to_list()
    c.check("map", "layer not a MapLayer", _not_in(df["layer"], {v.value for v in MapLayer}), ids, file)
    try:
        geoms = shapely.from_wkb(df["geometry"].to_numpy())
    except shapely.errors.GEOSException as exc:
        c.fail("map", "geometry is not valid WKB", str(exc), file)
        return
    types = shapely.get_type_id(geoms)
    is_line_layer = df["layer"].is_in([v.value for v in LINE_LAYERS]).to_numpy()
    line_types, area_types = (1, 2, 5), (3, 6)  # LineString, LinearRing, MultiLineString; Polygon, MultiPolygon
    wrong = np.where(is_line_layer, ~np.isin(types, line_types), ~np.isin(types, area_types))
    c.check(
        "map", "geometry type does not fit the layer (lines vs polygons)", wrong | shapely.is_empty(geoms), ids, file
    )
    c.check(
        "map",
        "geometry has non-finite coordinates",
        ~np.array([np.isfinite(shapely.get_coordinates(g)).all() for g in geoms], dtype=bool),
        ids,
        file,
    )


_TABLE_CHECKS: dict[str, Callable[[pl.DataFrame, _Checker, str | None], None]] = {
    "samples": _check_samples,
    "boxes": _check_boxes,
    "sensors": _check_sensors,
    "map": _check_map,
}


def _read_part(ds: Dataset, table: str, part: PartFile, c: _Checker) -> pl.DataFrame | None:
    """Checksum, schema and row count of one part file; the frame when it can be read."""
    path = ds.root / part.path
    if not path.exists():
        c.fail(table, "part file missing", part.path, part.path)
        return None
    if sha256_file(path) != part.sha256:
        c.fail(table, "sha256 differs from the manifest", part.path, part.path)
    try:
        schema = pl.read_parquet_schema(path)
        frame = pl.read_parquet(path)
    except Exception as exc:  # polars raises several types for corrupt Parquet
        c.fail(table, "not a readable Parquet file", f"{type(exc).__name__}: {exc}"[:200], part.path)
        return None
    expected = table_schema(table, ds.manifest.schema_version)
    if dict(schema) != dict(expected):
        diff = sorted({*schema.items()} ^ {*expected.items()}, key=str)
        c.fail(table, "schema differs from the sample schema", "; ".join(f"{k}: {v}" for k, v in diff[:6]), part.path)
        return None
    if frame.height != part.rows:
        c.fail(table, "row count differs from the manifest", f"{frame.height} != {part.rows}", part.path)
    return frame


def check_scene_frames(frames: Mapping[str, pl.DataFrame]) -> list[Problem]:
    """The per-record checks of :func:`validate_dataset` on one scene's tables before they are written.

    ``frames`` are the ``samples``, ``boxes`` and ``sensors`` frames of
    :func:`~cmmi_bench.core.tables.samples_to_frames`; the conversion driver runs this on every scene, so
    that a value ``cmmi-bench validate`` would flag (a 1e6 m box, a NaN pose) never enters the store.
    """
    report = ValidationReport("")
    c = _Checker(report)
    for table in ("samples", "boxes", "sensors"):
        _TABLE_CHECKS[table](frames[table], c, None)
    return report.problems


def validate_dataset(root: str | Path) -> ValidationReport:
    """Run every check on the dataset at ``root``; raises :class:`InputError` without a manifest."""
    ds = Dataset(root)
    report = ValidationReport(str(ds.root))
    c = _Checker(report)
    tokens: list[str] = []
    links: list[pl.DataFrame] = []
    box_samples: list[pl.Series] = []
    sensor_samples: list[pl.Series] = []
    map_ids: set[str] = set()
    for table, parts in ds.manifest.tables.items():
        for part in parts:
            frame = _read_part(ds, table, part, c)
            if frame is None:
                continue
            _TABLE_CHECKS[table](frame, c, part.path)
            if table == "samples":
                tokens.extend(frame["token"].to_list())
                links.append(frame.select("token", "prev_token", "next_token", "map_id", "scene_token"))
                c.check(
                    "samples",
                    "scene_token differs from the part's scene",
                    (frame["scene_token"] != part.key).to_numpy(),
                    frame["token"].to_list(),
                    part.path,
                )
            elif table == "boxes":
                box_samples.append(frame["sample_token"])
                keys = frame.select(pl.concat_str("sample_token", pl.col("box_index").cast(pl.String), separator="#"))
                c.check(
                    "boxes",
                    "duplicate (sample_token, box_index)",
                    keys.to_series().is_duplicated().to_numpy(),
                    keys.to_series().to_list(),
                    part.path,
                )
            elif table == "sensors":
                sensor_samples.append(frame["sample_token"])
            else:
                map_ids.update(frame["map_id"].unique().to_list())

    known = pl.Series("token", tokens, dtype=pl.String)
    c.check("samples", "duplicate token", known.is_duplicated().to_numpy(), tokens, None)
    if links:
        link = pl.concat(links)
        ids = link["token"].to_list()
        for col in ("prev_token", "next_token"):
            dangling = link[col].is_not_null() & ~link[col].is_in(known.implode())
            c.check("samples", f"{col} points to no sample", dangling.to_numpy(), ids, None)
        nxt = dict(zip(ids, link["next_token"].to_list()))
        not_reciprocal = [p is not None and p in nxt and nxt[p] != t for t, p in zip(ids, link["prev_token"].to_list())]
        c.check(
            "samples",
            "prev_token's sample does not point back with next_token",
            np.array(not_reciprocal, dtype=bool),
            ids,
            None,
        )
        if ds.manifest.tables["map"]:
            missing_map = link["map_id"].is_not_null() & ~link["map_id"].is_in(sorted(map_ids))
            c.check("samples", "map_id not in the map table", missing_map.to_numpy(), ids, None)
    for table, series in (("boxes", box_samples), ("sensors", sensor_samples)):
        if series:
            owners = pl.concat(series)
            c.check(
                table,
                "sample_token points to no sample",
                (~owners.is_in(known.implode())).to_numpy(),
                owners.to_list(),
                None,
            )
    return report
