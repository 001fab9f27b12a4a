"""An 8-pose 2 Hz trajectory as the 41 reference poses the LQR tracker follows.

This is ``navsim/evaluate/pdm_score.py`` (``transform_trajectory`` +
``get_trajectory_as_array``) on top of nuPlan's ``InterpolatedTrajectory``:

* the poses go from the ego rear-axle frame to the global frame through nuPlan's
  ``relative_to_absolute_poses`` (3x3 homogeneous matrices; the heading is
  ``atan2(m10, m00)`` of the product);
* the knots are the initial ego state at ``t0_us`` plus the 8 poses at
  ``int((k*0.5 + 0.5 + t0_s) * 1e6)`` µs (nuPlan ``_get_fixed_timesteps`` then ``TimePoint(int(t*1e6))``);
* the 41 sample times are ``int((arange(0, 4.1, 0.1)[j] + t0_s) * 1e6)`` µs clipped to the knots'
  span, ``t0_s = t0_us * 1e-6`` (``TimePoint.time_s``); the truncating ``int`` can shift a sample by 1 µs;
* x and y are interpolated linearly as scipy's ``interp1d`` does (the right knot of the
  segment found with ``searchsorted(side='left')``, so a sample on a knot is computed from the
  segment that ends there); the heading is ``np.unwrap``-ed over the 9 knots, interpolated the
  same way and wrapped by nuPlan's ``principal_value`` (``AngularInterpolator``).

Only the poses matter downstream: the tracker ignores the reference's velocities and
accelerations (``batch_lqr.py``).

Examples
--------
>>> import numpy as np
>>> poses = np.stack([np.arange(1, 9) * 2.5, np.zeros(8), np.zeros(8)], axis=-1)[None, None]
>>> ref = reference_poses(np.zeros((1, 3)), poses, np.array([0]))
>>> ref.shape, ref[0, 0, [0, 20, 40], 0].round(9).tolist()
((1, 1, 41, 3), [0.0, 10.0, 20.0])
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.metrics.navsim.state import NUM_STATES, STEP_S

#: The agent's trajectory: 8 poses at 0.5 s (``TrajectorySampling(time_horizon=4, interval_length=0.5)``).
TRAJECTORY_POSES = 8
TRAJECTORY_INTERVAL_S = 0.5


def principal_value(angle: NDArray[np.float64]) -> NDArray[np.float64]:
    """nuPlan ``principal_value``: wrap to [-pi, pi) as ``(a + pi) % 2pi - pi``."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


