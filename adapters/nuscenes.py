"""nuScenes and Lyft Level 5 devkit tables, read directly: ``cmmi-bench convert nuscenes``.

The source is the devkit layout: a data root with ``samples/``, ``sweeps/`` (nuScenes) or
``images/``, ``lidar/`` (Lyft), a folder of the 13 JSON tables (``v1.0-mini``,
``v1.0-trainval``, ``v1.01-train`` ...) and optionally the map expansion
``maps/expansion/<location>.json``. No devkit is imported.

What one keyframe (a ``sample`` record) becomes
-----------------------------------------------
* ``ego.pose``: the ``ego_pose`` of the sample's ``LIDAR_TOP`` keyframe (the pose the
  devkit's detection evaluation uses); nuScenes' ego frame is the rear axle, as here.
* ``ego_past`` / ``ego_future`` and the ego dynamics: from the ``LIDAR_TOP`` ego poses of
  the scene (keyframes and sweeps, 20 Hz on nuScenes), resampled at 2 Hz
  (:func:`cmmi_bench.adapters.nuscenes_common.ego_motion`).
* ``boxes``: every ``sample_annotation`` moved from the global frame into the keyframe's
  ego frame, size ``(l, w, h)`` from the table's ``(w, l, h)``; velocity as the devkit's
  ``box_velocity`` computes it (centred difference of the neighbouring annotations, NaN
  beyond 1.5 s, 3 s with both neighbours), rotated into the ego frame; lidar and radar
  point counts, attribute names (comma-joined when Lyft gives several), the visibility
  token; the instance's future from its annotations on later keyframes.
* ``sensors``: every keyframe ``sample_data`` of the sample (cameras with intrinsics and
  image size, the LiDAR sweep, radars), paths relative to the data root, nothing copied.
  ``sensor_to_ego`` is the sensor's pose at its own capture time in the ego frame of the
  keyframe: ``calibrated_sensor`` composed with the ego motion between the sensor's
  ``ego_pose`` and the keyframe's (a camera fires up to ~50 ms before the LiDAR keyframe);
  this is the transform mmdetection3d stores as ``sensor2lidar`` / ``lidar2cam``, so
  keyframe-frame points and boxes project into each image without further correction.
  Optionally (``sweeps``) the earlier LiDAR sweeps before the keyframe, the same way.

Reading: each table is decoded record by record (:func:`iter_json_list`), and only what a
conversion uses is kept (:func:`load_tables`: keyframe and LiDAR ``sample_data`` and their
``ego_pose``; token strings held once). On a synthetic table set of trainval size (850 scenes,
34,149 samples, 2.71 M sample_data and ego poses, 1.17 M annotations; 2.4 GB of JSON) the
tables take a peak of 4.5 GiB per process, against 8.4 GiB for ``json.load`` of every table.

Tables cut down to a subset (as in the devkit test fixtures) keep ``prev``/``next`` links
that point outside them; such a link is treated as the end of its chain. Every other
reference that does not resolve is an :class:`~cmmi_bench.core.errors.InputError` naming the
table file, the record and the field.
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, cast

import numpy as np

from cmmi_bench.adapters.nuscenes_common import (
    Flavour,
    TrackFutures,
    ego_motion,
    file_signature,
    futures_in_ego,
    pose_from_matrix,
    track_futures,
    track_point,
    unify_label,
)
from cmmi_bench.adapters.nuscenes_map import expansion_path, load_expansion
from cmmi_bench.core.adapter import Adapter, SceneData, SensorFiles
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import points_to_frame, rotate_2d, wrap_angle, yaw_from_quaternion
from cmmi_bench.core.prompt import COMMAND_RULE, command_from_future
from cmmi_bench.core.schema import (
    Box3D,
    EgoState,
    MapElement,
    Pose,
    Sample,
    SensorModality,
    SensorRef,
    SourceDataset,
    default_sensor_role,
)
from cmmi_bench.core.store import SourceInfo

#: The tables this adapter reads (``map.json`` is not needed: maps are found by location).
TABLES = (
    "scene",
    "sample",
    "sample_data",
    "ego_pose",
    "calibrated_sensor",
    "sensor",
    "sample_annotation",
    "instance",
    "category",
    "attribute",
    "visibility",
    "log",
)
#: The devkit's ``box_velocity`` default: neighbours further apart in time give no velocity.
VELOCITY_MAX_TIME_DIFF_S = 1.5
#: The channel whose keyframe defines the ego pose of a sample.
REFERENCE_CHANNEL = "LIDAR_TOP"
#: ``<channel><suffix><k>`` names the k-th sweep before the keyframe (1 = the newest).
SWEEP_SUFFIX = "_SWEEP_"
#: Bytes per point of a ``.bin`` LiDAR sweep (5 float32: x, y, z, intensity, ring/time).
LIDAR_POINT_BYTES = 20
#: How far from 1 a pose quaternion's norm may be (``cmmi-bench validate`` allows the same).
UNIT_QUATERNION_TOL = 1e-6


@dataclass(frozen=True, slots=True)
class Tables:
    """The JSON tables of one folder, indexed by token, with the reverse indexes a scene needs."""

    folder: Path
    rows: Mapping[str, Mapping[str, Mapping[str, Any]]]
    samples_by_scene: Mapping[str, Sequence[str]]
    data_by_sample: Mapping[str, Sequence[str]]
    annotations_by_sample: Mapping[str, Sequence[str]]

    def path(self, table: str) -> Path:
        return self.folder / f"{table}.json"

    def field(self, table: str, record: Mapping[str, Any], name: str) -> Any:
        """``record[name]``, or an :class:`InputError` naming the table file and the record."""
        try:
            return record[name]
        except KeyError:
            raise InputError(
                self.path(table), name, "a value (the field is missing)", record=record.get("token")
            ) from None

    def ref(self, table: str, record: Mapping[str, Any], name: str, target: str) -> Mapping[str, Any]:
        """The ``target`` record that ``record[name]`` points at; a dangling token is an :class:`InputError`."""
        token = self.field(table, record, name)
        try:
            return self.rows[target][token]
        except (KeyError, TypeError):
            raise InputError(
                self.path(table), name, f"a token of {target}.json", record=record.get("token"), got=repr(token)
            ) from None

    def pose(self, table: str, record: Mapping[str, Any]) -> Pose:
        """``record``'s ``translation`` and ``rotation`` as a :class:`Pose`; NaN/inf or a non-unit quaternion is an
        :class:`InputError`."""
        translation, rotation = self.field(table, record, "translation"), self.field(table, record, "rotation")
        try:
            pose = Pose(translation, rotation)
        except (TypeError, ValueError):
            raise InputError(
                self.path(table),
                "translation, rotation",
                "3 and 4 numbers",
                record=record.get("token"),
                got=f"{translation!r}, {rotation!r}"[:120],
            ) from None
        if (
            not np.isfinite(pose.translation).all()
            or not abs(float(np.linalg.norm(pose.rotation)) - 1.0) <= UNIT_QUATERNION_TOL
        ):
            raise InputError(
                self.path(table),
                "translation, rotation",
                "a finite translation and a unit quaternion",
                record=record.get("token"),
                got=f"{pose.translation.tolist()}, {pose.rotation.tolist()}",
            )
        return pose

    def link(self, table: str, token: str) -> Mapping[str, Any] | None:
        """The record a ``prev``/``next`` link names, ``None`` for an empty link or one leaving the tables."""
        return self.rows[table].get(token) if token else None


def find_tables(root: Path, version: str | None = None) -> Path:
    """The folder holding the JSON tables under ``root`` (``root/version``, or the only such folder).

    Raises
    ------
    InputError
        When ``version`` is given and missing, or when zero or several candidate folders exist.
    """
    if version is not None:
        folder = root / version
        if not (folder / "sample.json").is_file():
            raise InputError(folder / "sample.json", None, f"the nuScenes tables of version {version!r} under {root}")
        return folder
    candidates = sorted({p.parent for p in [*root.glob("*/sample.json"), *root.glob("*/*/sample.json")]})
    if (root / "sample.json").is_file():
        candidates.insert(0, root)
    if len(candidates) != 1:
        found = ", ".join(str(c.relative_to(root)) for c in candidates) or "none"
        raise InputError(root, None, "exactly one folder of nuScenes tables (or pass --version)", got=found)
    return candidates[0]


#: Characters read from a table file at a time (the file is decoded record by record, never held whole).
JSON_CHUNK_CHARS = 1 << 24
_JSON_SPACE = re.compile(r"[ \t\n\r]*")


def iter_json_list(path: Path, chunk_chars: int = JSON_CHUNK_CHARS) -> Iterator[Any]:
    """The elements of the JSON list in ``path``, decoded one at a time from ``chunk_chars``-character reads.

    Memory is one chunk plus one element, not the whole file's objects at once (trainval's
    ``sample_data.json`` is 1.3 GB). Anything but a list, or invalid JSON, is an
    :class:`InputError` naming the file.

    Examples
    --------
    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "t.json"
    >>> _ = path.write_text('[{"token": "a"}, {"token": "b", "x": [1, 2]}]')
    >>> [r["token"] for r in iter_json_list(path, chunk_chars=4)]
    ['a', 'b']
    """
    decoder = json.JSONDecoder()
    try:
        with open(path, encoding="utf-8") as fh:
            buf, i, offset, eof = "", 0, 0, False

            def more(grow: bool = False) -> None:
                """Read the next chunk; ``grow`` (an element did not fit) reads as much as is buffered, so copying stays
                linear."""
                nonlocal buf, i, offset, eof
                chunk = fh.read(max(chunk_chars, len(buf) - i) if grow else chunk_chars)
                eof = not chunk
                offset += i
                buf, i = buf[i:] + chunk, 0

            def skip_space() -> None:
                nonlocal i
                while True:
                    i = cast(re.Match[str], _JSON_SPACE.match(buf, i)).end()  # [ \t\n\r]* matches everywhere
                    if i < len(buf) or eof:
                        return
                    more()

            def fail(message: str) -> InputError:
                return InputError(path, None, "valid JSON", got=f"{message} at character {offset + i}")

            skip_space()
            if buf[i : i + 1] != "[":
                fh.seek(0)
                value = json.loads(fh.read())  # not a list: decode it whole for the error message
                raise InputError(path, None, "a JSON list of records", got=type(value).__name__)
            i += 1
            skip_space()
            if buf[i : i + 1] == "]":
                i += 1
            else:
                while True:
                    while True:  # an element must end before the buffer does, or the file must end
                        try:
                            value, end = decoder.raw_decode(buf, i)
                        except json.JSONDecodeError as exc:
                            if eof:
                                i = exc.pos
                                raise fail(exc.msg) from None
                            more(grow=True)
                            continue
                        if end < len(buf) or eof:
                            break
                        more(grow=True)
                    yield value
                    i = end
                    skip_space()
                    if buf[i : i + 1] == ",":
                        i += 1
                        skip_space()
                    elif buf[i : i + 1] == "]":
                        i += 1
                        break
                    else:
                        raise fail("Expecting ',' delimiter")
            skip_space()
            if i < len(buf):
                raise fail("Extra data")
    except FileNotFoundError:
        raise InputError(path, None, "the table file (file missing)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)) from None


def _read_table(
    folder: Path,
    table: str,
    keep: Callable[[Mapping[str, Any]], bool] | None = None,
    shared: dict[str, str] | None = None,
) -> dict[str, Mapping[str, Any]]:
    """``table``'s records by token: every record is checked, only those ``keep`` accepts are kept.

    ``shared`` deduplicates the token strings of the kept records (``token``, ``*_token``,
    ``*_tokens``, ``prev``, ``next``): a token repeated across records and tables is held once.
    """
    path = folder / f"{table}.json"
    if not path.is_file():
        raise InputError(path, None, f"the {table} table of the nuScenes schema (file missing)")
    rows: dict[str, Mapping[str, Any]] = {}
    token_keys: tuple[
        str, ...
    ] = ()  # the token fields, from the first kept record (a table's records share their fields)
    for index, record in enumerate(iter_json_list(path)):
        if not isinstance(record, dict) or not isinstance(record.get("token"), str):
            raise InputError(path, "token", "a record with a string token", record=index)
        if keep is not None and not keep(record):
            continue
        if shared is not None:
            if not rows:
                token_keys = tuple(
                    k for k in record if k in ("token", "prev", "next") or k.endswith(("token", "tokens"))
                )
            for key in token_keys:
                value = record.get(key)
                if type(value) is str:
                    record[key] = shared.setdefault(value, value)
                elif type(value) is list:
                    record[key] = [shared.setdefault(v, v) if type(v) is str else v for v in value]
        if record["token"] in rows:  # a second record would silently replace the first
            raise InputError(path, "token", "unique tokens", record=index, got=f"{record['token']!r} again")
        rows[record["token"]] = record
    return rows


def load_tables(folder: Path) -> Tables:
    """Read and index the tables of ``folder`` (cached per process while the files are unchanged: a worker reads them
    once).

    Only what a conversion can use is kept: ``sample_data`` records that are keyframes or
    belong to a LiDAR (the ego track and the ``sweeps`` follow LiDAR records between keyframes;
    every record when the tables have no LiDAR), and the ``ego_pose`` records those point at.
    On nuScenes trainval that drops the camera and radar sweeps, about 3/4 of both tables.
    """
    return _load_tables(folder, file_signature(*(folder / f"{table}.json" for table in TABLES)))


@lru_cache(maxsize=2)
def _load_tables(folder: Path, signature: tuple[tuple[int, int], ...]) -> Tables:
    shared: dict[str, str] = {}
    rows = {
        table: _read_table(folder, table, shared=shared) for table in TABLES if table not in ("sample_data", "ego_pose")
    }
    lidar_calibrations = {
        token
        for token, record in rows["calibrated_sensor"].items()
        if rows["sensor"].get(record.get("sensor_token", ""), {}).get("modality") == SensorModality.lidar.value
    }

    def needed_data(record: Mapping[str, Any]) -> bool:
        return (
            bool(record.get("is_key_frame"))
            or not lidar_calibrations
            or record.get("calibrated_sensor_token") in lidar_calibrations
        )

    rows["sample_data"] = _read_table(folder, "sample_data", needed_data, shared)
    poses = {record.get("ego_pose_token") for record in rows["sample_data"].values()}
    rows["ego_pose"] = _read_table(folder, "ego_pose", lambda record: record["token"] in poses, shared)
    tables = Tables(folder, rows, {}, {}, {})
    by_scene: dict[str, list[str]] = defaultdict(list)
    for token, record in rows["sample"].items():
        by_scene[tables.field("sample", record, "scene_token")].append(token)
    by_sample: dict[str, list[str]] = defaultdict(list)
    for token, record in rows["sample_data"].items():
        by_sample[tables.field("sample_data", record, "sample_token")].append(token)
    annotations: dict[str, list[str]] = defaultdict(list)
    for token, record in rows["sample_annotation"].items():
        tables.ref(
            "sample_annotation", record, "sample_token", "sample"
        )  # an annotation of no sample is an error, as in the devkit
        annotations[tables.field("sample_annotation", record, "sample_token")].append(token)
    return Tables(folder, rows, dict(by_scene), dict(by_sample), dict(annotations))


def box_velocity(
    tables: Tables, annotation: Mapping[str, Any], max_time_diff_s: float = VELOCITY_MAX_TIME_DIFF_S
) -> np.ndarray:
    """(3,) global velocity of an annotation as nuscenes-devkit's ``NuScenes.box_velocity`` computes it, m/s.

    The centred difference of the previous and next annotation of the instance over their
    sample times (one-sided at a track end); NaN for a lone annotation or when the time
    span exceeds ``max_time_diff_s`` (doubled when both neighbours are used).
    """
    prev = tables.link("sample_annotation", annotation.get("prev", ""))
    nxt = tables.link("sample_annotation", annotation.get("next", ""))
    first = prev if prev is not None and prev.get("sample_token") in tables.rows["sample"] else None
    last = nxt if nxt is not None and nxt.get("sample_token") in tables.rows["sample"] else None
    if first is None and last is None:
        return np.full(3, np.nan)
    first, last = first or annotation, last or annotation
    t_first = 1e-6 * float(tables.ref("sample_annotation", first, "sample_token", "sample")["timestamp"])
    t_last = 1e-6 * float(tables.ref("sample_annotation", last, "sample_token", "sample")["timestamp"])
    span = t_last - t_first
    limit = 2 * max_time_diff_s if first is not annotation and last is not annotation else max_time_diff_s
    if span > limit or span <= 0:
        return np.full(3, np.nan)
    return (
        np.asarray(last["translation"], dtype=np.float64) - np.asarray(first["translation"], dtype=np.float64)
    ) / span


def sensor_format(filename: str, declared: object = None) -> str:
    """``pcd.bin`` for nuScenes' raw LiDAR point files (the table says ``pcd``), else the declared format or the suffix.

    Examples
    --------
    >>> lidar, radar = "samples/LIDAR_TOP/x.pcd.bin", "samples/RADAR_FRONT/x.pcd"
    >>> sensor_format(lidar, "pcd"), sensor_format(radar, "pcd"), sensor_format("a/b.jpg")
    ('pcd.bin', 'pcd', 'jpg')
    """
    if filename.endswith(".pcd.bin"):
        return "pcd.bin"
    return str(declared) if declared else Path(filename).suffix.lstrip(".")


class NuScenesAdapter(Adapter):
    """The devkit tables under ``root`` (nuScenes, or Lyft Level 5 with ``flavour="lyft"``).

    Parameters
    ----------
    root
        The data root: sensor file names in ``sample_data.json`` are relative to it.
    version
        Table folder name under ``root`` (``v1.0-mini`` ...); found automatically when there is one.
    flavour
        ``nuscenes`` or ``lyft``: which label set the ``category`` table uses.
    split
        The ``Sample.split`` to write (default: the table folder's name).
    scene_names
        Convert only these scenes (by ``scene.name``); all when ``None``.
    check_files
        Look the referenced sensor files up (a found LiDAR sweep must be whole points); ``False``
        keeps every reference unchecked (tables only).
    require_sensors
        A referenced sensor file that is not there is bad input (the scene is skipped); by
        default the keyframe is kept without it and the absence counted in the manifest.
    tables
        A table folder elsewhere than under ``root`` (Lyft ships them apart).
    sweeps
        Also reference this many earlier sweeps of the reference LiDAR (``prev`` links of its
        keyframe, as mmdetection3d gathers them), channels ``LIDAR_TOP_SWEEP_1`` ... newest first,
        each with its motion-compensated ``sensor_to_ego``.
    """

    name = "nuscenes"

    def __init__(
        self,
        root: str | Path,
        version: str | None = None,
        *,
        flavour: Flavour | str = Flavour.nuscenes,
        split: str | None = None,
        scene_names: Collection[str] | None = None,
        check_files: bool = True,
        tables: str | Path | None = None,
        sweeps: int = 0,
        require_sensors: bool = False,
    ) -> None:
        self.root = Path(root).resolve()
        self.tables_dir = Path(tables).resolve() if tables is not None else find_tables(self.root, version)
        self.flavour = Flavour(flavour)
        self.split = split if split is not None else self.tables_dir.name
        self.scene_names = None if scene_names is None else tuple(sorted(set(scene_names)))
        self.check_files = check_files
        self.require_sensors = require_sensors
        if sweeps < 0:
            raise ValueError(f"sweeps must be >= 0, got {sweeps}")
        self.sweeps = sweeps

    @property
    def dataset(self) -> SourceDataset:
        return SourceDataset.lyft if self.flavour is Flavour.lyft else SourceDataset.nuscenes

    @property
    def sensor_root(self) -> Path:
        return self.root

    def source_info(self) -> SourceInfo:
        options: dict[str, Any] = {
            "flavour": self.flavour.value,
            "split": self.split,
            "tables": str(self.tables_dir),
            "check_files": self.check_files,
            "sweeps": self.sweeps,
            "require_sensors": self.require_sensors,
            "command_rule": COMMAND_RULE,
        }
        if self.scene_names is not None:
            options["scene_names"] = list(self.scene_names)
        return SourceInfo(self.dataset.value, self.tables_dir.name, str(self.root), options)

    def _tables(self) -> Tables:
        return load_tables(self.tables_dir)

    def scenes(self) -> list[str]:
        tables = self._tables()
        names = None if self.scene_names is None else set(self.scene_names)
        chosen = [t for t, r in tables.rows["scene"].items() if names is None or r.get("name") in names]
        if names is not None:
            missing = names - {tables.rows["scene"][t].get("name") for t in chosen}
            if missing:
                raise InputError(
                    tables.path("scene"), "name", "the scene names asked for", got=f"unknown {sorted(missing)[:5]}"
                )
        return chosen

    def _map_id(self, location: str) -> str | None:
        return (
            f"{self.flavour.value}-{location}" if location and expansion_path(self.root, location).is_file() else None
        )

    def load_map(self, map_id: str) -> list[MapElement]:
        """The map-expansion layers of the location ``map_id`` names (``<flavour>-<location>``)."""
        location = map_id.removeprefix(f"{self.flavour.value}-")
        return list(load_expansion(expansion_path(self.root, location), map_id))

    def convert_scene(self, scene_id: str) -> SceneData:
        try:
            return self._convert_scene(scene_id)
        except (
            TypeError,
            ValueError,
            IndexError,
            KeyError,
        ) as exc:  # a field of the wrong type or shape somewhere in the scene's records
            if isinstance(exc, InputError):
                raise
            raise InputError(
                self._tables().folder,
                None,
                "records with fields of the nuScenes schema's types",
                record=scene_id,
                got=f"{type(exc).__name__}: {exc}",
            ) from None

    def _convert_scene(self, scene_id: str) -> SceneData:
        tables = self._tables()
        scene = tables.rows["scene"].get(scene_id)
        if scene is None:
            raise InputError(tables.path("scene"), "token", "a scene of the tables", got=repr(scene_id))
        log = tables.ref("scene", scene, "log_token", "log")
        location = str(tables.field("log", log, "location"))
        map_id = self._map_id(location)
        tokens = sorted(
            tables.samples_by_scene.get(scene_id, ()), key=lambda t: float(tables.rows["sample"][t]["timestamp"])
        )
        keyframes = [self._reference_data(tables, t) for t in tokens]
        track_t, track = self._ego_track(tables, tokens)
        futures = track_futures(self._instance_tracks(tables, tokens))
        samples = []
        files = SensorFiles(self.require_sensors)
        for index, (token, reference) in enumerate(zip(tokens, keyframes)):
            record = tables.rows["sample"][token]
            ego_record = tables.ref("sample_data", reference, "ego_pose_token", "ego_pose")
            pose = tables.pose("ego_pose", ego_record)
            t0 = 1e-6 * float(tables.field("sample", record, "timestamp"))
            past, future, velocity, acceleration, yaw_rate = ego_motion(track_t, track, t0, pose)
            samples.append(
                Sample(
                    token=token,
                    dataset=self.dataset,
                    split=self.split,
                    scene_token=scene_id,
                    log_name=str(log.get("logfile") or scene.get("name") or scene_id),
                    map_location=location,
                    timestamp_us=round(float(record["timestamp"])),
                    frame_index=index,
                    ego=EgoState(pose, velocity, acceleration, yaw_rate),
                    prev_token=tokens[index - 1] if index > 0 else None,
                    next_token=tokens[index + 1] if index + 1 < len(tokens) else None,
                    map_id=map_id,
                    command=command_from_future(future),  # nuScenes logs no command
                    ego_past=past,
                    ego_future=future,
                    boxes=self._boxes(tables, token, pose, t0, futures),
                    sensors=self._sensors(tables, token, reference, ego_record, files),
                )
            )
        return SceneData(
            samples, absent_sensors=tuple(files.absent)
        )  # the location's map comes from load_map, once per dataset

    # -- pieces of a scene ---------------------------------------------------------------

    def _channel(self, tables: Tables, data: Mapping[str, Any]) -> tuple[str, str]:
        calibration = tables.ref("sample_data", data, "calibrated_sensor_token", "calibrated_sensor")
        sensor = tables.ref("calibrated_sensor", calibration, "sensor_token", "sensor")
        return str(tables.field("sensor", sensor, "channel")), str(tables.field("sensor", sensor, "modality"))

    def _reference_data(self, tables: Tables, sample_token: str) -> Mapping[str, Any]:
        """The sample's ``LIDAR_TOP`` keyframe ``sample_data`` (or its first keyframe LiDAR, or first keyframe)."""
        keyframes = [tables.rows["sample_data"][t] for t in tables.data_by_sample.get(sample_token, ())]
        keyframes = [d for d in keyframes if d.get("is_key_frame")]
        if not keyframes:
            raise InputError(
                tables.path("sample_data"),
                "sample_token",
                "at least one keyframe sample_data per sample",
                record=sample_token,
            )
        channels = [self._channel(tables, d) for d in keyframes]
        order = sorted(
            range(len(keyframes)),
            key=lambda i: (channels[i][0] != REFERENCE_CHANNEL, channels[i][1] != "lidar", channels[i][0]),
        )
        return keyframes[order[0]]

    def _ego_track(self, tables: Tables, tokens: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(N,) seconds and (N, 4) global (x, y, z, heading) of the scene's reference-channel ego poses."""
        if not tokens:
            return np.zeros(0), np.zeros((0, 4))
        channel = self._channel(tables, self._reference_data(tables, tokens[0]))[0]
        poses: dict[float, np.ndarray] = {}
        for token in tokens:
            for data_token in tables.data_by_sample.get(token, ()):
                data = tables.rows["sample_data"][data_token]
                if self._channel(tables, data)[0] != channel:
                    continue
                ego = tables.ref("sample_data", data, "ego_pose_token", "ego_pose")
                t = 1e-6 * float(tables.field("sample_data", data, "timestamp"))
                poses.setdefault(t, track_point(tables.pose("ego_pose", ego)))
        times = np.array(sorted(poses))
        return times, np.array([poses[t] for t in times]).reshape(-1, 4)

    def _instance_tracks(self, tables: Tables, tokens: Sequence[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """instance token -> ((K,) seconds, (K, 4) global box (x, y, z, yaw)) over the scene's keyframes."""
        tracks: dict[str, list[tuple[float, np.ndarray]]] = defaultdict(list)
        for token in tokens:
            t = 1e-6 * float(tables.rows["sample"][token]["timestamp"])
            for ann_token in tables.annotations_by_sample.get(token, ()):
                ann = tables.rows["sample_annotation"][ann_token]
                centre = tables.field("sample_annotation", ann, "translation")
                yaw = float(yaw_from_quaternion(tables.field("sample_annotation", ann, "rotation")))
                instance = tables.field("sample_annotation", ann, "instance_token")
                if (
                    tracks[instance] and tracks[instance][-1][0] == t
                ):  # two boxes of one object at one time: no track to follow
                    raise InputError(
                        tables.path("sample_annotation"),
                        "instance_token",
                        "one annotation per instance and sample",
                        record=ann_token,
                        got=repr(instance),
                    )
                tracks[instance].append((t, np.array([*centre[:3], yaw], dtype=np.float64)))
        return {k: (np.array([t for t, _ in v]), np.array([p for _, p in v])) for k, v in tracks.items()}

    def _boxes(
        self, tables: Tables, sample_token: str, pose: Pose, t0: float, futures: TrackFutures
    ) -> tuple[Box3D, ...]:
        table = "sample_annotation"
        records = [tables.rows[table][t] for t in tables.annotations_by_sample.get(sample_token, ())]
        if not records:
            return ()
        centres = points_to_frame(
            np.array([tables.field(table, r, "translation") for r in records], dtype=np.float64),
            pose.translation,
            pose.rotation,
        )
        rotations = np.array([tables.field(table, r, "rotation") for r in records], dtype=np.float64).reshape(-1, 4)
        # Headings and ground velocities turn by the ego yaw alone: nuScenes boxes rotate about
        # +z only, so the global box is recovered exactly (metrics/detection_inputs.py).
        ego_yaw = pose.yaw
        yaws = wrap_angle(yaw_from_quaternion(rotations) - ego_yaw)
        track_futures_here = futures_in_ego(futures, [r["instance_token"] for r in records], t0, pose)
        boxes = []
        for record, centre, yaw, future in zip(records, centres, yaws, track_futures_here):
            assert future is not None  # every annotation names its instance
            instance = tables.ref(table, record, "instance_token", "instance")
            category = tables.ref("instance", instance, "category_token", "category")
            label = str(tables.field("category", category, "name"))
            unified = unify_label(self.flavour, label)
            if unified is None:
                raise InputError(
                    tables.path("category"),
                    "name",
                    f"a {self.flavour.value} category of the taxonomy",
                    record=category["token"],
                    got=repr(label),
                )
            width, length, height = (float(v) for v in tables.field(table, record, "size"))
            if not np.isfinite([width, length, height, *centre, yaw]).all():
                raise InputError(
                    tables.path(table),
                    "translation, size, rotation",
                    "finite numbers",
                    record=record["token"],
                    got=f"centre {list(centre)}, size {[width, length, height]}, yaw {yaw}",
                )
            velocity = rotate_2d(box_velocity(tables, record)[:2], -ego_yaw)
            attributes = [tables.rows["attribute"].get(a) for a in record.get("attribute_tokens", ())]
            if any(a is None for a in attributes):
                raise InputError(
                    tables.path(table), "attribute_tokens", "tokens of attribute.json", record=record["token"]
                )
            visibility = str(record.get("visibility_token") or "")
            if visibility and visibility not in tables.rows["visibility"]:
                raise InputError(
                    tables.path(table),
                    "visibility_token",
                    "a token of visibility.json",
                    record=record["token"],
                    got=repr(visibility),
                )
            boxes.append(
                Box3D(
                    token=record["token"],
                    track_id=instance["token"],
                    category=unified,
                    source_label=label,
                    center=centre,
                    size=np.array((length, width, height), dtype=np.float64),
                    yaw=float(yaw),
                    velocity=velocity,
                    num_lidar_points=int(record.get("num_lidar_pts", -1)),
                    num_radar_points=int(record.get("num_radar_pts", -1)),
                    attribute=",".join(str(a["name"]) for a in attributes if a is not None),
                    visibility=visibility,
                    future=future,
                )
            )
        return tuple(boxes)

    def _sensors(
        self,
        tables: Tables,
        sample_token: str,
        reference: Mapping[str, Any],
        keyframe_ego: Mapping[str, Any],
        files: SensorFiles,
    ) -> tuple[SensorRef, ...]:
        """The keyframe ``sample_data`` of the sample, then ``sweeps`` earlier sweeps of the reference LiDAR
        (those whose files are absent left out, in ``files``)."""
        global_to_keyframe = np.linalg.inv(tables.pose("ego_pose", keyframe_ego).matrix)
        found: list[SensorRef | None] = []
        for data_token in tables.data_by_sample.get(sample_token, ()):
            data = tables.rows["sample_data"][data_token]
            if data.get("is_key_frame"):
                channel, modality = self._channel(tables, data)
                found.append(
                    self._sensor_ref(
                        tables, data, channel, modality, global_to_keyframe, keyframe_ego["token"], sample_token, files
                    )
                )
        refs = [r for r in found if r is not None]
        refs.sort(key=lambda r: r.channel)
        channel, modality = self._channel(tables, reference)
        later = reference
        for k in range(1, self.sweeps + 1):
            earlier = tables.link("sample_data", str(later.get("prev", "")))
            if earlier is None:
                break
            sweep = self._sensor_ref(
                tables,
                earlier,
                f"{channel}{SWEEP_SUFFIX}{k}",
                modality,
                global_to_keyframe,
                keyframe_ego["token"],
                sample_token,
                files,
            )
            if sweep is not None:
                refs.append(sweep)
            later = earlier
        return tuple(refs)

    def _sensor_ref(
        self,
        tables: Tables,
        data: Mapping[str, Any],
        channel: str,
        modality: str,
        global_to_keyframe: np.ndarray,
        keyframe_ego_token: str,
        sample_token: str,
        files: SensorFiles,
    ) -> SensorRef | None:
        """The reference of one ``sample_data`` record; ``None`` when its file is absent."""
        calibration = tables.ref("sample_data", data, "calibrated_sensor_token", "calibrated_sensor")
        rig = tables.pose("calibrated_sensor", calibration)
        ego = tables.ref("sample_data", data, "ego_pose_token", "ego_pose")
        if ego["token"] == keyframe_ego_token:
            sensor_to_ego = rig
        else:
            motion = global_to_keyframe @ tables.pose("ego_pose", ego).matrix
            sensor_to_ego = pose_from_matrix(motion @ rig.matrix)
        filename = str(tables.field("sample_data", data, "filename"))
        if self.check_files and not self._check_file(data, filename, channel, modality, sample_token, files):
            return None
        camera = modality == SensorModality.camera.value
        intrinsic = calibration.get("camera_intrinsic") if camera else None
        return SensorRef(
            channel=channel,
            modality=SensorModality(modality),
            path=filename,
            format=sensor_format(filename, data.get("fileformat")),
            timestamp_us=round(float(tables.field("sample_data", data, "timestamp"))),
            sensor_to_ego=sensor_to_ego,
            width=int(data.get("width") or 0) if camera else 0,
            height=int(data.get("height") or 0) if camera else 0,
            intrinsics=np.asarray(intrinsic, dtype=np.float64) if intrinsic else None,
            role=default_sensor_role(self.dataset, channel, modality),
        )

    def _check_file(
        self, data: Mapping[str, Any], filename: str, channel: str, modality: str, sample_token: str, files: SensorFiles
    ) -> bool:
        """Whether the file is there (whole, else bad input); an absent one goes to ``files``."""
        path = self.root / filename
        if not files.present(
            path,
            sample_token=sample_token,
            channel=channel,
            rel=filename,
            expected="the sensor file sample_data.json names",
            record=data["token"],
        ):
            return False
        size = path.stat().st_size
        if size == 0 or (
            modality == SensorModality.lidar.value and filename.endswith(".bin") and size % LIDAR_POINT_BYTES
        ):
            raise InputError(
                path,
                None,
                f"a whole sensor file ({LIDAR_POINT_BYTES}-byte points for a LiDAR .bin)",
                record=data["token"],
                got=f"{size} bytes",
            )
        return True
