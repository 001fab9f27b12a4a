"""The front camera of the synthetic world: a pinhole model and an OpenCV rasteriser.

Frames and conventions
----------------------
* **Ego frame** (:mod:`cmmi_bench.core.schema`): origin at the rear axle on the ground, x forward,
  y left, z up, metres. Map geometry and boxes come in this frame; the ground is z = 0.
* **Camera frame** (OpenCV): origin at the optical centre, **x right, y down, z forward**
  along the optical axis, metres. ``PinholeCamera.sensor_to_ego`` is the camera's pose in
  the ego frame (the same meaning as ``SensorRef.sensor_to_ego``).
* **Image**: pixel coordinates ``(u, v)``, u to the right (column), v down (row); integer
  coordinates are pixel centres, so pixel ``img[r, c]`` covers ``[c - 0.5, c + 0.5] x
  [r - 0.5, r + 0.5]``. ``intrinsics`` is the usual ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]``
  in pixels: ``(u, v, 1) ~ K @ p_camera``.
* **Images are RGB** ``(H, W, 3) uint8``; the encoders convert to OpenCV's BGR on the way to
  the file and :func:`decode_image` converts back.

The renderer paints, back to front: the sky, the ground plane (off-road colour below the
horizon), map areas (walkways, car parks, drivable area, intersections), crossings as
zebra stripes, stop lines, painted lines (road boundaries, dashed lane dividers, road
dividers), then the solid 3-D boxes far to near (painter's order by distance from the
camera), each box's camera-facing faces flat-shaded by a fixed sun. Every polygon is
clipped in 3-D to the view frustum (near plane and image sides) before projection, so
geometry that crosses behind the camera is drawn correctly. Output is deterministic: the
same inputs give the same bytes.

Examples
--------
>>> import numpy as np, shapely
>>> from cmmi_bench.core.schema import MapElement
>>> cam = default_front_camera(128, 128)
>>> road = MapElement("m", "road", "drivable_area", shapely.box(-10, -4, 80, 4))
>>> img = render_camera(cam, [road], [])
>>> img.shape, img.dtype
((128, 128, 3), dtype('uint8'))
>>> uv, depth, in_front = project_points(cam, [[20.0, 0.0, 1.5]])  # level with the lens, 20 m ahead
>>> uv.round(2).tolist(), bool(in_front[0])  # above the image centre: the camera pitches down 3 deg
([[63.5, 58.71]], True)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

from cmmi_bench.core.geometry import matrix_to_quaternion
from cmmi_bench.core.palette import (
    CAMERA_LAYER_RGB,
    CAMERA_SKY_HORIZON_RGB,
    CAMERA_SKY_TOP_RGB,
    CATEGORY_RGB,
    RGB,
)
from cmmi_bench.core.schema import (
    Box3D,
    MapElement,
    MapLayer,
    Pose,
    SensorModality,
    SensorRef,
    SourceDataset,
    default_sensor_role,
)
from cmmi_bench.synth.markings import GROUND_AREA_LAYERS, PAINTED_LINE_LAYERS, marking_quads, zebra_stripes

#: The channel name of the front camera (nuScenes naming).
FRONT_CAMERA_CHANNEL = "CAM_FRONT"
#: Near clipping plane, metres along the optical axis: nothing closer is drawn or projected.
NEAR_PLANE_M = 0.1
#: Polygons are clipped this many pixels outside the image, so no clipped edge is visible.
_CLIP_MARGIN_PX = 2.0
#: Sub-pixel bits for OpenCV's polygon fill (coordinates are passed as fixed point).
_SHIFT = 4
#: Direction towards the sun in the ego frame (unit), and the flat-shading model:
#: shade = ambient + diffuse * max(0, n . sun).
_SUN_EGO = np.array([-0.5, 0.4, 1.0]) / np.linalg.norm([-0.5, 0.4, 1.0])
_AMBIENT = 0.45
_DIFFUSE = 0.55
#: Box edges are drawn in the face colour times this factor.
_EDGE_DARKEN = 0.55

# Box corners in box-local units (multiply by size): bottom FL, FR, RR, RL, then top FL, FR, RR, RL.
_UNIT_CORNERS = 0.5 * np.array(
    [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]],
    dtype=np.float64,
)
# Faces as corner indices (cyclic order) with their outward normals in the box frame.
_FACES = np.array([[0, 1, 5, 4], [3, 7, 6, 2], [0, 4, 7, 3], [1, 2, 6, 5], [4, 5, 6, 7], [0, 3, 2, 1]])
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64)


@dataclass(frozen=True, slots=True, eq=False)
class PinholeCamera:
    """A distortion-free pinhole camera mounted on the ego vehicle.

    Attributes
    ----------
    width, height : image size, pixels.
    intrinsics : (3, 3) ``K`` in pixels, ``(u, v, 1) ~ K @ p_camera`` (camera frame: x right,
        y down, z forward; image: integer coordinates at pixel centres).
    sensor_to_ego : the camera frame's pose in the ego frame (rear axle, x forward, y left, z up).

    Examples
    --------
    >>> cam = default_front_camera(64, 48)
    >>> cam.width, cam.height, cam.ego_to_camera.shape
    (64, 48, (4, 4))
    """

    width: int
    height: int
    intrinsics: NDArray[np.float64]
    sensor_to_ego: Pose

    def __post_init__(self) -> None:
        k = np.array(self.intrinsics, dtype=np.float64, copy=True)
        if k.shape != (3, 3) or not np.allclose(k[2], [0.0, 0.0, 1.0]) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(f"intrinsics: expected a (3, 3) pinhole matrix with last row (0, 0, 1), got {k.tolist()}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        k.flags.writeable = False
        object.__setattr__(self, "intrinsics", k)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PinholeCamera):
            return NotImplemented
        return (
            (self.width, self.height) == (other.width, other.height)
            and bool(np.array_equal(self.intrinsics, other.intrinsics))
            and self.sensor_to_ego == other.sensor_to_ego
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def ego_to_camera(self) -> NDArray[np.float64]:
        """(4, 4) homogeneous transform taking ego-frame points into the camera frame."""
        m = self.sensor_to_ego.matrix
        inv = np.eye(4)
        inv[:3, :3] = m[:3, :3].T
        inv[:3, 3] = -m[:3, :3].T @ m[:3, 3]
        return inv

    def to_sensor_ref(
        self, path: str, timestamp_us: int, *, channel: str = FRONT_CAMERA_CHANNEL, fmt: str = "jpg"
    ) -> SensorRef:
        """The :class:`SensorRef` of an image taken with this camera, stored at ``path``.

        Examples
        --------
        >>> cam = default_front_camera(64, 64)
        >>> PinholeCamera.from_sensor_ref(cam.to_sensor_ref("a.jpg", 0)) == cam
        True
        """
        return SensorRef(
            channel=channel,
            modality=SensorModality.camera,
            path=path,
            format=fmt,
            timestamp_us=timestamp_us,
            sensor_to_ego=self.sensor_to_ego,
            width=self.width,
            height=self.height,
            intrinsics=self.intrinsics,
            role=default_sensor_role(SourceDataset.synthetic, channel, SensorModality.camera),
        )

    @classmethod
    def from_sensor_ref(cls, ref: SensorRef) -> PinholeCamera:
        """The camera described by a camera :class:`SensorRef` (size, intrinsics, mount)."""
        if ref.modality is not SensorModality.camera or ref.intrinsics is None:
            raise ValueError(f"sensor {ref.channel!r}: expected a camera with intrinsics, got {ref.modality.value}")
        return cls(ref.width, ref.height, ref.intrinsics, ref.sensor_to_ego)


def default_front_camera(
    width: int = 256,
    height: int = 256,
    *,
    hfov_deg: float = 70.0,
    pitch_down_deg: float = 3.0,
    mount_ego: tuple[float, float, float] = (1.7, 0.0, 1.5),
) -> PinholeCamera:
    """A forward-looking camera at nuScenes' CAM_FRONT position, square pixels.

    Mounted at ``mount_ego`` (ego frame, metres: 1.7 m ahead of the rear axle, on the
    centreline, 1.5 m above the ground), optical axis along ego +x pitched down by
    ``pitch_down_deg``, no roll. Intrinsics: ``fx = fy = (width / 2) / tan(hfov / 2)``,
    principal point at the image centre ``((width - 1) / 2, (height - 1) / 2)``, no skew.
    The vertical field of view follows from the aspect ratio.

    Parameters
    ----------
    width, height
        Image size in pixels (256 x 256 by default, cheap on a CPU; 384 x 384 and up work).
    hfov_deg
        Horizontal field of view, degrees (nuScenes' CAM_FRONT has about 65-70).
    pitch_down_deg
        Downward tilt of the optical axis, degrees (shows a little more road).
    mount_ego
        Optical centre in the ego frame, metres.

    Examples
    --------
    >>> cam = default_front_camera(384, 384)
    >>> round(float(cam.intrinsics[0, 0]), 2), float(cam.intrinsics[0, 2])
    (274.2, 191.5)
    """
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2.0)
    k = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])
    # Columns: camera x (right) = ego -y, camera y (down) = ego -z, camera z (forward) = ego +x.
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    p = np.radians(pitch_down_deg)
    pitch = np.array([[np.cos(p), 0.0, np.sin(p)], [0.0, 1.0, 0.0], [-np.sin(p), 0.0, np.cos(p)]])  # about ego +y
    rotation = matrix_to_quaternion(pitch @ level)
    return PinholeCamera(width, height, k, Pose(np.asarray(mount_ego, dtype=np.float64), rotation))


def project_points(
    camera: PinholeCamera, points_ego: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Project ego-frame points into the image.

    Parameters
    ----------
    camera
        The camera.
    points_ego
        ``(N, 3)`` points in the ego frame, metres.

    Returns
    -------
    uv
        ``(N, 2)`` pixel coordinates (u right, v down, integer at pixel centres); NaN for
        points not in front of the camera (their perspective projection is meaningless).
        Points in front but outside the image get coordinates outside ``[0, W) x [0, H)``.
    depth
        ``(N,)`` z in the camera frame (distance along the optical axis), metres.
    in_front
        ``(N,)`` True where ``depth > NEAR_PLANE_M``.

    Examples
    --------
    >>> cam = default_front_camera(100, 100, pitch_down_deg=0.0)
    >>> uv, depth, ok = project_points(cam, [[11.7, 0.0, 1.5], [0.0, 0.0, 1.5]])
    >>> uv[0].tolist(), depth.tolist(), ok.tolist()
    ([49.5, 49.5], [10.0, -1.7], [True, False])
    """
    points = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
    t = camera.ego_to_camera
    cam = points @ t[:3, :3].T + t[:3, 3]
    depth = cam[:, 2]
    in_front = depth > NEAR_PLANE_M
    uv = np.full((len(points), 2), np.nan)
    h = cam[in_front] @ camera.intrinsics.T
    uv[in_front] = h[:, :2] / h[:, 2:3]
    return uv, depth, in_front


def render_camera(
    camera: PinholeCamera, map_elements_ego: Sequence[MapElement], boxes: Sequence[Box3D]
) -> NDArray[np.uint8]:
    """Render what ``camera`` sees of a flat world: map on the ground plane, boxes on top.

    Parameters
    ----------
    camera
        The camera (its ``sensor_to_ego`` places it in the ego frame).
    map_elements_ego
        Map elements with geometry in the **ego frame** (as :meth:`Dataset.local_map`
        returns them), lying on the ground plane z = 0. Drawn layers: walkway, carpark,
        drivable_area, intersection (areas), ped_crossing (zebra stripes), stop_line
        (area), road_boundary, lane_divider (dashed), road_divider (lines); lane,
        lane_connector and roadblock are the same asphalt and are not drawn separately.
        Ground beyond the given elements is off-road.
    boxes
        3-D boxes in the ego frame (centre, size ``(l, w, h)``, yaw), drawn solid in the
        colour of their category (:data:`cmmi_bench.core.palette.CATEGORY_RGB`), each face
        multiplied by its shade.

    Returns
    -------
    ``(height, width, 3)`` uint8 **RGB** image.

    Examples
    --------
    >>> import numpy as np
    >>> from cmmi_bench.core.schema import Box3D
    >>> from cmmi_bench.core.taxonomy import Category
    >>> cam = default_front_camera(64, 64)
    >>> car = Box3D("b", "t", Category.car, "car", (12.0, 0.0, 0.8), (4.5, 1.9, 1.6), 0.0, (0.0, 0.0))
    >>> bool((render_camera(cam, [], [car]) == render_camera(cam, [], [car])).all())
    True
    """
    img = np.empty((camera.height, camera.width, 3), dtype=np.uint8)
    _paint_sky_and_ground(img, camera)
    by_layer: dict[MapLayer, list[shapely.Geometry]] = {}
    for element in map_elements_ego:
        by_layer.setdefault(element.layer, []).append(element.geometry)
    shapes: list[_Shape] = []
    for layer in GROUND_AREA_LAYERS:
        shapes += _ground_shapes(_polygons(by_layer.get(layer, [])), CAMERA_LAYER_RGB[layer])
    stripes = [s for c in _polygons(by_layer.get(MapLayer.ped_crossing, [])) for s in zebra_stripes(c)]
    shapes += _ground_shapes(stripes, CAMERA_LAYER_RGB[MapLayer.ped_crossing])
    shapes += _ground_shapes(_polygons(by_layer.get(MapLayer.stop_line, [])), CAMERA_LAYER_RGB[MapLayer.stop_line])
    for layer, width_m, dash_m, gap_m in PAINTED_LINE_LAYERS:
        lines = [
            part
            for g in by_layer.get(layer, [])
            for part in shapely.get_parts(g)
            if isinstance(part, shapely.LineString)
        ]
        quads = marking_quads(lines, width_m, dash_m=dash_m, gap_m=gap_m)
        ground = np.concatenate([quads, np.zeros(quads.shape[:2] + (1,))], axis=2)
        shapes += [_Shape((q,), CAMERA_LAYER_RGB[layer]) for q in ground]
    shapes += _box_shapes(camera, boxes)
    _paint_shapes(img, camera, shapes)
    return img


# --------------------------------------------------------------------------------------
# internals
# --------------------------------------------------------------------------------------


def _polygons(geometries: Sequence[shapely.Geometry]) -> list[shapely.Polygon]:
    return [p for g in geometries for p in shapely.get_parts(g) if isinstance(p, shapely.Polygon) and not p.is_empty]


@dataclass(frozen=True, slots=True)
class _Shape:
    """One filled polygon to paint: ``rings`` (V, 3) ego-frame points, exterior first, then holes."""

    rings: tuple[NDArray[np.float64], ...]
    fill: RGB
    edge: RGB | None = None


def _ground_shapes(polygons: Sequence[shapely.Polygon], rgb: RGB) -> list[_Shape]:
    """Ground polygons (z = 0) as shapes; holes are kept as rings (OpenCV fills even-odd)."""
    shapes = []
    for poly in polygons:
        rings = []
        for ring in (poly.exterior, *poly.interiors):
            xy = shapely.get_coordinates(ring)[:-1]
            if len(xy) >= 3:
                rings.append(np.column_stack([xy, np.zeros(len(xy))]))
        if rings:
            shapes.append(_Shape(tuple(rings), rgb))
    return shapes


def _box_shapes(camera: PinholeCamera, boxes: Sequence[Box3D]) -> list[_Shape]:
    """The camera-facing faces of every box, boxes far to near (painter's order).

    A box is convex, so its camera-facing faces never overlap each other in the image and
    need no order among themselves.
    """
    if not boxes:
        return []
    centers = np.array([b.center for b in boxes])
    sizes = np.array([b.size for b in boxes])
    yaws = np.array([b.yaw for b in boxes])
    cos, sin = np.cos(yaws), np.sin(yaws)
    rot = np.zeros((len(boxes), 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = cos, -sin, sin, cos, 1.0
    corners = np.einsum("bij,bkj->bki", rot, _UNIT_CORNERS[None] * sizes[:, None, :]) + centers[:, None, :]  # (B, 8, 3)
    normals = np.einsum("bij,fj->bfi", rot, _FACE_NORMALS)  # (B, 6, 3), ego frame
    face_pts = corners[:, _FACES]  # (B, 6, 4, 3)
    eye = camera.sensor_to_ego.translation
    facing = np.einsum("bfi,bfi->bf", face_pts.mean(axis=2) - eye, normals) < 0.0
    shade = _AMBIENT + _DIFFUSE * np.clip(normals @ _SUN_EGO, 0.0, None)  # (B, 6)
    base = np.array([CATEGORY_RGB[b.category] for b in boxes], dtype=np.float64)
    fill = np.clip(np.round(base[:, None, :] * shade[..., None]), 0, 255).astype(int)  # (B, 6, 3)
    edge = np.clip(np.round(fill * _EDGE_DARKEN), 0, 255).astype(int)
    order = np.argsort(-np.linalg.norm(centers - eye, axis=1), kind="stable")
    return [
        _Shape((face_pts[b, f],), _rgb(fill[b, f]), _rgb(edge[b, f])) for b in order for f in np.flatnonzero(facing[b])
    ]


def _rgb(values: NDArray[np.int_]) -> RGB:
    r, g, b = values.tolist()
    return (r, g, b)


def _paint_shapes(img: NDArray[np.uint8], camera: PinholeCamera, shapes: Sequence[_Shape]) -> None:
    """Clip every shape to the view frustum, project it and fill it, in the given order.

    One matrix product classifies every vertex against every frustum plane; only rings
    that straddle a plane go through the clipper, the others are kept or dropped whole.
    A shape whose exterior is clipped away is skipped (its holes lie inside it).
    """
    rings = [ring for shape in shapes for ring in shape.rings]
    if not rings:
        return
    planes = _frustum_planes(camera)
    t = camera.ego_to_camera
    sizes = np.array([len(r) for r in rings])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    cam = np.concatenate(rings) @ t[:3, :3].T + t[:3, 3]
    side = cam @ planes[:, :3].T + planes[:, 3]  # (N, 5): >= 0 inside
    lowest = np.minimum.reduceat(side, starts, axis=0)
    highest = np.maximum.reduceat(side, starts, axis=0)
    # (R,) each: a row reduction of a 2-D array, which numpy's stubs type as scalar-or-array
    dropped = cast(NDArray[np.bool_], (highest < 0.0).any(axis=1))
    whole = cast(NDArray[np.bool_], (lowest >= 0.0).all(axis=1))
    projected = _to_fixed_point(cam, camera.intrinsics)  # valid only where the vertex is in front
    pixel_rings: list[NDArray[np.int32] | None] = []
    for i, (start, size) in enumerate(zip(starts.tolist(), sizes.tolist())):
        if dropped[i]:
            pixel_rings.append(None)
        elif whole[i]:
            pixel_rings.append(projected[start : start + size])
        else:
            ring = cam[start : start + size]
            for p in np.flatnonzero(lowest[i] < 0.0):
                ring = _clip_convex(ring, planes[p])
                if len(ring) < 3:
                    break
            pixel_rings.append(_to_fixed_point(ring, camera.intrinsics) if len(ring) >= 3 else None)
    at = 0
    for shape in shapes:
        mine = pixel_rings[at : at + len(shape.rings)]
        at += len(shape.rings)
        if mine[0] is None:
            continue
        cv2.fillPoly(img, [r for r in mine if r is not None], shape.fill, cv2.LINE_AA, _SHIFT)
        if shape.edge is not None:
            cv2.polylines(img, [mine[0]], True, shape.edge, 1, cv2.LINE_AA, _SHIFT)


def _to_fixed_point(cam: NDArray[np.float64], intrinsics: NDArray[np.float64]) -> NDArray[np.int32]:
    """Camera-frame points to pixel coordinates in ``_SHIFT``-bit fixed point (garbage behind the camera)."""
    h = cam @ intrinsics.T
    depth = np.where(h[:, 2:3] > NEAR_PLANE_M, h[:, 2:3], 1.0)
    return np.round(h[:, :2] / depth * (1 << _SHIFT)).astype(np.int32)


def _frustum_planes(camera: PinholeCamera) -> NDArray[np.float64]:
    """(5, 4) half-spaces ``n . p + d >= 0`` (camera frame) of the near plane and the image sides.

    For ``z > 0``, ``u >= u0`` is ``(K[0] - u0 K[2]) . p >= 0`` (and alike for the other sides).
    """
    k = camera.intrinsics
    m = _CLIP_MARGIN_PX
    u0, u1 = -0.5 - m, camera.width - 0.5 + m
    v0, v1 = -0.5 - m, camera.height - 0.5 + m
    normals = np.stack([k[2], k[0] - u0 * k[2], u1 * k[2] - k[0], k[1] - v0 * k[2], v1 * k[2] - k[1]])
    return np.column_stack([normals, [-NEAR_PLANE_M, 0.0, 0.0, 0.0, 0.0]])


def _clip_convex(points: NDArray[np.float64], plane: NDArray[np.float64]) -> NDArray[np.float64]:
    """Sutherland-Hodgman: the part of polygon ``(V, D)`` where ``plane[:D] . p + plane[D] >= 0``.

    Vectorised over edges: vertex ``i`` is kept if inside, and the crossing point of edge
    ``i -> i+1`` is emitted after it when the edge crosses the plane.
    """
    dim = points.shape[1]
    s = points @ plane[:dim] + plane[dim]
    nxt = np.concatenate([points[1:], points[:1]])
    s_nxt = np.concatenate([s[1:], s[:1]])
    inside = s >= 0.0
    crosses = inside != (s_nxt >= 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(crosses, s / (s - s_nxt), 0.0)
    crossing = points + t[:, None] * (nxt - points)
    candidates = np.stack([points, crossing], axis=1).reshape(-1, dim)
    return candidates[np.stack([inside, crosses], axis=1).reshape(-1)]


def _paint_sky_and_ground(img: NDArray[np.uint8], camera: PinholeCamera) -> None:
    """Sky gradient above the horizon, off-road ground below it.

    A pixel ray ``r = K^-1 (u, v, 1)`` points below the horizon when its ego-frame z
    component is negative, i.e. ``r . n < 0`` with ``n`` the ego up-axis in the camera frame;
    that is the half-plane ``l . (u, v, 1) < 0`` of the image with ``l = K^-T n``.
    """
    h, w = camera.height, camera.width
    up_cam = camera.ego_to_camera[:3, :3] @ np.array([0.0, 0.0, 1.0])
    line = np.linalg.inv(camera.intrinsics).T @ up_cam
    # Gradient from the top row to the horizon row at the image centre column (clamped).
    centre_u = (w - 1) / 2.0
    horizon_v = -(line[0] * centre_u + line[2]) / line[1] if abs(line[1]) > 1e-12 else h / 2.0
    frac = np.clip(np.arange(h) / max(horizon_v, 1.0), 0.0, 1.0)[:, None]
    sky = (1.0 - frac) * np.array(CAMERA_SKY_TOP_RGB) + frac * np.array(CAMERA_SKY_HORIZON_RGB)
    img[:] = np.round(sky).astype(np.uint8)[:, None, :]
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    ground = _clip_convex(corners, -line)
    if len(ground) >= 3:
        cv2.fillPoly(
            img, [np.round(ground * (1 << _SHIFT)).astype(np.int32)], CAMERA_LAYER_RGB["off_road"], cv2.LINE_AA, _SHIFT
        )
