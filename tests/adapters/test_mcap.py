"""The MCAP adapter: real rosbag2 files, corrupt files, and hand-built ROS 2 recordings.

The real files (ros2/rosbag2 test resources) hold no driving topic: each must read without
a crash into zero samples and a listing whose topics, schemas and counts equal what the
``mcap`` library's own reader reports. The hand-built recordings are written with
``mcap_ros2.writer`` from poses and points defined here, so every expected value is known
independently of the adapter.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.writer import Writer as Ros2Writer

from cmmi_bench.adapters.mcap import (
    McapAdapter,
    ReadOptions,
    TopicRole,
    list_topics,
    parse_topic_mapping,
    read_recording,
)
from cmmi_bench.core.conversion import convert
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_from_yaw, wrap_angle
from cmmi_bench.core.validate import validate_dataset
from cmmi_bench.sensors.image import encode_jpeg
from cmmi_bench.sensors.point_cloud import decode_pcd_bin

SEP = "\n" + "=" * 80 + "\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
QUATERNION = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
POINTCLOUD2 = SEP.join(
    [
        "std_msgs/Header header\nuint32 height\nuint32 width\nsensor_msgs/PointField[] fields\nbool is_bigendian\n"
        "uint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense",
        HEADER,
        TIME,
        "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 "
        "INT32=5\nuint8 UINT32=6\n"
        "uint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count",
    ]
)
ODOMETRY = SEP.join(
    [
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance "
        "pose\ngeometry_msgs/TwistWithCovariance twist",
        HEADER,
        TIME,
        "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance",
        "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
        POINT,
        QUATERNION,
        "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\nfloat64[36] covariance",
        "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
        VECTOR3,
    ]
)
COMPRESSED_IMAGE = SEP.join(["std_msgs/Header header\nstring format\nuint8[] data", HEADER, TIME])
CAMERA_INFO = SEP.join(
    [
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] "
        "k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nsensor_msgs/RegionOfInterest roi",
        HEADER,
        TIME,
        "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool "
        "do_rectify",
    ]
)
TF_MESSAGE = SEP.join(
    [
        "geometry_msgs/TransformStamped[] transforms",
        "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\ngeometry_msgs/Transform "
        "transform",
        HEADER,
        TIME,
        "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
        VECTOR3,
        QUATERNION,
    ]
)
STRING = "string data"

T0_NS = 1_700_000_000 * 1_000_000_000
LIDAR_MOUNT = (np.array([0.9, 0.0, 1.8]), quaternion_from_yaw(0.05))
CAMERA_MOUNT = (
    np.array([1.5, 0.1, 1.5]),
    np.array([0.5, -0.5, 0.5, -0.5]),
)  # optical frame: x right, y down, z forward
K = np.array([[120.0, 0.0, 32.0], [0.0, 121.0, 24.0], [0.0, 0.0, 1.0]])


def ego_pose(t_s: float) -> tuple[np.ndarray, float]:
    """The hand-built drive: position (3,) and yaw at ``t_s`` seconds after T0 (a gentle left arc)."""
    return np.array([100.0 + 5.0 * t_s, -20.0 + 0.2 * t_s**2, 0.3]), 0.1 * t_s


def stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def xyzw(q: np.ndarray) -> dict:
    return {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}


def xyz(v: np.ndarray) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def cloud_points(k: int) -> np.ndarray:
    """(6, 5) x, y, z, intensity, ring of sweep ``k``; row 3 is a NaN return (a real driver's is_dense=false)."""
    pts = np.array(
        [
            [5.0 + k, 1.0, -1.2, 10.0, 0],
            [7.5, -2.0, 0.3, 40.0, 5],
            [12.0, 0.5, 1.0, 200.0, 31],
            [np.nan, np.nan, np.nan, 0.0, 2],
            [-3.0, 4.0, -0.5, 7.0, 12],
            [0.5, 0.25, 0.125, 1.0, 1],
        ]
    )
    return pts


def pointcloud2(t_ns: int, k: int) -> dict:
    """A velodyne-style PointCloud2: x, y, z, intensity float32 at 0..12, ring uint16 at 16, 4 padding bytes."""
    pts = cloud_points(k)
    rec = np.zeros(
        len(pts),
        dtype=np.dtype(
            {
                "names": ["x", "y", "z", "intensity", "ring"],
                "formats": ["<f4"] * 4 + ["<u2"],
                "offsets": [0, 4, 8, 12, 16],
                "itemsize": 22,
            }
        ),
    )
    for i, name in enumerate(["x", "y", "z", "intensity", "ring"]):
        rec[name] = pts[:, i]
    fields = [
        {"name": n, "offset": o, "datatype": d, "count": 1}
        for n, o, d in [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4)]
    ]
    return {
        "header": {"stamp": stamp(t_ns), "frame_id": "velodyne"},
        "height": 1,
        "width": len(pts),
        "fields": fields,
        "is_bigendian": False,
        "point_step": 22,
        "row_step": 22 * len(pts),
        "data": rec.tobytes(),
        "is_dense": False,
    }


