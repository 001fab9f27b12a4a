"""Conversion between the schema's dataclasses and its polars tables.

Every adapter writes through :func:`samples_to_frames` and :func:`map_to_frame`, and every
reader goes back through :func:`frames_to_samples` and :func:`frame_to_map`, so the
dataclasses in :mod:`cmmi_bench.core.schema` and the Parquet schemas cannot disagree.

Examples
--------
>>> from cmmi_bench.core.schema import Sample, EgoState, Pose
>>> s = Sample("t0", "synthetic", "train", "scene0", "log0", "town", 0, 0,
...            EgoState(Pose.identity(), (1.0, 0.0), (0.0, 0.0), 0.0))
>>> frames = samples_to_frames([s])
>>> frames["samples"].height, frames["boxes"].height
(1, 0)
>>> frames_to_samples(frames["samples"], frames["boxes"], frames["sensors"]) == [s]
True
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import polars as pl

from cmmi_bench.core.schema import (
    BOXES_SCHEMA,
    FUTURE_STEPS,
    MAP_SCHEMA,
    PAST_STEPS,
    SAMPLES_SCHEMA,
    SENSORS_SCHEMA,
    Box3D,
    EgoState,
    MapElement,
    Pose,
    Sample,
    SensorRef,
    TrafficLight,
    Trajectory,
)


def _stack(arrays: Sequence[np.ndarray], shape: tuple[int, ...], dtype: Any = np.float64) -> np.ndarray:
    if not arrays:
        return np.zeros((0, *shape), dtype=dtype)
    return np.stack(arrays).astype(dtype, copy=False)


class ValueOutOfRange(ValueError):
    """A record's integer field that its table column cannot hold (an int32 point count of 2**40, say).

    Raised by :func:`samples_to_frames` before anything is built, so that the caller can name
    the source file; ``table``, ``column``, ``record`` (the sample, box or sensor key), ``value``
    and ``expected`` (the column's range in words) say which value and why.
    """

    def __init__(self, table: str, column: str, record: str, value: int, expected: str) -> None:
        super().__init__(f"{table}.{column} of {record!r}: expected {expected}, got {value}")
        self.table = table
        self.column = column
        self.record = record
        self.value = value
        self.expected = expected

    def __reduce__(self) -> tuple[object, ...]:
        return type(self), (self.table, self.column, self.record, self.value, self.expected)


def _check_integers(table: str, columns: dict[str, Any], schema: pl.Schema, records: Sequence[str]) -> None:
    """Raise :class:`ValueOutOfRange` for the first value of an integer column outside its dtype's range.

    polars would raise its own overflow error deep inside the frame constructor, naming
    neither the record nor the field.
    """
    for name, dtype in schema.items():
        if not dtype.is_integer() or name not in columns or not len(columns[name]):
            continue
        values = columns[name]
        info = np.iinfo(np.dtype(str(dtype).lower()))  # Int32 -> int32 ...
        lo, hi = min(values), max(values)
        if lo < info.min or hi > info.max:
            row = next(i for i, v in enumerate(values) if not info.min <= v <= info.max)
            raise ValueOutOfRange(
                table, name, records[row], int(values[row]), f"an integer in [{info.min}, {info.max}] ({dtype})"
            )


def _frame(columns: dict[str, Any], schema: pl.Schema) -> pl.DataFrame:
    return pl.DataFrame([pl.Series(name, columns[name], dtype=dtype) for name, dtype in schema.items()])


def samples_to_frames(samples: Iterable[Sample]) -> dict[str, pl.DataFrame]:
    """Flatten samples into the ``samples``, ``boxes`` and ``sensors`` tables.

    Raises :class:`ValueOutOfRange` when an integer field does not fit its column.
    """
    samples = list(samples)
    boxes = [(s.token, i, b) for s in samples for i, b in enumerate(s.boxes)]
    sensors = [(s.token, i, r) for s in samples for i, r in enumerate(s.sensors)]
    sample_cols = {
        "token": [s.token for s in samples],
        "dataset": [s.dataset.value for s in samples],
        "split": [s.split for s in samples],
        "scene_token": [s.scene_token for s in samples],
        "log_name": [s.log_name for s in samples],
        "map_location": [s.map_location for s in samples],
        "map_id": [s.map_id for s in samples],
        "timestamp_us": [s.timestamp_us for s in samples],
        "frame_index": [s.frame_index for s in samples],
        "prev_token": [s.prev_token for s in samples],
        "next_token": [s.next_token for s in samples],
        "ego_translation": _stack([s.ego.pose.translation for s in samples], (3,)),
        "ego_rotation": _stack([s.ego.pose.rotation for s in samples], (4,)),
        "ego_velocity": _stack([s.ego.velocity for s in samples], (2,)),
        "ego_acceleration": _stack([s.ego.acceleration for s in samples], (2,)),
        "ego_yaw_rate": [s.ego.yaw_rate for s in samples],
        "command": [s.command.value for s in samples],
        "prompt": [s.prompt for s in samples],
        "ego_past": _stack([s.ego_past.poses for s in samples], (PAST_STEPS, 3)),
        "ego_past_valid": _stack([s.ego_past.valid for s in samples], (PAST_STEPS,), np.bool_),
        "ego_future": _stack([s.ego_future.poses for s in samples], (FUTURE_STEPS, 3)),
        "ego_future_valid": _stack([s.ego_future.valid for s in samples], (FUTURE_STEPS,), np.bool_),
        "route_lane_ids": [list(s.route_lane_ids) for s in samples],
        "traffic_lights": [
            [{"lane_connector_id": t.lane_connector_id, "state": t.state.value} for t in s.traffic_lights]
            for s in samples
        ],
    }
    box_cols = {
        "sample_token": [t for t, _, _ in boxes],
        "box_index": [i for _, i, _ in boxes],
        "token": [b.token for _, _, b in boxes],
        "track_id": [b.track_id for _, _, b in boxes],
        "category": [b.category.value for _, _, b in boxes],
        "source_label": [b.source_label for _, _, b in boxes],
        "center": _stack([b.center for _, _, b in boxes], (3,)),
        "size": _stack([b.size for _, _, b in boxes], (3,)),
        "yaw": [b.yaw for _, _, b in boxes],
        "velocity": _stack([b.velocity for _, _, b in boxes], (2,)),
        "num_lidar_points": [b.num_lidar_points for _, _, b in boxes],
        "num_radar_points": [b.num_radar_points for _, _, b in boxes],
        "attribute": [b.attribute for _, _, b in boxes],
        "visibility": [b.visibility for _, _, b in boxes],
        "future": _stack([b.future.poses for _, _, b in boxes], (FUTURE_STEPS, 3)),
        "future_valid": _stack([b.future.valid for _, _, b in boxes], (FUTURE_STEPS,), np.bool_),
    }
    sensor_cols = {
        "sample_token": [t for t, _, _ in sensors],
        "sensor_index": [i for _, i, _ in sensors],
        "channel": [r.channel for _, _, r in sensors],
        "modality": [r.modality.value for _, _, r in sensors],
        "path": [r.path for _, _, r in sensors],
        "format": [r.format for _, _, r in sensors],
        "timestamp_us": [r.timestamp_us for _, _, r in sensors],
        "width": [r.width for _, _, r in sensors],
        "height": [r.height for _, _, r in sensors],
        "intrinsics": [None if r.intrinsics is None else r.intrinsics.tolist() for _, _, r in sensors],
        "translation": _stack([r.sensor_to_ego.translation for _, _, r in sensors], (3,)),
        "rotation": _stack([r.sensor_to_ego.rotation for _, _, r in sensors], (4,)),
        "role": [None if r.role is None else r.role.value for _, _, r in sensors],
    }
    _check_integers("samples", sample_cols, SAMPLES_SCHEMA, [s.token for s in samples])
    _check_integers("boxes", box_cols, BOXES_SCHEMA, [b.token for _, _, b in boxes])
    _check_integers("sensors", sensor_cols, SENSORS_SCHEMA, [f"{t}/{r.channel}" for t, _, r in sensors])
    return {
        "samples": _frame(sample_cols, SAMPLES_SCHEMA),
        "boxes": _frame(box_cols, BOXES_SCHEMA),
        "sensors": _frame(sensor_cols, SENSORS_SCHEMA),
    }


def _rows_by_sample(frame: pl.DataFrame, index_column: str) -> dict[str, list[int]]:
    order = frame.with_row_index("_row").sort(["sample_token", index_column])
    grouped: dict[str, list[int]] = defaultdict(list)
    for token, row in zip(order["sample_token"].to_list(), order["_row"].to_list()):
        grouped[token].append(row)
    return grouped


def frames_to_boxes(boxes: pl.DataFrame) -> list[Box3D]:
    """Rebuild the :class:`Box3D` of every row of a ``boxes`` table, in row order."""
    center = boxes["center"].to_numpy()
    size = boxes["size"].to_numpy()
    velocity = boxes["velocity"].to_numpy()
    future = boxes["future"].to_numpy()
    future_valid = boxes["future_valid"].to_numpy()
    return [
        Box3D(
            token=row["token"],
            track_id=row["track_id"],
            category=row["category"],
            source_label=row["source_label"],
            center=center[i],
            size=size[i],
            yaw=row["yaw"],
            velocity=velocity[i],
            num_lidar_points=row["num_lidar_points"],
            num_radar_points=row["num_radar_points"],
            attribute=row["attribute"],
            visibility=row["visibility"],
            future=Trajectory(future[i], future_valid[i]),
        )
        for i, row in enumerate(
            boxes.select(pl.exclude("center", "size", "velocity", "future", "future_valid")).iter_rows(named=True)
        )
    ]


def frames_to_samples(samples: pl.DataFrame, boxes: pl.DataFrame, sensors: pl.DataFrame) -> list[Sample]:
    """Rebuild :class:`Sample` objects from the three per-sample tables.

    ``boxes`` and ``sensors`` may hold rows of other samples too; rows whose
    ``sample_token`` is not in ``samples`` are ignored.
    """
    all_boxes = frames_to_boxes(boxes)
    boxes_of = _rows_by_sample(boxes, "box_index")
    translation = sensors["translation"].to_numpy()
    rotation = sensors["rotation"].to_numpy()
    all_sensors = [
        SensorRef(
            channel=row["channel"],
            modality=row["modality"],
            path=row["path"],
            format=row["format"],
            timestamp_us=row["timestamp_us"],
            sensor_to_ego=Pose(translation[i], rotation[i]),
            width=row["width"],
            height=row["height"],
            intrinsics=row["intrinsics"],
            role=row["role"],  # null in a schema 1.0 dataset: the Sample fills in its source's role
        )
        for i, row in enumerate(sensors.select(pl.exclude("translation", "rotation")).iter_rows(named=True))
    ]
    sensors_of = _rows_by_sample(sensors, "sensor_index")

    arrays = {
        name: samples[name].to_numpy()
        for name in (
            "ego_translation",
            "ego_rotation",
            "ego_velocity",
            "ego_acceleration",
            "ego_past",
            "ego_past_valid",
            "ego_future",
            "ego_future_valid",
        )
    }
    scalar_rows = samples.select(pl.exclude(*arrays)).iter_rows(named=True)
    out = []
    for i, row in enumerate(scalar_rows):
        token = row["token"]
        out.append(
            Sample(
                token=token,
                dataset=row["dataset"],
                split=row["split"],
                scene_token=row["scene_token"],
                log_name=row["log_name"],
                map_location=row["map_location"],
                timestamp_us=row["timestamp_us"],
                frame_index=row["frame_index"],
                ego=EgoState(
                    Pose(arrays["ego_translation"][i], arrays["ego_rotation"][i]),
                    velocity=arrays["ego_velocity"][i],
                    acceleration=arrays["ego_acceleration"][i],
                    yaw_rate=row["ego_yaw_rate"],
                ),
                prev_token=row["prev_token"],
                next_token=row["next_token"],
                map_id=row["map_id"],
                command=row["command"],
                prompt=row["prompt"],
                ego_past=Trajectory(arrays["ego_past"][i], arrays["ego_past_valid"][i]),
                ego_future=Trajectory(arrays["ego_future"][i], arrays["ego_future_valid"][i]),
                route_lane_ids=tuple(row["route_lane_ids"]),
                traffic_lights=tuple(TrafficLight(t["lane_connector_id"], t["state"]) for t in row["traffic_lights"]),
                boxes=tuple(all_boxes[j] for j in boxes_of.get(token, ())),
                sensors=tuple(all_sensors[j] for j in sensors_of.get(token, ())),
            )
        )
    return out


def map_to_frame(elements: Iterable[MapElement]) -> pl.DataFrame:
    """Flatten map elements into the ``map`` table (geometry as WKB, with bounding boxes)."""
    import shapely  # not at module level: reading the other tables needs no geometry

    elements = list(elements)
    geoms = np.array([e.geometry for e in elements], dtype=object)
    bounds = shapely.bounds(geoms) if len(geoms) else np.zeros((0, 4))
    columns = {
        "map_id": [e.map_id for e in elements],
        "element_id": [e.element_id for e in elements],
        "layer": [e.layer.value for e in elements],
        "geometry": list(shapely.to_wkb(geoms)) if len(geoms) else [],
        "centerline": [None if e.centerline is None else shapely.to_wkb(e.centerline) for e in elements],
        "predecessors": [list(e.predecessors) for e in elements],
        "successors": [list(e.successors) for e in elements],
        "parent_id": [e.parent_id for e in elements],
        "speed_limit_mps": [e.speed_limit_mps for e in elements],
        "min_x": bounds[:, 0],
        "min_y": bounds[:, 1],
        "max_x": bounds[:, 2],
        "max_y": bounds[:, 3],
    }
    return _frame(columns, MAP_SCHEMA)


def frame_to_map(frame: pl.DataFrame) -> list[MapElement]:
    """Rebuild :class:`MapElement` objects from (a subset of) the ``map`` table."""
    import shapely

    geometry = shapely.from_wkb(frame["geometry"].to_numpy()) if frame.height else []
    return [
        MapElement(
            map_id=row["map_id"],
            element_id=row["element_id"],
            layer=row["layer"],
            geometry=geometry[i],
            centerline=None if row["centerline"] is None else shapely.from_wkb(row["centerline"]),
            predecessors=tuple(row["predecessors"]),
            successors=tuple(row["successors"]),
            parent_id=row["parent_id"],
            speed_limit_mps=row["speed_limit_mps"],
        )
        for i, row in enumerate(
            frame.select(pl.exclude("geometry", "min_x", "min_y", "max_x", "max_y")).iter_rows(named=True)
        )
    ]
