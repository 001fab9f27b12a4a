"""Line charts drawn with OpenCV: the paper's figures as RGB images, ready for PNG.

A :class:`Chart` is data only (axes, series of points, vertical reference lines, notes);
:func:`draw_chart` turns it into an image. Nothing here reads files or knows a metric.

Pixel mapping
-------------
The plot area is the rectangle whose frame lines are the pixel columns ``left`` and ``right``
and the pixel rows ``top`` and ``bottom`` (:class:`PlotArea`, returned by :func:`draw_chart`).
A data point ``(x, y)`` lands at

* ``u = left + f_x(x) * (right - left)`` (column), ``v = bottom - f_y(y) * (bottom - top)`` (row),
* ``f(value) = (value - low) / (high - low)`` on a linear axis and
  ``(log10 value - log10 low) / (log10 high - log10 low)`` on a log axis,

rounded to the nearest pixel; x grows to the right, y upwards. Images are RGB ``(H, W, 3)`` uint8.

Examples
--------
>>> chart = Chart("demo", Axis("x", 1.0, 100.0, log=True), Axis("y", 0.0, 10.0),
...               (Series("a", ((10.0, 5.0),), rgb=(31, 119, 180)),))
>>> img, area = draw_chart(chart, width=480, height=320)
>>> img.shape, area.pixel(chart.x, chart.y, 10.0, 5.0) == ((area.left + area.right) / 2, (area.top + area.bottom) / 2)
((320, 480, 3), True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.palette import RGB

#: Figure colours: white paper, dark frame and text, light grid.
BACKGROUND_RGB: RGB = (255, 255, 255)
FRAME_RGB: RGB = (40, 40, 48)
GRID_RGB: RGB = (226, 226, 230)
TEXT_RGB: RGB = (30, 30, 36)
NOTE_RGB: RGB = (90, 90, 100)

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TICK_SCALE = 0.42
_LABEL_SCALE = 0.5
_TITLE_SCALE = 0.6
_NOTE_SCALE = 0.38
_NOTE_LINE_PX = 16
_LEGEND_LINE_PX = 22
_MARKER_PX = 6
_TICK_PX = 5


class Marker(str, Enum):
    """A point's marker shape (always filled, so its centre pixel has the series colour)."""

    circle = "circle"
    square = "square"
    diamond = "diamond"


@dataclass(frozen=True)
class Axis:
    """One axis: its ``label``, data range ``[low, high]`` and scale (``log``: base-10, needs ``low > 0``)."""

    label: str
    low: float
    high: float
    log: bool = False

    def __post_init__(self) -> None:
        if not self.high > self.low or (self.log and not self.low > 0):
            raise ValueError(f"an axis needs high > low (and low > 0 on a log axis), got {self.low}..{self.high}")

    def fraction(self, value: float) -> float:
        """Where ``value`` sits between ``low`` (0) and ``high`` (1) on this axis's scale."""
        if self.log:
            return (math.log10(value) - math.log10(self.low)) / (math.log10(self.high) - math.log10(self.low))
        return (value - self.low) / (self.high - self.low)

    def ticks(self) -> list[float]:
        """Round tick values inside the range: 1-2-5 steps (linear), decades and their 2 and 5 multiples (log)."""
        if self.log:
            lo, hi = math.floor(math.log10(self.low)), math.ceil(math.log10(self.high))
            steps = (1.0, 2.0, 5.0) if hi - lo <= 3 else (1.0,)
            values = [m * 10.0**e for e in range(lo, hi + 1) for m in steps]
        else:
            raw = (self.high - self.low) / 6.0
            power = 10.0 ** math.floor(math.log10(raw))
            step = next(m * power for m in (1.0, 2.0, 5.0, 10.0) if m * power >= raw)
            values = [step * i for i in range(math.ceil(self.low / step), math.floor(self.high / step) + 1)]
        return [v for v in values if self.low - 1e-9 * abs(self.low) <= v <= self.high + 1e-9 * abs(self.high)]


@dataclass(frozen=True)
class Series:
    """Points of one legend entry, joined by a line in the given order when ``connect``.

    ``points`` are ``(x, y)`` in data units; ``point_labels`` (empty, or one per point) are
    written beside the markers.
    """

    label: str
    points: tuple[tuple[float, float], ...]
    point_labels: tuple[str, ...] = ()
    rgb: RGB = (31, 119, 180)
    marker: Marker = Marker.circle
    connect: bool = True

    def __post_init__(self) -> None:
        if self.point_labels and len(self.point_labels) != len(self.points):
            raise ValueError(f"{len(self.point_labels)} point labels for {len(self.points)} points")


@dataclass(frozen=True)
class VerticalLine:
    """A known x without a y (a dashed vertical line across the plot), with its legend ``label``."""

    x: float
    label: str
    rgb: RGB


