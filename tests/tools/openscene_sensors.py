"""Sensor files of OpenScene / NAVSIM logs, in their real on-disk formats, written here.

For each frame dict of an OpenScene log pickle (the layout ``tests/adapters/test_navsim.py``
builds) this writes what the frame's paths name under ``sensor_blobs/``:

* ``lidar_path``: the merged LiDAR cloud as OpenScene stores it, a PCD v0.7 file with ``DATA
  binary`` (little-endian packed records) and the fields ``x y z intensity ring lidar_info``, four
  bytes each, type ``F`` (float32), count 1, ``HEIGHT 1`` (an unorganised cloud), points in the
  LiDAR frame (the frame's ``lidar2ego``), metres. The points are a ground ring pattern around the
  LiDAR (32 rings, ``ring`` 0..31, ``lidar_info`` the index 0..4 of the five nuPlan LiDARs whose
  sweeps the merged cloud joins) and points on the surfaces of the frame's annotated boxes.
* each camera's ``data_path``: a 1920 x 1080 JPEG (nuPlan's image size, which the intrinsics of
  the log pickles are for), a colour gradient, one per camera (encoding is the generator's cost).

Examples
--------
>>> data = pcd_bytes(np.zeros((2, 6), np.float32))
>>> data.split(b"\\n")[2], data.split(b"\\n")[10], len(data.split(b"DATA binary\\n")[1])
(b'FIELDS x y z intensity ring lidar_info', b'DATA binary', 48)
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from cmmi_bench.sensors.image import encode_jpeg

#: The merged cloud's fields, in order, each a 4-byte float.
PCD_FIELDS = ("x", "y", "z", "intensity", "ring", "lidar_info")
RINGS, AZIMUTHS, LIDARS = 32, 360, 5
BOX_POINTS = 120
IMAGE_SIZE = (1920, 1080)  # width, height


def pcd_bytes(points: np.ndarray) -> bytes:
    """A binary PCD v0.7 file of (N, 6) ``PCD_FIELDS`` rows."""
    rows = np.ascontiguousarray(points, dtype="<f4")
    n = len(rows)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\n"
        f"FIELDS {' '.join(PCD_FIELDS)}\n"
        f"SIZE {' '.join(['4'] * len(PCD_FIELDS))}\n"
        f"TYPE {' '.join(['F'] * len(PCD_FIELDS))}\n"
        f"COUNT {' '.join(['1'] * len(PCD_FIELDS))}\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    return header.encode("ascii") + rows.tobytes()


def merged_cloud(frame: dict[str, Any], seed: int) -> np.ndarray:
    """(N, 6) float32 points of ``frame`` in its LiDAR frame: ground rings and box surfaces."""
    rng = np.random.default_rng(seed)
    lidar_t = np.asarray(frame["lidar2ego_translation"], np.float64)
    ring = np.repeat(np.arange(RINGS), AZIMUTHS)
    azimuth = np.tile(np.linspace(-np.pi, np.pi, AZIMUTHS, endpoint=False), RINGS)
    radius = 3.0 + 1.8 * ring + rng.normal(0.0, 0.02, ring.size)
    ground = np.column_stack(
        [radius * np.cos(azimuth), radius * np.sin(azimuth), rng.normal(0.0, 0.03, ring.size) - lidar_t[2]]
    )
    surfaces = []
    for x, y, z, length, width, height, yaw in np.asarray(frame["anns"]["gt_boxes"], np.float64).reshape(-1, 7):
        local = rng.uniform(-0.5, 0.5, (BOX_POINTS, 3))
        face = rng.integers(0, 3, BOX_POINTS)
        local[np.arange(BOX_POINTS), face] = np.sign(local[np.arange(BOX_POINTS), face]) * 0.5  # onto a face
        local *= (length, width, height)
        c, s = np.cos(yaw), np.sin(yaw)
        ego = local @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + (x, y, z)
        surfaces.append(ego - lidar_t)  # lidar2ego has no rotation in these logs
    xyz = np.vstack([ground, *surfaces])
    n_ground = len(ground)
    intensity = rng.integers(0, 256, len(xyz)).astype(np.float64)
    rings = np.concatenate([ring, rng.integers(0, RINGS, len(xyz) - n_ground)])
    lidar_info = rng.integers(0, LIDARS, len(xyz))
    return np.column_stack([xyz, intensity, rings, lidar_info]).astype(np.float32)


@lru_cache(maxsize=16)
def camera_image(seed: int) -> bytes:
    """A 1920 x 1080 JPEG: a horizontal and vertical colour gradient, shifted by ``seed``."""
    width, height = IMAGE_SIZE
    u = np.linspace(0, 255, width)[None, :]
    v = np.linspace(0, 255, height)[:, None]
    rgb = np.stack(
        [np.broadcast_to(u, (height, width)), np.broadcast_to(v, (height, width)), (u + v + 9 * seed) % 256], -1
    )
    return encode_jpeg(rgb.astype(np.uint8), quality=70)


def write_sensor_blobs(blobs: Path, frames: list[dict[str, Any]]) -> dict[str, int]:
    """Write every LiDAR and camera file ``frames`` name under ``blobs``; the points per LiDAR path."""
    points = {}
    for k, frame in enumerate(frames):
        cloud = merged_cloud(frame, seed=k)
        target = blobs / frame["lidar_path"]
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(pcd_bytes(cloud))
        points[frame["lidar_path"]] = len(cloud)
        for j, camera in enumerate(frame["cams"].values()):
            target = blobs / camera["data_path"]
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(camera_image(j))
    return points
