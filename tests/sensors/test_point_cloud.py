"""Every stored LiDAR format decoded by the one entry point, against independently written files."""

from __future__ import annotations

import laspy
import numpy as np
import polars as pl
import pytest

from cmmi_bench.core.errors import InputError
from cmmi_bench.sensors.point_cloud import PointCloudFormat, decode_point_cloud, encode_pcd_bin

AV2_SWEEP = "argoverse2/sensor/val/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/sensors/lidar/315966265259836000.feather"
POINTS = np.array(
    [[1.5, -2.25, 0.5, 17.0, 3.0], [10.0, 4.0, -1.0, 200.0, 31.0], [-3.0, 0.0, 2.0, 0.0, 0.0]], dtype=np.float32
)


def pcd_header(fields: str, size: str, type_: str, count: str, points: int, data: str) -> bytes:
    """A PCD v0.7 header as the PCL documentation spells it, with a comment line."""
    return (
        f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT "
        f"{count}\nWIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
    ).encode()


def test_pcd_bin_round_trip_and_truncation(tmp_path):
    path = tmp_path / "sweep.pcd.bin"
    path.write_bytes(encode_pcd_bin(POINTS))
    np.testing.assert_array_equal(decode_point_cloud(path, "pcd.bin"), POINTS)
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(InputError, match="20-byte rows") as err:
        decode_point_cloud(path, "pcd.bin", record="tok")
    assert err.value.path == str(path) and err.value.record == "tok"


def test_openscene_pcd_binary_with_its_fields():
    # OpenScene's merged cloud: x y z intensity ring lidar_info, float32 each; a NaN point is dropped
    rows = np.column_stack([POINTS, np.arange(3)]).astype("<f4")
    rows = np.vstack([rows, [np.nan, 0, 0, 0, 0, 0]]).astype("<f4")
    data = (
        pcd_header("x y z intensity ring lidar_info", "4 4 4 4 4 4", "F F F F F F", "1 1 1 1 1 1", 4, "binary")
        + rows.tobytes()
    )
    np.testing.assert_array_equal(decode_point_cloud(data, PointCloudFormat.pcd), POINTS)


def test_pcd_binary_mixed_types_padding_and_counts():
    # x y z float32, intensity uint8, a 3-byte pad field "_", ring uint16, normal with COUNT 3 (float64)
    dt = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("intensity", "u1"),
            ("_", "V3"),
            ("ring", "<u2"),
            ("normal", "<f8", 3),
        ]
    )
    rec = np.zeros(3, dtype=dt)
    for name, col in (("x", 0), ("y", 1), ("z", 2), ("intensity", 3), ("ring", 4)):
        rec[name] = POINTS[:, col]
    header = pcd_header("x y z intensity _ ring normal", "4 4 4 1 1 2 8", "F F F U U U F", "1 1 1 1 3 1 3", 3, "binary")
    np.testing.assert_array_equal(decode_point_cloud(header + rec.tobytes(), "pcd"), POINTS)


def test_pcd_ascii_fields_in_any_order():
    lines = "".join(f"{r[3]:g} {r[0]:g} {r[1]:g} {r[2]:g}\n" for r in POINTS)
    data = pcd_header("intensity x y z", "4 4 4 4", "F F F F", "1 1 1 1", 3, "ascii") + lines.encode()
    expected = POINTS.copy()
    expected[:, 4] = 0.0  # no ring field
    np.testing.assert_array_equal(decode_point_cloud(data, "pcd"), expected)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        (pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary_compressed") + b"\0" * 8, "DATA"),
        (pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "binary") + b"\0" * 20, "data"),  # 2 points need 24 bytes
        (pcd_header("x y intensity", "4 4 4", "F F F", "1 1 1", 1, "binary") + b"\0" * 12, "fields"),
        (pcd_header("x y z", "4 4", "F F F", "1 1 1", 1, "ascii") + b"1 2 3\n", "FIELDS"),
        (pcd_header("x y z", "4 4 4", "F F F", "1 1 1", 2, "ascii") + b"1 2 3\n", "POINTS"),
        (b"VERSION 0.7\nFIELDS x y z\n", "DATA"),
    ],
)
def test_bad_pcd_names_the_header_field(tmp_path, data, field):
    path = tmp_path / "bad.pcd"
    path.write_bytes(data)
    with pytest.raises(InputError) as err:
        decode_point_cloud(path, "pcd")
    assert err.value.field == field and err.value.path == str(path)


def test_av2_sweep_written_with_polars(tmp_path):
    # the AV2 sweep schema: float16 coordinates, uint8 intensity and laser_number, uint32 offsets
    table = pl.DataFrame(
        {
            "x": pl.Series(POINTS[:, 0], dtype=pl.Float16),
            "y": pl.Series(POINTS[:, 1], dtype=pl.Float16),
            "z": pl.Series(POINTS[:, 2], dtype=pl.Float16),
            "intensity": pl.Series(POINTS[:, 3].astype(np.uint8)),
            "laser_number": pl.Series(POINTS[:, 4].astype(np.uint8)),
            "offset_ns": pl.Series(np.arange(3, dtype=np.uint32)),
        }
    )
    path = tmp_path / "315966265259836000.feather"
    table.write_ipc(path)
    np.testing.assert_array_equal(decode_point_cloud(path, "feather"), POINTS)
    table.drop("intensity").write_ipc(path)
    with pytest.raises(InputError) as err:
        decode_point_cloud(path, "feather")
    assert err.value.field == "intensity"


def test_real_av2_sweep(real_data):
    path = real_data / AV2_SWEEP
    points = decode_point_cloud(path, "feather")
    table = pl.read_ipc(path)
    assert points.shape == (table.height, 5) and points.dtype == np.float32
    np.testing.assert_array_equal(points[:, 0], table["x"].cast(pl.Float32).to_numpy())
    np.testing.assert_array_equal(points[:, 4], table["laser_number"].cast(pl.Float32).to_numpy())
    assert points[:, 4].max() <= 63 and np.linalg.norm(points[:, :2], axis=1).max() > 50.0  # ego frame, metres


@pytest.mark.parametrize(("fmt", "y_sign"), [("laz", 1.0), ("laz-carla", -1.0)])
def test_laz_written_with_laspy(tmp_path, fmt, y_sign):
    las = laspy.create(point_format=0, file_version="1.2")
    las.header.scales = [0.001, 0.001, 0.001]
    las.header.offsets = [0.0, 0.0, 0.0]
    las.x, las.y, las.z = POINTS[:, 0], POINTS[:, 1], POINTS[:, 2]
    las.intensity = POINTS[:, 3].astype(np.uint16)
    path = tmp_path / "00000.laz"
    las.write(path)
    points = decode_point_cloud(path, fmt)
    expected = POINTS * [1.0, y_sign, 1.0, 1.0, 0.0]  # LAS has no ring
    np.testing.assert_allclose(points, expected, atol=5e-4)  # 1 mm quantisation


def test_unknown_format_and_missing_file(tmp_path):
    with pytest.raises(InputError) as err:
        decode_point_cloud(tmp_path / "x.ply", "ply")
    assert err.value.field == "format" and "pcd.bin" in err.value.expected
    with pytest.raises(InputError, match="readable pcd LiDAR file") as err:
        decode_point_cloud(tmp_path / "absent.pcd", "pcd")
    assert err.value.path == str(tmp_path / "absent.pcd")
