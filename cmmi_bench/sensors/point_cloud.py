"""LiDAR sweeps: every stored point-cloud format to ``(N, 5)`` float32 point arrays.

Points are rows ``x, y, z, intensity, ring`` (:data:`POINT_COLUMNS`), metres, in the frame the
file stores them in; the sample's ``SensorRef.sensor_to_ego`` moves them into the ego frame.
:func:`decode_point_cloud` is the one entry point, dispatching on ``SensorRef.format``
(:class:`PointCloudFormat`); each format's decoder documents its frame, columns and units.
Intensity keeps the source's scale (nuScenes 0..255, AV2 0..255, LAS 0..65535) and ``ring`` is
the laser index where the source has one, else 0. The only encoder is :func:`encode_pcd_bin`: the
synthetic world and the MCAP adapter store every sweep they write as nuScenes ``.pcd.bin``.

Examples
--------
>>> points = np.array([[1.0, 2.0, 3.0, 4.0, 5.0]], dtype=np.float32)
>>> decode_point_cloud(encode_pcd_bin(points), "pcd.bin").tolist()
[[1.0, 2.0, 3.0, 4.0, 5.0]]
"""

from __future__ import annotations

import io
from collections.abc import Callable, Mapping
from enum import Enum
from os import PathLike
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmmi_bench.core.errors import InputError, MissingExtra

#: Columns of a point row.
POINT_COLUMNS = ("x", "y", "z", "intensity", "ring")
#: Field names read as ``intensity`` and ``ring``, first match wins (PCD, ROS/Foxglove, AV2, LAS).
INTENSITY_FIELDS = ("intensity", "i", "reflectivity")
RING_FIELDS = ("ring", "laser_number", "channel", "laser_id")


class PointCloudFormat(str, Enum):
    """``SensorRef.format`` of a LiDAR payload."""

    pcd_bin = "pcd.bin"  # nuScenes: headerless little-endian float32 rows x, y, z, intensity, ring
    bin = "bin"  # Lyft Level 5 ``.bin``: the nuScenes layout under another suffix
    pcd = "pcd"  # PCD v0.7 (OpenScene / nuPlan merged clouds, nuScenes radar), DATA ascii or binary
    feather = "feather"  # Argoverse 2 sweep: Arrow IPC table, ego frame
    laz = "laz"  # LAS / LAZ, right-handed frame
    laz_carla = "laz-carla"  # Bench2Drive: LAZ in CARLA's left-handed ego frame


#: The ``SensorRef.format`` of a nuScenes-layout sweep (what :func:`encode_pcd_bin` writes).
PCD_BIN_FORMAT = PointCloudFormat.pcd_bin.value


