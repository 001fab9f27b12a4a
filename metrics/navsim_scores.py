"""Re-check an official NAVSIM per-token score CSV and aggregate it.

NAVSIM's ``run_pdm_score*.py`` scripts write one row per token with the sub-scores and the
final ``score``, then one or more summary rows. This module recomputes every per-token score
from its sub-scores with the version's formula, in the official operation order (the weighted
sum over the weights' sum, times the product of the multipliers):

* ``v1`` (NAVSIM v1.1 PDMS): ``NC * DAC * (5 EP + 5 TTC + 2 C) / 12``. v1.1 also carries DDC with
  weight 0, which adds exactly nothing, so it is left out.
* ``v2`` (NAVSIM v2 EPDMS): ``NC * DAC * DDC * TLC * (5 EP + 5 TTC + 2 LK + 2 HC + 2 EC) / 16``,
  where the EC weight is dropped (divisor 14) on rows whose ``two_frame_extended_comfort`` is
  NaN or whose file has no such column, as ``compute_final_scores`` does.

The aggregate is the mean of the per-token scores over the valid rows (NaN skipped, as pandas'
``mean(skipna=True)``), computed with an exact sum so it is independent of row order. A
summary row that is a plain mean over all rows (``aggregate_summary_row``, ``average``,
``average_all_frames``) is checked against it; other summary rows (``pseudo_closed_loop``,
``average_expert_frames``) are reported as the file states them.

A v2 file written before navsim commit 359c7f7 (2025-09-29) can legitimately disagree: the
human-agent filter changed the sub-score columns but not the final score. Those rows are
flagged, not hidden.

Examples
--------
>>> import tempfile, pathlib
>>> f = pathlib.Path(tempfile.mkdtemp()) / "scores.csv"
>>> _ = f.write_text(
...     "token,valid,no_at_fault_collisions,drivable_area_compliance,ego_progress,"
...     "time_to_collision_within_bound,comfort,score\\n"
...     "a,True,1.0,1.0,0.5,1.0,1.0,0.7916666666666666\\n"
...     "b,True,0.0,1.0,1.0,1.0,1.0,0.0\\n")
>>> check = check_score_csv(f)
>>> check.version, check.rows, check.mismatched_rows
(<NavsimVersion.V1: 'v1'>, 2, 0)
>>> round(check.summary()["pdms"], 4)
39.5833
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.protocols import NavsimVersion

#: Largest |recomputed - file| a per-token score may differ by. The official CSVs carry
#: round-trip (17-digit) floats and the recomputation follows the official operation order, so
#: real files agree bit for bit; 1e-9 leaves room for writers that print ~10 significant digits
#: while any formula difference (a weight, a dropped filter) moves a score by far more.
SCORE_TOLERANCE = 1e-9

#: Summary-row tokens written by the NAVSIM scoring scripts of the versions seen so far.
SUMMARY_ROW_TOKENS = frozenset(
    {"aggregate_summary_row", "average", "average_all_frames", "average_expert_frames", "pseudo_closed_loop"}
)
#: Summary rows that are the plain mean over all per-token rows, checked against the aggregate.
PLAIN_MEAN_ROW_TOKENS = frozenset({"aggregate_summary_row", "average", "average_all_frames"})

EXTENDED_COMFORT_COLUMN = "two_frame_extended_comfort"


@dataclass(frozen=True, slots=True)
class ScoreFormula:
    """A NAVSIM score: product of multipliers times a weighted mean of the other sub-scores.

    Attributes
    ----------
    version
        The NAVSIM version.
    multipliers
        CSV columns multiplied together, in the official ``MultiMetricIndex`` order.
    weighted
        ``(CSV column, weight)`` in the official ``WeightedMetricIndex`` order.
    optional_weighted
        ``(column, weight)`` of a sub-score whose weight is dropped where it is NaN or absent.
    summary_keys
        Output key of the score and of each sub-score column.
    """

    version: NavsimVersion
    multipliers: tuple[str, ...]
    weighted: tuple[tuple[str, float], ...]
    optional_weighted: tuple[str, float] | None
    summary_keys: Mapping[str, str]

    @property
    def score_key(self) -> str:
        """Output key of the final score (``pdms`` or ``epdms``)."""
        return self.summary_keys["score"]

    @property
    def required_columns(self) -> tuple[str, ...]:
        """Columns a CSV of this version must have."""
        return ("token", "valid", *self.multipliers, *(name for name, _ in self.weighted), "score")


FORMULAS: Mapping[NavsimVersion, ScoreFormula] = {
    NavsimVersion.V1: ScoreFormula(
        version=NavsimVersion.V1,
        multipliers=("no_at_fault_collisions", "drivable_area_compliance"),
        weighted=(("ego_progress", 5.0), ("time_to_collision_within_bound", 5.0), ("comfort", 2.0)),
        optional_weighted=None,
        summary_keys={
            "score": "pdms",
            "no_at_fault_collisions": "nc",
            "drivable_area_compliance": "dac",
            "time_to_collision_within_bound": "ttc",
            "comfort": "comfort",
            "ego_progress": "ep",
        },
    ),
    NavsimVersion.V2: ScoreFormula(
        version=NavsimVersion.V2,
        multipliers=(
            "no_at_fault_collisions",
            "drivable_area_compliance",
            "driving_direction_compliance",
            "traffic_light_compliance",
        ),
        weighted=(
            ("ego_progress", 5.0),
            ("time_to_collision_within_bound", 5.0),
            ("lane_keeping", 2.0),
            ("history_comfort", 2.0),
        ),
        optional_weighted=(EXTENDED_COMFORT_COLUMN, 2.0),
        summary_keys={
            "score": "epdms",
            "no_at_fault_collisions": "nc",
            "drivable_area_compliance": "dac",
            "driving_direction_compliance": "ddc",
            "traffic_light_compliance": "tlc",
            "ego_progress": "ep",
            "time_to_collision_within_bound": "ttc",
            "lane_keeping": "lk",
            "history_comfort": "hc",
            EXTENDED_COMFORT_COLUMN: "ec",
        },
    ),
}


def detect_version(columns: list[str] | tuple[str, ...]) -> NavsimVersion | None:
    """The NAVSIM version a score CSV's columns belong to, or ``None`` if neither.

    Examples
    --------
    >>> detect_version(["token", "valid", "lane_keeping", "history_comfort", "traffic_light_compliance"])
    <NavsimVersion.V2: 'v2'>
    >>> detect_version(["token", "comfort"])
    <NavsimVersion.V1: 'v1'>
    """
    names = set(columns)
    if {"lane_keeping", "history_comfort", "traffic_light_compliance"} <= names:
        return NavsimVersion.V2
    if "comfort" in names and "history_comfort" not in names:
        return NavsimVersion.V1
    return None


def recompute_scores(sub_scores: Mapping[str, np.ndarray], formula: ScoreFormula) -> np.ndarray:
    """Per-token scores from sub-score arrays (fractions), with the official operation order.

    Parameters
    ----------
    sub_scores
        Column name → float64 array of shape (N,). The optional weighted sub-score (v2 EC)
        may be missing; NaN entries of it drop its weight on that row.
    formula
        The version's :class:`ScoreFormula`.

    Returns
    -------
    numpy.ndarray
        Shape (N,), fractions in [0, 1]; NaN where a required sub-score is NaN.

    Examples
    --------
    >>> ones = np.ones(2)
    >>> subs = {name: ones for name in FORMULAS[NavsimVersion.V2].multipliers}
    >>> subs |= {"ego_progress": ones, "time_to_collision_within_bound": ones,
    ...          "lane_keeping": ones, "history_comfort": np.array([0.0, 0.0]),
    ...          "two_frame_extended_comfort": np.array([np.nan, 1.0])}
    >>> recompute_scores(subs, FORMULAS[NavsimVersion.V2]).tolist()   # 12/14 and 14/16
    [0.8571428571428571, 0.875]
    """
    multipliers = np.stack([np.asarray(sub_scores[name], dtype=np.float64) for name in formula.multipliers], axis=1)
    values = [np.asarray(sub_scores[name], dtype=np.float64) for name, _ in formula.weighted]
    weights = [np.full(multipliers.shape[0], weight) for _, weight in formula.weighted]
    if formula.optional_weighted is not None:
        name, weight = formula.optional_weighted
        optional = np.asarray(sub_scores.get(name, np.full(multipliers.shape[0], np.nan)), dtype=np.float64)
        absent = np.isnan(optional)
        # As compute_final_scores: the metric and its weight become 0 where it is NaN.
        values.append(np.where(absent, 0.0, optional))
        weights.append(np.where(absent, 0.0, weight))
    value_matrix = np.stack(values, axis=1)
    weight_matrix = np.stack(weights, axis=1)
    weighted_mean = (value_matrix * weight_matrix).sum(axis=1) / weight_matrix.sum(axis=1)
    scores: np.ndarray = multipliers.prod(axis=1) * weighted_mean
    return scores


def _deviation(stated: float, computed: float) -> float:
    if math.isnan(stated) or math.isnan(computed):
        return 0.0 if math.isnan(stated) and math.isnan(computed) else math.inf
    return abs(stated - computed)


def _exact_nanmean(values: np.ndarray) -> float:
    finite = values[~np.isnan(values)]
    return math.fsum(finite.tolist()) / finite.size if finite.size else math.nan


@dataclass(frozen=True, slots=True)
class ScoreCsvCheck:
    """The result of re-checking a NAVSIM score CSV.

    Attributes
    ----------
    path
        The CSV.
    version
        The scoring rules applied.
    rows
        Per-token rows (summary rows excluded).
    valid_rows
        Rows with ``valid`` true; only these are checked and aggregated.
    mismatched_rows
        Valid rows whose recomputed score differs from the file's by more than ``tolerance``.
    score_mean
        Mean of the recomputed per-token scores over the valid rows, fraction.
    file_score_mean
        The same mean of the file's own ``score`` column, fraction.
    sub_score_means
        CSV column → mean over the valid rows (NaN skipped), fractions.
    summary_rows
        Summary-row token → column → value, as the file states them.
    summary_row_deviation
        Largest |mean we compute - value stated| over the plain-mean summary rows and every
        column we aggregate; ``None`` when the file has no such row.
    tolerance
        The per-token tolerance used.
    per_token
        One row per token: ``token``, ``valid``, the sub-score columns, ``score_file``,
        ``score_recomputed``, ``abs_diff``, ``mismatch``.
    """

    path: str
    version: NavsimVersion
    rows: int
    valid_rows: int
    mismatched_rows: int
    score_mean: float
    file_score_mean: float
    sub_score_means: Mapping[str, float]
    summary_rows: Mapping[str, Mapping[str, float]]
    summary_row_deviation: float | None
    tolerance: float
    per_token: pl.DataFrame

    def summary(self) -> dict[str, float | int | None]:
        """The ``metrics.json`` summary: the score and sub-scores in percent, ``rows``, ``mismatched_rows``."""
        formula = FORMULAS[self.version]
        out: dict[str, float | int | None] = {formula.score_key: 100.0 * self.score_mean}
        for column, key in formula.summary_keys.items():
            if column != "score":
                mean = self.sub_score_means.get(column, math.nan)
                out[key] = None if math.isnan(mean) else 100.0 * mean
        out["rows"] = self.rows
        out["mismatched_rows"] = self.mismatched_rows
        return out


def _float_column(frame: pl.DataFrame, column: str, path: Path) -> np.ndarray:
    raw = frame[column]
    parsed = raw.str.strip_chars().cast(pl.Float64, strict=False)
    bad = frame.filter((raw.is_not_null() & parsed.is_null()) | parsed.is_infinite())
    if bad.height:
        raise InputError(path, column, "a finite number", record=bad["token"][0], got=repr(bad[column][0]))
    return parsed.fill_null(math.nan).to_numpy()


def _bool_column(frame: pl.DataFrame, path: Path) -> np.ndarray:
    lowered = frame["valid"].str.strip_chars().str.to_lowercase()
    bad = frame.filter(~lowered.is_in(["true", "false"]) | lowered.is_null())
    if bad.height:
        raise InputError(path, "valid", "True or False", record=bad["token"][0], got=repr(bad["valid"][0]))
    return (lowered == "true").to_numpy()


def check_score_csv(
    path: str | Path, *, version: NavsimVersion | str | None = None, tolerance: float = SCORE_TOLERANCE
) -> ScoreCsvCheck:
    """Recompute every per-token score of a NAVSIM score CSV and aggregate the file.

    Parameters
    ----------
    path
        The CSV NAVSIM's ``run_pdm_score*.py`` wrote (a leading unnamed index column is fine).
    version
        ``"v1"`` or ``"v2"``; detected from the columns when omitted.
    tolerance
        Largest accepted |recomputed - file| per token (fraction).

    Returns
    -------
    ScoreCsvCheck

    Raises
    ------
    InputError
        Unreadable CSV, no ``token`` column, a version the columns do not fit, a missing
        sub-score column, a non-numeric value, an empty value on a valid row, a ``valid`` that
        is not True/False, or a repeated token.

    Examples
    --------
    See the module docstring.
    """
    path = Path(path)
    try:
        frame = pl.read_csv(path, infer_schema=False)
    except FileNotFoundError:
        raise InputError(path, None, "an existing NAVSIM score CSV") from None
    except (pl.exceptions.PolarsError, OSError) as exc:
        raise InputError(path, None, "a readable CSV", got=str(exc).splitlines()[0]) from None
    if "token" not in frame.columns:
        raise InputError(path, "token", "a NAVSIM score CSV with a token column", got=f"columns {frame.columns}")
    untokened = frame["token"].str.strip_chars().fill_null("") == ""
    if untokened.any():
        first = untokened.arg_max()
        assert first is not None  # None only for an empty (or all-null) mask, and this one has a True
        raise InputError(path, "token", "a token on every row", record=first + 2, got="empty")  # file line number

    detected = detect_version(frame.columns)
    if version is None:
        if detected is None:
            raise InputError(path, None, "the sub-score columns of NAVSIM v1.1 or v2", got=f"columns {frame.columns}")
        chosen = detected
    else:
        chosen = NavsimVersion(version)
    formula = FORMULAS[chosen]
    for column in formula.required_columns:
        if column not in frame.columns:
            raise InputError(path, column, f"a column of a NAVSIM {chosen.value} score CSV", got="missing")

    is_summary = frame["token"].is_in(sorted(SUMMARY_ROW_TOKENS))
    body = frame.filter(~is_summary)
    repeated = body.filter(pl.col("token").is_duplicated())
    if repeated.height:
        raise InputError(path, "token", "each token once", record=repeated["token"][0], got="repeated")

    sub_columns = [*formula.multipliers, *(name for name, _ in formula.weighted)]
    if formula.optional_weighted is not None and formula.optional_weighted[0] in frame.columns:
        sub_columns.append(formula.optional_weighted[0])
    sub_scores = {column: _float_column(body, column, path) for column in sub_columns}
    file_scores = _float_column(body, "score", path)
    valid = _bool_column(body, path)

    # NAVSIM writes NaN sub-scores only on failed tokens (valid False); on a valid row a gap
    # means a damaged file, for example one cut off mid-row.
    for column in [*formula.multipliers, *(name for name, _ in formula.weighted), "score"]:
        values = file_scores if column == "score" else sub_scores[column]
        gaps = valid & np.isnan(values)
        if gaps.any():
            token = body["token"][int(np.flatnonzero(gaps)[0])]
            raise InputError(path, column, "a number on every valid row", record=token, got="empty or NaN")

    if not path.read_bytes().endswith(b"\n"):  # NAVSIM (pandas) ends every row with a newline: the last row was cut off
        raise InputError(
            path, None, "a CSV whose last row ends with a newline", got="a file cut off inside its last row"
        )
    recomputed = recompute_scores(sub_scores, formula)
    diff = np.abs(recomputed - file_scores)
    mismatch = valid & (diff > tolerance)

    means = {column: _exact_nanmean(values[valid]) for column, values in sub_scores.items()}
    score_mean = _exact_nanmean(recomputed[valid])
    file_score_mean = _exact_nanmean(file_scores[valid])

    summary_frame = frame.filter(is_summary)
    stated_columns = {column: _float_column(summary_frame, column, path) for column in [*sub_columns, "score"]}
    for column, values in stated_columns.items():
        if np.isnan(values).any():
            raise InputError(
                path,
                column,
                "a number in every summary row",
                record=summary_frame["token"][int(np.flatnonzero(np.isnan(values))[0])],
                got="empty",
            )
    summary_rows = {
        token: {column: float(values[i]) for column, values in stated_columns.items()}
        for i, token in enumerate(summary_frame["token"].to_list())
    }
    ours = {**means, "score": file_score_mean}
    deviations = [
        _deviation(stated[column], ours[column])
        for token, stated in summary_rows.items()
        if token in PLAIN_MEAN_ROW_TOKENS
        for column in stated
    ]

    per_token = pl.DataFrame(
        {
            "token": body["token"],
            "valid": valid,
            **sub_scores,
            "score_file": file_scores,
            "score_recomputed": recomputed,
            "abs_diff": diff,
            "mismatch": mismatch,
        }
    )
    return ScoreCsvCheck(
        path=str(path),
        version=chosen,
        rows=body.height,
        valid_rows=int(valid.sum()),
        mismatched_rows=int(mismatch.sum()),
        score_mean=score_mean,
        file_score_mean=file_score_mean,
        sub_score_means=means,
        summary_rows=summary_rows,
        summary_row_deviation=max(deviations) if deviations else None,
        tolerance=tolerance,
        per_token=per_token,
    )
