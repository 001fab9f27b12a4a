"""Per-token parity with the official NAVSIM scorer on its own metric caches.

``../shared/reference/navsim_official_fixture/`` (read in place, never copied) holds official
metric caches of 200 generated scenes, the trajectory scored for each, and what navsim's code
gave for them: v1.1 ``pdm_score`` and v2's one-stage pipeline (human-penalty filter,
log-replay traffic, ``infer_start_adjacent_mapping`` pairing for EC, ``compute_final_scores``).
Every sub-score and the score of every token must agree. Missing fixture: skipped locally,
a failure under CI (env ``CI`` set); see ``conftest.py``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from cmmi_bench.metrics.navsim.metric_cache import evaluate_metric_cache
from cmmi_bench.metrics.navsim_scores import FORMULAS
from cmmi_bench.metrics.protocols import NavsimVersion

#: |ours - official| allowed per value (the bound the parity is held to). Sub-scores are float64 fractions
#: computed from coordinates of ~1e3 m, so rounding differences are ~1e-13 (largest measured:
#: 2.8e-14, in EP); any rule difference (a 0/1 flip, a shifted normaliser) is far above 1e-6.
TOLERANCE = 1e-6
#: The official JSONL keys -> our CSV column names.
COLUMNS = {key: column for column, key in FORMULAS[NavsimVersion.V2].summary_keys.items() if key != "epdms"} | {
    "comfort": "comfort",
    "score": "score",
}


def _same(ours: float, official: float) -> bool:
    if math.isnan(official) or math.isnan(ours):
        return math.isnan(official) and math.isnan(ours)  # EC is NaN exactly where a scene has no previous frame
    return abs(ours - official) <= TOLERANCE


@pytest.mark.parametrize("version", [NavsimVersion.V1, NavsimVersion.V2])
def test_every_token_equals_the_official_scorer(navsim_fixture: Path, version: NavsimVersion) -> None:
    root = navsim_fixture
    predictions = {
        token: np.asarray(poses, dtype=np.float64)
        for token, poses in json.loads((root / "predictions.json").read_text()).items()
    }
    official = [
        json.loads(line)
        for line in (root / f"official_scores_{version.value}.jsonl").read_text().splitlines()
        if line.strip()
    ]
    accumulator = evaluate_metric_cache(root / f"metric_cache_{version.value}", predictions, version)
    ours = {row["token"]: row for row in accumulator.per_scene().to_dicts()}

    assert sorted(ours) == sorted(row["token"] for row in official)
    differences = [
        (row["token"], key, value, ours[row["token"]][COLUMNS[key]])
        for row in official
        for key, value in row.items()
        if key != "token" and not _same(ours[row["token"]][COLUMNS[key]], value)
    ]
    assert not differences, (
        f"{len(differences)} values differ from the official scorer, e.g. (token, column, official, ours): "
        f"{differences[:5]}"
    )
    # every official column was compared, and the fixture exercises each rule at least once
    keys = set(official[0]) - {"token"}
    assert {COLUMNS[key] for key in keys} | {"token"} <= set(accumulator.per_scene().columns)
    for key in keys - {"score"}:
        values = np.array([row[key] for row in official], dtype=np.float64)
        assert (values[np.isfinite(values)] < 1.0).any(), f"no token fails {key}: the fixture would not test it"

    summary = accumulator.summary()
    mean = 100.0 * float(np.mean([row["score"] for row in official]))
    assert summary[FORMULAS[version].score_key] == pytest.approx(mean, abs=100 * TOLERANCE)