@dataclass(frozen=True)
class Chart:
    """Everything a figure shows: title, axes, series, vertical lines and footnotes."""

    title: str
    x: Axis
    y: Axis
    series: tuple[Series, ...]
    verticals: tuple[VerticalLine, ...] = ()
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class PlotArea:
    """The pixel columns / rows of the plot frame (see the module docstring for the mapping)."""

    left: int
    top: int
    right: int
    bottom: int

    def pixel(self, x_axis: Axis, y_axis: Axis, x: float, y: float) -> tuple[float, float]:
        """``(u, v)``: column and row of data point ``(x, y)``, not rounded."""
        return (
            self.left + x_axis.fraction(x) * (self.right - self.left),
            self.bottom - y_axis.fraction(y) * (self.bottom - self.top),
        )


def axis_for(label: str, values: Sequence[float], *, log: bool = False, pad: float = 0.08) -> Axis:
    """An axis whose range holds ``values`` with ``pad`` of the span (of the log span on a log axis) either side.

    Examples
    --------
    >>> axis_for("PDMS", [80.0, 90.0]).low < 80.0 < 90.0 < axis_for("PDMS", [80.0, 90.0]).high
    True
    """
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    if not finite:
        raise ValueError(f"no finite value for axis {label!r}")
    if log:
        lo, hi = math.log10(min(finite)), math.log10(max(finite))
        span = max(hi - lo, 0.3)
        return Axis(
            label,
            10.0 ** (lo - pad * span - (span - (hi - lo)) / 2),
            10.0 ** (hi + pad * span + (span - (hi - lo)) / 2),
            log=True,
        )
    lo, hi = min(finite), max(finite)
    span = max(hi - lo, 1.0)
    mid_pad = (span - (hi - lo)) / 2
    return Axis(label, lo - pad * span - mid_pad, hi + pad * span + mid_pad)


def _text_width(text: str, scale: float) -> int:
    return cv2.getTextSize(text, _FONT, scale, 1)[0][0]


def _put(img: NDArray[np.uint8], text: str, origin: tuple[int, int], scale: float, rgb: RGB) -> None:
    cv2.putText(img, text, origin, _FONT, scale, rgb, 1, cv2.LINE_AA)


def _tick_text(value: float) -> str:
    return f"{value:g}"


def _marker(img: NDArray[np.uint8], u: int, v: int, marker: Marker, rgb: RGB) -> None:
    r = _MARKER_PX
    if marker is Marker.circle:
        cv2.circle(img, (u, v), r, rgb, -1, cv2.LINE_AA)
    elif marker is Marker.square:
        cv2.rectangle(img, (u - r + 1, v - r + 1), (u + r - 1, v + r - 1), rgb, -1)
    else:
        cv2.fillConvexPoly(
            img, np.array([[u, v - r - 1], [u + r + 1, v], [u, v + r + 1], [u - r - 1, v]], np.int32), rgb, cv2.LINE_AA
        )


def _dashed_vertical(img: NDArray[np.uint8], u: int, top: int, bottom: int, rgb: RGB) -> None:
    for v0 in range(top + 2, bottom - 1, 10):
        cv2.line(img, (u, v0), (u, min(v0 + 5, bottom - 2)), rgb, 2)


