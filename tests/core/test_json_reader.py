"""load_json gives exactly what json.load gives: the same values (floats bit for bit, NaN included), types, key order
and errors."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import Any

import pytest

from cmmi_bench.core.json_reader import load_json

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from nuscenes_detection_cases import make_case, write_case  # noqa: E402

#: Real JSON files of ../shared/real (AV2 map and Sim(2) files, Bench2Drive result files).
REAL_FILES = (
    "argoverse2/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/map/log_map_archive_7fab2350-7eaf-3b7e-a39d-6937a4c1bede____PIT_city_47896.json",
    "argoverse2/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/map/7fab2350-7eaf-3b7e-a39d-6937a4c1bede___img_Sim2_city.json",
    "bench2drive/merged/VAD.json",
    "bench2drive/lead_tfv6/per_route/14909/checkpoint_endpoint.json",
)


def assert_identical(ours: Any, theirs: Any, where: str = "$") -> None:
    """Same types, dict key order, and floats with the same bits (so NaN equals NaN, -0.0 differs from 0.0)."""
    assert type(ours) is type(theirs), f"{where}: {type(ours).__name__} != {type(theirs).__name__}"
    if isinstance(theirs, float):
        assert struct.pack("<d", ours) == struct.pack("<d", theirs), f"{where}: {ours!r} != {theirs!r}"
    elif isinstance(theirs, dict):
        assert list(ours) == list(theirs), f"{where}: keys differ"
        for key in theirs:
            assert_identical(ours[key], theirs[key], f"{where}.{key}")
    elif isinstance(theirs, list):
        assert len(ours) == len(theirs), f"{where}: lengths differ"
        for i, (a, b) in enumerate(zip(ours, theirs)):
            assert_identical(a, b, f"{where}[{i}]")
    else:
        assert ours == theirs, f"{where}: {ours!r} != {theirs!r}"


def json_load(path: Path) -> Any:
    with path.open() as fh:
        return json.load(fh)


def test_generated_detection_files_read_identically(tmp_path: Path) -> None:
    case = write_case(tmp_path, *make_case(3, 60, 12.0, 16.0))  # NaN velocities, ties, empty classes
    assert b"NaN" in (case / "gt.json").read_bytes()  # the NaN path is taken
    for name in ("gt.json", "pred.json"):
        assert_identical(load_json(case / name), json_load(case / name))


def test_real_files_read_identically(real_data: Path) -> None:
    for name in REAL_FILES:
        assert_identical(load_json(real_data / name), json_load(real_data / name), name)


@pytest.mark.parametrize(
    "text",
    [
        '{"v": [NaN, 1.5, -0.0, 0.0, 5e-324, 1e-400, -1e-400, 2.2250738585072014e-308, 1.7976931348623157e308, 0.1, '
        "1e22]}",
        "[18446744073709551616, -0, 1E5, 1.0, 3]",  # an integer beyond 64 bits, "-0" (an int), exponents
        '{"a": 1, "a": 2, "b": {"c": [NaN, {"d": NaN}], "e": NaN}}',  # duplicate keys; NaN at every depth
        "NaN",
        "[[NaN, [NaN]], NaN]",
        '{"s": "NaN in a string", "v": NaN}',
        '{"s": "a, NaN]", "v": [NaN]}',
        '{"n": null, "v": NaN}',
        '{"v": Infinity, "w": -Infinity, "x": NaN}',
        '{"s": "\\u00e9t\\u00e9", "t": "été"}',
        '["\\ud800"]',
        "[1e400]",
        " \t\r\n[1]\n",
    ],
)
def test_edge_cases_read_identically(tmp_path: Path, text: str) -> None:
    path = tmp_path / "a.json"
    path.write_text(text, encoding="utf-8")
    assert_identical(load_json(path), json_load(path))


@pytest.mark.parametrize(
    "raw", [b"[1,]", b'{"a": 1} x', b"\xef\xbb\xbf[1]", b'["a\x01"]', b"[nan]", b"[-NaN]", b"", b"\xff[1]"]
)
def test_invalid_input_raises_what_json_load_raises(tmp_path: Path, raw: bytes) -> None:
    path = tmp_path / "a.json"
    path.write_bytes(raw)
    with pytest.raises(Exception) as theirs:
        json_load(path)
    with pytest.raises(type(theirs.value)) as ours:
        load_json(path)
    assert str(ours.value) == str(theirs.value)
