"""Every source label maps into the unified taxonomy; the source label is never needed twice."""

import pytest

from cmmi_bench.core.taxonomy import AV2, NUSCENES, Category, UnknownLabel, unify, unify_carla

# The 23 nuScenes v1.0 categories, as listed in the nuScenes paper / category.json.
NUSCENES_23 = """
human.pedestrian.adult human.pedestrian.child human.pedestrian.wheelchair human.pedestrian.stroller
human.pedestrian.personal_mobility human.pedestrian.police_officer human.pedestrian.construction_worker
animal vehicle.car vehicle.motorcycle vehicle.bicycle vehicle.bus.bendy vehicle.bus.rigid vehicle.truck
vehicle.construction vehicle.emergency.ambulance vehicle.emergency.police vehicle.trailer
movable_object.barrier movable_object.trafficcone movable_object.pushable_pullable movable_object.debris
static_object.bicycle_rack
""".split()

# The 26 AV2 sensor-dataset competition categories (av2 evaluation constants).
AV2_26 = """
REGULAR_VEHICLE PEDESTRIAN BICYCLIST MOTORCYCLIST WHEELED_RIDER BOLLARD CONSTRUCTION_CONE SIGN
CONSTRUCTION_BARREL STOP_SIGN MOBILE_PEDESTRIAN_CROSSING_SIGN LARGE_VEHICLE BUS BOX_TRUCK TRUCK
VEHICULAR_TRAILER TRUCK_CAB SCHOOL_BUS ARTICULATED_BUS MESSAGE_BOARD_TRAILER BICYCLE MOTORCYCLE
WHEELED_DEVICE WHEELCHAIR STROLLER DOG
""".split()


def test_nuscenes_23_categories_all_mapped():
    assert len(NUSCENES_23) == 23
    assert set(NUSCENES) == set(NUSCENES_23)


def test_av2_competition_categories_all_mapped():
    assert len(AV2_26) == 26
    assert set(AV2_26) <= set(AV2)


@pytest.mark.parametrize(
    "source, label, expected",
    [
        ("nuscenes", "vehicle.bus.rigid", Category.bus),
        ("nuscenes", "movable_object.trafficcone", Category.traffic_cone),
        ("av2", "REGULAR_VEHICLE", Category.car),
        ("av2", "BOX_TRUCK", Category.truck),
        ("navsim", "vehicle", Category.car),
        ("navsim", "czone_sign", Category.sign),
        ("lyft", "other_vehicle", Category.other_vehicle),
        ("synthetic", "bus", Category.bus),
    ],
)
def test_unify(source, label, expected):
    assert unify(source, label) is expected


def test_unknown_labels_raise():
    with pytest.raises(UnknownLabel):
        unify("nuscenes", "vehicle.spaceship")
    with pytest.raises(UnknownLabel):
        unify("kitti", "Car")
    with pytest.raises(UnknownLabel):
        unify_carla("sensor.camera.rgb")


def test_carla_actors():
    assert unify_carla("vehicle.carlamotors.firetruck", "truck") is Category.emergency_vehicle
    assert unify_carla("vehicle.carlamotors.carlacola", "truck") is Category.truck
    assert unify_carla("static.prop.constructioncone") is Category.traffic_cone
    assert unify_carla("static.prop.streetbarrier") is Category.barrier


def test_category_groups():
    assert Category.bus.is_vehicle and not Category.pedestrian.is_vehicle
    assert Category.traffic_cone.is_static and Category.bicycle.is_vulnerable
