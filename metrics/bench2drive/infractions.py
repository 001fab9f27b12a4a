"""The per-km infraction numbers of the leaderboard's ``compute_global_statistics`` and the paper's columns."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import polars as pl

from cmmi_bench.core.leaderboard import InfractionKind, infraction_count_column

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
