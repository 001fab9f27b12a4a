"""One Bench2Drive evaluation: closed-loop scores, infraction rates and, with route definitions, abilities."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.leaderboard import LeaderboardResults
from cmmi_bench.metrics.bench2drive.abilities import (
    Ability,
    MultiAbilityResult,
    multi_ability_success_rates,
    read_route_definitions,
)
from cmmi_bench.metrics.bench2drive.closed_loop import BENCH2DRIVE_ROUTES, ClosedLoopScores, closed_loop_scores
from cmmi_bench.metrics.bench2drive.infractions import INFRACTION_NORMALISATION, InfractionRates, infraction_rates


@dataclass(frozen=True, slots=True)
class Bench2DriveEvaluation:
    """Everything ``cmmi-bench eval bench2drive`` reports.

    Attributes
    ----------
    results
        What was read.
    scores
        DS, RC, IS, SR.
    rates
        The global infraction numbers.
    abilities
        The multi-ability success rates, when a route XML was given.
    routes_xml
        That XML.
    """

    results: LeaderboardResults
    scores: ClosedLoopScores
    rates: InfractionRates
    abilities: MultiAbilityResult | None
    routes_xml: str | None

    def summary(self) -> dict[str, float | int]:
        """``driving_score``, ``route_completion``, ``success_rate`` (percent), ``infraction_score``
        (fraction), ``routes`` and the paper's ``cp`` ... ``yev``."""
        return {
            "driving_score": self.scores.driving_score,
            "route_completion": self.scores.route_completion,
            "infraction_score": self.scores.infraction_score,
            "success_rate": self.scores.success_rate,
            "routes": self.scores.routes,
            **self.rates.paper_columns(),
        }

    def per_ability(self) -> dict[str, dict[str, Any]]:
        """Ability → ``success_rate`` (percent or ``None``), ``routes``, ``successes``, and the
        Traffic_Signs junction credits or bounds."""
        if self.abilities is None:
            return {}
        return {
            ability.value: {
                "success_rate": score.success_rate,
                "routes": score.routes,
                "successes": score.successes,
                "junction_credits": score.junction_credits,
                "success_rate_bounds": None if score.success_rate_bounds is None else list(score.success_rate_bounds),
            }
            for ability, score in self.abilities.abilities.items()
        }

    def extra(self) -> dict[str, Any]:
        """Denominators, normalisation, every infraction number, and what was read."""
        extra: dict[str, Any] = {
            "denominator": self.scores.denominator,
            "successes": self.scores.successes,
            "infraction_normalisation": INFRACTION_NORMALISATION,
            "km_driven": self.rates.km_driven,
            "infractions": {kind.value: value for kind, value in self.rates.values.items()},
            "files_read": self.results.files_read,
            "files_without_records": list(self.results.files_without_records),
            "stated_by_file": dict(self.results.stated),
        }
        if self.abilities is not None:
            extra["multi_ability_mean"] = self.abilities.mean
            extra["multi_ability_mean_bounds"] = (
                None if self.abilities.mean_bounds is None else list(self.abilities.mean_bounds)
            )
            extra["missing_routes"] = list(self.abilities.missing_routes)
            if self.abilities.abilities[Ability.TRAFFIC_SIGNS].success_rate is None:
                extra["traffic_signs_note"] = (
                    "the official Traffic_Signs rate also credits failed routes that passed their first junction, "
                    "which needs the CARLA map; reported as bounds"
                )
        return extra


def evaluate_bench2drive(
    results: LeaderboardResults, *, routes_xml: str | Path | None = None, present_only: bool = False
) -> Bench2DriveEvaluation:
    """Score leaderboard results: DS, RC, IS, SR, the infraction numbers and, given the route
    XML, the multi-ability success rates.

    Parameters
    ----------
    results
        From :func:`read_leaderboard_results`.
    routes_xml
        The route definitions (``bench2drive220.xml``). When given, its route count replaces
        the hard-coded 220 and every record must belong to one of its routes.
    present_only
        Average over the routes present instead of the whole set.

    Returns
    -------
    Bench2DriveEvaluation

    Raises
    ------
    InputError
        The XML is bad or lacks a route the results hold.

    Examples
    --------
    >>> from cmmi_bench.core.leaderboard import (
    ...     InfractionKind, LeaderboardResults, ResultLayout, route_records_from_dicts)
    >>> rec = {"route_id": "RouteScenario_3_rep0", "status": "Perfect",
    ...        "infractions": {k.value: [] for k in InfractionKind},
    ...        "scores": {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0},
    ...        "meta": {"route_length": 80.0, "duration_game": 9.0, "duration_system": 20.0}}
    >>> results = LeaderboardResults(route_records_from_dicts([rec]), "<memory>", ResultLayout.FILE, 1)
    >>> evaluate_bench2drive(results, present_only=True).summary()["success_rate"]
    100.0
    """
    total_routes = BENCH2DRIVE_ROUTES
    abilities = None
    if routes_xml is not None:
        definitions = read_route_definitions(routes_xml)
        unknown = sorted(set(results.records["route"].to_list()) - set(definitions["route"].to_list()))
        if unknown:
            raise InputError(
                routes_xml, "route.id", "a route for every route record of the results", got=f"no route {unknown[:5]}"
            )
        total_routes = definitions.height
        abilities = multi_ability_success_rates(results.records, definitions)
    return Bench2DriveEvaluation(
        results=results,
        scores=closed_loop_scores(results.records, total_routes=total_routes, present_only=present_only),
        rates=infraction_rates(results.records),
        abilities=abilities,
        routes_xml=None if routes_xml is None else str(routes_xml),
    )
