"""unique_integers against np.unique."""

from __future__ import annotations

import numpy as np
import pytest

from cmmi_bench.core.arrays import unique_integers


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.uint8, np.int8])
@pytest.mark.parametrize("size", [0, 1, 2, 17, 10_000])
def test_equals_numpy_unique(dtype, size):
    rng = np.random.default_rng(size)
    info = np.iinfo(dtype)
    values = rng.integers(info.min, info.max, size=size, dtype=dtype, endpoint=True)
    values = np.concatenate([values, values[: size // 2]]).reshape(-1, 1)  # repeats, and a 2-D input
    got = unique_integers(values)
    np.testing.assert_array_equal(got, np.unique(values))
    assert got.dtype == np.dtype(dtype)


def test_refuses_floats():
    with pytest.raises(TypeError):
        unique_integers(np.array([1.0, 1.0]))