def transform(t_ns: int, parent: str, child: str, trans: np.ndarray, rot: np.ndarray) -> dict:
    return {
        "header": {"stamp": stamp(t_ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {"translation": xyz(trans), "rotation": xyzw(rot)},
    }


def write_drive(
    path: Path, *, pose_source: str = "odom", seconds: float = 6.0, hz: int = 10, extra_lidar: bool = False
) -> dict[int, bytes]:
    """Write a recording: odometry (or TF map->odom->base_link), static mounts on /tf_static,
    lidar, camera + calibration at ``hz``, and a /chatter topic; returns the JPEG bytes by ns."""
    images = {}
    with open(path, "wb") as fh:
        w = Ros2Writer(fh)
        schemas = {
            name: w.register_msgdef(name, text)
            for name, text in [
                ("sensor_msgs/msg/PointCloud2", POINTCLOUD2),
                ("nav_msgs/msg/Odometry", ODOMETRY),
                ("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE),
                ("sensor_msgs/msg/CameraInfo", CAMERA_INFO),
                ("tf2_msgs/msg/TFMessage", TF_MESSAGE),
                ("std_msgs/msg/String", STRING),
            ]
        }
        w.write_message(
            "/tf_static",
            schemas["tf2_msgs/msg/TFMessage"],
            {
                "transforms": [
                    transform(T0_NS, "base_link", "velodyne", *LIDAR_MOUNT),
                    transform(T0_NS, "base_link", "camera_front_optical", *CAMERA_MOUNT),
                ]
            },
            T0_NS,
        )
        if pose_source == "tf":  # a fixed map->odom offset, published once, and a moving odom->base_link
            offset = np.array([-50.0, 10.0, 0.0])
            w.write_message(
                "/tf",
                schemas["tf2_msgs/msg/TFMessage"],
                {"transforms": [transform(T0_NS, "map", "odom", offset, np.array([1.0, 0, 0, 0]))]},
                T0_NS,
            )
        for k in range(int(seconds * hz) + 1):
            t_ns = T0_NS + k * 1_000_000_000 // hz
            pos, yaw = ego_pose(k / hz)
            if pose_source == "odom":
                odom = {
                    "header": {"stamp": stamp(t_ns), "frame_id": "odom"},
                    "child_frame_id": "base_link",
                    "pose": {
                        "pose": {"position": xyz(pos), "orientation": xyzw(quaternion_from_yaw(yaw))},
                        "covariance": [0.0] * 36,
                    },
                    "twist": {
                        "twist": {"linear": xyz([5.0, 0.0, 0.0]), "angular": xyz([0.0, 0.0, 0.1])},
                        "covariance": [0.0] * 36,
                    },
                }
                w.write_message("/odom", schemas["nav_msgs/msg/Odometry"], odom, t_ns)
            else:
                w.write_message(
                    "/tf",
                    schemas["tf2_msgs/msg/TFMessage"],
                    {"transforms": [transform(t_ns, "odom", "base_link", pos - offset, quaternion_from_yaw(yaw))]},
                    t_ns,
                )
            w.write_message("/velodyne_points", schemas["sensor_msgs/msg/PointCloud2"], pointcloud2(t_ns, k), t_ns)
            if extra_lidar:
                w.write_message(
                    "/radar/points", schemas["sensor_msgs/msg/PointCloud2"], pointcloud2(t_ns, k + 100), t_ns
                )
            image = np.full((48, 64, 3), k * 3 % 255, dtype=np.uint8)
            images[t_ns] = encode_jpeg(image)
            w.write_message(
                "/camera/front/image/compressed",
                schemas["sensor_msgs/msg/CompressedImage"],
                {
                    "header": {"stamp": stamp(t_ns), "frame_id": "camera_front_optical"},
                    "format": "jpeg",
                    "data": images[t_ns],
                },
                t_ns,
            )
            info = {
                "header": {"stamp": stamp(t_ns), "frame_id": "camera_front_optical"},
                "height": 48,
                "width": 64,
                "distortion_model": "plumb_bob",
                "d": [0.0] * 5,
                "k": K.ravel().tolist(),
                "r": np.eye(3).ravel().tolist(),
                "p": np.hstack([K, np.zeros((3, 1))]).ravel().tolist(),
                "binning_x": 0,
                "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }
            w.write_message("/camera/front/camera_info", schemas["sensor_msgs/msg/CameraInfo"], info, t_ns)
            w.write_message("/chatter", schemas["std_msgs/msg/String"], {"data": f"hello {k}"}, t_ns)
        w.finish()
    return images


# --------------------------------------------------------------------------------------
# real rosbag2 files
# --------------------------------------------------------------------------------------


def independent_listing(path: Path) -> dict[str, tuple[str, str, int]]:
    """topic -> (schema name, message encoding, message count), straight from mcap's reader."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    counts = summary.statistics.channel_message_counts
    return {
        ch.topic: (summary.schemas[ch.schema_id].name, ch.message_encoding, counts.get(cid, 0))
        for cid, ch in summary.channels.items()
    }


def test_every_real_rosbag2_file_reads_into_a_listing_of_skipped_topics(real_data, tmp_path):
    files = sorted((real_data / "mcap").rglob("*.mcap"))
    assert len(files) >= 10
    for path in files:
        expected = independent_listing(path)
        data = read_recording([path])
        assert data.samples == () and not data.payloads, path.name
        got = {t.topic: (t.schema_name, t.message_encoding, t.message_count) for t in data.topics}
        assert got == expected, path.name
        assert all(t.role is None and t.reason for t in data.topics), path.name
    # the whole folder through the conversion driver: one scene per file, nothing skipped, a valid empty dataset
    manifest = convert(McapAdapter(real_data / "mcap"), tmp_path / "ds", progress=False)
    assert (
        manifest.counts["scenes"] == len(files) and manifest.counts["samples"] == 0 and manifest.counts["skipped"] == 0
    )
    assert validate_dataset(tmp_path / "ds").ok


def test_a_truncated_or_corrupted_file_is_an_input_error_naming_it(real_data, tmp_path):
    data = (real_data / "mcap" / "talker.mcap").read_bytes()
    truncated = tmp_path / "talker_truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as err:
        read_recording([truncated])
    assert err.value.path == str(truncated)
    # intact ends, garbage in the middle (the chunk CRCs and record lengths catch it)
    garbled = tmp_path / "talker_garbled.mcap"
    garbled.write_bytes(data[:200] + bytes(range(256)) * 20 + data[200 + 5120 :])
    with pytest.raises(InputError) as err:
        read_recording([garbled])
    assert err.value.path == str(garbled)
    # under the conversion driver a bad recording is skipped and reported, a good one kept
    shutil.copy(real_data / "mcap" / "talker.mcap", tmp_path / "talker.mcap")
    manifest = convert(McapAdapter(tmp_path), tmp_path / "ds", progress=False)
    skipped = {s["scene"]: s["reason"] for s in manifest.skipped}
    assert set(skipped) == {"talker_truncated", "talker_garbled"} and str(truncated) in skipped["talker_truncated"]
    assert "talker" in manifest.scenes


# --------------------------------------------------------------------------------------
# hand-built ROS 2 recordings
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("pose_source", ["odom", "tf"])
def test_hand_built_ros2_recording_converts_to_the_written_poses_and_points(tmp_path, pose_source):
    path = tmp_path / "drive.mcap"
    images = write_drive(path, pose_source=pose_source)
    data = read_recording([path])
    roles = {t.topic: (t.role, t.channel) for t in data.topics}
    assert roles["/velodyne_points"] == (TopicRole.lidar, "LIDAR_TOP")
    assert roles["/camera/front/image/compressed"] == (TopicRole.camera, "CAM_FRONT")
    assert roles["/camera/front/camera_info"][0] is TopicRole.calibration
    assert roles["/chatter"] == (None, "")
    # 6 s of 10 Hz lidar thinned to 2 Hz: keyframes at 0.0, 0.5, ..., 6.0 s
    assert [s.timestamp_us for s in data.samples] == [(T0_NS + k * 500_000_000) // 1000 for k in range(13)]
    for k, s in enumerate(data.samples):
        pos, yaw = ego_pose(0.5 * k)  # map -> odom -> base_link composes back to the drive's pose
        np.testing.assert_allclose(s.ego.pose.translation, pos, atol=1e-9)
        assert abs(wrap_angle(s.ego.pose.yaw - yaw)) < 1e-9
        # the future at 0.5 ... 4.0 s, in this keyframe's ego frame, where the drive lasts
        for j, dt in enumerate(np.arange(1, 9) * 0.5):
            t = 0.5 * k + dt
            assert bool(s.ego_future.valid[j]) == (t <= 6.0 + 1e-9), (k, j)
            if t <= 6.0:
                fpos, fyaw = ego_pose(t)
                d = fpos[:2] - pos[:2]
                c, sn = np.cos(yaw), np.sin(yaw)
                np.testing.assert_allclose(
                    s.ego_future.poses[j], [c * d[0] + sn * d[1], -sn * d[0] + c * d[1], fyaw - yaw], atol=1e-6
                )
        assert [bool(v) for v in s.ego_past.valid] == [0.5 * k - dt >= -1e-9 for dt in (2.0, 1.5, 1.0, 0.5)]
        if pose_source == "odom":  # the twist, as written
            np.testing.assert_allclose(s.ego.velocity, [5.0, 0.0])
            assert s.ego.yaw_rate == pytest.approx(0.1)
        else:  # central differences of the pose stream: d/dt of (5 t, 0.2 t^2) rotated into the ego frame
            if 0.25 <= 0.5 * k <= 5.75:
                t = 0.5 * k
                v_global = np.array([5.0, 0.4 * t])
                c, sn = np.cos(yaw), np.sin(yaw)
                np.testing.assert_allclose(
                    s.ego.velocity, [c * v_global[0] + sn * v_global[1], -sn * v_global[0] + c * v_global[1]], atol=1e-3
                )
                assert s.ego.yaw_rate == pytest.approx(0.1, abs=1e-9)
        lidar = next(r for r in s.sensors if r.channel == "LIDAR_TOP")
        cam = next(r for r in s.sensors if r.channel == "CAM_FRONT")
        np.testing.assert_allclose(lidar.sensor_to_ego.translation, LIDAR_MOUNT[0])
        np.testing.assert_allclose(lidar.sensor_to_ego.rotation, LIDAR_MOUNT[1])
        np.testing.assert_allclose(cam.sensor_to_ego.rotation, CAMERA_MOUNT[1])
        np.testing.assert_array_equal(cam.intrinsics, K)
        assert (cam.width, cam.height, cam.format, lidar.format) == (64, 48, "jpg", "pcd.bin")
        points = decode_pcd_bin(data.payloads[lidar.path.removeprefix("payloads/")])
        expected = cloud_points(5 * k)
        np.testing.assert_array_equal(points, expected[np.isfinite(expected[:, 0])].astype(np.float32))
        assert data.payloads[cam.path.removeprefix("payloads/")] == images[T0_NS + k * 500_000_000]


def test_topic_mapping_chooses_among_candidates_and_rejects_bad_pairs(tmp_path):
    path = tmp_path / "two_clouds.mcap"
    write_drive(path, seconds=1.0, extra_lidar=True)
    auto = {t.topic: t for t in list_topics([path])}
    assert auto["/velodyne_points"].role is TopicRole.lidar  # "points"/"velodyne" in the name wins the tie
    assert auto["/radar/points"].role is None and "/velodyne_points" in auto["/radar/points"].reason
    mapped = read_recording([path], ReadOptions(parse_topic_mapping(["lidar=/radar/points"])))
    lidar = mapped.samples[0].sensors[-1]
    first = decode_pcd_bin(mapped.payloads[lidar.path.removeprefix("payloads/")])
    assert first[0, 0] == np.float32(5.0 + 100)  # the /radar/points sweep of k = 0 starts at x = 105
    assert {t.topic: t.role for t in mapped.topics}["/velodyne_points"] is None
    with pytest.raises(InputError, match="/nowhere"):
        read_recording([path], ReadOptions((("lidar", "/nowhere"),)))
    with pytest.raises(InputError, match="chatter"):
        read_recording([path], ReadOptions((("lidar", "/chatter"),)))
    for bad in ["lidar", "=/x", "sonar=/x"]:
        with pytest.raises(ValueError):
            parse_topic_mapping([bad])
    with pytest.raises(ValueError, match="twice"):
        parse_topic_mapping(["lidar=/a", "lidar=/b"])


def test_rate_thins_keyframes_and_a_recording_without_poses_has_no_samples(tmp_path):
    path = tmp_path / "drive.mcap"
    write_drive(path, seconds=2.0)
    assert len(read_recording([path], ReadOptions(rate_hz=1.0)).samples) == 3
    assert len(read_recording([path], ReadOptions(rate_hz=10.0)).samples) == 21
    # an ego frame that no transform names falls back to the odometry's child frame
    assert len(read_recording([path], ReadOptions(ego_frame="chassis")).samples) == 5
    only_sensors = tmp_path / "sensors_only.mcap"
    with open(only_sensors, "wb") as fh:
        w = Ros2Writer(fh)
        schema = w.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2)
        w.write_message("/points", schema, pointcloud2(T0_NS, 0), T0_NS)
        w.finish()
    data = read_recording([only_sensors])  # no pose stream: nothing to anchor samples to, nothing invented
    assert data.samples == () and {t.topic: t.role for t in data.topics} == {"/points": TopicRole.lidar}


# --------------------------------------------------------------------------------------
# a Foxglove protobuf recording
# --------------------------------------------------------------------------------------


def foxglove_protobuf_classes() -> dict:
    """Protobuf classes named and shaped like Foxglove's schemas (the fields this test uses),
    built at run time so that no generated code is needed."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(
        name="foxglove/cmmi_test.proto",
        package="foxglove",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )

    def message(name: str, *spec: tuple) -> None:
        m = fdp.message_type.add(name=name)
        for number, (fname, ftype, *rest) in enumerate(spec, 1):
            f = m.field.add(
                name=fname,
                number=number,
                type=ftype,
                label=F.LABEL_REPEATED if "repeated" in rest else F.LABEL_OPTIONAL,
            )
            if rest and rest[0] != "repeated":
                f.type_name = rest[0]
            if ftype == F.TYPE_MESSAGE and "repeated" in rest and len(rest) > 1:
                f.type_name = rest[1]

    D, S, B, U32, I32, M = F.TYPE_DOUBLE, F.TYPE_STRING, F.TYPE_BYTES, F.TYPE_UINT32, F.TYPE_INT32, F.TYPE_MESSAGE
    ts = ("timestamp", M, ".google.protobuf.Timestamp")
    message("Vector3", ("x", D), ("y", D), ("z", D))
    message("Quaternion", ("x", D), ("y", D), ("z", D), ("w", D))
    message("Pose", ("position", M, ".foxglove.Vector3"), ("orientation", M, ".foxglove.Quaternion"))
    message(
        "FrameTransform",
        ts,
        ("parent_frame_id", S),
        ("child_frame_id", S),
        ("translation", M, ".foxglove.Vector3"),
        ("rotation", M, ".foxglove.Quaternion"),
    )
    message("PackedElementField", ("name", S), ("offset", U32), ("type", I32))
    message(
        "PointCloud",
        ts,
        ("frame_id", S),
        ("pose", M, ".foxglove.Pose"),
        ("point_stride", U32),
        ("fields", M, "repeated", ".foxglove.PackedElementField"),
        ("data", B),
    )
    message("CompressedImage", ts, ("frame_id", S), ("data", B), ("format", S))
    message("KeyValuePair", ("key", S), ("value", S))
    message("CubePrimitive", ("pose", M, ".foxglove.Pose"), ("size", M, ".foxglove.Vector3"))
    message(
        "SceneEntity",
        ts,
        ("frame_id", S),
        ("id", S),
        ("metadata", M, "repeated", ".foxglove.KeyValuePair"),
        ("cubes", M, "repeated", ".foxglove.CubePrimitive"),
    )
    message("SceneUpdate", ("entities", M, "repeated", ".foxglove.SceneEntity"))
    pool = descriptor_pool.DescriptorPool()
    pool.Add(descriptor_pb2.FileDescriptorProto.FromString(timestamp_pb2.DESCRIPTOR.serialized_pb))
    pool.Add(fdp)
    names = [
        "Vector3",
        "Quaternion",
        "Pose",
        "FrameTransform",
        "PackedElementField",
        "PointCloud",
        "CompressedImage",
        "KeyValuePair",
        "CubePrimitive",
        "SceneEntity",
        "SceneUpdate",
    ]
    classes = {n: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"foxglove.{n}")) for n in names}
    classes["Timestamp"] = message_factory.GetMessageClass(pool.FindMessageTypeByName("google.protobuf.Timestamp"))
    return classes


def test_foxglove_protobuf_recording_converts(tmp_path):
    from mcap_protobuf.writer import Writer as ProtobufWriter

    from cmmi_bench.sensors.image import encode_png

    pb = foxglove_protobuf_classes()

    def vec(v):
        return pb["Vector3"](x=v[0], y=v[1], z=v[2])

    def quat(q):
        return pb["Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0])

    def when(t_ns):
        return pb["Timestamp"](seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)

    box_global = np.array([130.0, -15.0, 1.0])
    points = np.array([[1.0, 2.0, 3.0], [4.0, -5.0, 0.5]], dtype="<f4")
    png = encode_png(np.zeros((6, 8, 3), np.uint8))
    path = tmp_path / "foxglove_pb.mcap"
    with open(path, "wb") as fh, ProtobufWriter(fh) as w:
        w.write_message(
            "/tf",
            pb["FrameTransform"](
                timestamp=when(T0_NS),
                parent_frame_id="base_link",
                child_frame_id="lidar",
                translation=vec(LIDAR_MOUNT[0]),
                rotation=quat(LIDAR_MOUNT[1]),
            ),
            T0_NS,
            T0_NS,
        )
        for k in range(5):
            t_ns = T0_NS + k * 500_000_000
            pos, yaw = ego_pose(0.5 * k)
            w.write_message(
                "/tf",
                pb["FrameTransform"](
                    timestamp=when(t_ns),
                    parent_frame_id="map",
                    child_frame_id="base_link",
                    translation=vec(pos),
                    rotation=quat(quaternion_from_yaw(yaw)),
                ),
                t_ns,
                t_ns,
            )
            fields = [pb["PackedElementField"](name=n, offset=4 * i, type=7) for i, n in enumerate("xyz")]
            cloud_pose = pb["Pose"](
                position=vec([0.0, 0.0, 1.0]), orientation=quat([1.0, 0.0, 0.0, 0.0])
            )  # points sit 1 m above the lidar origin
            w.write_message(
                "/lidar",
                pb["PointCloud"](
                    timestamp=when(t_ns),
                    frame_id="lidar",
                    pose=cloud_pose,
                    point_stride=12,
                    fields=fields,
                    data=points.tobytes(),
                ),
                t_ns,
                t_ns,
            )
            w.write_message(
                "/cam/front",
                pb["CompressedImage"](timestamp=when(t_ns), frame_id="cam", data=png, format="png"),
                t_ns,
                t_ns,
            )
            cube = pb["CubePrimitive"](
                pose=pb["Pose"](position=vec(box_global), orientation=quat(quaternion_from_yaw(1.0))),
                size=vec([4.0, 2.0, 1.5]),
            )
            entity = pb["SceneEntity"](
                timestamp=when(t_ns),
                frame_id="map",
                id="car-7",
                cubes=[cube],
                metadata=[pb["KeyValuePair"](key="category", value="car")],
            )
            w.write_message("/boxes", pb["SceneUpdate"](entities=[entity]), t_ns, t_ns)
    data = read_recording([path])
    assert {t.topic: t.role for t in data.topics} == {
        "/tf": TopicRole.tf,
        "/lidar": TopicRole.lidar,
        "/cam/front": TopicRole.camera,
        "/boxes": TopicRole.boxes,
    }
    assert len(data.samples) == 5
    for k, s in enumerate(data.samples):
        pos, yaw = ego_pose(0.5 * k)
        np.testing.assert_allclose(s.ego.pose.translation, pos, atol=1e-9)
        (box,) = s.boxes
        c, sn = np.cos(yaw), np.sin(yaw)
        d = box_global - pos
        np.testing.assert_allclose(box.center, [c * d[0] + sn * d[1], -sn * d[0] + c * d[1], d[2]], atol=1e-9)
        assert abs(wrap_angle(box.yaw - (1.0 - yaw))) < 1e-9 and box.track_id == "car-7" and box.category.value == "car"
        np.testing.assert_array_equal(box.size, [4.0, 2.0, 1.5])
        if k < 4:  # the track's future: the same (static) box at the next keyframes, in this ego frame
            assert box.future.valid[: 4 - k].all() and not box.future.valid[4 - k :].any()
        cam, lidar = s.sensors
        assert (cam.format, cam.width, cam.height, cam.intrinsics) == ("png", 8, 6, None)
        got = decode_pcd_bin(data.payloads[lidar.path.removeprefix("payloads/")])
        np.testing.assert_array_equal(got[:, :3], points + np.array([0, 0, 1], dtype="<f4"))
        np.testing.assert_allclose(lidar.sensor_to_ego.translation, LIDAR_MOUNT[0])


def test_a_rosbag2_folder_of_split_files_is_one_recording(real_data, tmp_path):
    bag = tmp_path / "recording"
    bag.mkdir()
    parts = sorted((real_data / "mcap").glob("multiple_files_*.mcap"))
    assert len(parts) == 3
    for p in parts:
        shutil.copy(p, bag / p.name)
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information:\n  storage_identifier: mcap\n")
    shutil.copy(real_data / "mcap" / "talker.mcap", tmp_path / "talker.mcap")
    adapter = McapAdapter(tmp_path)
    assert adapter.recordings() == {
        "recording": tuple(bag / p.name for p in parts),
        "talker": (tmp_path / "talker.mcap",),
    }
    (chatter,) = list_topics(adapter.recordings()["recording"])
    assert chatter.topic == "/chatter" and chatter.message_count == sum(
        independent_listing(p)["/chatter"][2] for p in parts
    )
    assert adapter.scenes() == ["recording", "talker"]


IMAGE = SEP.join(
    [
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 "
        "step\nuint8[] data",
        HEADER,
        TIME,
    ]
)


def test_raw_ros_images_are_stored_as_png_in_rgb_order(tmp_path):
    from cmmi_bench.sensors.image import decode_image

    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 0], bgr[..., 2] = 200, 10  # blue-ish in BGR order
    row = np.concatenate(
        [bgr.reshape(4, 15), np.full((4, 1), 99, np.uint8)], axis=1
    )  # one padding byte per row: step 16
    path = tmp_path / "raw.mcap"
    with open(path, "wb") as fh:
        w = Ros2Writer(fh)
        image_schema = w.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        odom_schema = w.register_msgdef("nav_msgs/msg/Odometry", ODOMETRY)
        for k in range(3):
            t_ns = T0_NS + k * 500_000_000
            odom = {
                "header": {"stamp": stamp(t_ns), "frame_id": "odom"},
                "child_frame_id": "base_link",
                "pose": {
                    "pose": {"position": xyz([k, 0, 0]), "orientation": xyzw(np.array([1.0, 0, 0, 0]))},
                    "covariance": [0.0] * 36,
                },
                "twist": {"twist": {"linear": xyz([2.0, 0, 0]), "angular": xyz([0, 0, 0])}, "covariance": [0.0] * 36},
            }
            w.write_message("/odom", odom_schema, odom, t_ns)
            msg = {
                "header": {"stamp": stamp(t_ns), "frame_id": "cam_left"},
                "height": 4,
                "width": 5,
                "encoding": "bgr8",
                "is_bigendian": 0,
                "step": 16,
                "data": row.tobytes(),
            }
            w.write_message("/camera/left/image_raw", image_schema, msg, t_ns)
        w.finish()
    data = read_recording([path])
    assert len(data.samples) == 3
    (cam,) = data.samples[0].sensors
    assert (cam.channel, cam.format, cam.width, cam.height) == ("CAM_LEFT", "png", 5, 4)
    np.testing.assert_array_equal(decode_image(data.payloads[cam.path.removeprefix("payloads/")]), bgr[..., ::-1])
