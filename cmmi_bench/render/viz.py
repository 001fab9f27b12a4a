"""Pictures of a sample: a bird's-eye view of the map and boxes, and the frame beside its camera image.

Frames and conventions
----------------------
* Inputs are in the sample's **ego frame** (rear axle, x forward, y left, z up, metres), as
  :meth:`cmmi_bench.core.store.Dataset.local_map` returns the map and as boxes and trajectories
  are stored.
* **BEV image**: the ego at the image centre, ego +x (forward) pointing **up**, ego +y
  (left) pointing **left**; an ego point ``(x, y)`` lands at pixel
  ``u = W / 2 - y * px_per_m``, ``v = H / 2 - x * px_per_m`` (u column, v row; integer
  coordinates at pixel centres, as OpenCV draws).
* Images are **RGB** ``(H, W, 3) uint8``; colours come from :mod:`cmmi_bench.core.palette`.

What the BEV shows, back to front: walkways, car parks, drivable area, intersections,
the route's lanes and lane connectors (tinted), zebra crossings, stop lines, road
boundaries, lane dividers (dashed), road dividers, lane connectors that have a traffic
light (centreline in the light's colour), optionally a heat layer (:class:`HeatLayer`, e.g.
POTR's risk cost map: translucent, light orange to dark red with the value, with a colour
bar), boxes (oriented rectangles in their category's colour with a heading tick), the ego
footprint, the ego's past (dots) and expert (GT) future (line), and optionally a model's
candidates (every one, thin), its chosen (refined) trajectory (thick) and its boxes (outlines).

Examples
--------
>>> import numpy as np
>>> from cmmi_bench.core.schema import EgoState, Pose, Sample
>>> s = Sample("t0", "synthetic", "train", "sc", "log", "town", 0, 0,
...            EgoState(Pose.identity(), (5.0, 0.0), (0.0, 0.0), 0.0))
>>> render_bev(s, [], extent_m=10.0, px_per_m=4.0).shape
(80, 80, 3)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import cv2
import numpy as np
import shapely
from numpy.typing import ArrayLike, NDArray

from cmmi_bench.core.geometry import box_corners_2d
from cmmi_bench.core.palette import (
    BEV_BACKGROUND_RGB,
    BEV_CANDIDATE_RGB,
    BEV_EGO_FUTURE_RGB,
    BEV_EGO_PAST_RGB,
    BEV_EGO_RGB,
    BEV_LAYER_RGB,
    BEV_PREDICTION_RGB,
    BEV_ROUTE_RGB,
    CAPTION_BACKGROUND_RGB,
    CAPTION_TEXT_RGB,
    CATEGORY_RGB,
    RGB,
    TRAFFIC_LIGHT_RGB,
)
from cmmi_bench.core.predictions import Prediction
from cmmi_bench.core.schema import MapElement, MapLayer, Sample, SensorModality, SensorRef, TrafficLightState
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.vehicle import PACIFICA
from cmmi_bench.render.figures import wrap_text
from cmmi_bench.sensors.image import read_image
from cmmi_bench.synth.camera import PinholeCamera, project_points
from cmmi_bench.synth.markings import GROUND_AREA_LAYERS, PAINTED_LINE_LAYERS, marking_quads, zebra_stripes

#: The ego footprint drawn in the BEV: nuPlan's Chrysler Pacifica (the NAVSIM ego), metres.
EGO_LENGTH_M = PACIFICA.length
EGO_WIDTH_M = PACIFICA.width
EGO_REAR_AXLE_TO_CENTER_M = PACIFICA.rear_axle_to_center

_SHIFT = 4  # sub-pixel bits for OpenCV drawing
_MIN_LINE_PX = 1.5  # painted lines are drawn at least this wide, so they survive zooming out
_MIN_OUTLINED_PX = 6.0  # smaller boxes get no outline or heading tick: those would hide the fill
_CAPTION_FONT = cv2.FONT_HERSHEY_SIMPLEX
_CAPTION_SCALE = 0.45
_CAPTION_LINE_PX = 18
_HEAT_LOW_RGB = np.array([255.0, 214.0, 90.0])  # the heat ramp: light orange (low) ...
_HEAT_HIGH_RGB = np.array([150.0, 10.0, 20.0])  # ... to dark red (the layer's maximum)
_HEAT_MAX_ALPHA = 0.55


@dataclass(frozen=True)
class HeatLayer:
    """A scalar field on an ego-frame BEV raster, drawn as a translucent heat layer.

    ``values`` is ``(H, W)``, row i along +x (forward), column j along +y (left); pixel
    ``(i, j)`` is centred at ``x = x_min + (i + pixel_centre) * resolution``,
    ``y = y_min + (j + pixel_centre) * resolution`` (metres), the layout of
    :class:`cmmi_bench.models.refine.BevGridSpec` and of a run's ``bev_seg`` arrays. The colour
    and opacity grow with ``value / max(values)``; 0 is transparent. ``label`` names it on the
    colour bar.
    """

    values: NDArray[np.float64]
    x_min: float
    y_min: float
    resolution: float
    pixel_centre: float = 0.5
    label: str = "risk"


class _BevCanvas:
    """An RGB canvas with the ego-frame -> pixel mapping of the BEV (ego up, left is left)."""

    def __init__(self, extent_m: float, px_per_m: float) -> None:
        size = int(round(2.0 * extent_m * px_per_m))
        self.px_per_m = px_per_m
        self.img = np.empty((size, size, 3), dtype=np.uint8)
        self.img[:] = BEV_BACKGROUND_RGB
        self.center = size / 2.0

    def pixels(self, xy: ArrayLike) -> NDArray[np.int32]:
        """``(..., 2)`` ego x, y (metres) to fixed-point pixel (u, v) with ``_SHIFT`` bits."""
        p = np.asarray(xy, dtype=np.float64)
        u = self.center - p[..., 1] * self.px_per_m
        v = self.center - p[..., 0] * self.px_per_m
        return np.round(np.stack([u, v], axis=-1) * (1 << _SHIFT)).astype(np.int32)

    def fill_polygons(self, polygons: Sequence[shapely.Polygon], rgb: RGB) -> None:
        for poly in polygons:
            rings = [self.pixels(shapely.get_coordinates(r)[:-1]) for r in (poly.exterior, *poly.interiors)]
            cv2.fillPoly(self.img, [r for r in rings if len(r) >= 3], rgb, cv2.LINE_AA, _SHIFT)

    def fill_quads(self, quads: NDArray[np.float64], rgb: RGB) -> None:
        for q in self.pixels(quads):
            cv2.fillConvexPoly(self.img, q, rgb, cv2.LINE_AA, _SHIFT)

    def polyline(self, xy: ArrayLike, rgb: RGB, thickness: int = 1, closed: bool = False) -> None:
        cv2.polylines(self.img, [self.pixels(xy)], closed, rgb, thickness, cv2.LINE_AA, _SHIFT)

    def heat(self, layer: HeatLayer) -> float:
        """Blend ``layer`` over the canvas (bilinear from its raster; transparent outside it); returns its maximum."""
        values = np.asarray(layer.values, dtype=np.float32)
        peak = float(np.nanmax(values)) if values.size else 0.0
        if not peak > 0:
            return max(peak, 0.0)
        size = self.img.shape[0]
        centres = np.arange(size, dtype=np.float64)
        metres = (self.center - centres) / self.px_per_m  # ego x of image row v, and ego y of image column u
        rows = (metres - layer.x_min) / layer.resolution - layer.pixel_centre
        cols = (metres - layer.y_min) / layer.resolution - layer.pixel_centre
        map_cols, map_rows = np.meshgrid(cols, rows)  # image (v, u): source column from y(u), row from x(v)
        sampled = cv2.remap(
            values,
            map_cols.astype(np.float32),
            map_rows.astype(np.float32),
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        t = np.clip(np.nan_to_num(sampled, nan=0.0) / peak, 0.0, 1.0)[..., None]
        colour = _HEAT_LOW_RGB + t * (_HEAT_HIGH_RGB - _HEAT_LOW_RGB)
        alpha = _HEAT_MAX_ALPHA * np.sqrt(t)
        self.img[:] = np.round(self.img * (1.0 - alpha) + colour * alpha).astype(np.uint8)
        return peak

    def dots(self, xy: ArrayLike, rgb: RGB, radius_px: int) -> None:
        for c in self.pixels(np.reshape(xy, (-1, 2))):
            cv2.circle(self.img, (int(c[0]), int(c[1])), radius_px << _SHIFT, rgb, -1, cv2.LINE_AA, _SHIFT)


def render_bev(
    sample: Sample,
    map_elements_ego: Sequence[MapElement],
    *,
    extent_m: float = 32.0,
    px_per_m: float = 8.0,
    predictions: Prediction | None = None,
    heat: HeatLayer | None = None,
) -> NDArray[np.uint8]:
    """Bird's-eye view of one sample: map layers, boxes, ego footprint, past and future.

    Parameters
    ----------
    sample
        The sample (its boxes, ego past/future, route lane ids and traffic lights are drawn).
    map_elements_ego
        Map elements in the sample's **ego frame** (``Dataset.local_map(sample, radius)``).
    extent_m
        Half the side of the square view, metres; the ego sits at the centre.
    px_per_m
        Resolution; the image is ``round(2 * extent_m * px_per_m)`` pixels square.
    predictions
        A model's output for this sample (ego frame): its candidates are drawn thin, its
        chosen trajectory thick, its boxes as outlines.
    heat
        A scalar field (e.g. POTR's risk cost map) blended over the map layers, under the
        boxes and trajectories, with a colour bar in the top-right corner.

    Returns
    -------
    ``(S, S, 3)`` uint8 RGB image, ego +x up (see the module docstring for the mapping).

    Examples
    --------
    >>> import numpy as np, shapely
    >>> from cmmi_bench.core.schema import EgoState, Pose, Sample, MapElement
    >>> s = Sample("t0", "synthetic", "train", "sc", "log", "town", 0, 0,
    ...            EgoState(Pose.identity(), (5.0, 0.0), (0.0, 0.0), 0.0))
    >>> road = MapElement("m", "r", "drivable_area", shapely.box(-40, -4, 40, 4))
    >>> img = render_bev(s, [road], extent_m=16.0, px_per_m=4.0)
    >>> img.shape, len(np.unique(img.reshape(-1, 3), axis=0)) > 2
    ((128, 128, 3), True)
    """
    canvas = _BevCanvas(extent_m, px_per_m)
    by_layer: dict[MapLayer, list[MapElement]] = {}
    for element in map_elements_ego:
        by_layer.setdefault(element.layer, []).append(element)

    def polygons(layer: MapLayer, keep: set[str] | None = None) -> list[shapely.Polygon]:
        return [
            p
            for e in by_layer.get(layer, [])
            if keep is None or e.element_id in keep
            for p in shapely.get_parts(e.geometry)
            if isinstance(p, shapely.Polygon) and not p.is_empty
        ]

    for layer in GROUND_AREA_LAYERS:
        canvas.fill_polygons(polygons(layer), BEV_LAYER_RGB[layer])
    route = set(sample.route_lane_ids)
    canvas.fill_polygons(polygons(MapLayer.lane, route) + polygons(MapLayer.lane_connector, route), BEV_ROUTE_RGB)
    canvas.fill_polygons(
        [s for c in polygons(MapLayer.ped_crossing) for s in zebra_stripes(c)], BEV_LAYER_RGB[MapLayer.ped_crossing]
    )
    canvas.fill_polygons(polygons(MapLayer.stop_line), BEV_LAYER_RGB[MapLayer.stop_line])
    for layer, width_m, dash_m, gap_m in PAINTED_LINE_LAYERS:
        lines = [
            p
            for e in by_layer.get(layer, [])
            for p in shapely.get_parts(e.geometry)
            if isinstance(p, shapely.LineString)
        ]
        quads = marking_quads(lines, max(width_m, _MIN_LINE_PX / px_per_m), dash_m=dash_m, gap_m=gap_m)
        canvas.fill_quads(quads, BEV_LAYER_RGB[layer])
    _draw_traffic_lights(canvas, sample, by_layer.get(MapLayer.lane_connector, []))
    peak = None if heat is None else canvas.heat(heat)
    _draw_boxes(canvas, sample)
    _draw_ego(canvas, sample)
    if predictions is not None:
        _draw_prediction(canvas, predictions)
    _draw_scale_bar(canvas)
    if heat is not None and peak is not None:
        _draw_colour_bar(canvas, heat.label, peak)
    return canvas.img


def render_frame(
    dataset: Dataset,
    sample: Sample,
    *,
    predictions: Prediction | None = None,
    extent_m: float = 32.0,
    px_per_m: float = 8.0,
    heat: HeatLayer | None = None,
    notes: Sequence[str] = (),
) -> NDArray[np.uint8]:
    """The BEV of ``sample`` beside its front camera image, with a caption below.

    The camera panel is the sample's ``CAM_FRONT`` payload (read from
    ``dataset.sensor_root / ref.path``) scaled to the BEV's height, with the expert's
    future (and the predicted trajectory, if given) projected onto the road through the
    sensor's intrinsics and extrinsics; a sample without a front camera gets a blank
    panel saying so. The caption holds the token, the driving command, the ego speed, the
    navigation prompt (wrapped), a colour key of the trajectories (with a prediction) and
    ``notes`` (one line each).

    Parameters
    ----------
    dataset
        The dataset the sample belongs to (map and sensor payloads are read from it).
    sample
        The sample to draw.
    predictions, extent_m, px_per_m, heat
        As for :func:`render_bev`.
    notes
        Extra caption lines (what the prediction and the heat layer are).

    Returns
    -------
    ``(H, W, 3)`` uint8 RGB image.

    Raises
    ------
    InputError
        The camera payload the sample references is missing or not a decodable image.

    Examples
    --------
    >>> import tempfile
    >>> from cmmi_bench.core.schema import EgoState, Pose
    >>> from cmmi_bench.core.store import DatasetWriter, SourceInfo
    >>> root = tempfile.mkdtemp()
    >>> s = Sample("t0", "synthetic", "train", "sc", "log", "town", 0, 0,
    ...            EgoState(Pose.identity(), (5.0, 0.0), (0.0, 0.0), 0.0), prompt="go straight")
    >>> with DatasetWriter(root, SourceInfo("synthetic", "1")) as w:
    ...     w.write_scene("sc", [s])
    >>> render_frame(Dataset(root), s, extent_m=8.0, px_per_m=8.0).shape[:2]
    (174, 260)
    """
    local_map = dataset.local_map(sample, radius=extent_m * np.sqrt(2.0))  # the whole square view
    bev = render_bev(sample, local_map, extent_m=extent_m, px_per_m=px_per_m, predictions=predictions, heat=heat)
    size = bev.shape[0]
    ref = _front_camera(sample)
    if ref is None:
        camera = _blank_panel(size, "no front camera image")
    else:
        camera = _camera_panel(dataset, sample, ref, predictions, size)
    gap = np.full((size, 4, 3), CAPTION_BACKGROUND_RGB, dtype=np.uint8)
    top = np.concatenate([bev, gap, camera], axis=1)
    speed = float(np.hypot(*sample.ego.velocity))
    header = f"{sample.token}   command: {sample.command.value}   speed: {speed:.1f} m/s"
    lines = [
        header,
        *_wrap(sample.prompt, top.shape[1] - 16),
        *(w for note in notes for w in _wrap(note, top.shape[1] - 16)),
    ]
    strips = [top, _caption(lines, top.shape[1])]
    if predictions is not None:
        k = 0 if predictions.candidates is None else len(predictions.candidates)
        strips.append(
            _key(
                [
                    ("GT (expert) future", BEV_EGO_FUTURE_RGB),
                    ("plan (refined, chosen)", BEV_PREDICTION_RGB),
                    (f"all {k} candidates", BEV_CANDIDATE_RGB),
                ],
                top.shape[1],
            )
        )
    return np.concatenate(strips, axis=0)


# --------------------------------------------------------------------------------------
# BEV pieces
# --------------------------------------------------------------------------------------


def _draw_traffic_lights(canvas: _BevCanvas, sample: Sample, connectors: Sequence[MapElement]) -> None:
    """Centrelines of the lane connectors a light governs, in the light's colour."""
    state = {light.lane_connector_id: light.state for light in sample.traffic_lights}
    for element in connectors:
        light = state.get(element.element_id)
        if light is None or light is TrafficLightState.unknown or element.centerline is None:
            continue
        canvas.polyline(shapely.get_coordinates(element.centerline), TRAFFIC_LIGHT_RGB[light], thickness=2)


