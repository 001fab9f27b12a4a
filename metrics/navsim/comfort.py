"""Comfort sub-metrics: v1.1 comfort (C), v2 history comfort (HC) and two-frame extended comfort (EC).

All follow ``pdm_planner/scoring/pdm_comfort_metrics.py``: ``scipy.signal.savgol_filter``
(``mode='interp'``; computed here by :mod:`.savitzky_golay`, without scipy) along time, every
signal rounded to 8 decimals, strict bounds ``lo < value < hi`` at every step (nuPlan's
thresholds, below). Quirks kept on purpose:

* v1.1 longitudinal / lateral acceleration are smoothed over the whole series
  (window = number of states, poly 2); the acceleration inside the jerk signals uses the
  *default* window 8 (the caller's window is not forwarded), then a first derivative with the
  window of the whole series;
* the yaw rate and yaw acceleration windows are always 5 (the argument is not forwarded to
  ``_approximate_derivatives``), yaw acceleration with poly order 3;
* v2 (HC): longitudinal and lateral acceleration are shifted to the box centre with nuPlan's
  ``get_acceleration_shifted`` (``a + d w^2 + d alpha``, d = (1.461, 0) m, so only ``ax`` changes)
  and smoothed with window 8; the jerk derivative window is ``min(15, n)``; the acceleration
  *magnitude* stays at the rear axle;
* ``delta`` of the derivatives is the mean of ``diff(time)``.

Examples
--------
>>> import numpy as np
>>> states = np.zeros((2, 41, 11)); states[1, 10:, 5] = -6.0   # a hard brake in the second
>>> comfortable(states).tolist()
[True, False]
"""

from __future__ import annotations

from enum import Enum
from typing import cast

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.metrics.navsim.footprint import PACIFICA, VehicleParameters
from cmmi_bench.metrics.navsim.savitzky_golay import savgol_filter
from cmmi_bench.metrics.navsim.state import STEP_S, StateIndex

#: nuPlan comfort bounds (``pdm_comfort_metrics.py``): (lower, upper), both strict.
LON_ACCELERATION_BOUNDS = (-4.05, 2.40)  # m/s^2
LAT_ACCELERATION_BOUNDS = (-4.89, 4.89)  # m/s^2
JERK_MAGNITUDE_BOUNDS = (-8.37, 8.37)  # m/s^3
LON_JERK_BOUNDS = (-4.13, 4.13)  # m/s^3
YAW_ACCELERATION_BOUNDS = (-1.93, 1.93)  # rad/s^2
YAW_RATE_BOUNDS = (-0.95, 0.95)  # rad/s

#: Extended-comfort limits on the RMS difference between two frames' signals (``<=``).
EC_ACCELERATION_LIMIT = 0.7  # m/s^2
EC_JERK_LIMIT = 0.5  # m/s^3
EC_YAW_RATE_LIMIT = 0.1  # rad/s
EC_YAW_ACCELERATION_LIMIT = 0.1  # rad/s^2
#: States shared by consecutive NAVSIM frames 0.5 s apart: ``round(0.5 / 0.1)``.
EC_OVERLAP = 5

DECIMALS = 8
ACCELERATION_WINDOW = 8
JERK_WINDOW_V2 = 15
YAW_WINDOW = 5


class ComfortRules(str, Enum):
    """Which signal definitions to use."""

    v1 = "v1.1"  # comfort (C) over the 41 simulated states
    v2 = "v2"  # history comfort (HC) over logged history + simulated states


def _times(n: int) -> NDArray[np.float64]:
    return np.arange(0, n).astype(np.float64) * STEP_S


def _smooth(signal: NDArray[np.float64], window: int, poly: int = 2) -> NDArray[np.float64]:
    smooth: NDArray[np.float64] = np.round(savgol_filter(signal, min(window, signal.shape[-1]), poly), DECIMALS)
    return smooth


def _derivative(signal: NDArray[np.float64], window: int, poly: int, order: int) -> NDArray[np.float64]:
    n = signal.shape[-1]
    delta = np.diff(_times(n)).mean()
    derivative: NDArray[np.float64] = np.round(
        savgol_filter(signal, min(window, n), poly, deriv=order, delta=delta), DECIMALS
    )
    return derivative


def _unwrap(heading: NDArray[np.float64]) -> NDArray[np.float64]:
    """``_phase_unwrap``: subtract 2 pi times the cumulative rounded jumps."""
    adjustment = np.zeros_like(heading)
    adjustment[..., 1:] = np.cumsum(np.round(np.diff(heading, axis=-1) / (2.0 * np.pi)), axis=-1)
    return heading - 2.0 * np.pi * adjustment


