"""Savitzky-Golay smoothing and differentiation along the last axis, as ``scipy.signal.savgol_filter``
(``mode='interp'``) computes it, in NumPy alone.

nuPlan's comfort metrics smooth and differentiate every signal with ``scipy.signal.savgol_filter``;
importing ``scipy.signal`` costs 1.2 to 1.5 s of CPU (it pulls in most of scipy), more than a
thousand scenes' comfort checks, and every process that scores would pay it. The filter itself
is a few small least-squares fits, done here the way scipy does them:

* inside the series, each output is the ``deriv``-th derivative, at the window's centre
  ``(window_length - 1) / 2``, of the degree-``polyorder`` least-squares polynomial through the
  ``window_length`` samples of the window that starts ``(window_length - 1) // 2`` samples before
  it; for an even window that centre falls half a sample after the output's own index, as in
  scipy;
* the first and the last ``window_length // 2`` outputs (``mode='interp'``) are that polynomial,
  fitted once to the first (last) ``window_length`` samples, evaluated at their own positions;
* derivatives are divided by ``delta ** deriv`` (``delta``: the sample spacing); a ``deriv``
  above ``polyorder`` is zero everywhere.

Every output is a fixed linear combination of ``window_length`` samples; the weights come from
the pseudo-inverse of the window's Vandermonde matrix, in positions centred on the window and
scaled to [-1, 1] so that the fit stays well conditioned. The results equal scipy's to float64
rounding (not bit for bit: the sums run in another order).

Examples
--------
A parabola is its own quadratic fit: smoothing returns it, the first derivative is exact.

>>> import numpy as np
>>> t = 1.0 + np.arange(7) * 0.5
>>> savgol_filter(t**2, 5, 2).round(12).tolist()
[1.0, 2.25, 4.0, 6.25, 9.0, 12.25, 16.0]
>>> savgol_filter(t**2, 5, 2, deriv=1, delta=0.5).round(12).tolist()
[2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray


def _fit_weights(window_length: int, polyorder: int, deriv: int, positions: NDArray[np.float64]) -> NDArray[np.float64]:
    """(P, window_length) weights: row p dotted with a window's samples is the ``deriv``-th derivative (per
    sample) of their degree-``polyorder`` least-squares polynomial at sample position ``positions[p]``
    (0 = the window's first sample)."""
    centre = (window_length - 1) / 2.0
    scale = max(centre, 1.0)
    u = (np.arange(window_length) - centre) / scale
    powers = np.arange(polyorder + 1)
    vandermonde = u[:, None] ** powers  # (window_length, polyorder + 1)
    coefficients = np.linalg.pinv(vandermonde)  # samples -> polynomial coefficients in u
    # d^k/du^k u^j = j! / (j - k)! u^(j - k) for j >= k, 0 below; d/dt = d/du / scale
    falling = np.array([math.perm(j, deriv) for j in powers], dtype=np.float64)
    at = (positions - centre) / scale
    derivative = falling * at[:, None] ** np.maximum(powers - deriv, 0)  # (P, polyorder + 1)
    weights: NDArray[np.float64] = (derivative @ coefficients) / scale**deriv
    return weights


@functools.lru_cache(maxsize=64)
def _filter_weights(
    window_length: int, polyorder: int, deriv: int, delta: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The filter's (half, window_length) first-edge weights, (window_length,) interior weights and (half,
    window_length) last-edge weights, per ``delta ** deriv``; read-only.

    Cached: the comfort metrics filter with a few fixed settings, and solving the fit again on
    every call would repeat the same work (the weights, hence the outputs, are the same bits)."""
    half = window_length // 2
    scale = 1.0 / delta**deriv
    edge = np.arange(half, dtype=np.float64)
    first = _fit_weights(window_length, polyorder, deriv, edge) * scale
    centre = _fit_weights(window_length, polyorder, deriv, np.array([(window_length - 1) / 2.0]))[0] * scale
    last = _fit_weights(window_length, polyorder, deriv, edge + (window_length - half)) * scale
    for weights in (first, centre, last):
        weights.flags.writeable = False
    return first, centre, last


def savgol_filter(
    signal: NDArray[np.floating], window_length: int, polyorder: int, deriv: int = 0, delta: float = 1.0
) -> NDArray[np.float64]:
    """Savitzky-Golay filter along the last axis, ``scipy.signal.savgol_filter(signal, window_length, polyorder,
    deriv, delta, axis=-1, mode='interp')``.

    Parameters
    ----------
    signal : (..., T) samples at a uniform spacing ``delta``; any float dtype, computed in float64.
    window_length : samples per fit, ``polyorder < window_length <= T``.
    polyorder : degree of the fitted polynomial, >= 0.
    deriv : order of the derivative, >= 0 (0: the smoothed signal).
    delta : sample spacing (say, seconds), > 0; derivatives are per ``delta ** deriv``.

    Returns
    -------
    (..., T) float64: the smoothed signal or its ``deriv``-th derivative (signal units per delta^deriv).

    Raises
    ------
    ValueError
        If the window, the order or the derivative is out of range.

    Notes
    -----
    NumPy alone, so that scoring does not import ``scipy.signal`` (1.2 to 1.5 s of CPU per process,
    most of scipy); the results equal scipy's to float64 rounding, not bit for bit.

    Examples
    --------
    >>> import numpy as np

    A straight line through each 3 samples (the edges: the first and last 3 samples' own line):

    >>> savgol_filter(np.array([0.0, 1.0, 0.0, 1.0, 0.0]), 3, 1).round(6).tolist()
    [0.333333, 0.333333, 0.666667, 0.333333, 0.333333]
    >>> savgol_filter(np.arange(6.0) ** 2, 4, 2, deriv=2).round(9).tolist()
    [2.0, 2.0, 2.0, 2.0, 2.0, 2.0]
    """
    values = np.asarray(signal, dtype=np.float64)
    n = values.shape[-1]
    if polyorder < 0 or deriv < 0:
        raise ValueError(f"polyorder and deriv must be >= 0, got {polyorder} and {deriv}")
    if not polyorder < window_length <= n:
        raise ValueError(f"need polyorder < window_length <= the signal's length: {polyorder}, {window_length}, {n}")
    half = window_length // 2
    first, centre, last = _filter_weights(window_length, polyorder, deriv, float(delta))
    windows = np.lib.stride_tricks.sliding_window_view(values, window_length, axis=-1)
    start = half - (window_length - 1) // 2  # 1 for an even window, 0 for an odd one
    out = np.empty_like(values)
    out[..., :half] = values[..., :window_length] @ first.T
    out[..., half : n - half] = windows[..., start : start + n - 2 * half, :] @ centre
    out[..., n - half :] = values[..., n - window_length :] @ last.T
    return out