def encode_pcd_bin(points: ArrayLike) -> bytes:
    """nuScenes ``.pcd.bin`` bytes: ``(N, 5)`` float32 ``x, y, z, intensity, ring``, row-major, no header.

    Examples
    --------
    >>> len(encode_pcd_bin(np.zeros((3, 5))))
    60
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != len(POINT_COLUMNS):
        raise ValueError(f"expected (N, 5) points {POINT_COLUMNS}, got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype="<f4").tobytes()


def decode_point_cloud(
    source: bytes | str | PathLike[str],
    format: str | PointCloudFormat,
    *,
    path: str | PathLike[str] | None = None,
    record: str | None = None,
) -> NDArray[np.float32]:
    """``(N, 5)`` float32 ``x, y, z, intensity, ring`` of a stored sweep (a writable array).

    ``source`` is the file or its bytes; ``format`` a :class:`PointCloudFormat` value
    (``SensorRef.format``). ``path`` names the file in errors when ``source`` is bytes, ``record``
    the sample. Raises :class:`InputError` naming the file for a missing file, an unknown format
    or bytes that are not that format; :class:`MissingExtra` for ``.laz`` without ``laspy``.
    """
    where = Path(source) if isinstance(source, (str, PathLike)) else path
    try:
        fmt = PointCloudFormat(format)
    except ValueError:
        raise InputError(
            where,
            "format",
            f"a point-cloud format ({', '.join(f.value for f in PointCloudFormat)})",
            record=record,
            got=repr(format),
        ) from None
    if isinstance(source, (str, PathLike)):
        try:
            data = Path(source).read_bytes()
        except OSError as exc:
            raise InputError(
                where,
                None,
                f"a readable {fmt.value} LiDAR file",
                record=record,
                got=f"{type(exc).__name__}: {exc.strerror}",
            ) from None
    else:
        data = bytes(source)
    return _DECODERS[fmt](data, where, record)


def decode_pcd_bin(
    data: bytes, path: str | PathLike[str] | None = None, record: str | None = None
) -> NDArray[np.float32]:
    """nuScenes ``.pcd.bin`` (and Lyft ``.bin``): headerless little-endian float32 rows
    ``x, y, z, intensity, ring`` in the LiDAR's own frame (nuScenes ``LIDAR_TOP``: x right,
    y forward, z up, metres; intensity 0..255; ring 0..31), kept as they are (NaNs included).

    Examples
    --------
    >>> decode_pcd_bin(encode_pcd_bin([[1, 2, 3, 4, 5]])).tolist()
    [[1.0, 2.0, 3.0, 4.0, 5.0]]
    """
    row = 4 * len(POINT_COLUMNS)
    if len(data) % row:
        raise InputError(
            path, None, "a .pcd.bin of 20-byte rows (5 little-endian float32)", record=record, got=f"{len(data)} bytes"
        )
    return np.frombuffer(data, dtype="<f4").reshape(-1, len(POINT_COLUMNS)).astype(np.float32)


def decode_packed_points(
    data: bytes,
    fields: Mapping[str, tuple[int, str]],
    stride: int,
    count: int,
    *,
    big_endian: bool = False,
    path: str | PathLike[str] | None = None,
    record: str | None = None,
) -> NDArray[np.float32]:
    """``(N, 5)`` float32 points from ``count`` packed records of ``stride`` bytes (PCD binary,
    ROS ``PointCloud2``, Foxglove ``PointCloud``); points with a non-finite x, y or z dropped.

    ``fields`` maps a field name to its byte offset in a record and numpy kind (``"f4"``,
    ``"u1"``...). ``x``, ``y``, ``z`` are required; intensity and ring are read from the first of
    :data:`INTENSITY_FIELDS` / :data:`RING_FIELDS` present, else 0.

    Examples
    --------
    >>> rec = np.array([(1.0, 2.0, 3.0, 7)], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "u1")])
    >>> fields = {"x": (0, "f4"), "y": (4, "f4"), "z": (8, "f4"), "intensity": (12, "u1")}
    >>> decode_packed_points(rec.tobytes(), fields, 13, 1).tolist()
    [[1.0, 2.0, 3.0, 7.0, 0.0]]
    """
    if any(axis not in fields for axis in "xyz"):
        raise InputError(path, "fields", "point fields x, y and z", record=record, got=", ".join(fields) or "none")
    if stride <= 0 or count < 0 or len(data) < stride * count:
        raise InputError(path, "data", f"{count} points of {stride} bytes", record=record, got=f"{len(data)} bytes")
    order = ">" if big_endian else "<"
    dtype = np.dtype(
        {
            "names": list(fields),
            "formats": [order + k for _, k in fields.values()],
            "offsets": [o for o, _ in fields.values()],
            "itemsize": stride,
        }
    )
    rec = np.frombuffer(data, dtype=dtype, count=count)
    out = np.zeros((count, len(POINT_COLUMNS)), dtype=np.float32)
    for col, names in enumerate((("x",), ("y",), ("z",), INTENSITY_FIELDS, RING_FIELDS)):
        name = next((n for n in names if n in fields), None)
        if name is not None:
            out[:, col] = rec[name]
    return out[np.isfinite(out[:, :3]).all(axis=1)]


# PCD TYPE letter + SIZE -> numpy kind
_PCD_KINDS = {
    ("F", 4): "f4",
    ("F", 8): "f8",
    ("U", 1): "u1",
    ("U", 2): "u2",
    ("U", 4): "u4",
    ("U", 8): "u8",
    ("I", 1): "i1",
    ("I", 2): "i2",
    ("I", 4): "i4",
    ("I", 8): "i8",
}
_PCD_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")


def decode_pcd(data: bytes, path: str | PathLike[str] | None = None, record: str | None = None) -> NDArray[np.float32]:
    """A PCD v0.7 file (the Point Cloud Library's format, which OpenScene / NAVSIM use for the
    merged LiDAR cloud ``MergedPointCloud/*.pcd`` and nuScenes for radar).

    An ASCII header, one ``KEY values`` line each (``#`` comments allowed): ``FIELDS`` names,
    ``SIZE`` bytes, ``TYPE`` ``F``/``U``/``I``, ``COUNT`` elements per field (default 1),
    ``WIDTH``, ``HEIGHT``, ``POINTS`` (default ``WIDTH * HEIGHT``) and ``DATA ascii`` or ``DATA
    binary`` (little-endian packed records), then the points. OpenScene's merged cloud has fields
    ``x y z intensity ring lidar_info`` in the LiDAR frame (``lidar2ego`` of the log's pickles),
    metres. A field with ``COUNT > 1`` contributes its first element; fields named ``_`` are
    padding. ``DATA binary_compressed`` (LZF) is not read: an :class:`InputError` says so.
    Non-finite points are dropped (organised clouds mark missing returns with NaN).

    Examples
    --------
    >>> header = b"VERSION 0.7\\nFIELDS x y z intensity\\nSIZE 4 4 4 4\\nTYPE F F F F\\nCOUNT 1 1 1 1\\n"
    >>> header += b"WIDTH 1\\nHEIGHT 1\\nVIEWPOINT 0 0 0 1 0 0 0\\nPOINTS 1\\nDATA ascii\\n"
    >>> decode_pcd(header + b"1.5 -2 0.25 9\\n").tolist()
    [[1.5, -2.0, 0.25, 9.0, 0.0]]
    """
    header: dict[str, list[str]] = {}
    offset = 0
    while "DATA" not in header:
        end = data.find(b"\n", offset)
        if end < 0:
            raise InputError(
                path,
                "DATA",
                "a PCD header ending in a DATA line",
                record=record,
                got=f"{len(header)} header lines and no DATA",
            )
        line = data[offset:end].split(b"#", 1)[0].decode("ascii", errors="replace").split()
        offset = end + 1
        if line:
            if line[0] not in _PCD_KEYS:
                raise InputError(path, line[0][:20], f"a PCD header key ({', '.join(_PCD_KEYS)})", record=record)
            header[line[0]] = line[1:]
    names = header.get("FIELDS", [])
    sizes, types = _pcd_ints(header, "SIZE", path, record), header.get("TYPE", [])
    counts = _pcd_ints(header, "COUNT", path, record) if "COUNT" in header else [1] * len(names)
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise InputError(
            path,
            "FIELDS",
            "as many SIZE, TYPE and COUNT entries as FIELDS",
            record=record,
            got=f"{len(names)} fields, {len(sizes)} sizes, {len(types)} types, {len(counts)} counts",
        )
    width, height = (_pcd_ints(header, key, path, record)[0] for key in ("WIDTH", "HEIGHT"))
    points = _pcd_ints(header, "POINTS", path, record)[0] if "POINTS" in header else width * height
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    kinds = []
    for name, size, kind in zip(names, sizes, types):
        if (kind.upper(), size) not in _PCD_KINDS:
            raise InputError(
                path,
                "TYPE",
                "F (4 or 8 bytes), U or I (1, 2, 4 or 8 bytes)",
                record=record,
                got=f"field {name!r}: {kind} of {size} bytes",
            )
        kinds.append(_PCD_KINDS[kind.upper(), size])
    if mode == "binary":
        fields, at = {}, 0
        for name, size, kind, count in zip(names, sizes, kinds, counts):
            if name != "_":
                fields[name] = (at, kind)
            at += size * count
        return decode_packed_points(data[offset:], fields, at, points, path=path, record=record)
    if mode == "ascii":
        columns = {name: int(c) for name, c in zip(names, np.cumsum([0, *counts[:-1]])) if name != "_"}
        text = data[offset:].decode("ascii", errors="replace")
        try:
            table = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2, max_rows=points)
        except ValueError as exc:
            raise InputError(path, "DATA", "ASCII point rows of numbers", record=record, got=str(exc)[:120]) from None
        if table.shape != (points, sum(counts)) and not (points == 0 and table.size == 0):
            raise InputError(
                path,
                "POINTS",
                f"{points} rows of {sum(counts)} numbers",
                record=record,
                got=f"{table.shape[0]} rows of {table.shape[1]}",
            )
        table = table.reshape(points, sum(counts))
        if any(axis not in columns for axis in "xyz"):
            raise InputError(path, "FIELDS", "point fields x, y and z", record=record, got=" ".join(names))
        out = np.zeros((points, len(POINT_COLUMNS)), dtype=np.float32)
        for col, choices in enumerate((("x",), ("y",), ("z",), INTENSITY_FIELDS, RING_FIELDS)):
            chosen = next((n for n in choices if n in columns), None)
            if chosen is not None:
                out[:, col] = table[:, columns[chosen]]
        return out[np.isfinite(out[:, :3]).all(axis=1)]
    raise InputError(
        path,
        "DATA",
        "ascii or binary (binary_compressed PCD is not supported)",
        record=record,
        got=" ".join(header["DATA"]) or "nothing",
    )


def _pcd_ints(
    header: Mapping[str, list[str]], key: str, path: str | PathLike[str] | None, record: str | None
) -> list[int]:
    values = header.get(key)
    try:
        if not values:
            raise ValueError
        return [int(v) for v in values]
    except ValueError:
        raise InputError(
            path, key, "non-negative integers in the PCD header", record=record, got=" ".join(values or []) or "missing"
        ) from None


#: Columns of an Argoverse 2 sweep feather: x, y, z float16 metres, intensity uint8,
#: laser_number uint8, offset_ns uint32 (time after the sweep's timestamp).
AV2_SWEEP_COLUMNS = ("x", "y", "z", "intensity", "laser_number", "offset_ns")


def decode_av2_feather(
    data: bytes, path: str | PathLike[str] | None = None, record: str | None = None
) -> NDArray[np.float32]:
    """An Argoverse 2 sweep ``sensors/lidar/<timestamp_ns>.feather`` (Arrow IPC).

    Columns :data:`AV2_SWEEP_COLUMNS`; the points of both roof LiDARs are already motion-compensated
    into the **ego frame** at the sweep's timestamp (the AV2 adapter's ``sensor_to_ego`` is the
    identity), metres; ``intensity`` 0..255; ``laser_number`` (0..63) becomes ``ring``.
    ``x``, ``y``, ``z`` and ``intensity`` are required, ``laser_number`` optional.
    """
    import polars as pl

    try:
        table = pl.read_ipc(io.BytesIO(data))
    except Exception as exc:  # polars raises several error types for a file that is not Arrow IPC
        raise InputError(
            path,
            None,
            "an Argoverse 2 sweep feather (Arrow IPC) file",
            record=record,
            got=f"{type(exc).__name__}: {exc}"[:160],
        ) from None
    missing = [c for c in AV2_SWEEP_COLUMNS[:4] if c not in table.columns]
    if missing:
        raise InputError(
            path,
            missing[0],
            f"AV2 sweep columns {', '.join(AV2_SWEEP_COLUMNS[:4])} (laser_number optional)",
            record=record,
            got=", ".join(table.columns) or "no columns",
        )
    out = np.zeros((table.height, len(POINT_COLUMNS)), dtype=np.float32)
    for col, name in enumerate(("x", "y", "z", "intensity", "laser_number")):
        if name in table.columns:
            try:
                out[:, col] = table[name].cast(pl.Float32).to_numpy()
            except Exception as exc:  # a non-numeric column
                raise InputError(path, name, "a numeric column", record=record, got=str(table.schema[name])) from exc
    return out


def decode_las(
    data: bytes, path: str | PathLike[str] | None = None, record: str | None = None, *, left_handed: bool = False
) -> NDArray[np.float32]:
    """A LAS or LAZ file (needs ``laspy`` with ``lazrs``: ``pip install 'cmmi-bench[laz]'``).

    ``x, y, z`` are the scaled coordinates (``X * scale + offset``), metres; ``intensity`` the
    LAS intensity (uint16); ``ring`` 0 (LAS point formats have no laser index). With
    ``left_handed`` (format ``laz-carla``, Bench2Drive) the file is in CARLA's **left-handed** ego
    frame (x forward, y right, z up) and ``y`` is negated into the right-handed ego frame (x
    forward, y left), as every other Bench2Drive quantity is; the points are already ego-frame.
    """
    try:
        import laspy
    except ImportError:  # pragma: no cover - depends on the installed extras
        raise MissingExtra("laz", "laspy", "reading .laz LiDAR sweeps") from None
    try:
        las = laspy.read(io.BytesIO(data))
    except Exception as exc:  # laspy raises several error types for bad files
        raise InputError(
            path, None, "a readable LAS/LAZ file", record=record, got=f"{type(exc).__name__}: {exc}"[:160]
        ) from None
    out = np.zeros((len(las.points), len(POINT_COLUMNS)), dtype=np.float32)
    out[:, 0], out[:, 1], out[:, 2] = np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)
    out[:, 3] = np.asarray(las.intensity)
    if left_handed:
        out[:, 1] *= -1.0
    return out


#: The decoder of each format: (bytes, the file for errors, the record for errors) -> (N, 5) points.
_DECODERS: Mapping[PointCloudFormat, Callable[[bytes, str | PathLike[str] | None, str | None], NDArray[np.float32]]] = {
    PointCloudFormat.pcd_bin: decode_pcd_bin,
    PointCloudFormat.bin: decode_pcd_bin,
    PointCloudFormat.pcd: decode_pcd,
    PointCloudFormat.feather: decode_av2_feather,
    PointCloudFormat.laz: decode_las,
    PointCloudFormat.laz_carla: lambda data, path, record: decode_las(data, path, record, left_handed=True),
}
