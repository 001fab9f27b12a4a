"""Best and second-best per column, as the paper bolds and underlines them.

The paper ranks by dense ranking: every row holding the best value is bold, every row holding
the next distinct value underlined (ties share a mark: two rows tied for the best are both
bold and the next value is still underlined), within the rows of the groups it ranks, with
missing values (the paper's "-") left out. ``tests/paper`` lists the few cells where the
paper's own marks depart from this rule.

Examples
--------
>>> rank_column([99.2, 98.3, 99.2, None, 97.0], Direction.higher)
[<Rank.best: 'best'>, <Rank.second: 'second'>, <Rank.best: 'best'>, None, None]
>>> rank_column([0.55, 0.72, 0.69], Direction.lower)
[<Rank.best: 'best'>, None, <Rank.second: 'second'>]
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import Enum

from cmmi_bench.paper.catalog import Direction


class Rank(str, Enum):
    """A cell's place in its column."""

    best = "best"
    second = "second"


def rank_column(
    values: Sequence[float | None], direction: Direction, eligible: Sequence[bool] | None = None
) -> list[Rank | None]:
    """The :class:`Rank` of each value (``None`` for the rest), better meaning ``direction``.

    Parameters
    ----------
    values : one column's values, ``None`` where the table has none.
    eligible : which rows take part (the paper ranks some groups only); default all.
    """
    take = [True] * len(values) if eligible is None else list(eligible)
    distinct = sorted({v for v, ok in zip(values, take) if ok and v is not None}, reverse=direction is Direction.higher)
    places = dict(zip(distinct[:2], (Rank.best, Rank.second)))
    return [places.get(v) if ok and v is not None else None for v, ok in zip(values, take)]
