"""The larger metric cache folders the benchmark makes from the official fixture
(``tests/tools/navsim_official_cases.py``): every copy is a set of new scenes that scores as the
originals do; navsim's score CSVs are read back."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from cmmi_bench.metrics.navsim.metric_cache import evaluate_metric_cache, metric_cache_index, read_metric_cache
from cmmi_bench.metrics.protocols import NavsimVersion

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools"))
from navsim_official_cases import official_scores, renumbered, replicate_metric_cache  # noqa: E402


def test_v2_copies_are_new_logs_of_new_scenes_that_score_as_the_originals(navsim_fixture: Path, tmp_path: Path):
    source = navsim_fixture / "metric_cache_v2"
    tokens = replicate_metric_cache(source, navsim_fixture / "predictions.json", tmp_path, copies=2)
    originals = metric_cache_index(source)
    assert len(tokens) == len(set(tokens)) == 2 * len(originals)
    index = metric_cache_index(tmp_path / "metric_cache")  # every file the metadata CSV lists exists
    assert sorted(index) == sorted(tokens)
    logs = {path.parents[2].name for path in originals.values()}

    token = sorted(originals)[4]
    copy = renumbered(token, 1, len(originals))
    assert copy is not None and copy not in originals
    original, copied = (read_metric_cache(p, NavsimVersion.V2) for p in (originals[token], index[copy]))
    assert copied.log_name == renumbered(original.log_name, 1, len(logs)) != original.log_name  # the pickled name
    assert copied.log_name == index[copy].parents[2].name
    assert np.array_equal(copied.initial_state, original.initial_state) and copied.timestamp_us == original.timestamp_us

    predictions = {
        t: np.asarray(p, dtype=np.float64) for t, p in json.loads((tmp_path / "predictions.json").read_text()).items()
    }
    rows = {
        r["token"]: r
        for r in evaluate_metric_cache(tmp_path / "metric_cache", predictions, NavsimVersion.V2).per_scene().to_dicts()
    }
    for t in originals:
        first, second = rows[t], rows[str(renumbered(t, 1, len(originals)))]
        assert all(
            (math.isnan(first[k]) and math.isnan(second[k])) or first[k] == second[k] for k in first if k != "token"
        ), t  # EC included: each copy's frames pair within its own logs, as the originals do


def test_names_keep_their_length():
    assert renumbered("oracle_log_0066", 4, 67) == "oracle_log_0334"
    assert renumbered("oracle_log", 1, 1) is None
    with pytest.raises(ValueError, match="does not fit"):
        renumbered("sc99", 1, 200)


def test_official_csv_rows_are_read_by_token(tmp_path: Path):
    csv = tmp_path / "2026.01.01.00.00.00.csv"
    csv.write_text(
        ",token,valid,no_at_fault_collisions,two_frame_extended_comfort,score\n"
        "0,a,True,1.0,,0.5\n"
        "1,b,True,0.0,1.0,0.0\n"
        "2,average_all_frames,True,0.5,1.0,0.25\n"
    )
    scores = official_scores(csv)
    assert sorted(scores) == ["a", "b"] and scores["b"] == {
        "no_at_fault_collisions": 0.0,
        "two_frame_extended_comfort": 1.0,
        "score": 0.0,
    }
    assert math.isnan(scores["a"]["two_frame_extended_comfort"])
    csv.write_text(",token,valid,score\n0,a,False,\n")
    with pytest.raises(ValueError, match="failed on token a"):
        official_scores(csv)
