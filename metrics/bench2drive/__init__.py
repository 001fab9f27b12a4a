"""Bench2Drive closed-loop metrics from CARLA leaderboard-2.0 result files.

The per-route scores (``score_route``, ``score_penalty``, ``score_composed``) are read as the
leaderboard wrote them (``leaderboard/utils/statistics_manager.py``); this package never
re-derives them. On top of them it reproduces, from the official Thinklab-SJTU/Bench2Drive
sources:

* Driving Score and Success Rate as ``tools/merge_route_json.py`` computes them: the sum over
  the route records divided by a hard-coded 220, so a route without a record counts 0.
* Route Completion and Infraction Score as the leaderboard's ``scores_mean``: the sum of
  ``score_route`` (``score_penalty``) over the records divided by the number of routes. A route
  without a record contributes the leaderboard's default of 0 to both.
* The infraction numbers of ``compute_global_statistics``: event counts per km driven, where
  km driven = sum of ``route_length / 1000 * score_route / 100`` (at least 0.001 km), rounded to
  3 decimals. Off-road (``outside_route_lanes``) is the exception: it is the distance driven
  outside the route lanes in km (the metres of each route's first message, / 1000), not
  divided by km driven.
* The multi-ability success rates of ``tools/ability_benchmark.py`` (at commit 7ec25d1, the
  commit of the shipped ``bench2drive220.xml``).

Modules: :mod:`~cmmi_bench.metrics.bench2drive.closed_loop` (DS, RC, IS, SR),
:mod:`~cmmi_bench.metrics.bench2drive.infractions` (per-km rates),
:mod:`~cmmi_bench.metrics.bench2drive.abilities` (route definitions and multi-ability rates) and
:mod:`~cmmi_bench.metrics.bench2drive.evaluate` (all of them at once); the result files are read
by :mod:`cmmi_bench.core.leaderboard`.

The Bench2Drive success rule: status ``Completed`` or ``Perfect`` and every infraction list
empty except ``min_speed_infractions`` (so ``outside_route_lanes``, ``route_timeout``,
``vehicle_blocked`` ... all break success).

Examples
--------
>>> from cmmi_bench.core.leaderboard import InfractionKind, route_records_from_dicts
>>> rec = {"route_id": "RouteScenario_1711_rep0", "status": "Perfect",
...        "infractions": {k.value: [] for k in InfractionKind},
...        "scores": {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0},
...        "meta": {"route_length": 250.0, "duration_game": 30.0, "duration_system": 60.0}}
>>> table = route_records_from_dicts([rec])
>>> scores = closed_loop_scores(table)
>>> round(scores.driving_score, 4), round(scores.success_rate, 4)   # one perfect route of 220
(0.4545, 0.4545)
>>> closed_loop_scores(table, present_only=True).driving_score
100.0
"""

from __future__ import annotations

from cmmi_bench.metrics.bench2drive.abilities import (
    ABILITY_SCENARIO_TYPES,
    ROUTE_DEFINITIONS_SCHEMA,
    Ability,
    AbilityScore,
    MultiAbilityResult,
    multi_ability_success_rates,
    read_route_definitions,
)
from cmmi_bench.metrics.bench2drive.closed_loop import BENCH2DRIVE_ROUTES, ClosedLoopScores, closed_loop_scores
from cmmi_bench.metrics.bench2drive.evaluate import Bench2DriveEvaluation, evaluate_bench2drive
from cmmi_bench.metrics.bench2drive.infractions import (
    INFRACTION_NORMALISATION,
    LEADERBOARD_ROUND_DIGITS,
    PAPER_INFRACTION_COLUMNS,
    InfractionRates,
    infraction_rates,
)

__all__ = [
    "BENCH2DRIVE_ROUTES",
    "ClosedLoopScores",
    "closed_loop_scores",
    "INFRACTION_NORMALISATION",
    "InfractionRates",
    "LEADERBOARD_ROUND_DIGITS",
    "PAPER_INFRACTION_COLUMNS",
    "infraction_rates",
    "ABILITY_SCENARIO_TYPES",
    "Ability",
    "AbilityScore",
    "MultiAbilityResult",
    "ROUTE_DEFINITIONS_SCHEMA",
    "multi_ability_success_rates",
    "read_route_definitions",
    "Bench2DriveEvaluation",
    "evaluate_bench2drive",
]
