"""The devkit's fixed vocabulary: detection classes, TP metrics, attributes and class exceptions."""

from __future__ import annotations

from enum import Enum


class DetectionClass(str, Enum):
    """The ten nuScenes detection classes, in the devkit's order."""

    CAR = "car"
    TRUCK = "truck"
    BUS = "bus"
    TRAILER = "trailer"
    CONSTRUCTION_VEHICLE = "construction_vehicle"
    PEDESTRIAN = "pedestrian"
    MOTORCYCLE = "motorcycle"
    BICYCLE = "bicycle"
    TRAFFIC_CONE = "traffic_cone"
    BARRIER = "barrier"


class TpMetric(str, Enum):
    """The five true-positive error metrics, in the devkit's order (``TP_METRICS``)."""

    TRANS_ERR = "trans_err"
    SCALE_ERR = "scale_err"
    ORIENT_ERR = "orient_err"
    VEL_ERR = "vel_err"
    ATTR_ERR = "attr_err"


#: Valid ``attribute_name`` values besides ``''``; a box stores the index into this tuple (-1 for '').
ATTRIBUTE_NAMES: tuple[str, ...] = (
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)

#: Classes removed when their centre lies inside a bicycle rack.
BIKE_RACK_CLASSES: frozenset[DetectionClass] = frozenset({DetectionClass.BICYCLE, DetectionClass.MOTORCYCLE})

#: Points of the interpolated recall axis (0, 0.01, ..., 1).
NUM_CURVE_POINTS = 101

CLASSES: tuple[DetectionClass, ...] = tuple(DetectionClass)
CLASS_INDEX = {c.value: i for i, c in enumerate(CLASSES)}
ATTRIBUTE_INDEX = {name: i for i, name in enumerate(ATTRIBUTE_NAMES)}

# Class exceptions of the devkit's DetectionEval.evaluate: these TP errors are undefined (NaN).
UNDEFINED_TP_METRICS = {
    DetectionClass.TRAFFIC_CONE: frozenset({TpMetric.ATTR_ERR, TpMetric.VEL_ERR, TpMetric.ORIENT_ERR}),
    DetectionClass.BARRIER: frozenset({TpMetric.ATTR_ERR, TpMetric.VEL_ERR}),
}
