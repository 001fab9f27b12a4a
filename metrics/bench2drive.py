"""Bench2Drive closed-loop metrics from CARLA leaderboard-2.0 result files.

The per-route scores (``score_route``, ``score_penalty``, ``score_composed``) are read as the
leaderboard wrote them (``leaderboard/utils/statistics_manager.py``); this module never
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

The Bench2Drive success rule: status ``Completed`` or ``Perfect`` and every infraction list
empty except ``min_speed_infractions`` (so ``outside_route_lanes``, ``route_timeout``,
``vehicle_blocked`` ... all break success).

Examples
--------
>>> from cmmi_bench.core.leaderboard import route_records_from_dicts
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

import math
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.leaderboard import (
    InfractionKind,
    LeaderboardResults,
    infraction_count_column,
)

#: Bench2Drive's evaluation set size, hard-coded as the denominator in ``merge_route_json.py``.
BENCH2DRIVE_ROUTES = 220
#: ``ROUND_DIGITS`` of ``statistics_manager.py``, used for the global per-km numbers.
LEADERBOARD_ROUND_DIGITS = 3
#: The per-category columns of the Bench2Drive paper's infraction table.
PAPER_INFRACTION_COLUMNS: Mapping[str, InfractionKind] = {
    "cp": InfractionKind.COLLISIONS_PEDESTRIAN,
    "cv": InfractionKind.COLLISIONS_VEHICLE,
    "cl": InfractionKind.COLLISIONS_LAYOUT,
    "rl": InfractionKind.RED_LIGHT,
    "ss": InfractionKind.STOP_INFRACTION,
    "or": InfractionKind.OUTSIDE_ROUTE_LANES,
    "ab": InfractionKind.VEHICLE_BLOCKED,
    "yev": InfractionKind.YIELD_EMERGENCY_VEHICLE,
}

#: How the infraction numbers are normalised, in words (written into every report).
INFRACTION_NORMALISATION = (
    "events per km driven, km driven = sum over route records of route_length/1000 * score_route/100 "
    "(at least 0.001 km), rounded to 3 decimals, as the leaderboard's compute_global_statistics; "
    "'or' (outside_route_lanes) is instead the km driven outside the route lanes (metres of each "
    "route's first message / 1000), not divided by km driven"
)


class Ability(str, Enum):
    """The five Bench2Drive driving abilities (``Overtaking``, ``Merging``, ``Emergency_Brake``,
    ``Give_Way``, ``Traffic_Signs`` in ``tools/ability_benchmark.py``)."""

    OVERTAKING = "overtaking"
    MERGING = "merging"
    EMERGENCY_BRAKE = "emergency_brake"
    GIVE_WAY = "give_way"
    TRAFFIC_SIGNS = "traffic_signs"


#: Scenario types of each ability, as listed in ``tools/ability_benchmark.py`` @ 7ec25d1.
#: A scenario type may belong to several abilities (only Traffic_Signs overlaps the others).
ABILITY_SCENARIO_TYPES: Mapping[Ability, frozenset[str]] = {
    Ability.OVERTAKING: frozenset({
        "Accident", "AccidentTwoWays", "ConstructionObstacle", "ConstructionObstacleTwoWays",
        "HazardAtSideLaneTwoWays", "HazardAtSideLane", "ParkedObstacleTwoWays", "ParkedObstacle",
        "VehicleOpensDoorTwoWays",
    }),
    Ability.MERGING: frozenset({
        "CrossingBicycleFlow", "EnterActorFlow", "HighwayExit", "InterurbanActorFlow", "HighwayCutIn",
        "InterurbanAdvancedActorFlow", "MergerIntoSlowTrafficV2", "MergerIntoSlowTraffic",
        "NonSignalizedJunctionLeftTurn", "NonSignalizedJunctionRightTurn",
        "NonSignalizedJunctionLeftTurnEnterFlow", "ParkingExit", "SequentialLaneChange",
        "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn", "SignalizedJunctionLeftTurnEnterFlow",
    }),
    Ability.EMERGENCY_BRAKE: frozenset({
        "BlockedIntersection", "DynamicObjectCrossing", "HardBreakRoute", "OppositeVehicleTakingPriority",
        "OppositeVehicleRunningRedLight", "ParkingCutIn", "PedestrianCrossing", "ParkingCrossingPedestrian",
        "StaticCutIn", "VehicleTurningRoute", "VehicleTurningRoutePedestrian", "ControlLoss",
    }),
    Ability.GIVE_WAY: frozenset({"InvadingTurn", "YieldToEmergencyVehicle"}),
    Ability.TRAFFIC_SIGNS: frozenset({
        "BlockedIntersection", "OppositeVehicleTakingPriority", "OppositeVehicleRunningRedLight",
        "PedestrianCrossing", "VehicleTurningRoute", "VehicleTurningRoutePedestrian", "EnterActorFlow",
        "CrossingBicycleFlow", "NonSignalizedJunctionLeftTurn", "NonSignalizedJunctionRightTurn",
        "NonSignalizedJunctionLeftTurnEnterFlow", "SignalizedJunctionLeftTurn", "SignalizedJunctionRightTurn",
        "SignalizedJunctionLeftTurnEnterFlow", "T_Junction", "VanillaNonSignalizedTurn",
        "VanillaSignalizedTurnEncounterGreenLight", "VanillaSignalizedTurnEncounterRedLight",
        "VanillaNonSignalizedTurnEncounterStopsign",
    }),
}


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


@dataclass(frozen=True, slots=True)
class InfractionRates:
    """The leaderboard's global infraction numbers.

    Attributes
    ----------
    km_driven
        Sum of ``route_length / 1000 * score_route / 100`` over the records, at least 0.001 km.
    values
        Per :class:`InfractionKind`: events per km driven, except ``OUTSIDE_ROUTE_LANES`` which is
        the km driven outside the route lanes (see :data:`INFRACTION_NORMALISATION`).
    decimals
        The rounding applied to ``values`` (``None``: unrounded).
    """

    km_driven: float
    values: Mapping[InfractionKind, float]
    decimals: int | None

    def paper_columns(self) -> dict[str, float]:
        """The paper's CP, CV, CL, RL, SS, OR, AB, YEV columns, keyed in lowercase."""
        return {name: self.values[kind] for name, kind in PAPER_INFRACTION_COLUMNS.items()}


