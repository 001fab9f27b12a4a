"""The unified object taxonomy and the label maps of every source dataset.

Each box keeps the source dataset's own label (``Box3D.source_label``) next to the unified
:class:`Category`; evaluators that need a dataset's own classes (the nuScenes detection
classes, the 26 AV2 competition categories) derive them from the source label, so
unification never loses information.
"""

from __future__ import annotations

from collections.abc import Mapping
from enum import Enum


class Category(str, Enum):
    """Unified object categories across nuScenes, Lyft, AV2, nuPlan/NAVSIM, CARLA and synthetic data."""

    car = "car"
    truck = "truck"
    bus = "bus"
    trailer = "trailer"
    construction_vehicle = "construction_vehicle"
    emergency_vehicle = "emergency_vehicle"
    other_vehicle = "other_vehicle"
    motorcycle = "motorcycle"
    bicycle = "bicycle"
    pedestrian = "pedestrian"
    animal = "animal"
    traffic_cone = "traffic_cone"
    barrier = "barrier"
    sign = "sign"
    static_object = "static_object"
    other = "other"

    @property
    def is_vehicle(self) -> bool:
        """Motor vehicles (the NAVSIM/nuPlan ``vehicle`` type)."""
        return self in _VEHICLES

    @property
    def is_vulnerable(self) -> bool:
        """Pedestrians, cyclists, motorcyclists and animals."""
        return self in (Category.pedestrian, Category.bicycle, Category.motorcycle, Category.animal)

    @property
    def is_static(self) -> bool:
        """Objects that do not move on their own (cones, barriers, signs, debris)."""
        return self in (Category.traffic_cone, Category.barrier, Category.sign, Category.static_object)


class ClassSet(str, Enum):
    """Which six BEV map-segmentation classes a (N, C, H, W) array holds, in the order of
    :data:`CLASS_NAMES` (the order :mod:`cmmi_bench.core.rasterize` draws them in; kept here,
    free of OpenCV and shapely, for the CLI's options and the evaluators of given arrays)."""

    nuscenes = "nuscenes"
    av2 = "av2"


#: BEVFusion's nuScenes ``map_classes`` (configs/nuscenes/default.yaml).
NUSCENES_MAP_CLASSES = ("drivable_area", "ped_crossing", "walkway", "stop_line", "carpark_area", "divider")

#: The paper's Argoverse 2 BEV segmentation classes (after CMGFA).
AV2_CLASSES = ("drivable", "bicycle", "vehicle", "stop_sign", "pedestrian", "bollard")

#: The class names of each :class:`ClassSet`, in the arrays' channel order.
CLASS_NAMES = {ClassSet.nuscenes: NUSCENES_MAP_CLASSES, ClassSet.av2: AV2_CLASSES}


_VEHICLES = frozenset(
    {
        Category.car,
        Category.truck,
        Category.bus,
        Category.trailer,
        Category.construction_vehicle,
        Category.emergency_vehicle,
        Category.other_vehicle,
    }
)

C = Category

#: nuScenes v1.0 category names (the 23 of ``category.json``).
NUSCENES: Mapping[str, Category] = {
    "human.pedestrian.adult": C.pedestrian,
    "human.pedestrian.child": C.pedestrian,
    "human.pedestrian.wheelchair": C.pedestrian,
    "human.pedestrian.stroller": C.pedestrian,
    "human.pedestrian.personal_mobility": C.pedestrian,
    "human.pedestrian.police_officer": C.pedestrian,
    "human.pedestrian.construction_worker": C.pedestrian,
    "animal": C.animal,
    "vehicle.car": C.car,
    "vehicle.motorcycle": C.motorcycle,
    "vehicle.bicycle": C.bicycle,
    "vehicle.bus.bendy": C.bus,
    "vehicle.bus.rigid": C.bus,
    "vehicle.truck": C.truck,
    "vehicle.construction": C.construction_vehicle,
    "vehicle.emergency.ambulance": C.emergency_vehicle,
    "vehicle.emergency.police": C.emergency_vehicle,
    "vehicle.trailer": C.trailer,
    "movable_object.barrier": C.barrier,
    "movable_object.trafficcone": C.traffic_cone,
    "movable_object.pushable_pullable": C.static_object,
    "movable_object.debris": C.static_object,
    "static_object.bicycle_rack": C.static_object,
}

#: nuScenes category -> detection class, as nuscenes-devkit's ``category_to_detection_name``
#: (``eval/detection/utils.py``); categories not listed (wheelchairs, strollers, emergency
#: vehicles, animals, debris, racks, ...) are not evaluated.
NUSCENES_DETECTION_CLASSES: Mapping[str, str] = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

#: Lyft Level 5 class names (nuScenes table schema, flat names).
LYFT: Mapping[str, Category] = {
    "car": C.car,
    "truck": C.truck,
    "bus": C.bus,
    "other_vehicle": C.other_vehicle,
    "emergency_vehicle": C.emergency_vehicle,
    "motorcycle": C.motorcycle,
    "bicycle": C.bicycle,
    "pedestrian": C.pedestrian,
    "animal": C.animal,
}

