"""The one colour palette of every picture the toolkit draws (camera renders, BEV frames).

All colours are **RGB** ``(r, g, b)`` tuples of ints in ``0..255``, because every image
the toolkit hands out is RGB; the encoders convert to OpenCV's BGR at the file boundary.
Categories keep the same colour in the camera image and in the BEV, so a box can be found
in both at a glance.

Examples
--------
>>> from cmmi_bench.core.taxonomy import Category
>>> CATEGORY_RGB[Category.car]
(31, 119, 180)
>>> set(CATEGORY_RGB) == set(Category)
True
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from cmmi_bench.core.schema import MapLayer, TrafficLightState
from cmmi_bench.core.taxonomy import Category

RGB = tuple[int, int, int]

#: Object colour per category (Tableau-style hues: distinct, readable on grey and white).
CATEGORY_RGB: Mapping[Category, RGB] = MappingProxyType(
    {
        Category.car: (31, 119, 180),
        Category.truck: (255, 127, 14),
        Category.bus: (44, 160, 44),
        Category.trailer: (140, 86, 75),
        Category.construction_vehicle: (188, 189, 34),
        Category.emergency_vehicle: (23, 190, 207),
        Category.other_vehicle: (82, 84, 163),
        Category.motorcycle: (227, 119, 194),
        Category.bicycle: (148, 103, 189),
        Category.pedestrian: (214, 39, 40),
        Category.animal: (196, 156, 148),
        Category.traffic_cone: (255, 152, 0),
        Category.barrier: (255, 187, 120),
        Category.sign: (219, 219, 141),
        Category.static_object: (158, 218, 229),
        Category.other: (199, 199, 199),
    }
)

#: Camera render: the world as a driver sees it.
CAMERA_SKY_TOP_RGB: RGB = (120, 165, 215)
CAMERA_SKY_HORIZON_RGB: RGB = (205, 222, 238)
CAMERA_LAYER_RGB: Mapping[MapLayer | str, RGB] = MappingProxyType(
    {
        "off_road": (112, 128, 96),  # the ground plane outside every mapped surface
        MapLayer.drivable_area: (78, 80, 86),
        MapLayer.intersection: (78, 80, 86),
        MapLayer.carpark: (98, 96, 104),
        MapLayer.walkway: (168, 166, 158),
        MapLayer.ped_crossing: (236, 236, 230),
        MapLayer.stop_line: (240, 240, 236),
        MapLayer.lane_divider: (226, 226, 220),
        MapLayer.road_divider: (236, 190, 50),
        MapLayer.road_boundary: (196, 196, 190),
    }
)

#: BEV frame: a light, map-like top view.
BEV_BACKGROUND_RGB: RGB = (246, 246, 244)
BEV_LAYER_RGB: Mapping[MapLayer, RGB] = MappingProxyType(
    {
        MapLayer.drivable_area: (196, 196, 202),
        MapLayer.intersection: (186, 186, 194),
        MapLayer.carpark: (222, 214, 230),
        MapLayer.walkway: (230, 226, 212),
        MapLayer.ped_crossing: (255, 255, 255),
        MapLayer.stop_line: (200, 60, 60),
        MapLayer.lane_divider: (255, 255, 255),
        MapLayer.road_divider: (230, 170, 30),
        MapLayer.road_boundary: (90, 90, 100),
    }
)
BEV_ROUTE_RGB: RGB = (164, 192, 236)
BEV_EGO_RGB: RGB = (20, 20, 24)
BEV_EGO_PAST_RGB: RGB = (120, 120, 128)
BEV_EGO_FUTURE_RGB: RGB = (0, 150, 136)
BEV_PREDICTION_RGB: RGB = (233, 30, 99)
BEV_CANDIDATE_RGB: RGB = (244, 143, 177)
CAPTION_BACKGROUND_RGB: RGB = (32, 33, 36)
CAPTION_TEXT_RGB: RGB = (240, 240, 240)

TRAFFIC_LIGHT_RGB: Mapping[TrafficLightState, RGB] = MappingProxyType(
    {
        TrafficLightState.green: (46, 160, 67),
        TrafficLightState.yellow: (240, 180, 0),
        TrafficLightState.red: (215, 40, 40),
        TrafficLightState.unknown: (150, 150, 150),
    }
)
