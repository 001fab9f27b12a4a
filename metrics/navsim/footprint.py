"""The ego footprint: nuPlan's Chrysler Pacifica and its box corners.

Corner order follows ``pdm_enums.BBCoordsIndex`` (FRONT_LEFT, REAR_LEFT, REAR_RIGHT,
FRONT_RIGHT, CENTER) and the arithmetic follows ``pdm_array_representation.
state_array_to_coords_array`` and ``pdm_geometry_utils.translate_lon_and_lat``: the centre is
the rear axle moved ``rear_axle_to_center`` along the heading, each corner the centre moved
``±half_length`` along the heading and ``±half_width`` along heading + pi/2.

Examples
--------
>>> import numpy as np
>>> c = ego_corners(np.zeros((1, 11)))
>>> c.shape, c[0, Corner.FRONT_LEFT].round(4).tolist(), c[0, Corner.CENTER].round(4).tolist()
((1, 5, 2), [4.049, 1.1485], [1.461, 0.0])
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.core.vehicle import PACIFICA, VehicleParameters
from cmmi_bench.metrics.navsim.state import StateIndex

__all__ = ["PACIFICA", "Corner", "VehicleParameters", "ego_corners"]


class Corner(IntEnum):
    """Rows of a corner array (``pdm_enums.BBCoordsIndex``)."""

    FRONT_LEFT = 0
    REAR_LEFT = 1
    REAR_RIGHT = 2
    FRONT_RIGHT = 3
    CENTER = 4


def ego_corners(states: NDArray[np.float64], vehicle: VehicleParameters = PACIFICA) -> NDArray[np.float64]:
    """Box corners and centre of ego states.

    Parameters
    ----------
    states : (..., 11) state arrays (rear axle, global frame).

    Returns
    -------
    (..., 5, 2) x, y in metres, rows in :class:`Corner` order.
    """
    heading = states[..., StateIndex.HEADING]
    # x and y apart: the same products and sums as on (x, y) pairs
    lon_unit = np.cos(heading), np.sin(heading)
    lat_unit = np.cos(heading + np.pi / 2), np.sin(heading + np.pi / 2)
    center = [states[..., axis] + vehicle.rear_axle_to_center * lon_unit[axis] for axis in (StateIndex.X, StateIndex.Y)]
    out = np.empty(states.shape[:-1] + (5, 2), dtype=np.float64)
    for corner, lon, lat in (
        (Corner.FRONT_LEFT, vehicle.half_length, vehicle.half_width),
        (Corner.REAR_LEFT, -vehicle.half_length, vehicle.half_width),
        (Corner.REAR_RIGHT, -vehicle.half_length, -vehicle.half_width),
        (Corner.FRONT_RIGHT, vehicle.half_length, -vehicle.half_width),
    ):
        for axis in (0, 1):
            # the translation is summed first, lateral term first, as translate_lon_and_lat does
            out[..., corner, axis] = center[axis] + (lat * lat_unit[axis] + lon * lon_unit[axis])
    for axis in (0, 1):
        out[..., Corner.CENTER, axis] = center[axis]
    return out


def box_corners(boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """Corners of oriented boxes, counter-clockwise from front-left (FL, RL, RR, FR).

    Parameters
    ----------
    boxes : (..., 5) centre x, y (m), heading (rad), length, width (m).

    Returns
    -------
    (..., 4, 2) corner x, y in metres.
    """
    x, y, heading, length, width = (boxes[..., i] for i in range(5))
    cos, sin = np.cos(heading), np.sin(heading)
    lon = np.stack([cos, sin], axis=-1) * (length / 2)[..., None]
    lat = np.stack([-sin, cos], axis=-1) * (width / 2)[..., None]
    center = np.stack([x, y], axis=-1)
    return np.stack([center + lon + lat, center - lon + lat, center - lon - lat, center + lon - lat], axis=-2)