#: Argoverse 2 sensor-dataset categories (the 26 competition categories and the other 4 annotated ones).
AV2: Mapping[str, Category] = {
    "REGULAR_VEHICLE": C.car,
    "PEDESTRIAN": C.pedestrian,
    "BICYCLIST": C.bicycle,
    "MOTORCYCLIST": C.motorcycle,
    "WHEELED_RIDER": C.pedestrian,
    "BOLLARD": C.barrier,
    "CONSTRUCTION_CONE": C.traffic_cone,
    "SIGN": C.sign,
    "CONSTRUCTION_BARREL": C.barrier,
    "STOP_SIGN": C.sign,
    "MOBILE_PEDESTRIAN_CROSSING_SIGN": C.sign,
    "LARGE_VEHICLE": C.truck,
    "BUS": C.bus,
    "BOX_TRUCK": C.truck,
    "TRUCK": C.truck,
    "VEHICULAR_TRAILER": C.trailer,
    "TRUCK_CAB": C.truck,
    "SCHOOL_BUS": C.bus,
    "ARTICULATED_BUS": C.bus,
    "MESSAGE_BOARD_TRAILER": C.trailer,
    "BICYCLE": C.bicycle,
    "MOTORCYCLE": C.motorcycle,
    "WHEELED_DEVICE": C.other,
    "WHEELCHAIR": C.pedestrian,
    "STROLLER": C.pedestrian,
    "DOG": C.animal,
    "OFFICIAL_SIGNALER": C.pedestrian,
    "TRAFFIC_LIGHT_TRAILER": C.trailer,
    "ANIMAL": C.animal,
    "RAILED_VEHICLE": C.other_vehicle,
}

#: nuPlan / NAVSIM tracked-object types (``gt_names`` of the OpenScene pickles).
NUPLAN: Mapping[str, Category] = {
    "vehicle": C.car,
    "pedestrian": C.pedestrian,
    "bicycle": C.bicycle,
    "traffic_cone": C.traffic_cone,
    "barrier": C.barrier,
    "czone_sign": C.sign,
    "generic_object": C.other,
}

#: CARLA ``base_type`` of vehicles as Bench2Drive annotates them.
CARLA_VEHICLE_BASE_TYPES: Mapping[str, Category] = {
    "car": C.car,
    "van": C.car,
    "truck": C.truck,
    "bus": C.bus,
    "motorcycle": C.motorcycle,
    "bicycle": C.bicycle,
}

#: Labels of synthetic worlds are the unified category names themselves.
SYNTHETIC: Mapping[str, Category] = {c.value: c for c in Category}

LABEL_MAPS: Mapping[str, Mapping[str, Category]] = {
    "nuscenes": NUSCENES,
    "lyft": LYFT,
    "av2": AV2,
    "nuplan": NUPLAN,
    "navsim": NUPLAN,
    "synthetic": SYNTHETIC,
}


class UnknownLabel(KeyError):
    """A source label that the taxonomy of its dataset does not know."""


def unify(source: str, label: str) -> Category:
    """Map a source dataset's label to the unified :class:`Category`.

    Examples
    --------
    >>> unify("nuscenes", "vehicle.bus.bendy")
    <Category.bus: 'bus'>
    >>> unify("av2", "CONSTRUCTION_CONE").value
    'traffic_cone'
    """
    try:
        table = LABEL_MAPS[source]
    except KeyError:
        raise UnknownLabel(f"no label map for source {source!r}; known: {sorted(LABEL_MAPS)}") from None
    try:
        return table[label]
    except KeyError:
        raise UnknownLabel(f"{source} label {label!r} is not in the taxonomy") from None


def unify_carla(type_id: str, base_type: str | None = None) -> Category:
    """Map a CARLA actor (``type_id`` such as ``vehicle.tesla.model3``) to a :class:`Category`.

    Examples
    --------
    >>> unify_carla("vehicle.ford.ambulance", "van").value
    'emergency_vehicle'
    >>> unify_carla("walker.pedestrian.0012").value
    'pedestrian'
    """
    if type_id.startswith("walker."):
        return C.pedestrian
    if type_id.startswith("vehicle."):
        if any(tag in type_id for tag in ("ambulance", "firetruck", "police")):
            return C.emergency_vehicle
        if base_type is not None and base_type.lower() in CARLA_VEHICLE_BASE_TYPES:
            return CARLA_VEHICLE_BASE_TYPES[base_type.lower()]
        return C.car
    if type_id.startswith("static.prop."):
        prop = type_id.removeprefix("static.prop.")
        if "cone" in prop:
            return C.traffic_cone
        if any(tag in prop for tag in ("barrier", "warning", "barrel")):
            return C.barrier
        return C.static_object
    if type_id.startswith("traffic."):
        return C.sign
    raise UnknownLabel(f"CARLA actor {type_id!r} is not in the taxonomy")
