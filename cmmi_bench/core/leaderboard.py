"""CARLA leaderboard-2.0 result files, as Bench2Drive's closed-loop evaluation writes them.

A results path is one leaderboard checkpoint JSON, or a folder of per-route checkpoints (the
layout ``tools/merge_route_json.py`` reads; its own ``merged.json`` is skipped). Every route
record becomes one row of :data:`ROUTE_RECORDS_SCHEMA`: identity, status, the leaderboard's
scores as it wrote them, the route length and the count of each infraction list. The Bench2Drive
adapter stores these tables and :mod:`cmmi_bench.metrics.bench2drive` scores them.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Any

import polars as pl
from polars.datatypes import DataType, DataTypeClass

from cmmi_bench.core.errors import InputError

#: Route statuses that count as reaching the end of the route.
SUCCESS_STATUSES = ("Completed", "Perfect")


#: File name the official merge script writes into the result folder and skips when reading it.
MERGED_FILE_NAME = "merged.json"


_ROUTE_ID = re.compile(r"^RouteScenario_(\d+)_rep(\d+)$")


class InfractionKind(str, Enum):
    """The infraction lists of a leaderboard-2.0 route record (keys of ``record["infractions"]``)."""

    COLLISIONS_LAYOUT = "collisions_layout"
    COLLISIONS_PEDESTRIAN = "collisions_pedestrian"
    COLLISIONS_VEHICLE = "collisions_vehicle"
    RED_LIGHT = "red_light"
    STOP_INFRACTION = "stop_infraction"
    OUTSIDE_ROUTE_LANES = "outside_route_lanes"
    MIN_SPEED = "min_speed_infractions"
    YIELD_EMERGENCY_VEHICLE = "yield_emergency_vehicle_infractions"
    SCENARIO_TIMEOUT = "scenario_timeouts"
    ROUTE_DEVIATION = "route_dev"
    VEHICLE_BLOCKED = "vehicle_blocked"
    ROUTE_TIMEOUT = "route_timeout"


def infraction_count_column(kind: InfractionKind) -> str:
    return f"n_{kind.value}"


_ROUTE_RECORD_COLUMNS: dict[str, DataType | DataTypeClass] = {
    "source_file": pl.String,
    "route_id": pl.String,  # "RouteScenario_<route>_rep<repetition>"
    "route": pl.Int64,
    "repetition": pl.Int64,
    "scenario_name": pl.String,
    "town": pl.String,
    "weather_id": pl.String,
    "save_name": pl.String,
    "status": pl.String,
    "num_infractions": pl.Int64,
    **{kind.value: pl.List(pl.String) for kind in InfractionKind},
    **{infraction_count_column(kind): pl.Int64 for kind in InfractionKind},
    "outside_route_lanes_m": pl.Float64,  # metres in the first outside-lanes message, else 0
    "score_route": pl.Float64,  # route completion, percent
    "score_penalty": pl.Float64,  # product of the penalty factors, fraction
    "score_composed": pl.Float64,  # route driving score, 0-100
    "route_length_m": pl.Float64,
    "duration_game_s": pl.Float64,
    "duration_system_s": pl.Float64,
    "success": pl.Boolean,
}
#: Columns of the route-records table, one row per route record.
ROUTE_RECORDS_SCHEMA = pl.Schema(_ROUTE_RECORD_COLUMNS)


class ResultLayout(str, Enum):
    """What a result path held."""

    FILE = "file"  # one JSON with ``_checkpoint.records`` (merged.json or one checkpoint)
    FOLDER = "folder"  # a folder searched recursively for per-route ``*.json`` checkpoints


@dataclass(frozen=True, slots=True)
class LeaderboardResults:
    """Route records read from leaderboard result files.

    Attributes
    ----------
    records
        One row per route record, columns :data:`ROUTE_RECORDS_SCHEMA`, in file order
        (files sorted by path).
    path
        The file or folder that was read.
    layout
        Whether ``path`` was one file or a folder of files.
    files_read
        Number of JSON files read.
    files_without_records
        Files whose ``_checkpoint.records`` was empty (a route that never produced a record,
        for example an entry left in status ``Started``); their routes count as missing.
    stated
        Numbers a merged file states about itself (``driving score``, ``success rate``,
        ``eval num`` of ``merge_route_json.py``), keyed as in the file, to compare against.
    """

    records: pl.DataFrame
    path: str
    layout: ResultLayout
    files_read: int
    files_without_records: tuple[str, ...] = ()
    stated: Mapping[str, float] = field(default_factory=dict)


def _require(
    mapping: Mapping[str, Any], key: str, path: str, where: str, record: str | int | None, expected: str
) -> Any:
    if not isinstance(mapping, Mapping):
        raise InputError(path, where.rstrip(".") or key, "an object", record=record, got=type(mapping).__name__)
    if key not in mapping:
        raise InputError(path, f"{where}{key}", expected, record=record, got="missing")
    return mapping[key]


def _number(value: Any, path: str, name: str, record: str | int | None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(path, name, "a finite number", record=record, got=repr(value))
    return float(value)


def _optional_text(raw: Mapping[str, Any], key: str) -> str | None:
    value = raw.get(key)
    return None if value is None else str(value)


def _outside_lanes_metres(messages: list[str], path: str, record: str) -> float:
    # compute_global_statistics reads only the first message, word 8:
    # "Agent went outside its route lanes for about <metres> meters (<pct>% of the completed route)".
    if not messages:
        return 0.0
    words = messages[0].split(" ")
    try:
        return float(words[8])
    except (IndexError, ValueError):
        raise InputError(
            path,
            f"infractions.{InfractionKind.OUTSIDE_ROUTE_LANES.value}",
            "a message 'Agent went outside its route lanes for about <metres> meters ...'",
            record=record,
            got=repr(messages[0]),
        ) from None


def _parse_record(raw: Any, path: str, position: int) -> dict[str, Any]:
    if not isinstance(raw, Mapping):
        raise InputError(
            path, "_checkpoint.records", "a list of route-record objects", record=position, got=type(raw).__name__
        )
    route_id = _require(raw, "route_id", path, "", position, "a route id 'RouteScenario_<id>_rep<k>'")
    match = _ROUTE_ID.match(route_id) if isinstance(route_id, str) else None
    if match is None:
        raise InputError(
            path, "route_id", "a route id 'RouteScenario_<id>_rep<k>'", record=position, got=repr(route_id)
        )
    status = _require(raw, "status", path, "", route_id, "a status string")
    if not isinstance(status, str):
        raise InputError(path, "status", "a status string", record=route_id, got=repr(status))
    infractions = _require(raw, "infractions", path, "", route_id, "an object of infraction lists")
    if not isinstance(infractions, Mapping):
        raise InputError(
            path, "infractions", "an object of infraction lists", record=route_id, got=type(infractions).__name__
        )
    unknown = sorted(set(infractions) - {kind.value for kind in InfractionKind})
    if unknown:
        # The success rule looks at every list, so an unknown one cannot be ignored silently.
        raise InputError(
            path,
            f"infractions.{unknown[0]}",
            "only the leaderboard-2.0 infraction keys",
            record=route_id,
            got="an unknown key",
        )
    row: dict[str, Any] = {
        "route_id": route_id,
        "route": int(match.group(1)),
        "repetition": int(match.group(2)),
        "scenario_name": _optional_text(raw, "scenario_name"),
        "town": _optional_text(raw, "town_name"),
        "weather_id": _optional_text(raw, "weather_id"),
        "save_name": _optional_text(raw, "save_name"),
        "status": status,
    }
    for kind in InfractionKind:
        messages = _require(infractions, kind.value, path, "infractions.", route_id, "a list of message strings")
        if not isinstance(messages, list) or not all(isinstance(m, str) for m in messages):
            raise InputError(
                path, f"infractions.{kind.value}", "a list of message strings", record=route_id, got=repr(messages)[:80]
            )
        row[kind.value] = messages
        row[infraction_count_column(kind)] = len(messages)
    row["num_infractions"] = sum(row[infraction_count_column(kind)] for kind in InfractionKind)
    row["outside_route_lanes_m"] = _outside_lanes_metres(row[InfractionKind.OUTSIDE_ROUTE_LANES.value], path, route_id)
    scores = _require(raw, "scores", path, "", route_id, "an object with score_route, score_penalty, score_composed")
    for key in ("score_route", "score_penalty", "score_composed"):
        value = _require(scores, key, path, "scores.", route_id, "a finite number")
        row[key] = _number(value, path, f"scores.{key}", route_id)
    meta = _require(raw, "meta", path, "", route_id, "an object with route_length, duration_game, duration_system")
    meta_columns = (
        ("route_length", "route_length_m"),
        ("duration_game", "duration_game_s"),
        ("duration_system", "duration_system_s"),
    )
    for key, column in meta_columns:
        value = _require(meta, key, path, "meta.", route_id, "a finite number")
        row[column] = _number(value, path, f"meta.{key}", route_id)
    return row


def _success_expr() -> pl.Expr:
    others = [pl.col(infraction_count_column(kind)) for kind in InfractionKind if kind is not InfractionKind.MIN_SPEED]
    return pl.col("status").is_in(SUCCESS_STATUSES) & (pl.sum_horizontal(others) == 0)


def route_records_from_dicts(records: Sequence[Any], *, path: str = "<memory>") -> pl.DataFrame:
    """Validate leaderboard route-record dicts and flatten them into the route-records table.

    Parameters
    ----------
    records
        The ``_checkpoint.records`` entries (dicts as the leaderboard writes them).
    path
        The file the records came from: named in errors and in the ``source_file`` column.

    Returns
    -------
    polars.DataFrame
        Columns :data:`ROUTE_RECORDS_SCHEMA`; ``success`` applies the Bench2Drive rule.

    Raises
    ------
    InputError
        A record lacks a field, has a wrongly typed one, or a malformed route id.

    Examples
    --------
    >>> rec = {"route_id": "RouteScenario_3_rep0", "status": "Completed",
    ...        "infractions": {k.value: [] for k in InfractionKind},
    ...        "scores": {"score_route": 100, "score_penalty": 1.0, "score_composed": 100.0},
    ...        "meta": {"route_length": 80.0, "duration_game": 9.0, "duration_system": 20.0}}
    >>> rec["infractions"]["min_speed_infractions"] = ["Average speed is 80.0% of the surrounding traffic's one"]
    >>> t = route_records_from_dicts([rec])
    >>> t.select("route", "n_min_speed_infractions", "success").row(0)
    (3, 1, True)
    """
    rows = [_parse_record(raw, path, i) for i, raw in enumerate(records)]
    columns = {
        name: [row[name] for row in rows] for name in ROUTE_RECORDS_SCHEMA if name not in ("source_file", "success")
    }
    columns["source_file"] = [path] * len(rows)
    frame = pl.DataFrame(
        [
            pl.Series(name, columns[name], dtype=dtype)
            for name, dtype in ROUTE_RECORDS_SCHEMA.items()
            if name != "success"
        ]
    )
    return frame.with_columns(_success_expr().alias("success"))


def _load_json(file: Path) -> Any:
    try:
        return json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(file, None, "valid JSON (UTF-8 text)", got=str(exc)[:200]) from None
    except OSError as exc:
        raise InputError(file, None, "a readable JSON file", got=str(exc)) from None


def _checkpoint_records(data: Any, file: Path) -> list[Any]:
    checkpoint = data.get("_checkpoint") if isinstance(data, Mapping) else None
    records = checkpoint.get("records") if isinstance(checkpoint, Mapping) else None
    if not isinstance(records, list):
        raise InputError(file, "_checkpoint.records", "a leaderboard result JSON with a _checkpoint.records list")
    return records


def read_leaderboard_results(path: str | Path) -> LeaderboardResults:
    """Read a merged result JSON, one checkpoint JSON, or a folder of per-route checkpoints.

    A folder is searched recursively for ``*.json`` (every one must be a leaderboard result;
    ``merged.json`` is skipped as the official merge script does), in sorted path order.

    Parameters
    ----------
    path
        A ``.json`` file with ``_checkpoint.records`` or a folder of such files.

    Returns
    -------
    LeaderboardResults
        The route-records table plus what was read.

    Raises
    ------
    InputError
        Missing path, unreadable or truncated JSON, a file without ``_checkpoint.records``, a bad
        record, or the same route id in two records.

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> rec = {"route_id": "RouteScenario_3_rep0", "status": "Failed - Agent got blocked",
    ...        "infractions": {k.value: [] for k in InfractionKind},
    ...        "scores": {"score_route": 40.0, "score_penalty": 1.0, "score_composed": 40.0},
    ...        "meta": {"route_length": 80.0, "duration_game": 9.0, "duration_system": 20.0}}
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "merged_run.json"
    >>> _ = f.write_text(json.dumps({"_checkpoint": {"records": [rec]}}))
    >>> read_leaderboard_results(f).records.height
    1
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.rglob("*.json") if p.name != MERGED_FILE_NAME)
        if not files:
            raise InputError(path, None, "a folder holding leaderboard result *.json files", got="no JSON files")
        layout = ResultLayout.FOLDER
    elif path.is_file():
        files = [path]
        layout = ResultLayout.FILE
    else:
        raise InputError(path, None, "an existing result JSON file or folder", got="no such path")

    frames: list[pl.DataFrame] = []
    empty: list[str] = []
    stated: dict[str, float] = {}
    first_file_of: dict[str, str] = {}
    for file in files:
        data = _load_json(file)
        raw_records = _checkpoint_records(data, file)
        if not raw_records:
            empty.append(str(file))
            continue
        table = route_records_from_dicts(raw_records, path=str(file))
        for route_id in table["route_id"]:
            if route_id in first_file_of:
                raise InputError(
                    file,
                    "route_id",
                    "each route id in one record only",
                    record=route_id,
                    got=f"also in {first_file_of[route_id]}",
                )
            first_file_of[route_id] = str(file)
        frames.append(table)
        if layout is ResultLayout.FILE:
            stated = {
                key: float(value)
                for key, value in data.items()
                if key in ("driving score", "success rate", "eval num") and isinstance(value, (int, float))
            }
    records = pl.concat(frames) if frames else route_records_from_dicts([])
    return LeaderboardResults(records, str(path), layout, len(files), tuple(empty), stated)
