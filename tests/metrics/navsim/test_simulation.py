"""LQR tracker + kinematic bicycle: analytically known roll-outs and the model's quirks."""

from __future__ import annotations

import numpy as np

from cmmi_bench.metrics.navsim.simulation import BICYCLE_STEP_S, propagate, simulate
from cmmi_bench.metrics.navsim.state import StateIndex as S
from cmmi_bench.metrics.navsim.state import initial_state_array

WHEEL_BASE = 3.089  # nuPlan Pacifica


def _start(speed: float, heading: float = 0.0) -> np.ndarray:
    return initial_state_array(np.array([[0.0, 0.0, heading]]), np.array([[speed, 0.0]]), np.zeros((1, 2)))


def test_bicycle_step_is_the_timepoint_difference():
    # pdm_simulator.py integrates over TimeDuration(100000 us).time_s, not over 0.1
    assert BICYCLE_STEP_S == 100000 * 1e-6 != 0.1


def test_straight_constant_speed_trajectory_is_tracked_exactly():
    speed = 5.0
    reference = np.zeros((1, 1, 41, 3))
    reference[..., 0] = speed * 0.1 * np.arange(41)
    states = simulate(_start(speed), reference)[0, 0]
    # zero tracking error: zero acceleration and steering; Euler steps of speed * dt_bicycle
    np.testing.assert_allclose(states[:, S.VELOCITY_X], speed, atol=1e-9)
    np.testing.assert_allclose(states[:, S.X], speed * BICYCLE_STEP_S * np.arange(41), atol=1e-8)
    np.testing.assert_allclose(states[:, [S.Y, S.HEADING, S.STEERING_ANGLE]], 0.0, atol=1e-12)


def test_stopped_ego_stays_stopped():
    states = simulate(_start(0.0, heading=0.7), np.tile([0.0, 0.0, 0.7], (1, 1, 41, 1)))[0, 0]
    # both speeds <= 0.2 m/s: the stopping P controller, a = -0.5 (0 - 0) = 0, steering rate 0
    assert np.array_equal(states[:, :2], np.zeros((41, 2)))
    # heading re-wrapped by principal_value each step: equal up to its rounding
    np.testing.assert_allclose(states[:, S.HEADING], 0.7, rtol=0, atol=1e-15)
    assert np.all(states[:, S.VELOCITY_X] == 0.0)


def test_stopping_controller_and_acceleration_lag():
    # v = 0.1 m/s, stationary reference: v_ref = 0, both <= 0.2 -> a_cmd = -0.5 * (0.1 - 0)
    states = simulate(_start(0.1), np.zeros((1, 1, 41, 3)))[0, 0]
    dt = BICYCLE_STEP_S
    lagged = dt / (dt + 0.2) * (-0.05 - 0.0) + 0.0
    assert np.isclose(states[1, S.ACCELERATION_X], lagged, rtol=0, atol=1e-15)
    assert np.isclose(states[1, S.VELOCITY_X], 0.1 + lagged * dt, rtol=0, atol=1e-15)
    assert states[1, S.STEERING_ANGLE] == 0.0


def test_first_order_lag_formula():
    state = np.zeros((1, 11))
    state[0, S.VELOCITY_X] = 2.0
    out = propagate(state, np.array([1.0]), np.array([1.0]), dt=0.1)
    # a <- a + dt/(dt + 0.2) (a_cmd - a); delta <- delta + dt/(dt + 0.05) (delta + dt*rate - delta)
    assert np.isclose(out[0, S.ACCELERATION_X], 0.1 / 0.3, rtol=0, atol=1e-15)
    steer = 0.1 / 0.15 * 0.1
    assert np.isclose(out[0, S.STEERING_ANGLE], steer, rtol=0, atol=1e-15)
    assert np.isclose(out[0, S.STEERING_RATE], steer / 0.1, rtol=0, atol=1e-12)
    assert np.isclose(out[0, S.VELOCITY_X], 2.0 + 0.1 / 0.3 * 0.1, rtol=0, atol=1e-15)
    # x uses the old speed and heading; vy and ay are zero in the kinematic model
    assert np.isclose(out[0, S.X], 0.2, rtol=0, atol=1e-15)
    assert out[0, S.VELOCITY_Y] == 0.0 and out[0, S.ACCELERATION_Y] == 0.0
    # yaw rate from the *new* speed and steering angle, yaw acceleration its difference / dt
    yaw_rate = out[0, S.VELOCITY_X] * np.tan(steer) / WHEEL_BASE
    assert np.isclose(out[0, S.ANGULAR_VELOCITY], yaw_rate, rtol=0, atol=1e-15)
    assert np.isclose(out[0, S.ANGULAR_ACCELERATION], yaw_rate / 0.1, rtol=0, atol=1e-12)


def test_heading_rate_uses_the_old_steering_angle():
    state = np.zeros((2, 11))
    state[:, S.VELOCITY_X] = 10.0
    state[:, S.STEERING_ANGLE] = 0.1
    out = propagate(state, np.zeros(2), np.array([0.0, 3.0]), dt=0.1)
    # the heading moves by v tan(delta_old) / L * dt whatever the steering command
    expected = 10.0 * np.tan(0.1) / WHEEL_BASE * 0.1
    np.testing.assert_allclose(out[:, S.HEADING], expected, rtol=0, atol=1e-15)
    assert out[1, S.STEERING_ANGLE] > out[0, S.STEERING_ANGLE]


def test_steering_is_clipped_and_heading_wrapped():
    state = np.zeros((1, 11))
    state[0, S.STEERING_ANGLE] = np.pi / 3
    state[0, S.HEADING] = np.pi - 1e-3
    state[0, S.VELOCITY_X] = 10.0
    out = propagate(state, np.zeros(1), np.array([100.0]), dt=0.1)
    assert out[0, S.STEERING_ANGLE] == np.pi / 3
    assert -np.pi <= out[0, S.HEADING] < 0  # crossed +pi, wrapped by principal_value


def test_feasible_curve_is_tracked_within_tolerance():
    # a 5 m/s arc of radius 40 m, starting on it with the matching heading
    speed, radius = 5.0, 40.0
    angle = speed * 0.1 * np.arange(41) / radius
    reference = np.stack([radius * np.sin(angle), radius * (1 - np.cos(angle)), angle], axis=-1)[None, None]
    states = simulate(_start(speed), reference)[0, 0]
    position_error = np.hypot(*(states[:, :2] - reference[0, 0, :, :2]).T)
    assert position_error.max() < 0.5  # metres, over 4 s
    assert np.abs(states[:, S.VELOCITY_X] - speed).max() < 0.5


def test_batch_rows_are_independent():
    speed = np.array([3.0, 8.0])
    reference = np.zeros((2, 2, 41, 3))
    reference[..., 0] = speed[:, None, None] * 0.1 * np.arange(41)
    reference[:, 1, :, 1] = 0.02 * np.arange(41) ** 1.5
    starts = initial_state_array(np.zeros((2, 3)), np.column_stack([speed, np.zeros(2)]), np.zeros((2, 2)))
    together = simulate(starts, reference)
    alone = simulate(starts[1:], reference[1:, ::-1])
    np.testing.assert_array_equal(together[1, 1], alone[0, 0])
