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


def test_reference_lidar_is_lidar_top_else_the_first_lidar(scene_factory):
    from dataclasses import replace

    from cmmi_bench.core.schema import Pose, SensorRef

    sample = scene_factory(n=1)[0]
    lidar = lambda ch: SensorRef(ch, "lidar", f"{ch}.bin", "pcd.bin", 0, Pose.identity())  # noqa: E731
    camera = next(s for s in sample.sensors if s.modality.value == "camera")
    assert replace(sample, sensors=(camera, lidar("LIDAR_FRONT_LEFT"), lidar("LIDAR_TOP"))).lidar.channel == "LIDAR_TOP"  # Lyft
    assert replace(sample, sensors=(camera, lidar("lidar"))).lidar.channel == "lidar"  # AV2
    assert replace(sample, sensors=(camera,)).lidar is None
