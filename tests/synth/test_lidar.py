"""The synthetic roof LiDAR: ray casting, rings, noise, the .pcd.bin format, and camera agreement."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import pytest
import shapely

from cmmi_bench.core.geometry import points_from_frame
from cmmi_bench.core.palette import CATEGORY_RGB
from cmmi_bench.core.schema import Box3D, MapElement, MapLayer, Pose
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.sensors.point_cloud import decode_pcd_bin, encode_pcd_bin
from cmmi_bench.synth.camera import default_front_camera, project_points, render_camera
from cmmi_bench.synth.ground import rasterize_ground
from cmmi_bench.synth.lidar import (
    CATEGORY_REFLECTIVITY,
    GROUND_REFLECTIVITY,
    LidarConfig,
    default_lidar,
    points_in_box,
    raycast_lidar,
)

EXACT = LidarConfig(dropout_prob=0.0, range_noise_std_m=0.0)


def _box(category: Category, center: tuple[float, float], size: tuple[float, float, float], yaw: float = 0.0) -> Box3D:
    return Box3D(
        f"b-{center}", "t", category, category.value, (center[0], center[1], size[2] / 2), size, yaw, (0.0, 0.0)
    )


def _to_ego(config: LidarConfig, points: np.ndarray) -> np.ndarray:
    return points_from_frame(
        points[:, :3].astype(np.float64), config.sensor_to_ego.translation, config.sensor_to_ego.rotation
    )


def _dense_reference_ranges(config: LidarConfig, boxes: Sequence[Box3D]) -> np.ndarray:
    """Range of every ray (firing order, inf for no hit): ground plane and every box, no culling."""
    dirs = config.ray_directions() @ config.sensor_to_ego.matrix[:3, :3].T
    origin = config.sensor_to_ego.translation
    with np.errstate(divide="ignore"):
        best = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)
    for box in boxes:
        c, s = np.cos(box.yaw), np.sin(box.yaw)
        to_box = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
        o, d = to_box @ (origin - box.center), dirs @ to_box.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-0.5 * box.size - o) / d, (0.5 * box.size - o) / d
        near = np.nanmax(np.minimum(t1, t2), axis=1)
        far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (near <= far) & (near > 0)
        best = np.where(hit & (near < best), near, best)
    return np.where(best <= config.max_range_m, best, np.inf)


def test_beams_span_the_hdl32_field_of_view() -> None:
    cfg = default_lidar()
    elevations = cfg.elevations_deg
    assert len(elevations) == 32 and elevations[0] == pytest.approx(-30.67) and elevations[-1] == pytest.approx(10.67)
    assert np.all(np.diff(elevations) > 0)  # ring 0 lowest
    dirs = cfg.ray_directions()
    assert dirs.shape == (cfg.azimuth_steps * 32, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    np.testing.assert_allclose(np.degrees(np.arcsin(dirs[:32, 2])), elevations)  # first firing: all rings at azimuth 0


def test_ground_hits_at_the_analytic_range_of_each_beam() -> None:
    points = raycast_lidar(EXACT, [], np.random.default_rng(0))
    height = EXACT.sensor_to_ego.translation[2]
    analytic = height / np.sin(-np.radians(EXACT.elevations_deg))  # positive for downward beams
    reaching = np.flatnonzero((analytic > 0) & (analytic <= EXACT.max_range_m))
    ring = points[:, 4].astype(int)
    assert sorted(set(ring.tolist())) == reaching.tolist()
    assert np.bincount(ring, minlength=32)[reaching].tolist() == [EXACT.azimuth_steps] * len(reaching)
    np.testing.assert_allclose(np.linalg.norm(points[:, :3], axis=1), analytic[ring], rtol=1e-5)
    np.testing.assert_allclose(points[:, 2], -height, atol=1e-4)  # on the ground, in the LiDAR frame
    np.testing.assert_allclose(
        points[:, 3], GROUND_REFLECTIVITY * np.sin(-np.radians(EXACT.elevations_deg))[ring], rtol=1e-5
    )
    assert points.dtype == np.float32


def test_ground_returns_carry_the_reflectivity_of_the_surface_they_hit() -> None:
    # A 8 m road along x with a walkway on its left; a car on the road hides some of it.
    road = MapElement("m", "road", MapLayer.drivable_area, shapely.box(-80, -4, 80, 4))
    walk = MapElement("m", "walk", MapLayer.walkway, shapely.box(-80, 4, 80, 7))
    ground = rasterize_ground([road, walk], half_extent_m=EXACT.max_range_m, resolution_m=0.2)
    car = _box(Category.car, (12.0, 0.0), (4.5, 1.9, 1.6))
    points = raycast_lidar(EXACT, [car], np.random.default_rng(0), ground)
    ego = _to_ego(EXACT, points)
    on_ground = np.abs(ego[:, 2]) < 1e-3
    y = ego[on_ground, 1]
    # Reference: the surface under each return from its ego-frame y, and Lambert's cosine from
    # the ray's direction (the mount has no rotation); returns within a pixel of an edge left out.
    surface = np.where(np.abs(y) < 4, 12.0, np.where((y > 4) & (y < 7), 28.0, 45.0))
    cosine = -points[on_ground, 2] / np.linalg.norm(points[on_ground, :3], axis=1)
    clear = (np.abs(np.abs(y) - 4) > 0.2) & (np.abs(y - 7) > 0.2)
    np.testing.assert_allclose(points[on_ground, 3][clear], (surface * cosine)[clear], rtol=1e-5)
    assert {12.0, 28.0, 45.0} <= set(surface[clear].tolist())
    # Returns from the car keep its category's reflectivity, and the sweep is the one without a map
    # but for the ground's intensities.
    plain = raycast_lidar(EXACT, [car], np.random.default_rng(0))
    np.testing.assert_array_equal(plain[:, [0, 1, 2, 4]], points[:, [0, 1, 2, 4]])
    np.testing.assert_array_equal(plain[~on_ground, 3], points[~on_ground, 3])


def test_ray_hits_a_box_at_the_known_distance() -> None:
    wall = _box(Category.bus, (20.94, 0.0), (2.0, 30.0, 4.0))  # rear face at ego x = 19.94, 19 m ahead of the sensor
    points = raycast_lidar(EXACT, [wall], np.random.default_rng(0))
    ring = points[:, 4].astype(int)
    el = np.radians(EXACT.elevations_deg)
    ahead = (np.abs(points[:, 1]) < 1e-9) & (points[:, 0] > 0)  # azimuth 0
    height_on_wall = 1.84 + 19.0 * np.tan(el)
    meets = (height_on_wall > 0.0) & (height_on_wall < 4.0)
    assert meets.sum() >= 5
    assert not np.isin(ring[ahead], np.flatnonzero(height_on_wall >= 4.0)).any()  # over the wall: sky, no return
    for r in np.flatnonzero(meets):
        hit = points[ahead & (ring == r)]
        assert len(hit) == 1, r
        np.testing.assert_allclose(hit[0, 0], 19.0, atol=1e-4)
        np.testing.assert_allclose(np.linalg.norm(hit[0, :3]), 19.0 / np.cos(el[r]), rtol=1e-5)
        np.testing.assert_allclose(hit[0, 3], CATEGORY_REFLECTIVITY[Category.bus] * np.cos(el[r]), rtol=1e-4)


def test_yawed_box_hit_matches_analytic_corner() -> None:
    diamond = _box(Category.car, (10.94, 0.0), (2.0, 2.0, 6.0), np.pi / 4)  # a corner points at the sensor
    points = raycast_lidar(EXACT, [diamond], np.random.default_rng(0))
    level = points[(np.abs(points[:, 1]) < 1e-9) & (points[:, 0] > 0) & (points[:, 4] == 23)]  # azimuth 0, elevation ~0
    np.testing.assert_allclose(level[0, 0], 10.0 - np.sqrt(2.0), atol=1e-4)


def test_culled_ray_cast_matches_a_dense_reference() -> None:
    rng = np.random.default_rng(7)
    boxes = []
    for i in range(40):
        xy = rng.uniform(-75, 75, 2)
        if np.hypot(*xy) < 5:
            continue
        size = rng.uniform([0.4, 0.4, 0.7], [12.0, 3.0, 4.0])
        center = (xy[0], xy[1], rng.uniform(0.3, 3.0))
        boxes.append(Box3D(f"b{i}", "t", Category.car, "car", center, size, rng.uniform(-np.pi, np.pi), (0, 0)))
    boxes.append(_box(Category.truck, (1.0, 3.5), (10.0, 2.5, 3.5)))  # right beside the sensor: spans half the azimuths
    quaternion = np.array([0.999, 0.02, -0.03, 0.01])
    tilted = LidarConfig(
        dropout_prob=0.0,
        range_noise_std_m=0.0,
        sensor_to_ego=Pose([0.5, 0.2, 1.9], quaternion / np.linalg.norm(quaternion)),
    )
    for cfg in (EXACT, tilted):
        expected = _dense_reference_ranges(cfg, boxes)
        points = raycast_lidar(cfg, boxes, np.random.default_rng(0))
        assert len(points) == np.isfinite(expected).sum()
        np.testing.assert_allclose(
            np.linalg.norm(points[:, :3], axis=1), expected[np.isfinite(expected)], rtol=1e-5, atol=1e-4
        )


def test_dropout_rate_and_range_noise() -> None:
    cfg = LidarConfig(dropout_prob=0.3, range_noise_std_m=0.05)
    exact = raycast_lidar(EXACT, [], np.random.default_rng(0))
    noisy = raycast_lidar(cfg, [], np.random.default_rng(1))
    assert len(noisy) / len(exact) == pytest.approx(0.7, abs=0.02)
    height = cfg.sensor_to_ego.translation[2]
    ring = noisy[:, 4].astype(int)
    error = np.linalg.norm(noisy[:, :3], axis=1) - height / np.sin(-np.radians(cfg.elevations_deg[ring]))
    assert abs(error.mean()) < 0.005 and error.std() == pytest.approx(0.05, rel=0.1)


def test_same_rng_state_same_points_and_fixed_rng_use() -> None:
    boxes = [_box(Category.car, (12.0, 2.0), (4.5, 1.9, 1.6), 0.3)]
    a = raycast_lidar(default_lidar(), boxes, np.random.default_rng(42))
    b = raycast_lidar(default_lidar(), boxes, np.random.default_rng(42))
    assert np.array_equal(a, b)
    r1, r2 = np.random.default_rng(5), np.random.default_rng(5)
    raycast_lidar(default_lidar(), boxes, r1)
    raycast_lidar(default_lidar(), [], r2)
    assert r1.random() == r2.random()  # what was hit does not change how much randomness is used


def test_pcd_bin_round_trip_and_layout() -> None:
    points = raycast_lidar(
        default_lidar(), [_box(Category.car, (12.0, 2.0), (4.5, 1.9, 1.6))], np.random.default_rng(0)
    )
    data = encode_pcd_bin(points)
    assert len(data) == 20 * len(points)
    assert np.array_equal(np.frombuffer(data, dtype="<f4").reshape(-1, 5), points)  # row-major x, y, z, intensity, ring
    assert np.array_equal(decode_pcd_bin(data), points)
    with pytest.raises(ValueError):
        decode_pcd_bin(data[:-4])
    with pytest.raises(ValueError):
        encode_pcd_bin(points[:, :4])


def test_points_in_box() -> None:
    box = _box(Category.car, (10.0, -2.0), (4.0, 2.0, 1.5), np.pi / 6)
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    local = np.array(
        [[1.9, 0.9, 0.7], [2.1, 0.0, 0.7], [0.0, 1.1, 0.7], [0.0, 0.0, 0.9], [-1.9, -0.9, -0.7]]
    )  # from the centre
    ego = local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + box.center
    assert points_in_box(ego, box).tolist() == [True, False, False, False, True]
    assert points_in_box(ego, box, margin_m=0.2).tolist() == [True, True, True, True, True]


def test_sweep_against_fifty_boxes_is_fast() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(-60, 60, (200, 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > 6][:50]
    boxes = [
        Box3D(f"b{i}", "t", "car", "car", (x, y, 0.8), (4.5, 1.9, 1.6), rng.uniform(-3, 3), (0, 0))
        for i, (x, y) in enumerate(xy)
    ]
    cfg, gen = default_lidar(), np.random.default_rng(0)
    raycast_lidar(cfg, boxes, gen)
    best = np.inf
    for _ in range(3):
        start = time.process_time()
        raycast_lidar(cfg, boxes, gen)
        best = min(best, time.process_time() - start)
    assert best < 0.1


def test_lidar_points_of_each_box_fall_inside_its_camera_footprint() -> None:
    """The acceptance test of the sensors: camera and LiDAR see the same boxes in the same place."""
    camera, lidar = default_front_camera(256, 256), default_lidar()
    boxes = [
        _box(Category.car, (14.0, -1.75), (4.5, 1.9, 1.6), 0.05),
        _box(Category.truck, (26.0, 5.5), (8.0, 2.5, 3.2), np.pi),
        _box(Category.pedestrian, (9.0, 4.0), (0.6, 0.6, 1.75), 0.7),
        _box(Category.traffic_cone, (7.0, -3.5), (0.4, 0.4, 0.7)),
        _box(Category.bus, (40.0, -20.0), (12.0, 2.6, 3.2), np.pi / 2),
        _box(Category.bicycle, (16.0, 9.0), (1.8, 0.6, 1.5), 0.2),
    ]
    points = _to_ego(lidar, raycast_lidar(lidar, boxes, np.random.default_rng(0)))
    for box in boxes:
        inside = points[points_in_box(points, box)]
        assert len(inside) >= 5, box.category
        corners_uv, _, corners_in_front = project_points(camera, _corners(box))
        assert corners_in_front.all()
        footprint = shapely.MultiPoint(corners_uv).convex_hull.buffer(1e-6)
        uv, _, in_front = project_points(camera, inside)
        assert in_front.all()
        assert shapely.contains_xy(footprint, uv[:, 0], uv[:, 1]).all(), box.category
        # The camera draws the box where its LiDAR points land (rendered alone: no occlusion by the others).
        u, v = np.round(uv).astype(int).T
        on_image = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        pixels = render_camera(camera, [], [box])[v[on_image], u[on_image]].astype(float)
        base = np.asarray(CATEGORY_RGB[box.category], dtype=float)
        shade = pixels @ base / (base @ base)
        is_box = np.abs(pixels - shade[:, None] * base).max(axis=1) <= 25.0
        assert is_box.mean() >= 0.95, box.category


def _corners(box: Box3D) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    local = 0.5 * signs * box.size
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    return local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + box.center