def infraction_rates(records: pl.DataFrame, *, decimals: int | None = LEADERBOARD_ROUND_DIGITS) -> InfractionRates:
    """Infraction numbers per km driven, as ``compute_global_statistics`` computes them.

    Parameters
    ----------
    records
        The route-records table (:data:`~cmmi_bench.core.leaderboard.ROUTE_RECORDS_SCHEMA`).
    decimals
        Round like the leaderboard (3) or not at all (``None``).

    Returns
    -------
    InfractionRates

    Examples
    --------
    >>> from cmmi_bench.core.leaderboard import route_records_from_dicts
    >>> rec = {"route_id": "RouteScenario_3_rep0", "status": "Completed",
    ...        "infractions": {k.value: [] for k in InfractionKind},
    ...        "scores": {"score_route": 50.0, "score_penalty": 0.6, "score_composed": 30.0},
    ...        "meta": {"route_length": 4000.0, "duration_game": 9.0, "duration_system": 20.0}}
    >>> rec["infractions"]["collisions_vehicle"] = ["Agent collided against object with type=vehicle.audi.tt"]
    >>> rates = infraction_rates(route_records_from_dicts([rec]))
    >>> rates.km_driven, rates.paper_columns()["cv"]   # 1 collision in 4 km * 50 %
    (2.0, 0.5)
    """
    length_km = records["route_length_m"].to_numpy() / 1000
    # Same operation order as the leaderboard: route_length / 1000 * score_route / 100.
    km_driven = max(math.fsum((length_km * records["score_route"].to_numpy() / 100).tolist()), 0.001)
    values: dict[InfractionKind, float] = {}
    for kind in InfractionKind:
        if kind is InfractionKind.OUTSIDE_ROUTE_LANES:
            value = math.fsum((records["outside_route_lanes_m"].to_numpy() / 1000).tolist())
        else:
            value = float(records[infraction_count_column(kind)].sum()) / km_driven
        values[kind] = value if decimals is None else round(value, decimals)
    return InfractionRates(km_driven=km_driven, values=values, decimals=decimals)


ROUTE_DEFINITIONS_SCHEMA = pl.Schema({"route": pl.Int64, "town": pl.String, "scenario_type": pl.String})


