"""The multi-ability success rates of ``tools/ability_benchmark.py`` and the route definitions they read."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import numpy as np
import polars as pl

from cmmi_bench.core.errors import InputError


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
    Ability.OVERTAKING: frozenset(
        {
            "Accident",
            "AccidentTwoWays",
            "ConstructionObstacle",
            "ConstructionObstacleTwoWays",
            "HazardAtSideLaneTwoWays",
            "HazardAtSideLane",
            "ParkedObstacleTwoWays",
            "ParkedObstacle",
            "VehicleOpensDoorTwoWays",
        }
    ),
    Ability.MERGING: frozenset(
        {
            "CrossingBicycleFlow",
            "EnterActorFlow",
            "HighwayExit",
            "InterurbanActorFlow",
            "HighwayCutIn",
            "InterurbanAdvancedActorFlow",
            "MergerIntoSlowTrafficV2",
            "MergerIntoSlowTraffic",
            "NonSignalizedJunctionLeftTurn",
            "NonSignalizedJunctionRightTurn",
            "NonSignalizedJunctionLeftTurnEnterFlow",
            "ParkingExit",
            "SequentialLaneChange",
            "SignalizedJunctionLeftTurn",
            "SignalizedJunctionRightTurn",
            "SignalizedJunctionLeftTurnEnterFlow",
        }
    ),
    Ability.EMERGENCY_BRAKE: frozenset(
        {
            "BlockedIntersection",
            "DynamicObjectCrossing",
            "HardBreakRoute",
            "OppositeVehicleTakingPriority",
            "OppositeVehicleRunningRedLight",
            "ParkingCutIn",
            "PedestrianCrossing",
            "ParkingCrossingPedestrian",
            "StaticCutIn",
            "VehicleTurningRoute",
            "VehicleTurningRoutePedestrian",
            "ControlLoss",
        }
    ),
    Ability.GIVE_WAY: frozenset({"InvadingTurn", "YieldToEmergencyVehicle"}),
    Ability.TRAFFIC_SIGNS: frozenset(
        {
            "BlockedIntersection",
            "OppositeVehicleTakingPriority",
            "OppositeVehicleRunningRedLight",
            "PedestrianCrossing",
            "VehicleTurningRoute",
            "VehicleTurningRoutePedestrian",
            "EnterActorFlow",
            "CrossingBicycleFlow",
            "NonSignalizedJunctionLeftTurn",
            "NonSignalizedJunctionRightTurn",
            "NonSignalizedJunctionLeftTurnEnterFlow",
            "SignalizedJunctionLeftTurn",
            "SignalizedJunctionRightTurn",
            "SignalizedJunctionLeftTurnEnterFlow",
            "T_Junction",
            "VanillaNonSignalizedTurn",
            "VanillaSignalizedTurnEncounterGreenLight",
            "VanillaSignalizedTurnEncounterRedLight",
            "VanillaNonSignalizedTurnEncounterStopsign",
        }
    ),
}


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
    import xml.etree.ElementTree as ET  # here: the XML parser loads with --routes-xml only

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
            raise InputError(
                xml_path, "route.scenarios.scenario.type", "a scenario type", record=route_id, got="missing"
            )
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
            creditable = selected.filter(
                ~pl.col("success") & (pl.col("n_stop_infraction") == 0) & (pl.col("n_red_light") == 0)
            )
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
    known_rates = [r for r in rates if r is not None]
    mean = sum(known_rates) / len(rates) if len(known_rates) == len(rates) else None
    mean_bounds = None
    traffic_signs = abilities[Ability.TRAFFIC_SIGNS]
    others = [s.success_rate for a, s in abilities.items() if a is not Ability.TRAFFIC_SIGNS]
    known_others = [r for r in others if r is not None]
    if traffic_signs.success_rate_bounds is not None and len(known_others) == len(others):
        fixed = sum(known_others)
        low, high = traffic_signs.success_rate_bounds
        mean_bounds = ((fixed + low) / len(abilities), (fixed + high) / len(abilities))
    return MultiAbilityResult(abilities, mean, mean_bounds, missing)