def _box_outline(center_xy: ArrayLike, length: float, width: float, yaw: float) -> NDArray[np.float64]:
    corners: NDArray[np.float64] = box_corners_2d(center_xy, length, width, yaw)[0]
    return corners


def _heading_tick(center_xy: NDArray[np.float64], length: float, yaw: float) -> NDArray[np.float64]:
    """From the box centre to the middle of its front edge."""
    front = center_xy + 0.5 * length * np.array([np.cos(yaw), np.sin(yaw)])
    return np.stack([center_xy, front])


def _draw_boxes(canvas: _BevCanvas, sample: Sample) -> None:
    for box in sample.boxes:
        rgb = CATEGORY_RGB[box.category]
        corners = _box_outline(box.center[:2], box.size[0], box.size[1], box.yaw)
        cv2.fillConvexPoly(canvas.img, canvas.pixels(corners), rgb, cv2.LINE_AA, _SHIFT)
        if min(box.size[0], box.size[1]) * canvas.px_per_m >= _MIN_OUTLINED_PX:
            dark = _darken(rgb)
            canvas.polyline(corners, dark, closed=True)
            canvas.polyline(_heading_tick(box.center[:2], box.size[0], box.yaw), dark)


def _darken(rgb: RGB, factor: float = 0.55) -> RGB:
    """The outline colour of a filled shape: the fill, darker."""
    return (int(rgb[0] * factor), int(rgb[1] * factor), int(rgb[2] * factor))


