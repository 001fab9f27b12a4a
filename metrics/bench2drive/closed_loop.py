"""Driving Score, Route Completion, Infraction Score and Success Rate over the route records."""

from __future__ import annotations

import math
from dataclasses import dataclass

import polars as pl

#: Bench2Drive's evaluation set size, hard-coded as the denominator in ``merge_route_json.py``.
BENCH2DRIVE_ROUTES = 220


@dataclass(frozen=True, slots=True)
class ClosedLoopScores:
    """The headline Bench2Drive numbers.

    Attributes
    ----------
    driving_score
        Sum of ``score_composed`` / ``denominator``, 0-100.
    route_completion
        Sum of ``score_route`` / ``denominator``, percent.
    infraction_score
        Sum of ``score_penalty`` / ``denominator``, a fraction in [0, 1].
    success_rate
        Successful routes / ``denominator``, percent.
    routes
        Route records present.
    successes
        Route records that pass the Bench2Drive success rule.
    denominator
        220 (or the given route count), or ``routes`` with ``present_only``.
    """

    driving_score: float
    route_completion: float
    infraction_score: float
    success_rate: float
    routes: int
    successes: int
    denominator: int


def closed_loop_scores(
    records: pl.DataFrame, *, total_routes: int = BENCH2DRIVE_ROUTES, present_only: bool = False
) -> ClosedLoopScores:
    """Driving Score, Route Completion, Infraction Score and Success Rate.

    Sums are exact (``math.fsum``), so the result does not depend on record order.

    Parameters
    ----------
    records
        The route-records table (:data:`~cmmi_bench.core.leaderboard.ROUTE_RECORDS_SCHEMA`).
    total_routes
        The evaluation-set size; routes without a record count 0.
    present_only
        Average over the records present instead of ``total_routes``.

    Returns
    -------
    ClosedLoopScores
        NaN scores when the denominator is 0.

    Examples
    --------
    >>> t = pl.DataFrame({"score_composed": [60.0, 0.0], "score_route": [100.0, 20.0],
    ...                   "score_penalty": [0.6, 1.0], "success": [False, False]})
    >>> s = closed_loop_scores(t, total_routes=4)
    >>> s.driving_score, s.route_completion, s.infraction_score, s.success_rate
    (15.0, 30.0, 0.4, 0.0)
    """
    routes = records.height
    successes = int(records["success"].sum())
    denominator = routes if present_only else total_routes

    def mean(column: str) -> float:
        return math.fsum(records[column].to_list()) / denominator if denominator else math.nan

    return ClosedLoopScores(
        driving_score=mean("score_composed"),
        route_completion=mean("score_route"),
        infraction_score=mean("score_penalty"),
        success_rate=100.0 * successes / denominator if denominator else math.nan,
        routes=routes,
        successes=successes,
        denominator=denominator,
    )