def relative_to_absolute(origin: NDArray[np.float64], poses: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses in the frame of ``origin`` moved to ``origin``'s parent frame.

    Parameters
    ----------
    origin : (B, 3) x, y, heading of the frame (global rear axle).
    poses : (B, ..., 3) x, y, heading relative to ``origin``.

    Returns
    -------
    (B, ..., 3) global poses, heading in (-pi, pi].
    """
    extra = (slice(None),) + (None,) * (poses.ndim - 2)
    ox, oy, oh = (origin[extra + (i,)] for i in range(3))
    c, s = np.cos(oh), np.sin(oh)
    x, y, h = poses[..., 0], poses[..., 1], poses[..., 2]
    rc, rs = np.cos(h), np.sin(h)
    # the entries of origin_matrix @ pose_matrix, summed in matmul's order
    m00 = c * rc + (-s) * rs
    m10 = s * rc + c * rs
    m02 = c * x + (-s) * y + ox
    m12 = s * x + c * y + oy
    return np.stack([m02, m12, np.arctan2(m10, m00)], axis=-1)


def knot_times_us(t0_us: NDArray[np.int64]) -> NDArray[np.float64]:
    """(B, 9) µs of the initial state and the 8 trajectory poses, as float64 (interp1d's x)."""
    t0_s = np.asarray(t0_us, dtype=np.int64) * 1e-6
    offsets = np.arange(0.0, TRAJECTORY_POSES * TRAJECTORY_INTERVAL_S, TRAJECTORY_INTERVAL_S) + TRAJECTORY_INTERVAL_S
    knots = np.trunc((offsets[None, :] + t0_s[:, None]) * 1e6).astype(np.int64)
    return np.concatenate([np.asarray(t0_us, dtype=np.int64)[:, None], knots], axis=1).astype(np.float64)


def sample_times_us(t0_us: NDArray[np.int64], knots_us: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, 41) µs at which ``get_trajectory_as_array`` samples, clipped to the knots' span."""
    t0_s = np.asarray(t0_us, dtype=np.int64) * 1e-6
    offsets = np.arange(0.0, (NUM_STATES - 1) * STEP_S + STEP_S, STEP_S)
    times = np.trunc((offsets[None, :] + t0_s[:, None]) * 1e6).astype(np.int64).astype(np.float64)
    return np.clip(times, knots_us[:, :1], knots_us[:, -1:])


def interp1d_linear(x: NDArray[np.float64], y: NDArray[np.float64], x_new: NDArray[np.float64]) -> NDArray[np.float64]:
    """scipy ``interp1d(kind='linear')`` per row: ``x`` (B, K) increasing, ``y`` (B, ..., K), ``x_new`` (B, S).

    Returns (B, ..., S). ``x_new`` must lie within each row's ``[x[0], x[-1]]``.
    """
    # searchsorted(side='left') per row: the number of knots strictly before each sample
    idx = np.clip((x[:, None, :] < x_new[:, :, None]).sum(axis=-1), 1, x.shape[1] - 1)
    x_lo = np.take_along_axis(x, idx - 1, axis=1)
    x_hi = np.take_along_axis(x, idx, axis=1)
    extra = (slice(None),) + (None,) * (y.ndim - 2)
    gather = np.broadcast_to(idx[extra], y.shape[:-1] + idx.shape[-1:])
    y_lo = np.take_along_axis(y, gather - 1, axis=-1)
    y_hi = np.take_along_axis(y, gather, axis=-1)
    slope = (y_hi - y_lo) / (x_hi - x_lo)[extra]
    return slope * (x_new - x_lo)[extra] + y_lo


def reference_poses(
    initial_pose: NDArray[np.float64], trajectories: NDArray[np.float64], t0_us: NDArray[np.int64]
) -> NDArray[np.float64]:
    """The 41 reference poses (0 ... 4 s at 10 Hz) of 8-pose trajectories.

    Parameters
    ----------
    initial_pose : (B, 3) the ego's rear-axle x, y (m), heading (rad) at t0, global frame.
    trajectories : (B, P, 8, 3) poses at 0.5 ... 4.0 s in the ego rear-axle frame at t0.
    t0_us : (B,) integer timestamp of t0 in µs (only its sub-second digits change results).

    Returns
    -------
    (B, P, 41, 3) global rear-axle x, y, heading at t0 + 0.0, 0.1, ..., 4.0 s.
    """
    initial_pose = np.asarray(initial_pose, dtype=np.float64)
    trajectories = np.asarray(trajectories, dtype=np.float64)
    b, p = trajectories.shape[:2]
    absolute = relative_to_absolute(initial_pose, trajectories)  # (B, P, 8, 3)
    knots = np.concatenate([np.broadcast_to(initial_pose[:, None, None, :], (b, p, 1, 3)), absolute], axis=2)
    knots_us = knot_times_us(t0_us)
    samples_us = sample_times_us(t0_us, knots_us)
    xy = interp1d_linear(knots_us, np.moveaxis(knots[..., :2], 2, -1), samples_us)  # (B, P, 2, 41)
    heading = interp1d_linear(knots_us, np.unwrap(knots[..., 2], axis=-1), samples_us)  # (B, P, 41)
    return np.concatenate([np.moveaxis(xy, -2, -1), principal_value(heading)[..., None]], axis=-1)
