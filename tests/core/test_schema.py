"""The sample schema: dataclass invariants, value equality, and the on-disk schema."""

import dataclasses

import numpy as np
import pytest

from cmmi_bench.core import schema
from cmmi_bench.core.schema import Box3D, EgoState, Pose, Sample, Trajectory
from cmmi_bench.core.tables import frames_to_samples, samples_to_frames


def _ego():
    return EgoState(Pose.identity(), (1.0, 0.0), (0.0, 0.0), 0.0)


def test_trajectory_sampling_constants():
    assert schema.FUTURE_TIMES_S.tolist() == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0]
    assert schema.PAST_TIMES_S.tolist() == [-2.0, -1.5, -1.0, -0.5]


def test_records_are_frozen_and_arrays_read_only():
    pose = Pose([1.0, 2.0, 3.0], [1.0, 0, 0, 0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        pose.translation = np.zeros(3)  # type: ignore[misc]
    with pytest.raises(ValueError):
        pose.translation[0] = 5.0


@pytest.mark.parametrize(
    "build",
    [
        lambda: Pose([1.0, 2.0], [1.0, 0, 0, 0]),
        lambda: Trajectory(np.zeros((8, 2)), np.ones(8, bool)),
        lambda: Trajectory(np.zeros((8, 3)), np.ones(7, bool)),
        lambda: Sample("t", "synthetic", "train", "s", "l", "m", 0, 0, _ego(), ego_future=Trajectory.invalid(6)),
        lambda: Sample("t", "not-a-dataset", "train", "s", "l", "m", 0, 0, _ego()),
        lambda: Sample("t", "synthetic", "train", "s", "l", "m", 0, 0, _ego(), command="u-turn"),
        lambda: Box3D("b", "k", "spaceship", "x", np.zeros(3), np.ones(3), 0.0, np.zeros(2)),
    ],
)
def test_malformed_records_are_refused(build):
    with pytest.raises(ValueError):
        build()


def test_equality_by_value_with_nan(scene_factory):
    a, b = scene_factory(seed=3), scene_factory(seed=3)
    assert a == b  # independent objects, NaN velocities included
    assert a != scene_factory(seed=4)


def test_dataclass_fields_cover_every_column():
    # every on-disk column is produced from and restored to a dataclass field
    frames = samples_to_frames([])
    for name, table in frames.items():
        assert dict(table.schema) == dict(schema.TABLE_SCHEMAS[name])


def test_frames_round_trip(scene_factory):
    samples = scene_factory(n=5, seed=7)
    frames = samples_to_frames(samples)
    assert frames["boxes"].height == sum(len(s.boxes) for s in samples)
    assert frames_to_samples(frames["samples"], frames["boxes"], frames["sensors"]) == samples


def test_ego_speed_and_pose_yaw():
    ego = EgoState(Pose([0, 0, 0], [np.cos(0.25), 0, 0, np.sin(0.25)]), (3.0, 4.0), (0.0, 0.0), 0.1)
    assert ego.speed == 5.0
    assert ego.pose.yaw == pytest.approx(0.5)


def test_sensors_are_picked_by_role_not_by_channel_name(scene_factory):
    from dataclasses import replace

    from cmmi_bench.core.schema import Pose, SensorRef, SensorRole, default_sensor_role

    sample = scene_factory(n=1)[0]
    lidar = lambda ch, role="other": SensorRef(ch, "lidar", f"{ch}.bin", "pcd.bin", 0, Pose.identity(), role=role)  # noqa: E731
    camera = next(s for s in sample.sensors if s.modality.value == "camera")
    assert camera.role is SensorRole.front_camera and sample.front_camera is camera
    picked = replace(sample, sensors=(camera, lidar("LIDAR_TOP"), lidar("LIDAR_PC", "reference_lidar")))
    assert picked.lidar.channel == "LIDAR_PC"  # the role decides, not the name LIDAR_TOP
    assert replace(sample, sensors=(camera, lidar("LIDAR_TOP"))).lidar is None
    # a reference without a role gets its source's role for the channel from the sample holding it
    unset = SensorRef(
        "LIDAR_TOP", "lidar", "l.bin", "pcd.bin", 0.0, Pose.identity(), intrinsics=[[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    )
    assert (
        unset.role is None and type(unset.timestamp_us) is int and unset.intrinsics.dtype == np.float64
    )  # still normalised
    assert replace(sample, sensors=(unset,)).lidar.role is SensorRole.reference_lidar
    assert replace(sample, dataset="navsim", sensors=(unset,)).lidar is None  # NAVSIM's reference LiDAR is LIDAR_PC
    with pytest.raises(ValueError, match="more than one sensor with role reference_lidar"):
        replace(sample, sensors=(lidar("a", "reference_lidar"), lidar("b", "reference_lidar")))
    with pytest.raises(ValueError, match="needs modality camera"):
        lidar("LIDAR_TOP", "front_camera")
    roles = {
        (src, ch): default_sensor_role(src, ch, mod).value
        for src, ch, mod in [
            ("nuscenes", "CAM_FRONT", "camera"),
            ("navsim", "CAM_F0", "camera"),
            ("navsim", "CAM_FRONT", "camera"),
            ("av2", "ring_front_center", "camera"),
            ("av2", "lidar", "lidar"),
            ("navsim", "LIDAR_PC", "lidar"),
            ("nuscenes", "LIDAR_TOP_sweep_1", "lidar"),
        ]
    }
    assert roles == {
        ("nuscenes", "CAM_FRONT"): "front_camera",
        ("navsim", "CAM_F0"): "front_camera",
        ("navsim", "CAM_FRONT"): "other",
        ("av2", "ring_front_center"): "front_camera",
        ("av2", "lidar"): "reference_lidar",
        ("navsim", "LIDAR_PC"): "reference_lidar",
        ("nuscenes", "LIDAR_TOP_sweep_1"): "other",
    }