def _draw_ego(canvas: _BevCanvas, sample: Sample) -> None:
    past = sample.ego_past.poses[sample.ego_past.valid, :2]
    if len(past):
        canvas.dots(past, BEV_EGO_PAST_RGB, 2)
    future = sample.ego_future.poses[sample.ego_future.valid, :2]
    if len(future):
        canvas.polyline(np.concatenate([[[0.0, 0.0]], future]), BEV_EGO_FUTURE_RGB, thickness=2)
        canvas.dots(future, BEV_EGO_FUTURE_RGB, 2)
    corners = _box_outline([EGO_REAR_AXLE_TO_CENTER_M, 0.0], EGO_LENGTH_M, EGO_WIDTH_M, 0.0)
    cv2.fillConvexPoly(canvas.img, canvas.pixels(corners), BEV_EGO_RGB, cv2.LINE_AA, _SHIFT)
    tick = _heading_tick(np.array([EGO_REAR_AXLE_TO_CENTER_M, 0.0]), EGO_LENGTH_M, 0.0)
    canvas.polyline(tick, BEV_BACKGROUND_RGB, thickness=2)


def _draw_prediction(canvas: _BevCanvas, prediction: Prediction) -> None:
    if prediction.candidates is not None:
        for candidate in np.asarray(prediction.candidates):
            canvas.polyline(np.concatenate([[[0.0, 0.0]], candidate[:, :2]]), BEV_CANDIDATE_RGB)
    trajectory = np.asarray(prediction.trajectory)[:, :2]
    canvas.polyline(np.concatenate([[[0.0, 0.0]], trajectory]), BEV_PREDICTION_RGB, thickness=2)
    canvas.dots(trajectory, BEV_PREDICTION_RGB, 2)
    for box in prediction.boxes:
        corners = _box_outline(box.center[:2], box.size[0], box.size[1], box.yaw)
        canvas.polyline(corners, CATEGORY_RGB[box.category], thickness=1, closed=True)


