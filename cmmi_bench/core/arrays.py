"""Array helpers that NumPy has, but slowly for the sizes the scorers use."""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

Integer = TypeVar("Integer", bound=np.integer[Any])


def unique_integers(values: NDArray[Integer]) -> NDArray[Integer]:
    """The distinct values of an integer array in ascending order: ``np.unique(values)``, by sorting.

    ``np.unique`` without ``return_index`` / ``return_inverse`` / ``return_counts`` finds the
    distinct values with a hash table since NumPy 2.3 and then sorts them; for the int64 keys of
    the polygon grid and the scene index (10^5 to 10^6 of them, a third distinct) that is 10 to 20
    times slower than sorting and dropping repeats, which gives the same array.

    Parameters
    ----------
    values : integers of any shape (flattened first, as ``np.unique`` does).

    Returns
    -------
    (U,) the distinct values, ascending, in ``values``' dtype.

    Raises
    ------
    TypeError
        For a dtype other than an integer one.

    Examples
    --------
    >>> import numpy as np
    >>> unique_integers(np.array([[3, 1], [3, 2]])).tolist()
    [1, 2, 3]
    """
    ordered = np.sort(np.asarray(values).ravel())
    if not np.issubdtype(ordered.dtype, np.integer):
        raise TypeError(f"unique_integers takes integers, got {ordered.dtype}")
    keep = np.ones(ordered.size, dtype=bool)
    np.not_equal(ordered[1:], ordered[:-1], out=keep[1:])
    unique: NDArray[Integer] = ordered[keep]
    return unique
