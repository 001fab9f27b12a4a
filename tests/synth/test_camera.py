"""The synthetic front camera: pinhole projection, extrinsics, and the OpenCV render."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from cmmi_bench.core.geometry import quaternion_to_matrix
from cmmi_bench.core.palette import CAMERA_LAYER_RGB, CATEGORY_RGB
from cmmi_bench.core.schema import Box3D, MapElement, MapLayer
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.sensors.image import decode_image, encode_jpeg, encode_png
from cmmi_bench.synth.camera import PinholeCamera, default_front_camera, project_points, render_camera


def _box(category: Category, center: tuple[float, float], size: tuple[float, float, float], yaw: float = 0.0) -> Box3D:
    return Box3D(
        f"b-{center}", "t", category, category.value, (center[0], center[1], size[2] / 2), size, yaw, (0.0, 0.0)
    )


def _road() -> list[MapElement]:
    return [
        MapElement("m", "da", MapLayer.drivable_area, shapely.box(-20, -7, 150, 7)),
        MapElement("m", "wk", MapLayer.walkway, shapely.box(-20, 7, 150, 10)),
        MapElement("m", "pc", MapLayer.ped_crossing, shapely.box(30, -7, 34, 7)),
        MapElement("m", "sl", MapLayer.stop_line, shapely.box(28.5, -7, 29.0, 0)),
        MapElement("m", "ld", MapLayer.lane_divider, shapely.LineString([(-20, 3.5), (28, 3.5)])),
        MapElement("m", "rd", MapLayer.road_divider, shapely.LineString([(-20, 0), (28, 0)])),
        MapElement("m", "rb", MapLayer.road_boundary, shapely.LineString([(-20, -7), (150, -7)])),
    ]


def _shade_of(pixel: np.ndarray, base: tuple[int, int, int]) -> float:
    """The factor s with pixel ~ s * base, asserting the pixel is that colour shaded."""
    b = np.asarray(base, dtype=float)
    s = float(pixel @ b / (b @ b))
    assert np.abs(pixel - s * b).max() <= 2.0, f"pixel {pixel.tolist()} is not a shade of {base}"
    return s


def test_default_camera_intrinsics_come_from_the_field_of_view() -> None:
    cam = default_front_camera(384, 256, hfov_deg=60.0)
    f = 192 / np.tan(np.radians(30.0))
    np.testing.assert_allclose(cam.intrinsics, [[f, 0, 191.5], [0, f, 127.5], [0, 0, 1]])
    assert (cam.width, cam.height) == (384, 256)
    np.testing.assert_allclose(cam.sensor_to_ego.translation, [1.7, 0.0, 1.5])


def test_camera_axes_in_the_ego_frame() -> None:
    pitch = np.radians(3.0)
    rot = quaternion_to_matrix(default_front_camera(pitch_down_deg=3.0).sensor_to_ego.rotation)
    np.testing.assert_allclose(
        rot @ [0, 0, 1], [np.cos(pitch), 0, -np.sin(pitch)], atol=1e-12
    )  # optical axis: forward, down
    np.testing.assert_allclose(rot @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # image right = ego right (-y)
    np.testing.assert_allclose(rot @ [0, 1, 0], [-np.sin(pitch), 0, -np.cos(pitch)], atol=1e-12)  # image down


def test_ego_to_camera_inverts_the_mount() -> None:
    cam = default_front_camera()
    np.testing.assert_allclose(cam.ego_to_camera @ cam.sensor_to_ego.matrix, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("pitch_down_deg", [0.0, 3.0, 10.0])
def test_point_on_the_optical_axis_projects_to_the_principal_point(pitch_down_deg: float) -> None:
    cam = default_front_camera(320, 240, pitch_down_deg=pitch_down_deg)
    axis = quaternion_to_matrix(cam.sensor_to_ego.rotation)[:, 2]
    uv, depth, in_front = project_points(cam, [cam.sensor_to_ego.translation + 12.5 * axis])
    np.testing.assert_allclose(uv[0], cam.intrinsics[:2, 2], atol=1e-9)
    np.testing.assert_allclose(depth, [12.5])
    assert in_front.tolist() == [True]


def test_projection_of_known_geometry() -> None:
    cam = default_front_camera(200, 200, hfov_deg=90.0, pitch_down_deg=0.0)  # fx = fy = 100, c = 99.5
    points = [
        [11.7, 1.0, 1.5],  # 10 m ahead of the lens, 1 m left: 10 px left of centre
        [11.7, 0.0, 0.5],  # 1 m below the lens: 10 px down
        [1.7 + 20.0, -20.0, 1.5],  # 45 deg right: on the right image edge
        [0.0, 0.0, 1.5],  # behind the camera
    ]
    uv, depth, in_front = project_points(cam, points)
    np.testing.assert_allclose(uv[:3], [[89.5, 99.5], [99.5, 109.5], [199.5, 99.5]])
    np.testing.assert_allclose(depth, [10.0, 10.0, 20.0, -1.7])
    assert in_front.tolist() == [True, True, True, False]
    assert np.isnan(uv[3]).all()


def test_sensor_ref_round_trip() -> None:
    cam = default_front_camera(96, 64)
    ref = cam.to_sensor_ref("sc/cam.jpg", 123)
    assert (ref.channel, ref.width, ref.height, ref.format) == ("CAM_FRONT", 96, 64, "jpg")
    assert PinholeCamera.from_sensor_ref(ref) == cam


def test_render_is_deterministic_and_encodes_deterministically() -> None:
    cam = default_front_camera(128, 128)
    boxes = [_box(Category.car, (15, -1.75), (4.5, 1.9, 1.6)), _box(Category.truck, (25, 5), (8, 2.5, 3.2), np.pi)]
    a, b = render_camera(cam, _road(), boxes), render_camera(cam, _road(), boxes)
    assert a.shape == (128, 128, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert encode_jpeg(a, 90) == encode_jpeg(b, 90)
    assert np.array_equal(decode_image(encode_png(a)), a)
    assert np.abs(decode_image(encode_jpeg(a, 95)).astype(int) - a).mean() < 3.0


def test_sky_above_and_ground_below_the_horizon() -> None:
    cam = default_front_camera(64, 64, pitch_down_deg=0.0)  # horizon on the middle row (v = 31.5)
    img = render_camera(cam, [], [])
    assert (img[:30, :, 2] > img[:30, :, 1]).all()  # blue sky
    assert (img[34:] == CAMERA_LAYER_RGB["off_road"]).all()


def test_road_that_reaches_behind_the_camera_is_clipped_not_lost() -> None:
    cam = default_front_camera(64, 64)
    img = render_camera(cam, [MapElement("m", "da", MapLayer.drivable_area, shapely.box(-50, -20, 200, 20))], [])
    assert (img[40:, 10:54] == CAMERA_LAYER_RGB[MapLayer.drivable_area]).all()


def test_markings_are_drawn_on_the_road() -> None:
    cam = default_front_camera(256, 256)
    img = render_camera(cam, _road(), [])
    for layer in (MapLayer.drivable_area, MapLayer.walkway, MapLayer.road_divider, MapLayer.ped_crossing):
        assert (img == np.asarray(CAMERA_LAYER_RGB[layer], dtype=np.uint8)).all(axis=-1).any(), layer
    uv, _, _ = project_points(cam, [[10.0, 0.0, 0.0]])  # the yellow road divider 10 m ahead
    u, v = np.round(uv[0]).astype(int)
    assert tuple(img[v, u]) == CAMERA_LAYER_RGB[MapLayer.road_divider]


@pytest.mark.parametrize(
    ("category", "center", "size", "yaw"),
    [
        (Category.car, (12.0, 0.0), (4.5, 1.9, 1.6), 0.0),
        (Category.bus, (25.0, -4.0), (12.0, 2.6, 3.2), 0.4),
        (Category.pedestrian, (8.0, 2.0), (0.6, 0.6, 1.75), 1.0),
        (Category.traffic_cone, (6.0, -1.0), (0.4, 0.4, 0.7), 0.0),
    ],
)
def test_box_in_front_shows_its_colour_at_its_projected_centre(
    category: Category, center: tuple[float, float], size: tuple[float, float, float], yaw: float
) -> None:
    cam = default_front_camera(256, 256)
    box = _box(category, center, size, yaw)
    img = render_camera(cam, _road(), [box])
    uv, _, in_front = project_points(cam, [box.center])
    assert in_front[0]
    u, v = np.round(uv[0]).astype(int)
    shade = _shade_of(img[v, u].astype(float), CATEGORY_RGB[category])
    assert 0.4 <= shade <= 1.0


def test_painters_order_puts_the_nearer_box_in_front() -> None:
    cam = default_front_camera(128, 128)
    near, far = (
        _box(Category.pedestrian, (8.0, 0.0), (0.8, 0.8, 1.8)),
        _box(Category.bus, (20.0, 0.0), (12.0, 2.6, 3.2)),
    )
    uv, _, _ = project_points(cam, [near.center])
    u, v = np.round(uv[0]).astype(int)
    for boxes in ([near, far], [far, near]):
        _shade_of(render_camera(cam, [], boxes)[v, u].astype(float), CATEGORY_RGB[Category.pedestrian])


def test_box_crossing_the_camera_plane_is_clipped() -> None:
    cam = default_front_camera(128, 128)
    alongside = _box(Category.truck, (2.0, 2.6), (12.0, 2.5, 3.5))  # from 4 m behind to 8 m ahead, just left
    img = render_camera(cam, [], [alongside])
    left_edge = img[20:100, 0].astype(float)
    shades = [_shade_of(p, CATEGORY_RGB[Category.truck]) for p in left_edge[::10]]
    assert min(shades) > 0.3
    assert not np.array_equal(img, render_camera(cam, [], []))


def test_boxes_behind_the_camera_are_not_drawn() -> None:
    cam = default_front_camera(64, 64)
    assert np.array_equal(
        render_camera(cam, [], [_box(Category.car, (-10.0, 0.0), (4.5, 1.9, 1.6))]), render_camera(cam, [], [])
    )


def test_large_image_renders() -> None:
    img = render_camera(default_front_camera(384, 384), _road(), [_box(Category.car, (15, -1.75), (4.5, 1.9, 1.6))])
    assert img.shape == (384, 384, 3)
