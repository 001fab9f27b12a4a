"""Closed-loop roll-out of reference poses: NAVSIM's batched LQR tracker and kinematic bicycle.

A vectorised re-implementation of ``PDMSimulator.simulate_proposals``
(``navsim/planning/simulation/planner/pdm_planner/simulation/pdm_simulator.py``), batched
over scenes *and* proposals: 40 steps of 0.1 s, each a tracker command followed by one
bicycle-model step for every trajectory at once.

Tracker (``batch_lqr.py``, ``batch_lqr_utils.py``, a port of nuPlan's ``LQRTracker``)
    * The reference velocity (40 values) and curvature (40 values) profiles are regularised
      least-squares fits to the 41 reference poses (jerk penalty 1e-4, curvature-rate penalty
      1e-2, initial-curvature penalty 1e-10). The "jerk" penalty is, as navsim builds its
      difference matrix, a ridge penalty on the accelerations (:func:`_jerk_penalty_matrix`).
    * At step k the look-ahead index is ``min(k + 10, 39)`` (the profile has 40 entries, so
      the last usable index is 39); the curvature window is ``curvature[k:idx]`` padded with
      ``curvature[idx]``.
    * Both the look-ahead reference speed and the current speed <= 0.2 m/s: a P controller
      ``a = -0.5 (v - v_ref)`` with zero steering rate.
    * Otherwise a one-step longitudinal LQR (q = 10, r = 1, acceleration held for 10 steps)
      and a lateral LQR on [lateral error, heading error, steering angle] (Q = diag(1, 10, 0),
      R = 1) over the 10-step linearised dynamics; the heading and steering entries of the
      zero-input error are wrapped with ``atan2(sin, cos)``.
    * The tracking error is measured against the reference pose at the current index;
      the current speed is the state's ``vx``.

Motion model (``batch_kinematic_bicycle.py``)
    * Commands pass a first-order lag: ``a <- a + dt/(dt + 0.2) (a_cmd - a)`` and
      ``delta <- delta + dt/(dt + 0.05) (delta + dt*steer_rate_cmd - delta)``.
    * Explicit Euler at the rear axle; the heading rate uses the *old* steering angle
      (``v tan(delta_old) / L``) while x, y use the old heading and speed; the new speed is
      ``v + a_lagged dt``; heading through ``principal_value``; steering clipped to ±pi/3.
    * ``vy = ay = 0``; ``yaw rate = v_new tan(delta_new) / L``; ``yaw acc = Δyaw rate / dt``.

Examples
--------
>>> import numpy as np
>>> from cmmi_bench.metrics.navsim.state import initial_state_array
>>> init = initial_state_array(np.zeros((1, 3)), np.array([[5.0, 0.0]]), np.zeros((1, 2)))
>>> ref = np.zeros((1, 1, 41, 3)); ref[..., 0] = 5.0 * 0.1 * np.arange(41)
>>> out = simulate(init, ref)
>>> out.shape, bool(np.abs(out[0, 0, :, 0] - ref[0, 0, :, 0]).max() < 1e-6)
((1, 1, 41, 11), True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.metrics.navsim.footprint import PACIFICA, VehicleParameters
from cmmi_bench.metrics.navsim.interpolation import principal_value
from cmmi_bench.metrics.navsim.state import NUM_STEPS, STATE_SIZE, STEP_S, StateIndex

#: The bicycle model integrates over ``TimeDuration.time_s`` of a 100 000 µs step, which is
#: ``100000 * 1e-6 = 0.09999999999999999``, not 0.1 (``pdm_simulator.py`` passes the difference
#: of two ``TimePoint``s); the tracker discretises with the plain 0.1 s interval.
BICYCLE_STEP_S = 100_000 * 1e-6
_FIT_CHUNK = 256


@dataclass(frozen=True, slots=True)
class TrackerParameters:
    """``BatchLQRTracker`` defaults."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_proportional_gain: float = 0.5
    stopping_velocity: float = 0.2


@dataclass(frozen=True, slots=True)
class BicycleParameters:
    """``BatchKinematicBicycleModel`` defaults."""

    max_steering_angle: float = np.pi / 3
    accel_time_constant: float = 0.2
    steering_angle_time_constant: float = 0.05


def normalize_angle(angle: NDArray[np.float64]) -> NDArray[np.float64]:
    """navsim ``normalize_angle``: ``atan2(sin a, cos a)``."""
    return np.arctan2(np.sin(angle), np.cos(angle))


