"""10 Hz object boxes from 2 Hz keyframes with StateInterpolator semantics."""

from __future__ import annotations

import numpy as np

from cmmi_bench.metrics.navsim.observation import interpolate_keyframes, overlapping_at_start


def _track(xs, present, heading=None, speed=None):
    k = len(xs)
    boxes = np.zeros((1, k, 1, 5))
    boxes[0, :, 0, 0] = xs
    boxes[0, :, 0, 2] = 0.0 if heading is None else heading
    boxes[0, :, 0, 3:] = (4.0, 2.0)
    velocity = np.zeros((1, k, 1, 2))
    velocity[0, :, 0, 0] = 0.0 if speed is None else speed
    return boxes, velocity, np.asarray(present, bool).reshape(1, k, 1)


def test_linear_interpolation_inside_the_seen_span():
    xs = np.arange(11) * 5.0
    present = np.zeros(11, bool)
    present[2:5] = True  # 1.0, 1.5, 2.0 s
    obs = interpolate_keyframes(*_track(xs, present), np.ones((1, 1), bool), horizon_s=5.0)
    assert obs.boxes.shape == (1, 51, 1, 5)
    assert obs.present[0, :, 0].nonzero()[0].tolist() == list(range(10, 21))
    np.testing.assert_allclose(obs.boxes[0, 10:21, 0, 0], 10.0 + np.arange(11) * 1.0, atol=1e-9)


def test_missing_keyframe_is_bridged():
    xs = np.arange(11) * 5.0
    xs[3] = 999.0  # never used: absent
    present = np.ones(11, bool)
    present[3] = False
    obs = interpolate_keyframes(*_track(xs, present), np.ones((1, 1), bool), horizon_s=5.0)
    assert obs.present[0, :, 0].all()
    np.testing.assert_allclose(obs.boxes[0, 15, 0, 0], 15.0, atol=1e-9)  # between 1.0 s (10 m) and 2.0 s (20 m)


def test_single_keyframe_track_is_in_every_frame_unchanged():
    xs = np.full(11, 7.0)
    present = np.zeros(11, bool)
    present[6] = True  # seen only at 3.0 s
    obs = interpolate_keyframes(*_track(xs, present, heading=4.0, speed=3.0), np.ones((1, 1), bool), horizon_s=5.0)
    assert obs.present[0, :, 0].all()
    assert np.all(obs.boxes[0, :, 0, 2] == 4.0)  # not even wrapped: the original object
    assert obs.first_speed[0, 0] == 3.0


def test_heading_interpolates_across_pi_and_first_seen_state():
    headings = np.array([3.0, -3.0] + [-3.0] * 9)  # +0.283 rad turn through pi
    present = np.zeros(11, bool)
    present[:2] = True
    obs = interpolate_keyframes(
        *_track(np.zeros(11), present, heading=headings, speed=np.arange(11.0)), np.ones((1, 1), bool), 5.0
    )
    # unwrapped knots 3.0 and 2 pi - 3.0; linear in between, then wrapped with atan2
    for frame in (2, 4):
        unwrapped = 3.0 + frame / 5 * (2 * np.pi - 6.0)
        assert np.isclose(obs.boxes[0, frame, 0, 2], np.arctan2(np.sin(unwrapped), np.cos(unwrapped)), atol=1e-12)
    assert obs.boxes[0, 4, 0, 2] < 0 < obs.boxes[0, 2, 0, 2]  # crossed pi on the short arc
    assert np.isclose(abs(obs.boxes[0, 5, 0, 2]), 3.0)
    assert obs.first_heading[0, 0] == 3.0 and obs.first_speed[0, 0] == 0.0
    assert not obs.present[0, 6:, 0].any()


def test_horizon_v2_has_41_frames():
    obs = interpolate_keyframes(*_track(np.arange(11) * 1.0, np.ones(11, bool)), np.ones((1, 1), bool), horizon_s=4.0)
    assert obs.boxes.shape[1] == 41 and obs.present[0, :, 0].all()


def test_overlapping_at_start():
    boxes, velocity, present = _track(np.full(11, 2.0), np.ones(11, bool))
    obs = interpolate_keyframes(boxes, velocity, present, np.ones((1, 1), bool), 5.0)
    ego = np.array([[1.461, 0.0, 0.0, 5.176, 2.297]])  # the Pacifica at the origin
    assert overlapping_at_start(obs, ego).tolist() == [[True]]
    assert overlapping_at_start(obs, ego + [20.0, 0, 0, 0, 0]).tolist() == [[False]]