def read_route_definitions(xml_path: str | Path) -> pl.DataFrame:
    """Routes of a leaderboard route XML (such as ``bench2drive220.xml``).

    Each route's scenario type is the ``type`` of its first ``<scenario>``, as
    ``ability_benchmark.py`` takes it.

    Returns
    -------
    polars.DataFrame
        Columns :data:`ROUTE_DEFINITIONS_SCHEMA`, in file order.

    Raises
    ------
    InputError
        Missing or malformed XML, a route without a numeric id or without a scenario type,
        or a repeated route id.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "routes.xml"
    >>> _ = f.write_text('<routes><route id="7" town="Town12"><scenarios>'
    ...                  '<scenario name="Accident_1" type="Accident"/></scenarios></route></routes>')
    >>> read_route_definitions(f).row(0)
    (7, 'Town12', 'Accident')
    """
    xml_path = Path(xml_path)
    try:
        root = ET.parse(xml_path).getroot()
    except FileNotFoundError:
        raise InputError(xml_path, None, "an existing route XML file") from None
    except ET.ParseError as exc:
        raise InputError(xml_path, None, "valid XML", got=str(exc)) from None
    rows: list[tuple[int, str | None, str]] = []
    for position, route in enumerate(root.findall("route")):
        route_id = route.get("id")
        if route_id is None or not route_id.isdigit():
            raise InputError(xml_path, "route.id", "a numeric route id", record=position, got=repr(route_id))
        scenario = route.find("scenarios/scenario")
        scenario_type = None if scenario is None else scenario.get("type")
        if not scenario_type:
            raise InputError(xml_path, "route.scenarios.scenario.type", "a scenario type", record=route_id, got="missing")
        rows.append((int(route_id), route.get("town"), scenario_type))
    if not rows:
        raise InputError(xml_path, "route", "at least one <route>", got="none")
    frame = pl.DataFrame(rows, schema=ROUTE_DEFINITIONS_SCHEMA, orient="row")
    repeated = frame.filter(pl.col("route").is_duplicated())
    if repeated.height:
        raise InputError(xml_path, "route.id", "each route id once", record=int(repeated["route"][0]), got="repeated")
    return frame


@dataclass(frozen=True, slots=True)
class AbilityScore:
    """One ability's success rate.

    Attributes
    ----------
    ability
        Which ability.
    routes
        Routes of this ability that have a record.
    successes
        Of those, routes that pass the success rule.
    junction_credits
        Traffic_Signs only: failed routes credited for clearing the first junction; ``None``
        when some route could be credited but no junction completions were given (and for
        the other abilities).
    success_rate
        (successes + junction credits) / routes, percent; ``None`` when unknown or no routes.
    success_rate_bounds
        Traffic_Signs without junction completions: the rate with no failed route credited
        and with every creditable one credited (completion > 0, no stop or red-light
        infraction), percent.
    """

    ability: Ability
    routes: int
    successes: int
    junction_credits: int | None
    success_rate: float | None
    success_rate_bounds: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True)
class MultiAbilityResult:
    """The five ability success rates and their mean.

    Attributes
    ----------
    abilities
        Per ability.
    mean
        Mean of the five success rates, percent; ``None`` when one is unknown.
    mean_bounds
        The mean over the Traffic_Signs bounds when only that rate is unknown.
    missing_routes
        Route ids of the XML without a record (``crashed`` in the official output); they are
        left out of every ability's count.
    """

    abilities: Mapping[Ability, AbilityScore]
    mean: float | None
    mean_bounds: tuple[float, float] | None
    missing_routes: tuple[int, ...]