def _integrate_profile(
    initial: NDArray[np.float64], derivatives: NDArray[np.float64], dt: float
) -> NDArray[np.float64]:
    """(N,) initial value and (N, M) derivatives -> (N, M+1) profile by cumulative Euler steps."""
    steps = np.cumsum(derivatives * dt, axis=-1)
    profile: NDArray[np.float64] = initial[:, None] + np.concatenate([np.zeros_like(initial)[:, None], steps], axis=-1)
    return profile


def _regularised_least_squares(
    a: NDArray[np.float64], penalty: NDArray[np.float64], y: NDArray[np.float64]
) -> NDArray[np.float64]:
    """argmin ||y - A x||^2 + x^T P x per batch row.

    The original multiplies by ``pinv(A^T A + P)``; that matrix is symmetric positive
    definite (A has full column rank or P is definite), so its pseudo-inverse is its inverse
    and a linear solve gives the same solution up to rounding, about 20x faster than the SVD.
    """
    a_t = np.swapaxes(a, -1, -2)
    return np.linalg.solve(a_t @ a + penalty, np.einsum("bij,bj->bi", a_t, y)[..., None])[..., 0]


def _jerk_penalty_matrix(unknowns: int) -> NDArray[np.float64]:
    """R^T R of the velocity fit's regulariser, R (unknowns - 2, unknowns) over [v0, a_0 .. a_{m-2}].

    The intent is R x = [a_1 - a_0, a_2 - a_1, ...] (a jerk penalty), but navsim's
    ``_make_banded_difference_matrix`` writes ``+eye`` into columns 1.. and then ``-eye`` into
    columns ..-1 of the same zero matrix, and the second write zeroes every +1 but the last row's.
    Its R is therefore ``-a_i`` in row i, plus ``+a_{i+1}`` in the last row only: a ridge penalty
    on the accelerations. The scores follow that matrix, so it is reproduced here.
    """
    rows = unknowns - 2
    r = np.zeros((rows, unknowns))
    r[np.arange(rows), np.arange(1, rows + 1)] = -1.0
    r[rows - 1, rows + 1] = 1.0
    return r.T @ r


