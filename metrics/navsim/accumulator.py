"""Accumulate per-scene NAVSIM scores and summarise them (the final number is a plain mean).

As ``run_pdm_score.py``: the reported PDMS / EPDMS is the mean over scenes of the per-scene
score, and each sub-score column is its own mean (NaN skipped, as pandas does for EC), so
recombining the column means does not reproduce the score (navsim issue #116).

Examples
--------
>>> import numpy as np
>>> from cmmi_bench.metrics.protocols import NavsimVersion
>>> from cmmi_bench.metrics.navsim.pipeline import TrajectoryScores
>>> acc = NavsimAccumulator(NavsimVersion.V1)
>>> cols = ("no_at_fault_collisions", "drivable_area_compliance", "driving_direction_compliance",
...         "ego_progress", "time_to_collision_within_bound", "comfort")
>>> scores = TrajectoryScores(NavsimVersion.V1, {c: np.array([1.0, 0.0]) for c in cols}, np.array([1.0, 0.0]))
>>> acc.update(["a", "b"], scores)
>>> acc.summary()["pdms"], len(acc.per_scene())
(50.0, 2)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import polars as pl

from cmmi_bench.metrics.navsim.pipeline import TrajectoryScores
from cmmi_bench.metrics.navsim.scorer import SUB_SCORES
from cmmi_bench.metrics.navsim_scores import FORMULAS
from cmmi_bench.metrics.protocols import NavsimVersion


class NavsimAccumulator:
    """Collects per-scene results; :meth:`summary` in percent, :meth:`per_scene` as a table."""

    def __init__(self, version: NavsimVersion) -> None:
        self.version = NavsimVersion(version)
        self._tokens: list[str] = []
        self._columns: dict[str, list[np.ndarray]] = {name: [] for name in (*SUB_SCORES[self.version], "score")}

    def update(self, tokens: Sequence[str], scores: TrajectoryScores) -> None:
        """Add one batch of scenes (``tokens`` in the order of ``scores``' rows)."""
        if scores.version is not self.version:
            raise ValueError(f"scores are {scores.version.value}, the accumulator is {self.version.value}")
        self._tokens.extend(tokens)
        for name in SUB_SCORES[self.version]:
            self._columns[name].append(np.asarray(scores.sub_scores[name], dtype=np.float64))
        self._columns["score"].append(np.asarray(scores.score, dtype=np.float64))

    def _column(self, name: str) -> np.ndarray:
        return np.concatenate(self._columns[name]) if self._columns[name] else np.zeros(0)

    def per_scene(self) -> pl.DataFrame:
        """``token`` plus one column per sub-score and ``score`` (fractions), one row per scene."""
        return pl.DataFrame({"token": self._tokens} | {name: self._column(name) for name in self._columns})

    def summary(self) -> dict[str, float | int | None]:
        """Score and sub-score means in percent (``pdms`` / ``epdms``, ``nc``, ``dac``, ...) and ``scenes``."""
        formula = FORMULAS[self.version]
        out: dict[str, float | int | None] = {}
        for column, key in formula.summary_keys.items():
            values = self._column(column)
            finite = values[~np.isnan(values)]
            out[key] = 100.0 * float(np.mean(finite)) if len(finite) else None
        out["scenes"] = len(self._tokens)
        return out
