"""The dataset store: a converted dataset is a folder of Parquet tables and a manifest.

Layout::

    DATASET/
      manifest.json                   # written last: the commit point of a conversion
      samples/part-g<G>-<H>.parquet   # one file per scene (H: hash of the scene id)
      boxes/part-g<G>-<H>.parquet
      sensors/part-g<G>-<H>.parquet
      map/part-g<G>-<H>.parquet       # one file per map (H: hash of the map id)
      payloads/...                    # optional copies of sensor files (self-contained dataset)

Why per-scene part files: conversion streams (memory bounded by one scene), workers
write in parallel, and an interrupted conversion resumes from its journal
(``.journal.json``) without redoing finished scenes. The manifest lists the parts sorted
by scene id, so an interrupted-then-resumed conversion gives the same tables as an
uninterrupted one. Why the generation ``G`` in the file name: rewriting a dataset in
place never touches the files the current manifest points at, so a crash midway leaves
the previous dataset whole and readable; the old generation is deleted only after the
new manifest has been renamed into place.

The map is normalised: elements are stored once per ``map_id`` in the global frame (a
city map serves thousands of samples) and cropped around the ego on read
(:meth:`Dataset.local_map`), with bounding-box columns that polars pushes down.

Examples
--------
>>> import tempfile
>>> from cmmi_bench.core.schema import Sample, EgoState, Pose
>>> root = tempfile.mkdtemp()
>>> s = Sample("t0", "synthetic", "train", "scene0", "log0", "town", 0, 0,
...            EgoState(Pose.identity(), (1.0, 0.0), (0.0, 0.0), 0.0))
>>> with DatasetWriter(root, SourceInfo("synthetic", "1")) as w:
...     w.write_scene("scene0", [s])
>>> ds = Dataset(root)
>>> ds.manifest.counts["samples"], ds.sample("t0") == s
(1, True)
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import shutil
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import polars as pl

from cmmi_bench import __version__
from cmmi_bench.core import atomic
from cmmi_bench.core.atomic import sha256_file
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import se2_to_frame
from cmmi_bench.core.schema import SCHEMA_VERSION, TABLE_SCHEMAS, MapElement, Sample, table_schema
from cmmi_bench.core.tables import frame_to_map, frames_to_samples, map_to_frame, samples_to_frames

if TYPE_CHECKING:  # shapely loads with the map (cmmi_bench.core.tables), not with the store
    import shapely

MANIFEST_FILE = "manifest.json"
JOURNAL_FILE = ".journal.json"
PAYLOAD_DIR = "payloads"
DATASET_FORMAT = "cmmi-bench-dataset"
PER_SCENE_TABLES = ("samples", "boxes", "sensors")


def payload_path(rel_path: str) -> str:
    """The ``SensorRef.path`` of a payload stored with :meth:`DatasetWriter.add_payload`."""
    return f"{PAYLOAD_DIR}/{rel_path}"


def _key_hash(key: str) -> str:
    return hashlib.sha1(key.encode("utf-8")).hexdigest()[:16]


@dataclass(frozen=True, slots=True)
class SourceInfo:
    """What a dataset was converted from: ``dataset`` name, its ``version``, the source path,
    the adapter's options (anything that changes the output must be in here)."""

    dataset: str
    version: str
    path: str | None = None
    options: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"dataset": self.dataset, "version": self.version, "path": self.path, "options": dict(self.options)}


@dataclass(frozen=True, slots=True)
class AbsentSensor:
    """A sensor a keyframe has in its source whose file is not there.

    The keyframe is kept without that :class:`~cmmi_bench.core.schema.SensorRef`; the manifest
    counts the absences per scene and channel (``absent_sensors``, see
    :meth:`DatasetWriter.write_scene`). ``path`` is where the file was looked for, relative to
    the dataset's sensor root when it has one.
    """

    sample_token: str
    channel: str
    path: str