def fit_velocity_curvature(
    poses: NDArray[np.float64], params: TrackerParameters = TrackerParameters(), dt: float = STEP_S
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Velocity and curvature profiles of reference poses.

    Parameters
    ----------
    poses : (N, T, 3) reference x, y, heading at ``dt`` spacing.

    Returns
    -------
    velocity, curvature : (N, T - 1) m/s and 1/m at the first T - 1 poses.
    """
    n, t, _ = poses.shape
    m = t - 1
    displacement = np.diff(poses, axis=1)
    xy = displacement[..., :2].reshape(n, 2 * m)  # [dx0, dy0, dx1, dy1, ...]
    dheading = normalize_angle(displacement[..., 2])

    # displacement_i = (v0 + sum_{j<i} a_j dt) dt (cos h_i, sin h_i); unknowns [v0, a_0 .. a_{m-2}]
    direction = np.empty((n, 2 * m))
    direction[:, 0::2] = np.cos(poses[:, :-1, 2])
    direction[:, 1::2] = np.sin(poses[:, :-1, 2])
    later = np.repeat(np.triu(np.ones((m, m), dtype=bool), k=1), 2, axis=0)  # a_j for j >= i: no part of displacement i
    a = np.where(later, 0.0, (direction * dt**2)[..., None])
    a[..., 0] = direction * dt
    x = _regularised_least_squares(a, params.jerk_penalty * np.broadcast_to(_jerk_penalty_matrix(m), (n, m, m)), xy)
    velocity = _integrate_profile(x[:, 0], x[:, 1:], dt)  # (N, m)

    # dheading_i = v_i dt (k0 + sum_{j<i} kr_j dt); unknowns [k0, kr_0 .. kr_{m-2}]
    tri = np.tri(m)
    c = np.empty((n, m, m))
    c[:, 0, 1:] = tri[0, 1:]
    c[:, 1:, 1:] = tri[1:, 1:] * (velocity * dt**2)[:, 1:, None]
    c[:, :, 0] = velocity * dt
    penalty = params.curvature_rate_penalty * np.eye(m)
    penalty[0, 0] = params.initial_curvature_penalty
    k = _regularised_least_squares(c, np.broadcast_to(penalty, (n, m, m)), dheading)
    curvature = _integrate_profile(k[:, 0], k[:, 1:], dt)
    return velocity, curvature


def _lateral_steering_rate(
    lateral_state: NDArray[np.float64],
    velocity_profile: NDArray[np.float64],
    curvature_profile: NDArray[np.float64],
    params: TrackerParameters,
    wheel_base: float,
    dt: float,
) -> NDArray[np.float64]:
    """One-step lateral LQR: (N, 3) state, (N, H) velocity and curvature -> (N,) steering rate.

    The horizon's transitions are products of ``I + v dt E01 + (v dt / L) E12`` (lateral
    error, heading error, steering angle), so they are applied row by row here: the same
    sums as the matrix products without their terms that are exact zeros.
    """
    n = lateral_state.shape[0]
    # columns 0-2: the transition matrix, 3: the control vector, 4: the affine term; the
    # rows of all five are updated alike, so they are stacked (row, column, trajectory) and
    # updated at once
    stacked = np.zeros((3, 5, n))
    for i in range(3):
        stacked[i, i] = 1.0
    for h in range(params.tracking_horizon):
        alpha = velocity_profile[:, h] * dt
        beta = alpha / wheel_base
        # rows 0 and 1 of step @ M: M0 + alpha M1 and M1 + beta M2; row 2 is unchanged
        stacked[0] += alpha * stacked[1]
        stacked[1] += beta * stacked[2]
        stacked[2, 3] += dt
        stacked[1, 4] += -velocity_profile[:, h] * curvature_profile[:, h] * dt
    by_trajectory = np.moveaxis(stacked, -1, 0)  # (N, 3, 5)
    transition = np.ascontiguousarray(by_trajectory[:, :, :3])
    control = np.ascontiguousarray(by_trajectory[:, :, 3:4])
    affine = by_trajectory[:, :, 4]
    error = np.einsum("bij,bj->bi", transition, lateral_state) + affine
    error[:, 1:] = normalize_angle(error[:, 1:])
    bt_q = np.swapaxes(control, 1, 2) * np.asarray(params.q_lateral)[None, None, :]  # (N, 1, 3), Q diagonal
    gain = -1.0 / (np.einsum("bij,bji->bi", bt_q, control) + params.r_lateral)
    steering_rate: NDArray[np.float64] = (gain * np.einsum("bij,bj->bi", bt_q, error))[:, 0]
    return steering_rate


def track(
    states: NDArray[np.float64],
    reference: NDArray[np.float64],
    velocity: NDArray[np.float64],
    curvature: NDArray[np.float64],
    step: int,
    params: TrackerParameters = TrackerParameters(),
    wheel_base: float = PACIFICA.wheel_base,
    dt: float = STEP_S,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """LQR commands at simulation step ``step``.

    Parameters
    ----------
    states : (N, 11) current simulated states.
    reference : (N, 41, 3) reference poses.
    velocity, curvature : (N, 40) profiles from :func:`fit_velocity_curvature`.

    Returns
    -------
    acceleration (N,) m/s^2 and steering rate (N,) rad/s commands.
    """
    horizon = params.tracking_horizon
    current = reference[:, step]
    dx = states[:, StateIndex.X] - current[:, 0]
    dy = states[:, StateIndex.Y] - current[:, 1]
    lateral_state = np.stack(
        [
            -dx * np.sin(current[:, 2]) + dy * np.cos(current[:, 2]),
            normalize_angle(states[:, StateIndex.HEADING] - current[:, 2]),
            states[:, StateIndex.STEERING_ANGLE],
        ],
        axis=-1,
    )
    speed = states[:, StateIndex.VELOCITY_X]

    look_ahead = min(step + horizon, velocity.shape[1] - 1)
    reference_speed = velocity[:, look_ahead]
    curvature_window = np.empty((len(states), horizon))
    length = look_ahead - step
    curvature_window[:, :length] = curvature[:, step:look_ahead]
    curvature_window[:, length:] = curvature[:, look_ahead, None]

    acceleration = np.zeros(len(states))
    steering_rate = np.zeros(len(states))
    stop = (reference_speed <= params.stopping_velocity) & (speed <= params.stopping_velocity)
    acceleration[stop] = -params.stopping_proportional_gain * (speed[stop] - reference_speed[stop])

    go = ~stop
    b = horizon * dt  # speed after the horizon = v + (H dt) a
    error = speed[go] - reference_speed[go]
    acceleration[go] = (
        -1.0 / (b * params.q_longitudinal * b + params.r_longitudinal) * b * params.q_longitudinal * error
    )
    speed_profile = _integrate_profile(speed[go], np.repeat(acceleration[go, None], horizon, axis=-1), dt)[:, :horizon]
    steering_rate[go] = _lateral_steering_rate(
        lateral_state[go], speed_profile, curvature_window[go], params, wheel_base, dt
    )
    return acceleration, steering_rate


def propagate(
    states: NDArray[np.float64],
    acceleration_command: NDArray[np.float64],
    steering_rate_command: NDArray[np.float64],
    bicycle: BicycleParameters = BicycleParameters(),
    wheel_base: float = PACIFICA.wheel_base,
    dt: float = BICYCLE_STEP_S,
) -> NDArray[np.float64]:
    """One kinematic-bicycle step: (N, 11) states and (N,) commands -> (N, 11) next states."""
    S = StateIndex
    accel = states[:, S.ACCELERATION_X]
    steer = states[:, S.STEERING_ANGLE]
    ideal_steer = dt * steering_rate_command + steer
    lagged_accel = dt / (dt + bicycle.accel_time_constant) * (acceleration_command - accel) + accel
    lagged_steer = dt / (dt + bicycle.steering_angle_time_constant) * (ideal_steer - steer) + steer
    lagged_steer_rate = (lagged_steer - steer) / dt

    speed = states[:, S.VELOCITY_X]
    heading = states[:, S.HEADING]
    out = states.copy()
    out[:, S.X] = states[:, S.X] + speed * np.cos(heading) * dt
    out[:, S.Y] = states[:, S.Y] + speed * np.sin(heading) * dt
    # the heading rate uses the steering angle *before* this step's lag update (get_state_dot
    # reads the propagating state, whose steering angle is still the old one)
    out[:, S.HEADING] = principal_value(heading + speed * np.tan(steer) / wheel_base * dt)
    out[:, S.VELOCITY_X] = speed + lagged_accel * dt
    out[:, S.VELOCITY_Y] = 0.0
    out[:, S.STEERING_ANGLE] = np.clip(
        steer + lagged_steer_rate * dt, -bicycle.max_steering_angle, bicycle.max_steering_angle
    )
    out[:, S.ANGULAR_VELOCITY] = out[:, S.VELOCITY_X] * np.tan(out[:, S.STEERING_ANGLE]) / wheel_base
    out[:, S.ACCELERATION_X] = lagged_accel
    out[:, S.ACCELERATION_Y] = 0.0
    out[:, S.ANGULAR_ACCELERATION] = (out[:, S.ANGULAR_VELOCITY] - states[:, S.ANGULAR_VELOCITY]) / dt
    out[:, S.STEERING_RATE] = lagged_steer_rate
    return out


def simulate(
    initial_states: NDArray[np.float64],
    reference: NDArray[np.float64],
    vehicle: VehicleParameters = PACIFICA,
    tracker: TrackerParameters = TrackerParameters(),
    bicycle: BicycleParameters = BicycleParameters(),
) -> NDArray[np.float64]:
    """Track reference poses with the LQR controller and roll out the bicycle model.

    Parameters
    ----------
    initial_states : (B, 11) ego state at t0 (rear axle, global frame, SI units).
    reference : (B, P, 41, 3) reference x, y, heading at 0.0 ... 4.0 s (10 Hz), global frame.

    Returns
    -------
    (B, P, 41, 11) simulated states; index 0 is the initial state.
    """
    b, p, t, _ = reference.shape
    flat_reference = np.ascontiguousarray(reference, dtype=np.float64).reshape(b * p, t, 3)
    # the (N, 80, 40) least-squares systems are fitted in chunks to stay in cache
    fits = [fit_velocity_curvature(flat_reference[i : i + _FIT_CHUNK], tracker) for i in range(0, b * p, _FIT_CHUNK)]
    velocity = np.concatenate([fit[0] for fit in fits]) if fits else np.zeros((0, t - 1))
    curvature = np.concatenate([fit[1] for fit in fits]) if fits else np.zeros((0, t - 1))
    states = np.empty((b * p, t, STATE_SIZE))
    states[:, 0] = np.repeat(np.asarray(initial_states, dtype=np.float64), p, axis=0)
    for step in range(NUM_STEPS):
        acceleration, steering_rate = track(
            states[:, step], flat_reference, velocity, curvature, step, tracker, vehicle.wheel_base
        )
        states[:, step + 1] = propagate(states[:, step], acceleration, steering_rate, bicycle, vehicle.wheel_base)
    return states.reshape(b, p, t, STATE_SIZE)
