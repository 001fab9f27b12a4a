"""Frame conventions: quaternions (w, x, y, z), yaw counter-clockwise, SE(2) round trips."""

import numpy as np
import pytest

from cmmi_bench.core import geometry as g


def test_yaw_quaternion_round_trip():
    yaw = np.linspace(-np.pi + 1e-9, np.pi - 1e-9, 101)
    np.testing.assert_allclose(g.yaw_from_quaternion(g.quaternion_from_yaw(yaw)), yaw, atol=1e-12)


def test_positive_yaw_turns_x_towards_y():
    # counter-clockwise: +90 degrees maps the forward axis onto the left axis
    r = g.quaternion_to_matrix(g.quaternion_from_yaw(np.pi / 2))
    np.testing.assert_allclose(r @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)


def test_matrix_quaternion_round_trip_random_rotations():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(g.matrix_to_quaternion(g.quaternion_to_matrix(q)), q, atol=1e-12)


def test_quaternion_multiply_composes_rotations():
    a, b = g.quaternion_from_yaw(0.3), g.quaternion_from_yaw(0.5)
    np.testing.assert_allclose(g.quaternion_multiply(a, b), g.quaternion_from_yaw(0.8), atol=1e-15)
    qx = np.array([np.cos(0.2), np.sin(0.2), 0.0, 0.0])
    np.testing.assert_allclose(
        g.quaternion_to_matrix(g.quaternion_multiply(a, qx)),
        g.quaternion_to_matrix(a) @ g.quaternion_to_matrix(qx),
        atol=1e-15,
    )


def test_points_frame_round_trip_and_known_case():
    t, q = np.array([10.0, 5.0, 1.0]), g.quaternion_from_yaw(np.pi / 2)
    # a point 2 m ahead of an ego facing +y (global) sits at global (10, 7)
    np.testing.assert_allclose(g.points_from_frame([[2.0, 0.0, 0.0]], t, q), [[10.0, 7.0, 1.0]], atol=1e-12)
    pts = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_allclose(g.points_to_frame(g.points_from_frame(pts, t, q), t, q), pts, atol=1e-12)


def test_se2_round_trip():
    rng = np.random.default_rng(2)
    poses = rng.normal(size=(50, 3)) * [30, 30, 3]
    origin = np.array([3.0, -4.0, 2.5])
    back = g.se2_from_frame(g.se2_to_frame(poses, origin), origin)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-12)
    np.testing.assert_allclose(g.wrap_angle(back[:, 2] - poses[:, 2]), 0.0, atol=1e-12)


@pytest.mark.parametrize(
    "angle, wrapped", [(np.pi, -np.pi), (-np.pi, -np.pi), (3 * np.pi, -np.pi), (0.5, 0.5), (-7.0, -7.0 + 2 * np.pi)]
)
def test_wrap_angle(angle, wrapped):
    assert g.wrap_angle(angle) == pytest.approx(wrapped)


def test_box_corners_order_front_left_first():
    corners = g.box_corners_2d([[0.0, 0.0]], [4.0], [2.0], [0.0])[0]
    np.testing.assert_allclose(corners, [[2, 1], [-2, 1], [-2, -1], [2, -1]])