def draw_chart(chart: Chart, *, width: int = 1000, height: int = 640) -> tuple[NDArray[np.uint8], PlotArea]:
    """Draw ``chart``: frame, grid and ticks, lines and markers, point labels, legend (right), notes (below).

    Parameters
    ----------
    chart
        What to draw; points outside an axis range are clipped by the frame.
    width, height
        Image size in pixels; the legend takes what its longest entry needs on the right,
        the notes one text line each at the bottom.

    Returns
    -------
    ``((height, width, 3) uint8 RGB image, the plot frame)``.

    Examples
    --------
    >>> chart = Chart("t", Axis("x", 0.0, 4.0), Axis("y", 0.0, 4.0), (Series("s", ((1.0, 1.0), (3.0, 3.0))),))
    >>> img, area = draw_chart(chart, width=400, height=300)
    >>> u, v = (round(c) for c in area.pixel(chart.x, chart.y, 3.0, 3.0))
    >>> tuple(img[v, u]) == chart.series[0].rgb
    True
    """
    img = np.full((height, width, 3), BACKGROUND_RGB, dtype=np.uint8)
    notes = [line for note in chart.notes for line in wrap_text(note, width - 16, _NOTE_SCALE)]
    legend = [(s.label, s.rgb, s.marker) for s in chart.series] + [(v.label, v.rgb, None) for v in chart.verticals]
    legend_width = max((_text_width(text, _TICK_SCALE) for text, _, _ in legend), default=0) + 48
    y_tick_width = max((_text_width(_tick_text(t), _TICK_SCALE) for t in chart.y.ticks()), default=0)
    area = PlotArea(
        left=y_tick_width + 44, top=40, right=width - legend_width - 16, bottom=height - 56 - _NOTE_LINE_PX * len(notes)
    )
    if area.right - area.left < 80 or area.bottom - area.top < 80:
        raise ValueError(f"a {width} x {height} image leaves no room for the plot beside the legend and notes")

    def px(x: float, y: float) -> tuple[int, int]:
        u, v = area.pixel(chart.x, chart.y, x, y)
        return int(round(u)), int(round(v))

    # grid and ticks
    for t in chart.x.ticks():
        u = px(t, chart.y.low)[0]
        cv2.line(img, (u, area.top + 1), (u, area.bottom - 1), GRID_RGB, 1)
        cv2.line(img, (u, area.bottom), (u, area.bottom + _TICK_PX), FRAME_RGB, 1)
        text = _tick_text(t)
        _put(img, text, (u - _text_width(text, _TICK_SCALE) // 2, area.bottom + _TICK_PX + 16), _TICK_SCALE, TEXT_RGB)
    for t in chart.y.ticks():
        v = px(chart.x.low, t)[1]
        cv2.line(img, (area.left + 1, v), (area.right - 1, v), GRID_RGB, 1)
        cv2.line(img, (area.left - _TICK_PX, v), (area.left, v), FRAME_RGB, 1)
        text = _tick_text(t)
        _put(img, text, (area.left - _TICK_PX - 4 - _text_width(text, _TICK_SCALE), v + 5), _TICK_SCALE, TEXT_RGB)

    # data, clipped to the inside of the frame
    inner = img[area.top + 1 : area.bottom, area.left + 1 : area.right]
    view = np.ascontiguousarray(inner)
    offset = np.array([area.left + 1, area.top + 1])
    for line in chart.verticals:
        _dashed_vertical(view, px(line.x, chart.y.low)[0] - offset[0], 0, view.shape[0], line.rgb)
    for series in chart.series:
        pts = np.array([px(x, y) for x, y in series.points], dtype=np.int32) - offset
        if series.connect and len(pts) > 1:
            cv2.polylines(view, [pts], False, series.rgb, 2, cv2.LINE_AA)
    for series in chart.series:
        for (u, v), _ in zip(np.array([px(x, y) for x, y in series.points], dtype=np.int32) - offset, series.points):
            _marker(view, int(u), int(v), series.marker, series.rgb)
    for series in chart.series:
        anchors = np.array([px(x, y) for x, y in series.points], dtype=np.int32) - offset
        for i, ((u, v), text) in enumerate(zip(anchors, series.point_labels)):
            below = i % 2 == 1  # alternate above / below, so labels of neighbouring points do not overprint
            _put(
                view,
                text,
                (int(u) + _MARKER_PX - 2, int(v) + (2 * _MARKER_PX + 8 if below else -_MARKER_PX - 2)),
                _TICK_SCALE,
                series.rgb,
            )
    inner[:] = view

    # frame, axis labels, title
    cv2.rectangle(img, (area.left, area.top), (area.right, area.bottom), FRAME_RGB, 1)
    x_label = chart.x.label + (" (log scale)" if chart.x.log else "")
    _put(
        img,
        x_label,
        ((area.left + area.right - _text_width(x_label, _LABEL_SCALE)) // 2, area.bottom + 44),
        _LABEL_SCALE,
        TEXT_RGB,
    )
    y_label = cv2.rotate(
        _label_strip(chart.y.label + (" (log scale)" if chart.y.log else "")), cv2.ROTATE_90_COUNTERCLOCKWISE
    )
    v0 = max(0, (area.top + area.bottom - y_label.shape[0]) // 2)
    rows = min(y_label.shape[0], height - v0)
    img[v0 : v0 + rows, 4 : 4 + y_label.shape[1]] = y_label[:rows]
    _put(img, chart.title, (area.left, area.top - 14), _TITLE_SCALE, TEXT_RGB)

    # legend (right of the plot) and notes (below)
    x0 = area.right + 16
    for i, (text, rgb, marker) in enumerate(legend):
        v = area.top + 12 + i * _LEGEND_LINE_PX
        if marker is None:
            _dashed_vertical(img, x0 + 10, v - 8, v + 8, rgb)
        else:
            cv2.line(img, (x0, v), (x0 + 22, v), rgb, 2, cv2.LINE_AA)
            _marker(img, x0 + 11, v, marker, rgb)
        _put(img, text, (x0 + 32, v + 5), _TICK_SCALE, TEXT_RGB)
    for i, note in enumerate(notes):
        _put(img, note, (8, height - 8 - _NOTE_LINE_PX * (len(notes) - 1 - i)), _NOTE_SCALE, NOTE_RGB)
    return img, area


def wrap_text(text: str, width_px: int, scale: float) -> list[str]:
    """Greedy word wrap of ``text`` to lines at most ``width_px`` wide in OpenCV's simplex font at ``scale``.

    Examples
    --------
    >>> wrap_text("one two three", 60, 0.5)
    ['one two', 'three']
    """
    lines: list[str] = []
    current = ""
    for word in text.split():
        trial = f"{current} {word}".strip()
        if current and _text_width(trial, scale) > width_px:
            lines.append(current)
            current = word
        else:
            current = trial
    return [*lines, current] if current else lines


def _label_strip(text: str) -> NDArray[np.uint8]:
    """``text`` on a background strip, horizontal (rotated by the caller for a vertical axis label)."""
    (w, h), base = cv2.getTextSize(text, _FONT, _LABEL_SCALE, 1)
    strip = np.full((h + base + 6, w + 4, 3), BACKGROUND_RGB, dtype=np.uint8)
    _put(strip, text, (2, h + 3), _LABEL_SCALE, TEXT_RGB)
    return strip
