"""Frames, rotations and rigid transforms.

Conventions used everywhere in the toolkit:

* **Quaternions** are ``(w, x, y, z)``, scalar first, unit norm, active rotations
  (``R @ p`` rotates a point into the parent frame).
* **Ego frame**: origin at the centre of the rear axle projected on the ground, x forward,
  y left, z up (right-handed). **Yaw** is the rotation about +z, counter-clockwise seen
  from above, in radians, 0 along +x.
* **Global frame**: the dataset's own map/city frame (metres), z up.
* **SE(2) poses** are ``(..., 3)`` arrays ``(x, y, heading)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap angles to ``[-pi, pi)`` radians.

    Examples
    --------
    >>> float(wrap_angle(3 * np.pi / 2))
    -1.5707963267948966
    """
    a = np.asarray(angle, dtype=np.float64)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def quaternion_to_matrix(q: ArrayLike) -> FloatArray:
    """``(..., 4)`` unit quaternions (w, x, y, z) to ``(..., 3, 3)`` rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    m = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(m: ArrayLike) -> FloatArray:
    """``(..., 3, 3)`` rotation matrices to ``(..., 4)`` unit quaternions (w, x, y, z), w >= 0.

    Uses the numerically stable branch selection of Shepperd's method.
    """
    m = np.asarray(m, dtype=np.float64)
    batch = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    choice = np.argmax(np.concatenate([tr[:, None], diag], axis=1), axis=1)
    q = np.empty((m.shape[0], 4))
    for k in range(4):
        sel = choice == k
        if not sel.any():
            continue
        s = m[sel]
        if k == 0:
            r = np.sqrt(1.0 + tr[sel]) * 2
            q[sel] = np.stack(
                [0.25 * r, (s[:, 2, 1] - s[:, 1, 2]) / r, (s[:, 0, 2] - s[:, 2, 0]) / r, (s[:, 1, 0] - s[:, 0, 1]) / r],
                axis=1,
            )
        elif k == 1:
            r = np.sqrt(1.0 + s[:, 0, 0] - s[:, 1, 1] - s[:, 2, 2]) * 2
            q[sel] = np.stack(
                [(s[:, 2, 1] - s[:, 1, 2]) / r, 0.25 * r, (s[:, 0, 1] + s[:, 1, 0]) / r, (s[:, 0, 2] + s[:, 2, 0]) / r],
                axis=1,
            )
        elif k == 2:
            r = np.sqrt(1.0 + s[:, 1, 1] - s[:, 0, 0] - s[:, 2, 2]) * 2
            q[sel] = np.stack(
                [(s[:, 0, 2] - s[:, 2, 0]) / r, (s[:, 0, 1] + s[:, 1, 0]) / r, 0.25 * r, (s[:, 1, 2] + s[:, 2, 1]) / r],
                axis=1,
            )
        else:
            r = np.sqrt(1.0 + s[:, 2, 2] - s[:, 0, 0] - s[:, 1, 1]) * 2
            q[sel] = np.stack(
                [(s[:, 1, 0] - s[:, 0, 1]) / r, (s[:, 0, 2] + s[:, 2, 0]) / r, (s[:, 1, 2] + s[:, 2, 1]) / r, 0.25 * r],
                axis=1,
            )
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(batch + (4,))


def quaternion_from_yaw(yaw: ArrayLike) -> FloatArray:
    """Rotations about +z by ``yaw`` radians as ``(..., 4)`` quaternions (w, x, y, z)."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def yaw_from_quaternion(q: ArrayLike) -> FloatArray:
    """Heading of the rotated +x axis projected on the ground plane, radians in ``[-pi, pi]``.

    Examples
    --------
    >>> float(yaw_from_quaternion(quaternion_from_yaw(0.3)))
    0.3
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    yaw: NDArray[np.float64] = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return yaw


def rotate_2d(vectors: ArrayLike, angle: ArrayLike) -> FloatArray:
    """``(..., 2)`` vectors turned counter-clockwise by ``angle`` radians (broadcast).

    Examples
    --------
    >>> rotate_2d([1.0, 0.0], np.pi / 2).round(12).tolist()
    [0.0, 1.0]
    """
    v = np.asarray(vectors, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions (w, x, y, z): apply b, then a."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def points_to_frame(points: ArrayLike, translation: ArrayLike, rotation: ArrayLike) -> FloatArray:
    """Express ``(N, 3)`` parent-frame points in the child frame whose pose is (translation, rotation).

    ``translation`` (3,) and ``rotation`` (4,) (w, x, y, z) give the child frame's pose in
    the parent frame, e.g. the ego pose in the global frame: global points come back in
    the ego frame.
    """
    r = quaternion_to_matrix(rotation)
    return (np.asarray(points, dtype=np.float64) - np.asarray(translation, dtype=np.float64)) @ r


def points_from_frame(points: ArrayLike, translation: ArrayLike, rotation: ArrayLike) -> FloatArray:
    """Inverse of :func:`points_to_frame`: child-frame ``(N, 3)`` points into the parent frame."""
    r = quaternion_to_matrix(rotation)
    return np.asarray(points, dtype=np.float64) @ r.T + np.asarray(translation, dtype=np.float64)


def se2_to_frame(poses: ArrayLike, origin: ArrayLike) -> FloatArray:
    """Express ``(..., 3)`` SE(2) poses (x, y, heading) relative to ``origin`` (3,).

    Examples
    --------
    >>> se2_to_frame([[1.0, 1.0, np.pi / 2]], [1.0, 0.0, np.pi / 2]).round(12).tolist()
    [[1.0, 0.0, 0.0]]
    """
    poses = np.asarray(poses, dtype=np.float64)
    ox, oy, oh = np.asarray(origin, dtype=np.float64)
    c, s = np.cos(oh), np.sin(oh)
    dx, dy = poses[..., 0] - ox, poses[..., 1] - oy
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - oh)], axis=-1)


def se2_from_frame(poses: ArrayLike, origin: ArrayLike) -> FloatArray:
    """Inverse of :func:`se2_to_frame`: poses relative to ``origin`` back to the parent frame."""
    poses = np.asarray(poses, dtype=np.float64)
    ox, oy, oh = np.asarray(origin, dtype=np.float64)
    c, s = np.cos(oh), np.sin(oh)
    x, y = poses[..., 0], poses[..., 1]
    return np.stack([ox + c * x - s * y, oy + s * x + c * y, wrap_angle(poses[..., 2] + oh)], axis=-1)


def box_corners_2d(center_xy: ArrayLike, length: ArrayLike, width: ArrayLike, yaw: ArrayLike) -> FloatArray:
    """Ground-plane corners of oriented boxes, ``(N, 4, 2)``, counter-clockwise from front-left.

    Order: front-left, rear-left, rear-right, front-right (the order nuPlan uses).
    """
    c = np.atleast_2d(np.asarray(center_xy, dtype=np.float64))
    half_l = 0.5 * np.atleast_1d(np.asarray(length, dtype=np.float64))
    half_w = 0.5 * np.atleast_1d(np.asarray(width, dtype=np.float64))
    yaw = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
    local = np.stack(
        [
            np.stack([half_l, half_w], -1),
            np.stack([-half_l, half_w], -1),
            np.stack([-half_l, -half_w], -1),
            np.stack([half_l, -half_w], -1),
        ],
        axis=1,
    )
    cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = cos * local[..., 0] - sin * local[..., 1] + c[:, None, 0]
    y = sin * local[..., 0] + cos * local[..., 1] + c[:, None, 1]
    return np.stack([x, y], axis=-1)
