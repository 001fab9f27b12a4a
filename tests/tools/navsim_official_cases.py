"""Inputs for NAVSIM's official scorer beside ``cmmi-bench eval navsim --metric-cache``, and its outputs read back.

:func:`replicate_metric_cache` makes a larger metric cache folder from a small one (the parity
fixture's 200 scenes): each copy's scenes get new tokens and, where log names are numbered, new
logs, so that the copies are scenes of their own to both scorers (v2 pairs the frames of a log
for EC: a copy's frames stay together in their own log). :func:`official_scores` reads the CSV that
navsim's ``run_pdm_score*.py`` scripts write.

Examples
--------
>>> renumbered("sc00042", 2, 200)
'sc00442'
>>> renumbered("oracle_log", 2, 67) is None
True
"""

from __future__ import annotations

import csv
import json
import lzma
import math
import pickletools
import re
from pathlib import Path

CACHE_FILE = "metric_cache.pkl"
#: Pickle opcodes that carry a ``str`` and the size of their length field (bytes after the opcode).
_STRING_LENGTH_BYTES = {"SHORT_BINUNICODE": 1, "BINUNICODE": 4, "BINUNICODE8": 8}
#: The fixture's JSONL keys -> the official CSV columns.
OFFICIAL_COLUMNS = {
    "nc": "no_at_fault_collisions",
    "dac": "drivable_area_compliance",
    "ddc": "driving_direction_compliance",
    "tlc": "traffic_light_compliance",
    "ep": "ego_progress",
    "ttc": "time_to_collision_within_bound",
    "lk": "lane_keeping",
    "hc": "history_comfort",
    "ec": "two_frame_extended_comfort",
    "comfort": "comfort",
    "score": "score",
}


def renumbered(name: str, copy: int, stride: int) -> str | None:
    """``name`` with its trailing number raised by ``copy * stride``, same width; ``None`` without one.

    Raises ``ValueError`` when the new number no longer fits the width (the pickles are rewritten
    in place, so names keep their length).
    """
    match = re.fullmatch(r"(.*?)(\d+)", name)
    if match is None:
        return None
    prefix, digits = match.groups()
    number = str(int(digits) + copy * stride).zfill(len(digits))
    if len(number) != len(digits):
        raise ValueError(f"{name}: copy {copy} (+{copy * stride}) does not fit {len(digits)} digits")
    return prefix + number


def string_spans(pickled: bytes, values: set[str]) -> list[tuple[int, str]]:
    """(offset, value) of every pickled ``str`` whose value is in ``values``: where its UTF-8 bytes start.

    Whole string values only, found opcode by opcode, never bytes inside other data.
    """
    return [
        (pos + 1 + _STRING_LENGTH_BYTES[opcode.name], arg)
        for opcode, arg, pos in pickletools.genops(pickled)
        if opcode.name in _STRING_LENGTH_BYTES and arg in values
    ]


def rename_strings(pickled: bytes, spans: list[tuple[int, str]], names: dict[str, str]) -> bytes:
    """``pickled`` with the strings at ``spans`` (:func:`string_spans`) renamed by ``names``, each keeping its
    length (so the pickle's frame lengths stay right)."""
    data = bytearray(pickled)
    for start, old in spans:
        new = names[old].encode()
        if len(new) != len(old.encode()):
            raise ValueError(f"{old!r} -> {names[old]!r}: a renamed string must keep its length")
        data[start : start + len(new)] = new
    return bytes(data)


def replicate_metric_cache(source: Path, predictions: Path, target: Path, copies: int) -> list[str]:
    """Write ``copies`` copies of the metric cache folder ``source`` and its predictions under ``target``.

    Copy ``k`` (0 .. copies-1) renumbers each token by ``k * tokens`` and each numbered log name by
    ``k * logs`` (copy 0 keeps the names); a log name without a number is kept, its copies sharing
    the log (v1.1, which pairs no frames). Inside each pickle the token and log name strings (the
    cache's ``log_name``, the parts of its ``file_path``) are renamed; the file is lzma-compressed
    at preset 0 as navsim's ``MetricCache.dump`` writes it. Writes ``target/metric_cache/`` (with
    ``metadata/metric_cache_metadata_node_0.csv`` listing the new files by absolute path, as
    navsim's caching does) and ``target/predictions.json``. Returns the tokens written.
    """
    files = sorted(source.glob(f"*/*/*/{CACHE_FILE}"))
    trajectories = json.loads(predictions.read_text())
    tokens = {path.parent.name for path in files}
    logs = {path.parents[2].name for path in files}
    cache = target / "metric_cache"
    listed, written, replicated = [], [], {}
    for path in files:
        token, scene_type, log = path.parent.name, path.parents[1].name, path.parents[2].name
        pickled = lzma.decompress(path.read_bytes())
        spans = string_spans(pickled, {token, log})
        if not spans:
            raise ValueError(f"{path}: neither {token!r} nor {log!r} found in the pickle")
        for copy in range(copies):
            new_token, new_log = renumbered(token, copy, len(tokens)), renumbered(log, copy, len(logs)) or log
            if new_token is None:
                raise ValueError(f"{path}: token {token!r} has no number to renumber")
            out = cache / new_log / scene_type / new_token / CACHE_FILE
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(lzma.compress(rename_strings(pickled, spans, {token: new_token, log: new_log}), preset=0))
            listed.append(str(out.resolve()))
            written.append(new_token)
            replicated[new_token] = trajectories[token]
    (cache / "metadata").mkdir(exist_ok=True)
    (cache / "metadata" / "metric_cache_metadata_node_0.csv").write_text(
        "\n".join(["file_name", *sorted(listed)]) + "\n"
    )
    (target / "predictions.json").write_text(json.dumps(replicated))
    return written


def official_scores(csv_path: Path) -> dict[str, dict[str, float]]:
    """token -> {official column: value} of a ``run_pdm_score*.py`` CSV (its average row left out)."""
    with csv_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    scores = {}
    for row in rows:
        if row["token"].startswith("average"):
            continue
        if row["valid"] != "True":
            raise ValueError(f"{csv_path}: the official scorer failed on token {row['token']}")
        scores[row["token"]] = {
            column: float(row[column]) if row[column] != "" else math.nan
            for column in OFFICIAL_COLUMNS.values()
            if column in row
        }
    return scores


def newest_csv(folder: Path) -> Path:
    """The CSV an official run wrote into ``folder`` (its name is a timestamp)."""
    found = sorted(folder.glob("*.csv"))
    if not found:
        raise FileNotFoundError(f"no score CSV in {folder}")
    return found[-1]