def _centre_acceleration_x(states: NDArray[np.float64], vehicle: VehicleParameters) -> NDArray[np.float64]:
    d = vehicle.rear_axle_to_center
    omega = states[..., StateIndex.ANGULAR_VELOCITY]
    alpha = states[..., StateIndex.ANGULAR_ACCELERATION]
    return states[..., StateIndex.ACCELERATION_X] + d * omega**2 + d * alpha


def _within(signal: NDArray[np.float64], bounds: tuple[float, float]) -> NDArray[np.bool_]:
    # The stubs type a reduction over one axis as "scalar or array"; over the time axis of (N, T) it is (N,).
    return cast(NDArray[np.bool_], ((signal > bounds[0]) & (signal < bounds[1])).all(axis=-1))


def _magnitude(states: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.hypot(states[..., StateIndex.ACCELERATION_X], states[..., StateIndex.ACCELERATION_Y])


def comfortable(
    states: NDArray[np.float64], rules: ComfortRules = ComfortRules.v1, vehicle: VehicleParameters = PACIFICA
) -> NDArray[np.bool_]:
    """Whether each state series satisfies all six comfort bounds.

    Parameters
    ----------
    states : (N, T, 11) states at uniform 0.1 s steps (rear axle, global frame); for HC the
        logged history states followed by the 41 simulated ones.
    rules : v1.1 comfort or v2 history comfort.

    Returns
    -------
    (N,) bool.
    """
    n = states.shape[-2]
    acceleration_window = n if rules is ComfortRules.v1 else ACCELERATION_WINDOW
    jerk_window = n if rules is ComfortRules.v1 else JERK_WINDOW_V2
    ax = states[..., StateIndex.ACCELERATION_X] if rules is ComfortRules.v1 else _centre_acceleration_x(states, vehicle)
    ay = states[..., StateIndex.ACCELERATION_Y]
    heading = _unwrap(states[..., StateIndex.HEADING])
    checks = (
        _within(_smooth(ax, acceleration_window), LON_ACCELERATION_BOUNDS),
        _within(_smooth(ay, acceleration_window), LAT_ACCELERATION_BOUNDS),
        _within(
            _derivative(_smooth(_magnitude(states), ACCELERATION_WINDOW), jerk_window, poly=2, order=1),
            JERK_MAGNITUDE_BOUNDS,
        ),
        _within(_derivative(_smooth(ax, ACCELERATION_WINDOW), jerk_window, poly=2, order=1), LON_JERK_BOUNDS),
        _within(_derivative(heading, YAW_WINDOW, poly=3, order=2), YAW_ACCELERATION_BOUNDS),
        _within(_derivative(heading, YAW_WINDOW, poly=2, order=1), YAW_RATE_BOUNDS),
    )
    ok: NDArray[np.bool_] = np.logical_and.reduce(checks)
    return ok


def _rms(values: NDArray[np.float64]) -> NDArray[np.float64]:
    rms: NDArray[np.float64] = np.sqrt(np.mean(values**2, axis=-1))
    return rms


def extended_comfort(current: NDArray[np.float64], previous: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Two-frame extended comfort (EC) between consecutive frames' simulated trajectories.

    ``scene_aggregator.py::_compute_two_frame_comfort`` compares the overlapping 3.6 s:
    ``current[:, :-5]`` against ``previous[:, 5:]``; ``ego_is_two_frame_extended_comfort``
    then takes the RMS over time of the differences of four signals (acceleration magnitude
    smoothed with window 8; its derivative with window 15; yaw rate and yaw acceleration with
    window 5, poly 2) and requires each ``<=`` its limit.

    Parameters
    ----------
    current, previous : (N, 41, 11) simulated states of a frame and of the frame 0.5 s earlier.

    Returns
    -------
    (N,) bool.
    """
    a, b = current[:, :-EC_OVERLAP], previous[:, EC_OVERLAP:]

    def features(states: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        acceleration = _smooth(_magnitude(states), ACCELERATION_WINDOW)
        heading = _unwrap(states[..., StateIndex.HEADING])
        return (
            acceleration,
            _derivative(acceleration, JERK_WINDOW_V2, poly=2, order=1),
            _derivative(heading, YAW_WINDOW, poly=2, order=1),
            _derivative(heading, YAW_WINDOW, poly=2, order=2),
        )

    limits = (EC_ACCELERATION_LIMIT, EC_JERK_LIMIT, EC_YAW_RATE_LIMIT, EC_YAW_ACCELERATION_LIMIT)
    within_limits = [_rms(fa - fb) <= limit for fa, fb, limit in zip(features(a), features(b), limits)]
    ok: NDArray[np.bool_] = np.logical_and.reduce(within_limits)
    return ok