def _absence_summary(scene_id: str, absent: Sequence[AbsentSensor]) -> list[dict[str, Any]]:
    """The manifest's entries for one scene: per channel, how many keyframes lack it and one path looked for.

    Per channel rather than per keyframe: a split without camera images would otherwise list
    every keyframe of every camera.
    """
    by_channel: dict[str, list[AbsentSensor]] = {}
    for a in absent:
        by_channel.setdefault(a.channel, []).append(a)
    return [
        {
            "scene": scene_id,
            "channel": channel,
            "keyframes": len({a.sample_token for a in group}),
            "example": group[0].path,
        }
        for channel, group in sorted(by_channel.items())
    ]


@dataclass(frozen=True, slots=True)
class PartFile:
    """One Parquet part of a table: path relative to the dataset root, row count, sha256."""

    path: str
    rows: int
    sha256: str
    key: str  # the scene id or map id the part holds

    def to_json(self) -> dict[str, Any]:
        return {"path": self.path, "rows": self.rows, "sha256": self.sha256, "key": self.key}


@dataclass(frozen=True, slots=True)
class Manifest:
    """The parsed ``manifest.json`` of a dataset."""

    schema_version: str
    source: dict[str, Any]
    converter: dict[str, Any]
    created_utc: str
    generation: int
    sensor_root: str | None
    tables: dict[str, tuple[PartFile, ...]]
    scenes: tuple[str, ...]
    skipped: tuple[dict[str, Any], ...]
    #: per scene and channel, the keyframes kept without that sensor because its file is not there
    absent_sensors: tuple[dict[str, Any], ...] = ()
    #: how the samples' splits were chosen after the conversion (:func:`resplit`): the rule and
    #: its counts; ``None`` when they are the source's own
    curation: dict[str, Any] | None = None

    @property
    def counts(self) -> dict[str, int]:
        """Row counts per table plus ``scenes``, ``skipped`` and ``absent_sensors`` (keyframe-sensor pairs)."""
        counts = {name: sum(p.rows for p in parts) for name, parts in self.tables.items()}
        counts["scenes"] = len(self.scenes)
        counts["skipped"] = len(self.skipped)
        counts["absent_sensors"] = sum(int(a["keyframes"]) for a in self.absent_sensors)
        return counts

    def to_json(self) -> dict[str, Any]:
        return {
            "format": DATASET_FORMAT,
            "schema_version": self.schema_version,
            "source": self.source,
            "converter": self.converter,
            "created_utc": self.created_utc,
            "generation": self.generation,
            "sensor_root": self.sensor_root,
            "counts": self.counts,
            "tables": {name: [p.to_json() for p in parts] for name, parts in self.tables.items()},
            "scenes": list(self.scenes),
            "skipped": list(self.skipped),
            "absent_sensors": list(self.absent_sensors),
            "curation": self.curation,
        }

    @classmethod
    def read(cls, path: Path) -> Manifest:
        """Parse ``path`` (a manifest file), raising :class:`InputError` on anything malformed."""
        try:
            obj = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(
                path, None, "a converted dataset folder with a manifest.json (run `cmmi-bench convert` first)"
            ) from None
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(path, None, "valid JSON", got=str(exc)) from None
        if not isinstance(obj, dict) or obj.get("format") != DATASET_FORMAT:
            raise InputError(
                path, "format", f"{DATASET_FORMAT!r}", got=repr(obj.get("format") if isinstance(obj, dict) else obj)
            )
        version = str(obj.get("schema_version", ""))
        if version.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
            raise InputError(
                path,
                "schema_version",
                f"major version {SCHEMA_VERSION.split('.')[0]} (this toolkit reads {SCHEMA_VERSION})",
                got=version,
            )
        try:
            tables = {
                name: tuple(
                    PartFile(p["path"], int(p["rows"]), p["sha256"], p["key"]) for p in obj["tables"].get(name, [])
                )
                for name in TABLE_SCHEMAS
            }
            return cls(
                schema_version=version,
                source=obj["source"],
                converter=obj["converter"],
                created_utc=obj["created_utc"],
                generation=int(obj["generation"]),
                sensor_root=obj.get("sensor_root"),
                tables=tables,
                scenes=tuple(obj["scenes"]),
                skipped=tuple(obj.get("skipped", [])),
                absent_sensors=tuple(obj.get("absent_sensors", [])),
                curation=obj.get("curation"),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(
                path, str(exc).strip("'"), "a complete cmmi-bench manifest", got=type(exc).__name__
            ) from None


def _next_generation(root: Path) -> int:
    """One more than any generation present in ``root`` (manifest or stray part files)."""
    seen = [-1]
    for part in root.glob("*/part-g*-*.parquet"):
        head = part.name.removeprefix("part-g").split("-", 1)[0]
        if head.isdigit():
            seen.append(int(head))
    try:
        seen.append(Manifest.read(root / MANIFEST_FILE).generation)
    except InputError:
        pass  # no manifest, or a corrupt one: the part files still tell
    return max(seen) + 1


class DatasetWriter:
    """Stream scenes into a dataset folder; :meth:`commit` writes the manifest.

    Use as a context manager: leaving the block normally commits, an exception leaves the
    journal so that the same conversion can resume. Scenes already finished by an earlier,
    interrupted run with the same :class:`SourceInfo` are reported by :meth:`done` and
    need not be written again.

    Parameters
    ----------
    root
        The dataset folder (created if missing).
    source
        What is being converted; a journal left by a conversion of something else is discarded.
    sensor_root
        Absolute folder that ``SensorRef.path`` is relative to, or ``None`` when the
        payloads live in the dataset folder itself (see :meth:`add_payload`).
    """

    def __init__(self, root: str | Path, source: SourceInfo, *, sensor_root: str | Path | None = None) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.source = source
        self.sensor_root = None if sensor_root is None else str(Path(sensor_root).resolve())
        self._journal_path = self.root / JOURNAL_FILE
        journal = self._load_journal()
        if journal is None:
            generation = _next_generation(self.root)
            journal = {
                "source": source.to_json(),
                "sensor_root": self.sensor_root,
                "generation": generation,
                "parts": {},
                "skipped": {},
            }
        self._journal = journal
        self.generation: int = journal["generation"]

    def _load_journal(self) -> dict[str, Any] | None:
        try:
            journal: dict[str, Any] = json.loads(self._journal_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        if journal.get("source") != self.source.to_json() or journal.get("sensor_root") != self.sensor_root:
            return None  # a different conversion was interrupted here: start over
        return journal

    def __enter__(self) -> DatasetWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.commit()

    def done(self) -> set[str]:
        """Scene ids already written (by this run or a resumed earlier one)."""
        return set(self._journal["parts"].get("samples", {}))

    def _write_part(self, table: str, key: str, frame: pl.DataFrame) -> None:
        rel = f"{table}/part-g{self.generation}-{_key_hash(key)}.parquet"
        with atomic.atomic_path(self.root / rel) as tmp:
            frame.write_parquet(tmp, compression="zstd", statistics=True)
        part = PartFile(rel, frame.height, sha256_file(self.root / rel), key)
        self._journal["parts"].setdefault(table, {})[key] = part.to_json()

    def _save_journal(self) -> None:
        atomic.write_json(self._journal_path, self._journal)

    def write_scene(self, scene_id: str, samples: Sequence[Sample], absent: Sequence[AbsentSensor] = ()) -> None:
        """Write one scene's samples (with their boxes and sensors) as part files; ``absent``
        lists the sensors its keyframes were kept without (counted in the manifest).

        Raises :class:`~cmmi_bench.core.tables.ValueOutOfRange` (nothing written) for a value its column cannot hold.
        """
        self.write_scene_frames(scene_id, samples_to_frames(samples), absent)

    def write_scene_frames(
        self, scene_id: str, frames: Mapping[str, pl.DataFrame], absent: Sequence[AbsentSensor] = ()
    ) -> None:
        """:meth:`write_scene` for samples already flattened by :func:`~cmmi_bench.core.tables.samples_to_frames`."""
        # samples last: a scene counts as done once its samples part is in the journal
        for table in ("boxes", "sensors", "samples"):
            self._write_part(table, scene_id, frames[table])
        self._journal["skipped"].pop(scene_id, None)
        absences = self._journal.setdefault("absent", {})
        absences.pop(scene_id, None)
        if absent:
            absences[scene_id] = _absence_summary(scene_id, absent)
        self._save_journal()

    def write_map(self, map_id: str, elements: Sequence[MapElement]) -> None:
        """Write the map elements of ``map_id`` (global frame); once per map."""
        self._write_part("map", map_id, map_to_frame(elements))
        self._save_journal()

    def has_map(self, map_id: str) -> bool:
        return map_id in self._journal["parts"].get("map", {})

    def skip(self, scene_id: str, record: str | None, reason: str) -> None:
        """Record that a scene (or a record of it) was skipped; listed in the manifest."""
        self._journal["skipped"][scene_id] = {"scene": scene_id, "record": record, "reason": reason}
        self._save_journal()

    def add_payload(self, rel_path: str, source: Path | bytes) -> str:
        """Copy a sensor file into ``DATASET/payloads/`` atomically; returns its ``SensorRef.path``."""
        if self.sensor_root is not None:
            raise ValueError("payloads can be added only to a self-contained dataset (sensor_root=None)")
        rel = payload_path(rel_path)
        with atomic.atomic_path(self.root / rel) as tmp:
            if isinstance(source, bytes):
                tmp.write_bytes(source)
            else:
                shutil.copyfile(source, tmp)
        return rel

    def commit(self) -> Manifest:
        """Write ``manifest.json`` (atomically, last), then delete superseded part files."""
        parts = self._journal["parts"]
        tables = {name: tuple(PartFile(**p) for _, p in sorted(parts.get(name, {}).items())) for name in TABLE_SCHEMAS}
        manifest = Manifest(
            schema_version=SCHEMA_VERSION,
            source=self.source.to_json(),
            converter={"name": "cmmi-bench", "version": __version__},
            created_utc=_dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat(),
            generation=self.generation,
            sensor_root=self.sensor_root,
            tables=tables,
            scenes=tuple(sorted(parts.get("samples", {}))),
            skipped=tuple(v for _, v in sorted(self._journal["skipped"].items())),
            absent_sensors=tuple(a for _, entries in sorted(self._journal.get("absent", {}).items()) for a in entries),
        )
        atomic.write_json(self.root / MANIFEST_FILE, manifest.to_json())
        self._journal_path.unlink(missing_ok=True)
        live = {p.path for ps in tables.values() for p in ps}
        for name in TABLE_SCHEMAS:
            for stale in (self.root / name).glob("part-*.parquet"):
                if f"{name}/{stale.name}" not in live:
                    stale.unlink()
        return manifest


def resplit(root: str | Path, splits: Mapping[str, str], curation: Mapping[str, Any]) -> Manifest:
    """Give samples of the dataset at ``root`` new splits, in place, and record why in its manifest.

    Parameters
    ----------
    root
        A converted dataset folder.
    splits
        Sample token -> its new ``split``; samples not in it keep theirs.
    curation
        JSON-ready record of the rule that chose the splits (and its counts): the manifest's
        ``curation``, replacing any earlier one.

    Returns
    -------
    The new manifest. Only the samples table is rewritten, as a new generation of part files
    (same rows, same order, only ``split`` changed); the manifest is renamed into place last
    and the superseded samples parts deleted after it, so a crash leaves the old dataset whole.

    Examples
    --------
    >>> import tempfile
    >>> from cmmi_bench.core.schema import EgoState, Pose, Sample
    >>> root = tempfile.mkdtemp()
    >>> ego = EgoState(Pose.identity(), (1.0, 0.0), (0.0, 0.0), 0.0)
    >>> s = Sample("t0", "synthetic", "train", "scene0", "log0", "town", 0, 0, ego)
    >>> with DatasetWriter(root, SourceInfo("synthetic", "1")) as w:
    ...     w.write_scene("scene0", [s])
    >>> manifest = resplit(root, {"t0": "navtrain"}, {"rule": "example"})
    >>> Dataset(root).sample("t0").split, Dataset(root).manifest.curation
    ('navtrain', {'rule': 'example'})
    """
    root = Path(root)
    old = Manifest.read(root / MANIFEST_FILE)
    generation = _next_generation(root)
    mapping = pl.DataFrame(
        {"token": list(splits), "new_split": list(splits.values())}, schema={"token": pl.String, "new_split": pl.String}
    )
    parts = []
    for part in old.tables["samples"]:
        frame = pl.read_parquet(root / part.path)
        frame = (
            frame.join(mapping, on="token", how="left", maintain_order="left")
            .with_columns(pl.coalesce("new_split", "split").alias("split"))
            .drop("new_split")
        )
        rel = f"samples/part-g{generation}-{_key_hash(part.key)}.parquet"
        with atomic.atomic_path(root / rel) as tmp:
            frame.write_parquet(tmp, compression="zstd", statistics=True)
        parts.append(PartFile(rel, frame.height, sha256_file(root / rel), part.key))
    manifest = dataclasses.replace(
        old, generation=generation, tables={**old.tables, "samples": tuple(parts)}, curation=dict(curation)
    )
    atomic.write_json(root / MANIFEST_FILE, manifest.to_json())
    for stale in old.tables["samples"]:
        (root / stale.path).unlink(missing_ok=True)
    return manifest


class Dataset:
    """A converted dataset, read lazily.

    ``scan(table)`` gives a polars ``LazyFrame`` over all part files (nothing is read until
    collected), :meth:`iter_samples` streams :class:`Sample` objects one scene at a time.
    """

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.manifest = Manifest.read(self.root / MANIFEST_FILE)
        # (table, key) -> part files, so that one scene's or one map's rows are read from its own files
        self._parts_of: dict[tuple[str, str], list[Path]] = {}
        for table, parts in self.manifest.tables.items():
            for p in parts:
                self._parts_of.setdefault((table, p.key), []).append(self.root / p.path)

    def __repr__(self) -> str:
        c = self.manifest.counts
        return (
            f"Dataset({str(self.root)!r}, {self.manifest.source.get('dataset')}, samples={c['samples']}, "
            f"scenes={c['scenes']})"
        )

    def __len__(self) -> int:
        return self.manifest.counts["samples"]

    @property
    def sensor_root(self) -> Path:
        """Folder that ``SensorRef.path`` values are relative to."""
        return Path(self.manifest.sensor_root) if self.manifest.sensor_root else self.root

    def part_paths(self, table: str) -> list[Path]:
        return [self.root / p.path for p in self.manifest.tables[table]]

    def scan(self, table: str) -> pl.LazyFrame:
        """Lazy frame over ``table`` (``samples``, ``boxes``, ``sensors`` or ``map``) in the current
        schema: columns a dataset of an older minor version lacks come back as nulls."""
        schema = TABLE_SCHEMAS[table]
        paths = self.part_paths(table)
        if not paths:
            return pl.LazyFrame(schema=schema)
        return self._read(paths, table)

    def _read(self, paths: list[Path] | Path, table: str) -> pl.LazyFrame:
        """Part files of ``table`` as stored at the dataset's schema version, brought to the current one."""
        schema, stored = TABLE_SCHEMAS[table], table_schema(table, self.manifest.schema_version)
        frame = pl.scan_parquet(paths, schema=stored)
        if len(stored) == len(schema):
            return frame
        return frame.with_columns(
            pl.lit(None, dtype).alias(name) for name, dtype in schema.items() if name not in stored
        ).select(schema.names())

    def iter_samples(self) -> Iterator[Sample]:
        """All samples, scene by scene (sorted by scene id), in stored order."""
        by_key = {t: {p.key: self.root / p.path for p in self.manifest.tables[t]} for t in PER_SCENE_TABLES}
        for scene in self.manifest.scenes:
            frames = [
                self._read(by_key[t][scene], t).collect()
                if scene in by_key[t]
                else pl.DataFrame(schema=TABLE_SCHEMAS[t])
                for t in PER_SCENE_TABLES
            ]
            yield from frames_to_samples(*frames)

    def samples(self, tokens: Sequence[str]) -> list[Sample]:
        """The samples with the given tokens, in that order (:class:`KeyError` for unknown tokens)."""
        wanted = pl.Series("token", list(tokens), dtype=pl.String)
        samples = self.scan("samples").filter(pl.col("token").is_in(wanted.implode())).collect()
        boxes = self.scan("boxes").filter(pl.col("sample_token").is_in(wanted.implode())).collect()
        sensors = self.scan("sensors").filter(pl.col("sample_token").is_in(wanted.implode())).collect()
        found = {s.token: s for s in frames_to_samples(samples, boxes, sensors)}
        missing = [t for t in tokens if t not in found]
        if missing:
            raise KeyError(f"{len(missing)} token(s) not in {self.root}: {missing[:5]}")
        return [found[t] for t in tokens]

    def sample(self, token: str) -> Sample:
        """One sample by token."""
        return self.samples([token])[0]

    def sample_parts(self) -> pl.DataFrame:
        """One row per sample in stored order: ``token``, ``split`` and ``part``, the key (scene id)
        of the per-scene part files that hold it, for :meth:`samples_in_parts` and :meth:`scan_parts`."""
        parts = self.manifest.tables["samples"]
        if not parts:
            return pl.DataFrame(schema={"token": pl.String, "split": pl.String, "part": pl.String})
        frame = self._read([self.root / p.path for p in parts], "samples").select("token", "split").collect()
        rows = [p.rows for p in parts]
        if sum(rows) != frame.height:
            raise InputError(
                self.root / MANIFEST_FILE,
                "tables.samples.rows",
                f"{frame.height} rows in the part files",
                got=str(sum(rows)),
            )
        # the part files are read in manifest order, each whole
        keys = pl.Series("part", [p.key for p in parts], dtype=pl.String)
        return frame.with_columns(keys.gather(np.repeat(np.arange(len(parts)), rows)))

    def scan_parts(self, table: str, keys: Sequence[str]) -> pl.LazyFrame:
        """Lazy frame over the part files of ``table`` that hold the scenes ``keys`` (:meth:`sample_parts`)."""
        paths = [path for key in dict.fromkeys(keys) for path in self._parts_of.get((table, key), [])]
        if not paths:
            return pl.LazyFrame(schema=TABLE_SCHEMAS[table])
        return self._read(paths, table)

    def samples_in_parts(self, keys: Sequence[str], tokens: Sequence[str], *, boxes: bool = True) -> list[Sample]:
        """:meth:`samples` for tokens held by the scene parts ``keys`` (:meth:`sample_parts`), in the
        order of ``tokens``: reads those scenes' part files only (one query per table), where
        :meth:`samples` opens every part of the dataset. ``boxes=False`` leaves the samples
        without boxes and skips that table."""
        wanted = pl.Series("token", list(tokens), dtype=pl.String).implode()
        frames = []
        for table in PER_SCENE_TABLES:
            column = "token" if table == "samples" else "sample_token"
            if boxes or table != "boxes":
                frames.append(self.scan_parts(table, keys).filter(pl.col(column).is_in(wanted)).collect())
            else:
                frames.append(pl.DataFrame(schema=TABLE_SCHEMAS[table]))
        found = {s.token: s for s in frames_to_samples(*frames)}
        missing = [t for t in tokens if t not in found]
        if missing:
            raise KeyError(f"{len(missing)} token(s) not in parts {list(keys)[:3]} of {self.root}: {missing[:5]}")
        return [found[t] for t in tokens]

    def map_elements(
        self, map_id: str, bbox: tuple[float, float, float, float] | None = None, layers: Sequence[str] | None = None
    ) -> list[MapElement]:
        """Map elements of ``map_id`` (global frame) whose bounds meet ``bbox`` (min_x, min_y, max_x, max_y)."""
        return frame_to_map(self.map_rows(map_id, bbox, layers).collect())

    def map_rows(
        self, map_id: str, bbox: tuple[float, float, float, float] | None = None, layers: Sequence[str] | None = None
    ) -> pl.LazyFrame:
        """The ``map`` table rows of :meth:`map_elements`, in stored order, undecoded (geometries as WKB)."""
        # the writer puts each map in its own part (key = map_id): read that one, not every map's
        own = self._parts_of.get(("map", map_id))
        query = (self._read(own, "map") if own else self.scan("map")).filter(pl.col("map_id") == map_id)
        if bbox is not None:
            x0, y0, x1, y1 = bbox
            query = query.filter(
                (pl.col("max_x") >= x0) & (pl.col("min_x") <= x1) & (pl.col("max_y") >= y0) & (pl.col("min_y") <= y1)
            )
        if layers is not None:
            query = query.filter(pl.col("layer").is_in([str(getattr(v, "value", v)) for v in layers]))
        return query

    def map_regions(
        self,
        regions: Sequence[tuple[str, tuple[float, float, float, float] | None]],
        layers: Sequence[str] | None = None,
    ) -> dict[str, list[MapElement]]:
        """Map elements of several regions in one read: ``{map_id: elements}`` (global frame).

        ``regions`` pairs a map with a bounding box (min_x, min_y, max_x, max_y; ``None`` for
        the whole map); an element is kept when its bounds meet its map's box. A batch that
        touches a few maps of a large dataset reads those maps' nearby elements in one
        collection, not each whole map.
        """
        if not regions:
            return {}
        out: dict[str, list[MapElement]] = {}
        for element in frame_to_map(
            pl.concat([self.map_rows(map_id, bbox, layers) for map_id, bbox in regions]).collect()
        ):
            out.setdefault(element.map_id, []).append(element)
        return out

    def local_map(self, sample: Sample, radius: float = 50.0, layers: Sequence[str] | None = None) -> list[MapElement]:
        """The map around ``sample``'s ego, in that sample's **ego frame** (metres).

        Elements whose bounding box meets the square of half-size ``radius`` around the ego
        are kept whole (not clipped) and moved into the ego frame.
        """
        if sample.map_id is None:
            return []
        x, y = sample.ego.pose.translation[:2]
        elements = self.map_elements(sample.map_id, (x - radius, y - radius, x + radius, y + radius), layers)
        origin = np.array([x, y, sample.ego.pose.yaw])
        return [_to_ego(e, origin) for e in elements]


def _to_ego(element: MapElement, origin: np.ndarray) -> MapElement:
    import shapely

    def move(geom: shapely.Geometry) -> shapely.Geometry:
        def tf(xy: np.ndarray) -> np.ndarray:
            poses = np.column_stack([xy, np.zeros(len(xy))])
            return se2_to_frame(poses, origin)[:, :2]

        return shapely.transform(geom, tf)

    return MapElement(
        map_id=element.map_id,
        element_id=element.element_id,
        layer=element.layer,
        geometry=move(element.geometry),
        centerline=None if element.centerline is None else move(element.centerline),
        predecessors=element.predecessors,
        successors=element.successors,
        parent_id=element.parent_id,
        speed_limit_mps=element.speed_limit_mps,
    )
