"""Pacifica footprint: dimensions, corner order and positions."""

from __future__ import annotations

import numpy as np

from cmmi_bench.metrics.navsim.footprint import PACIFICA, Corner, box_corners, ego_corners


def test_pacifica_dimensions():
    assert PACIFICA.width == 2.297
    assert np.isclose(PACIFICA.length, 5.176)
    assert np.isclose(PACIFICA.rear_axle_to_center, 1.461)
    assert PACIFICA.wheel_base == 3.089


def test_corner_order_and_positions_heading_zero():
    corners = ego_corners(np.zeros((1, 11)))[0]
    assert [c.name for c in Corner] == ["FRONT_LEFT", "REAR_LEFT", "REAR_RIGHT", "FRONT_RIGHT", "CENTER"]
    expected = [[4.049, 1.1485], [-1.127, 1.1485], [-1.127, -1.1485], [4.049, -1.1485], [1.461, 0.0]]
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_corners_rotate_with_heading_about_the_rear_axle():
    state = np.zeros((1, 11))
    state[0, :3] = [10.0, 20.0, np.pi / 2]
    corners = ego_corners(state)[0]
    expected = [
        [10 - 1.1485, 20 + 4.049],
        [10 - 1.1485, 20 - 1.127],
        [10 + 1.1485, 20 - 1.127],
        [10 + 1.1485, 20 + 4.049],
        [10, 21.461],
    ]
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_object_box_corners():
    corners = box_corners(np.array([[1.0, 2.0, 0.0, 4.0, 2.0]]))[0]
    np.testing.assert_allclose(corners, [[3, 3], [-1, 3], [-1, 1], [3, 1]], atol=1e-12)
