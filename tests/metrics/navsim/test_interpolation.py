"""8-pose trajectory -> 41 reference poses: frames, µs timestamps, linear and angular interpolation."""

from __future__ import annotations

import numpy as np

from cmmi_bench.metrics.navsim.interpolation import (
    knot_times_us,
    reference_poses,
    relative_to_absolute,
    sample_times_us,
)


def test_relative_to_absolute_pose():
    out = relative_to_absolute(np.array([[1.0, 2.0, np.pi / 2]]), np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, np.pi / 2]]]))
    np.testing.assert_allclose(out[0], [[1.0, 3.0, np.pi / 2], [0.0, 2.0, np.pi]], atol=1e-12)


def test_timestamps_follow_the_int_conversion():
    # a realistic nuPlan t0 where float64 seconds lose the microseconds
    t0 = 1_630_000_000_700_000
    t0_s = t0 * 1e-6
    knots = [t0] + [int((k * 0.5 + 0.5 + t0_s) * 1e6) for k in range(8)]
    samples = [min(max(int((x + t0_s) * 1e6), knots[0]), knots[-1]) for x in np.arange(0.0, 4.0 + 0.1, 0.1)]
    got_knots = knot_times_us(np.array([t0]))[0]
    got_samples = sample_times_us(np.array([t0]), got_knots[None])[0]
    assert got_knots.tolist() == [float(k) for k in knots]
    assert got_samples.tolist() == [float(s) for s in samples]
    # the truncation really moves samples off the 100 ms grid (and the first one is clipped to t0)
    assert samples[0] == t0 and samples[1] == t0 + 100_000 - 1


def test_straight_line_is_interpolated_linearly():
    poses = np.stack([np.arange(1, 9) * 2.0, np.zeros(8), np.zeros(8)], axis=-1)  # 4 m/s
    out = reference_poses(np.array([[10.0, -3.0, 0.0]]), poses[None, None], np.array([0]))[0, 0]
    assert out.shape == (41, 3)
    np.testing.assert_allclose(out[:, 0], 10.0 + 0.4 * np.arange(41), atol=1e-9)
    np.testing.assert_allclose(out[:, 1:], [[-3.0, 0.0]] * 41, atol=1e-12)


def test_rotated_origin_and_timestamp_offset():
    # origin heading pi/2: forward is +y; t0 with µs digits shifts samples by < 1e-5 of a segment
    poses = np.stack([np.arange(1, 9) * 1.0, np.zeros(8), np.zeros(8)], axis=-1)
    out = reference_poses(np.array([[0.0, 0.0, np.pi / 2]]), poses[None, None], np.array([1_630_000_000_700_000]))[0, 0]
    np.testing.assert_allclose(out[:, 1], 0.2 * np.arange(41), atol=1e-4)
    np.testing.assert_allclose(out[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(out[:, 2], np.pi / 2, atol=1e-12)


def test_heading_is_unwrapped_across_pi():
    # ego heading 3.0 rad turning left by 0.1 rad per pose: the global heading passes +pi
    headings = 0.1 * np.arange(1, 9)
    poses = np.stack([np.arange(1, 9) * 1.0, np.zeros(8), headings], axis=-1)
    out = reference_poses(np.array([[0.0, 0.0, 3.0]]), poses[None, None], np.array([0]))[0, 0]
    expected = np.interp(np.arange(41) * 0.1, np.arange(9) * 0.5, 3.0 + np.concatenate([[0.0], headings]))
    wrapped = (expected + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(out[:, 2], wrapped, atol=1e-9)
    assert expected.max() > np.pi and out[:, 2].min() < -3.0  # crossed and wrapped, no spin through 0
    assert np.all(np.abs(np.diff(np.unwrap(out[:, 2]))) < 0.03)
