"""Our NumPy Savitzky-Golay filter against ``scipy.signal.savgol_filter(..., mode='interp')`` itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import savgol_filter as scipy_savgol_filter

from cmmi_bench.metrics.navsim.savitzky_golay import savgol_filter

EPS = np.finfo(np.float64).eps


def _tolerance(signal: np.ndarray, window_length: int, polyorder: int, deriv: int, delta: float) -> float:
    """What float64 allows between two least-squares fits of the same window.

    A least-squares solution carries about cond(A) * eps of relative error; scipy fits the window's
    Vandermonde matrix in unscaled positions (-pos ... pos), whose condition number grows as
    window^polyorder, so that dominates; the derivative multiplies the fitted coefficients by up
    to deriv!; both scale with the signal's magnitude and 1 / delta^deriv. 32: the summations' and
    the solvers' own few ulps.
    """
    positions = np.arange(window_length) - (window_length - 1) / 2.0
    condition = np.linalg.cond(positions[:, None] ** np.arange(polyorder + 1))
    return 32.0 * math.factorial(deriv) * condition * EPS * float(np.abs(signal).max()) / delta**deriv


def test_matches_scipy_on_random_signals_windows_orders_and_derivatives():
    rng = np.random.default_rng(20260)
    for _ in range(600):
        n = int(rng.integers(1, 90))
        window_length = int(rng.integers(1, n + 1))
        polyorder = int(rng.integers(0, min(window_length - 1, 6) + 1))
        deriv = int(rng.integers(0, polyorder + 2))  # polyorder + 1: zero everywhere
        delta = float(10.0 ** rng.uniform(-2, 1))
        magnitude = float(10.0 ** rng.uniform(-3, 6))
        signal = magnitude * (rng.normal(size=(3, n)) + rng.normal() * rng.integers(0, 2))
        ours = savgol_filter(signal, window_length, polyorder, deriv=deriv, delta=delta)
        official = scipy_savgol_filter(signal, window_length, polyorder, deriv=deriv, delta=delta, axis=-1)
        assert ours.shape == official.shape and ours.dtype == np.float64
        tolerance = _tolerance(signal, window_length, polyorder, deriv, delta)
        np.testing.assert_allclose(
            ours, official, rtol=0, atol=tolerance, err_msg=f"{n=} {window_length=} {polyorder=} {deriv=} {delta=}"
        )


@pytest.mark.parametrize(
    ("window_length", "polyorder", "deriv"),
    [(41, 2, 0), (41, 2, 1), (8, 2, 0), (15, 2, 1), (5, 2, 1), (5, 3, 2), (5, 2, 2), (36, 2, 0), (8, 2, 1)],
)
def test_matches_scipy_on_the_comfort_metrics_settings(window_length, polyorder, deriv):
    """The windows the comfort metrics use (whole 41-state series, 8, 15, 5; 36 for EC), along a batch."""
    rng = np.random.default_rng(window_length * 100 + polyorder * 10 + deriv)
    n = max(window_length, 41)
    signal = np.cumsum(rng.normal(size=(64, n)), axis=-1)
    ours = savgol_filter(signal, window_length, polyorder, deriv=deriv, delta=0.1)
    official = scipy_savgol_filter(signal, window_length, polyorder, deriv=deriv, delta=0.1, axis=-1)
    np.testing.assert_allclose(ours, official, rtol=0, atol=_tolerance(signal, window_length, polyorder, deriv, 0.1))


@pytest.mark.parametrize(
    ("window_length", "polyorder", "deriv"),
    [(4, 4, 0), (6, 2, 0), (0, 0, 0), (3, -1, 0), (3, 1, -1)],
)
def test_out_of_range_arguments_are_refused(window_length, polyorder, deriv):
    with pytest.raises(ValueError):
        savgol_filter(np.zeros(5), window_length, polyorder, deriv=deriv)