def _draw_colour_bar(canvas: _BevCanvas, label: str, peak: float) -> None:
    """The heat ramp from 0 (bottom) to the layer's maximum (top), in the top-right corner."""
    size = canvas.img.shape[0]
    height, width = max(24, size // 6), 8
    x1, y0 = size - 8, 8
    t = np.linspace(1.0, 0.0, height)[:, None, None]
    ramp = _HEAT_LOW_RGB + t * (_HEAT_HIGH_RGB - _HEAT_LOW_RGB)
    canvas.img[y0 : y0 + height, x1 - width : x1] = np.round(np.broadcast_to(ramp, (height, width, 3))).astype(np.uint8)
    for text, y in ((f"{label} {peak:.3g}", y0 + 9), ("0", y0 + height)):
        w = cv2.getTextSize(text, _CAPTION_FONT, 0.35, 1)[0][0]
        cv2.putText(canvas.img, text, (x1 - width - 4 - w, y), _CAPTION_FONT, 0.35, BEV_EGO_RGB, 1, cv2.LINE_AA)


def _draw_scale_bar(canvas: _BevCanvas) -> None:
    """A 10 m bar in the bottom-left corner (5 m when the view is small)."""
    size = canvas.img.shape[0]
    metres = 10 if 10 * canvas.px_per_m <= 0.4 * size else 5
    x0, y = 8, size - 10
    x1 = x0 + int(round(metres * canvas.px_per_m))
    cv2.line(canvas.img, (x0, y), (x1, y), BEV_EGO_RGB, 2, cv2.LINE_AA)
    cv2.putText(canvas.img, f"{metres} m", (x0, y - 5), _CAPTION_FONT, 0.35, BEV_EGO_RGB, 1, cv2.LINE_AA)


# --------------------------------------------------------------------------------------
# camera panel and caption
# --------------------------------------------------------------------------------------


def _front_camera(sample: Sample) -> SensorRef | None:
    """The sample's front camera by role, else its first camera (a picture of some view beats none)."""
    cameras = [s for s in sample.sensors if s.modality is SensorModality.camera]
    return sample.front_camera or (cameras[0] if cameras else None)


def _camera_panel(
    dataset: Dataset, sample: Sample, ref: SensorRef, prediction: Prediction | None, size: int
) -> NDArray[np.uint8]:
    img = read_image(dataset.sensor_root / ref.path, record=sample.token)
    if ref.intrinsics is not None:
        camera = PinholeCamera(img.shape[1], img.shape[0], ref.intrinsics, ref.sensor_to_ego)
        future = sample.ego_future.poses[sample.ego_future.valid, :2]
        _draw_ground_path(img, camera, future, BEV_EGO_FUTURE_RGB)
        if prediction is not None:
            _draw_ground_path(img, camera, np.asarray(prediction.trajectory)[:, :2], BEV_PREDICTION_RGB)
    width = max(1, int(round(img.shape[1] * size / img.shape[0])))
    interpolation = cv2.INTER_AREA if size < img.shape[0] else cv2.INTER_LINEAR
    # OpenCV's stubs type every image as integer-or-float; resizing keeps the uint8 of the decoded image
    return cast("NDArray[np.uint8]", cv2.resize(img, (width, size), interpolation=interpolation))


def _draw_ground_path(img: NDArray[np.uint8], camera: PinholeCamera, path_xy: NDArray[np.float64], rgb: RGB) -> None:
    """Draw an ego-frame ground path (from the rear axle on) into the camera image, where it is in front."""
    if not len(path_xy):
        return
    xy = np.concatenate([[[0.0, 0.0]], path_xy])
    uv, _, in_front = project_points(camera, np.column_stack([xy, np.zeros(len(xy))]))
    both = in_front[:-1] & in_front[1:]
    thickness = max(1, camera.width // 128)
    for a, b in zip(uv[:-1][both], uv[1:][both]):
        p0 = tuple(np.round(a * (1 << _SHIFT)).astype(int).tolist())
        p1 = tuple(np.round(b * (1 << _SHIFT)).astype(int).tolist())
        cv2.line(img, p0, p1, rgb, thickness, cv2.LINE_AA, _SHIFT)


def _blank_panel(size: int, message: str) -> NDArray[np.uint8]:
    panel = np.full((size, size, 3), CAPTION_BACKGROUND_RGB, dtype=np.uint8)
    cv2.putText(panel, message, (8, size // 2), _CAPTION_FONT, _CAPTION_SCALE, CAPTION_TEXT_RGB, 1, cv2.LINE_AA)
    return panel


def _wrap(text: str, width_px: int) -> list[str]:
    return wrap_text(text, width_px, _CAPTION_SCALE)


def _key(entries: Sequence[tuple[str, RGB]], width: int) -> NDArray[np.uint8]:
    """One caption line of colour swatches (a short thick line) and their names."""
    strip = np.full((_CAPTION_LINE_PX + 6, width, 3), CAPTION_BACKGROUND_RGB, dtype=np.uint8)
    x = 8
    for text, rgb in entries:
        cv2.line(strip, (x, 10), (x + 20, 10), rgb, 3, cv2.LINE_AA)
        cv2.putText(strip, text, (x + 26, 15), _CAPTION_FONT, _CAPTION_SCALE, CAPTION_TEXT_RGB, 1, cv2.LINE_AA)
        x += 26 + cv2.getTextSize(text, _CAPTION_FONT, _CAPTION_SCALE, 1)[0][0] + 18
    return strip


def _caption(lines: Sequence[str], width: int) -> NDArray[np.uint8]:
    strip = np.full((_CAPTION_LINE_PX * len(lines) + 10, width, 3), CAPTION_BACKGROUND_RGB, dtype=np.uint8)
    for i, line in enumerate(lines):
        cv2.putText(
            strip, line, (8, 18 + i * _CAPTION_LINE_PX), _CAPTION_FONT, _CAPTION_SCALE, CAPTION_TEXT_RGB, 1, cv2.LINE_AA
        )
    return strip