def multi_ability_success_rates(
    records: pl.DataFrame,
    route_definitions: pl.DataFrame,
    *,
    junction_completion: Mapping[int, float] | None = None,
) -> MultiAbilityResult:
    """Success rate per driving ability, as ``tools/ability_benchmark.py`` @ 7ec25d1.

    Every route of ``route_definitions`` that has a record counts for each ability whose
    scenario list holds its scenario type; it is a success under the Bench2Drive rule. A
    failed Traffic_Signs route is still credited when its route completion exceeds its
    junction completion and it has no stop-sign or red-light infraction. The official script
    derives the junction completion from the CARLA map ((index of the first junction waypoint
    on the 1-m route trace + 8) / trace length); without CARLA it must be supplied, otherwise
    the Traffic_Signs rate is reported as bounds.

    Parameters
    ----------
    records
        The route-records table; the first record of a route id is used, as the official
        lookup does.
    route_definitions
        From :func:`read_route_definitions`.
    junction_completion
        Route id → junction completion (fraction of the route) for the failed Traffic_Signs
        routes.

    Returns
    -------
    MultiAbilityResult

    Raises
    ------
    ValueError
        ``junction_completion`` lacks a failed Traffic_Signs route.

    Examples
    --------
    >>> records = pl.DataFrame({"route": [1, 2], "success": [True, False], "score_route": [100.0, 50.0],
    ...                         "n_stop_infraction": [0, 0], "n_red_light": [0, 0]})
    >>> routes = pl.DataFrame({"route": [1, 2, 3], "town": ["T"] * 3,
    ...                        "scenario_type": ["Accident", "Accident", "InvadingTurn"]})
    >>> result = multi_ability_success_rates(records, routes)
    >>> result.abilities[Ability.OVERTAKING].success_rate, result.missing_routes
    (50.0, (3,))
    """
    first_records = records.select("route", "success", "score_route", "n_stop_infraction", "n_red_light").unique(
        subset="route", keep="first", maintain_order=True
    )
    joined = route_definitions.join(first_records, on="route", how="left", maintain_order="left")
    missing = tuple(joined.filter(pl.col("success").is_null())["route"].to_list())
    present = joined.filter(pl.col("success").is_not_null())

    abilities: dict[Ability, AbilityScore] = {}
    for ability, scenario_types in ABILITY_SCENARIO_TYPES.items():
        selected = present.filter(pl.col("scenario_type").is_in(sorted(scenario_types)))
        routes = selected.height
        successes = int(selected["success"].sum())
        credits: int | None = None
        bounds: tuple[float, float] | None = None
        if ability is Ability.TRAFFIC_SIGNS:
            creditable = selected.filter(~pl.col("success") & (pl.col("n_stop_infraction") == 0) & (pl.col("n_red_light") == 0))
            failed_routes = selected.filter(~pl.col("success"))["route"].to_list()
            if junction_completion is not None or not failed_routes:
                completion = junction_completion or {}
                lacking = [r for r in failed_routes if r not in completion]
                if lacking:
                    raise ValueError(f"junction_completion lacks failed Traffic_Signs routes {lacking}")
                thresholds = np.array([completion[r] for r in creditable["route"].to_list()], dtype=np.float64)
                credits = int(np.count_nonzero(creditable["score_route"].to_numpy() / 100.0 > thresholds))
            else:
                # Every junction completion is > 0, so a route can only be credited with completion > 0.
                upper = int((creditable["score_route"] > 0).sum())
                bounds = (100.0 * successes / routes, 100.0 * (successes + upper) / routes)
        known = ability is not Ability.TRAFFIC_SIGNS or credits is not None
        rate = 100.0 * (successes + (credits or 0)) / routes if routes and known else None
        abilities[ability] = AbilityScore(ability, routes, successes, credits, rate, bounds)

    rates = [score.success_rate for score in abilities.values()]
    mean = sum(rates) / len(rates) if all(r is not None for r in rates) else None  # type: ignore[arg-type]
    mean_bounds = None
    traffic_signs = abilities[Ability.TRAFFIC_SIGNS]
    others = [s.success_rate for a, s in abilities.items() if a is not Ability.TRAFFIC_SIGNS]
    if traffic_signs.success_rate_bounds is not None and all(r is not None for r in others):
        fixed = sum(others)  # type: ignore[arg-type]
        low, high = traffic_signs.success_rate_bounds
        mean_bounds = ((fixed + low) / len(abilities), (fixed + high) / len(abilities))
    return MultiAbilityResult(abilities, mean, mean_bounds, missing)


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
            extra["multi_ability_mean_bounds"] = None if self.abilities.mean_bounds is None else list(self.abilities.mean_bounds)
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
    >>> from cmmi_bench.core.leaderboard import ResultLayout, route_records_from_dicts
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
            raise InputError(routes_xml, "route.id", "a route for every route record of the results", got=f"no route {unknown[:5]}")
        total_routes = definitions.height
        abilities = multi_ability_success_rates(results.records, definitions)
    return Bench2DriveEvaluation(
        results=results,
        scores=closed_loop_scores(results.records, total_routes=total_routes, present_only=present_only),
        rates=infraction_rates(results.records),
        abilities=abilities,
        routes_xml=None if routes_xml is None else str(routes_xml),
    )
