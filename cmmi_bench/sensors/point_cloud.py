"""LiDAR sweeps: nuScenes ``.pcd.bin`` bytes to and from ``(N, 5)`` float32 point arrays.

Points are rows ``x, y, z, intensity, ring`` in the sensor's own frame (metres; intensity
0..255), the layout nuScenes stores and the store keeps for every converted sweep.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

#: Columns of a point row, and the ``SensorRef.format`` of a sweep file.
POINT_COLUMNS = ("x", "y", "z", "intensity", "ring")
PCD_BIN_FORMAT = "pcd.bin"


def encode_pcd_bin(points: ArrayLike) -> bytes:
    """nuScenes ``.pcd.bin`` bytes: ``(N, 5)`` float32 ``x, y, z, intensity, ring``, row-major, no header.

    Examples
    --------
    >>> len(encode_pcd_bin(np.zeros((3, 5))))
    60
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != len(POINT_COLUMNS):
        raise ValueError(f"expected (N, 5) points {POINT_COLUMNS}, got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype="<f4").tobytes()


def decode_pcd_bin(data: bytes) -> NDArray[np.float32]:
    """Read nuScenes ``.pcd.bin`` bytes back into ``(N, 5)`` float32 points (a writable copy).

    Examples
    --------
    >>> decode_pcd_bin(encode_pcd_bin([[1, 2, 3, 4, 5]])).tolist()
    [[1.0, 2.0, 3.0, 4.0, 5.0]]
    """
    row = 4 * len(POINT_COLUMNS)
    if len(data) % row:
        raise ValueError(f"a .pcd.bin holds 20-byte rows (5 float32); got {len(data)} bytes")
    return np.frombuffer(data, dtype="<f4").reshape(-1, len(POINT_COLUMNS)).astype(np.float32)
