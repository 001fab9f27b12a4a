"""``cmmi-bench export-mcap DATASET OUT.mcap``: a converted dataset (and a run's predictions) as MCAP for Foxglove.

Every message is JSON with a JSON Schema that carries the Foxglove schema name, so
Foxglove's 3D, Image and Raw Messages panels open the file as it is:

====================  ==========================  =================================================
topic                 schema                      what
====================  ==========================  =================================================
``/tf``               ``foxglove.FrameTransforms``  ``map -> base_link`` (the ego rear axle) at every
                                                  keyframe and at the ego past/future times (the
                                                  2 Hz pose stream), ``base_link -> CHANNEL`` (the
                                                  sensor mounts) at every keyframe
``/lidar``            ``foxglove.PointCloud``     the LiDAR sweeps (any stored format), sensor
                                                  frame, fields x, y, z, intensity, ring (float32)
``/cam/<name>``       ``foxglove.CompressedImage``  each camera's JPEG/PNG (``CAM_FRONT`` ->
                                                  ``/cam/front``), frame ``CHANNEL``
``/cam/<name>/calibration``  ``foxglove.CameraCalibration``  its intrinsics and size
``/gt/boxes``         ``foxglove.SceneUpdate``    one cube per box (ego frame); the box's other
                                                  fields in the entity metadata
``/pred/boxes``       ``foxglove.SceneUpdate``    predicted boxes of ``--pred`` (metadata: category, score)
``/plan``             ``foxglove.SceneUpdate``    the predicted trajectory (thick line) and the
                                                  candidates (thin lines), ego frame
``/map``              ``foxglove.SceneUpdate``    the map's outlines and centrelines, frame ``map``
``/cmmi/sample``      ``cmmi_bench.SampleInfo``   token and the sample fields no Foxglove schema has
====================  ==========================  =================================================

The map table of each exported map is attached (``MAP_ATTACHMENT_MEDIA_TYPE``, Parquet), so
that ``cmmi-bench convert mcap`` reads back the same samples, map included. Log times are
the samples' and sensors' timestamps (ns). Scenes whose time ranges overlap cannot share
one file (their pose streams would interleave): export them one at a time with ``scenes``.
The file is written to a temporary name and renamed into place.

Examples
--------
>>> import tempfile, pathlib
>>> from cmmi_bench.synth.adapter import generate_dataset
>>> from cmmi_bench.synth.world import SynthConfig
>>> root = pathlib.Path(tempfile.mkdtemp())
>>> _ = generate_dataset(root / "ds", 1, config=SynthConfig(duration_s=1.0, sensors=False), progress=False)
>>> summary = export_mcap(root / "ds", root / "ds.mcap", progress=False)
>>> summary.scenes, summary.samples
(1, 2)
"""

from __future__ import annotations

import base64
import io
import itertools
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cmmi_bench import __version__
from cmmi_bench.core import atomic
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_from_yaw
from cmmi_bench.core.mcap_layout import MAP_ATTACHMENT_MEDIA_TYPE, SAMPLE_INFO_SCHEMA
from cmmi_bench.core.palette import BEV_CANDIDATE_RGB, BEV_LAYER_RGB, BEV_PREDICTION_RGB, CATEGORY_RGB
from cmmi_bench.core.predictions import Prediction, frame_to_predictions, read_predictions
from cmmi_bench.core.schema import (
    FUTURE_TIMES_S,
    LINE_LAYERS,
    PAST_TIMES_S,
    MapElement,
    Pose,
    Sample,
    SensorModality,
    SensorRef,
    Trajectory,
)
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.tables import map_to_frame
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.sensors.point_cloud import PointCloudFormat, decode_point_cloud, encode_pcd_bin

MAP_FRAME = "map"
EGO_FRAME = "base_link"
LIDAR_TOPIC = "/lidar"
_NS = 1_000_000_000
# Poses of the ego past/future closer than this to a keyframe's own pose are not added to /tf.
_POSE_DEDUP_NS = 10_000_000
_IMAGE_FORMATS = {"jpg": "jpeg", "jpeg": "jpeg", "png": "png"}
_POINT_FORMATS = frozenset(f.value for f in PointCloudFormat)

# --------------------------------------------------------------------------------------
# JSON Schemas of the Foxglove messages written (field names and types as Foxglove defines them)
# --------------------------------------------------------------------------------------


def _obj(**props: Any) -> dict[str, Any]:
    return {"type": "object", "properties": props}


def _arr(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_TIME = _obj(sec={"type": "integer", "minimum": 0}, nsec={"type": "integer", "minimum": 0, "maximum": 999_999_999})
_VEC3 = _obj(x=_NUM, y=_NUM, z=_NUM)
_QUAT = _obj(x=_NUM, y=_NUM, z=_NUM, w=_NUM)
_POSE = _obj(position=_VEC3, orientation=_QUAT)
_COLOR = _obj(r=_NUM, g=_NUM, b=_NUM, a=_NUM)
_FRAME_TRANSFORM = _obj(timestamp=_TIME, parent_frame_id=_STR, child_frame_id=_STR, translation=_VEC3, rotation=_QUAT)
_CUBE = _obj(pose=_POSE, size=_VEC3, color=_COLOR)
_LINE = _obj(
    type=_INT,
    pose=_POSE,
    thickness=_NUM,
    scale_invariant=_BOOL,
    points=_arr(_VEC3),
    color=_COLOR,
    colors=_arr(_COLOR),
    indices=_arr(_INT),
)
_ENTITY = _obj(
    timestamp=_TIME,
    frame_id=_STR,
    id=_STR,
    lifetime=_TIME,
    frame_locked=_BOOL,
    metadata=_arr(_obj(key=_STR, value=_STR)),
    arrows=_arr(_obj()),
    cubes=_arr(_CUBE),
    spheres=_arr(_obj()),
    cylinders=_arr(_obj()),
    lines=_arr(_LINE),
    triangles=_arr(_obj()),
    texts=_arr(_obj()),
    models=_arr(_obj()),
)

SCHEMAS: Mapping[str, dict[str, Any]] = {
    "foxglove.FrameTransforms": _obj(transforms=_arr(_FRAME_TRANSFORM)),
    "foxglove.PointCloud": _obj(
        timestamp=_TIME,
        frame_id=_STR,
        pose=_POSE,
        point_stride=_INT,
        fields=_arr(_obj(name=_STR, offset=_INT, type=_INT)),
        data=_BYTES,
    ),
    "foxglove.CompressedImage": _obj(timestamp=_TIME, frame_id=_STR, data=_BYTES, format=_STR),
    "foxglove.CameraCalibration": _obj(
        timestamp=_TIME,
        frame_id=_STR,
        width=_INT,
        height=_INT,
        distortion_model=_STR,
        D=_arr(_NUM),
        K=_arr(_NUM),
        R=_arr(_NUM),
        P=_arr(_NUM),
    ),
    "foxglove.SceneUpdate": _obj(deletions=_arr(_obj(timestamp=_TIME, type=_INT, id=_STR)), entities=_arr(_ENTITY)),
    SAMPLE_INFO_SCHEMA: _obj(
        timestamp=_TIME,
        token=_STR,
        dataset=_STR,
        split=_STR,
        scene_token=_STR,
        log_name=_STR,
        map_location=_STR,
        map_id={"type": ["string", "null"]},
        frame_index=_INT,
        prev_token={"type": ["string", "null"]},
        next_token={"type": ["string", "null"]},
        command=_STR,
        prompt=_STR,
        route_lane_ids=_arr(_STR),
        traffic_lights=_arr(_obj(lane_connector_id=_STR, state=_STR)),
        velocity=_arr(_NUM),
        acceleration=_arr(_NUM),
        yaw_rate=_NUM,
    ),
}
#: foxglove.NumericType FLOAT32, and the point layout of a ``.pcd.bin`` sweep
_FLOAT32 = 7
_PCD_FIELDS = [
    {"name": n, "offset": 4 * i, "type": _FLOAT32} for i, n in enumerate(("x", "y", "z", "intensity", "ring"))
]
_LINE_STRIP, _DELETE_ALL = 0, 1


def _time(ns: int) -> dict[str, int]:
    return {"sec": ns // _NS, "nsec": ns % _NS}


#: A 3-vector or quaternion as a sequence or a NumPy array.
Vector = Sequence[float] | NDArray[np.floating[Any]]


def _xyz(v: Vector) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _xyzw(q: Vector) -> dict[str, float]:
    """A (w, x, y, z) quaternion as Foxglove's (x, y, z, w) object."""
    return {"x": float(q[1]), "y": float(q[2]), "z": float(q[3]), "w": float(q[0])}


def _rgba(rgb: Sequence[int], alpha: float) -> dict[str, float]:
    return {"r": rgb[0] / 255.0, "g": rgb[1] / 255.0, "b": rgb[2] / 255.0, "a": float(alpha)}


def _entity(
    ns: int,
    frame: str,
    eid: str,
    *,
    locked: bool,
    metadata: Mapping[str, str] = {},
    cubes: Sequence[Any] = (),
    lines: Sequence[Any] = (),
) -> dict[str, Any]:
    return {
        "timestamp": _time(ns),
        "frame_id": frame,
        "id": eid,
        "lifetime": _time(0),
        "frame_locked": locked,
        "metadata": [{"key": k, "value": v} for k, v in metadata.items()],
        "arrows": [],
        "cubes": list(cubes),
        "spheres": [],
        "cylinders": [],
        "lines": list(lines),
        "triangles": [],
        "texts": [],
        "models": [],
    }


def _scene_update(ns: int, entities: Sequence[dict[str, Any]]) -> dict[str, Any]:
    # delete everything first: boxes that left the scene must not linger (lifetime 0 is forever)
    return {"deletions": [{"timestamp": _time(ns), "type": _DELETE_ALL, "id": ""}], "entities": list(entities)}


def _line(points: np.ndarray, rgb: Sequence[int], thickness: float, alpha: float = 1.0) -> dict[str, Any]:
    return {
        "type": _LINE_STRIP,
        "pose": {"position": _xyz((0, 0, 0)), "orientation": _xyzw((1, 0, 0, 0))},
        "thickness": thickness,
        "scale_invariant": False,
        "points": [_xyz((p[0], p[1], p[2] if len(p) > 2 else 0.0)) for p in points],
        "color": _rgba(rgb, alpha),
        "colors": [],
        "indices": [],
    }


def _cube(center: Vector, size: Vector, yaw: float, rgb: Sequence[int], alpha: float) -> dict[str, Any]:
    return {
        "pose": {"position": _xyz(center), "orientation": _xyzw(quaternion_from_yaw(yaw))},
        "size": _xyz(size),
        "color": _rgba(rgb, alpha),
    }


# --------------------------------------------------------------------------------------
# messages of one scene
# --------------------------------------------------------------------------------------


def camera_topic(channel: str) -> str:
    """``CAM_FRONT`` -> ``/cam/front`` (the inverse of the reader's camera naming)."""
    return "/cam/" + channel.lower().removeprefix("cam_")


def _global_se2(traj: Trajectory, origin: Pose) -> list[tuple[int, np.ndarray]]:
    """(step, (x, y, yaw) global) of each valid pose of an ego-frame trajectory."""
    x0, y0, h0 = origin.translation[0], origin.translation[1], origin.yaw
    c, s = np.cos(h0), np.sin(h0)
    out = []
    for j, (x, y, h) in enumerate(traj.poses):
        if traj.valid[j]:
            out.append((j, np.array([x0 + c * x - s * y, y0 + s * x + c * y, h0 + h])))
    return out


def _pose_stream(samples: Sequence[Sample]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """``map -> base_link`` at every keyframe and at every ego past/future time, by ns."""
    stream = {s.timestamp_us * 1000: (s.ego.pose.translation, s.ego.pose.rotation) for s in samples}
    keys = np.array(sorted(stream), dtype=np.int64)
    for s in samples:
        t0 = s.timestamp_us * 1000
        for traj, offsets in ((s.ego_past, PAST_TIMES_S), (s.ego_future, FUTURE_TIMES_S)):
            for j, (x, y, yaw) in _global_se2(traj, s.ego.pose):
                t = t0 + int(round(offsets[j] * _NS))
                near = keys[np.searchsorted(keys, t) - 1 : np.searchsorted(keys, t) + 1] if len(keys) else keys
                if t in stream or (len(near) and np.min(np.abs(near - t)) < _POSE_DEDUP_NS):
                    continue
                stream[t] = (np.array([x, y, s.ego.pose.translation[2]]), quaternion_from_yaw(yaw))
    return stream


def _sensor_bytes(ds: Dataset, sample: Sample, ref: SensorRef) -> bytes:
    path = ds.sensor_root / ref.path
    try:
        return path.read_bytes()
    except OSError as exc:
        raise InputError(path, "path", "an existing sensor file", record=sample.token, got=str(exc)) from None


def _sample_info(s: Sample) -> dict[str, Any]:
    return {
        "timestamp": _time(s.timestamp_us * 1000),
        "token": s.token,
        "dataset": s.dataset.value,
        "split": s.split,
        "scene_token": s.scene_token,
        "log_name": s.log_name,
        "map_location": s.map_location,
        "map_id": s.map_id,
        "frame_index": s.frame_index,
        "prev_token": s.prev_token,
        "next_token": s.next_token,
        "command": s.command.value,
        "prompt": s.prompt,
        "route_lane_ids": list(s.route_lane_ids),
        "traffic_lights": [
            {"lane_connector_id": tl.lane_connector_id, "state": tl.state.value} for tl in s.traffic_lights
        ],
        "velocity": s.ego.velocity.tolist(),
        "acceleration": s.ego.acceleration.tolist(),
        "yaw_rate": s.ego.yaw_rate,
    }


def _gt_boxes(s: Sample) -> dict[str, Any]:
    ns = s.timestamp_us * 1000
    entities = []
    for b in s.boxes:
        meta = {
            "token": b.token,
            "track_id": b.track_id,
            "category": b.category.value,
            "source_label": b.source_label,
            "velocity_x": repr(float(b.velocity[0])),
            "velocity_y": repr(float(b.velocity[1])),
            "num_lidar_points": str(b.num_lidar_points),
            "num_radar_points": str(b.num_radar_points),
            "attribute": b.attribute,
            "visibility": b.visibility,
            "future": json.dumps(b.future.poses.tolist()),
            "future_valid": json.dumps(b.future.valid.tolist()),
        }
        entities.append(
            _entity(
                ns,
                EGO_FRAME,
                b.token,
                locked=True,
                metadata=meta,
                cubes=[_cube(b.center, b.size, b.yaw, CATEGORY_RGB[b.category], 0.5)],
            )
        )
    return _scene_update(ns, entities)


def _prediction_messages(s: Sample, p: Prediction) -> list[tuple[int, str, Any]]:
    ns = s.timestamp_us * 1000
    boxes = [
        _entity(
            ns,
            EGO_FRAME,
            f"pred-{k}",
            locked=True,
            metadata={"category": Category(b.category).value, "score": repr(float(b.score))},
            cubes=[_cube(b.center, b.size, b.yaw, CATEGORY_RGB[Category(b.category)], 0.2 + 0.6 * float(b.score))],
        )
        for k, b in enumerate(p.boxes)
    ]
    plan_lines = []
    if p.candidates is not None and len(p.candidates) > 1:
        for cand in p.candidates:
            plan_lines.append(_line(np.vstack([np.zeros((1, 3)), cand])[:, :2], BEV_CANDIDATE_RGB, 0.1, 0.6))
    plan_lines.append(_line(np.vstack([np.zeros((1, 3)), np.asarray(p.trajectory)])[:, :2], BEV_PREDICTION_RGB, 0.3))
    plan = _entity(ns, EGO_FRAME, "plan", locked=True, lines=plan_lines)
    return [(ns, "/pred/boxes", _scene_update(ns, boxes)), (ns, "/plan", _scene_update(ns, [plan]))]


def _map_update(ns: int, elements: Sequence[MapElement]) -> dict[str, Any]:
    by_layer: dict[str, list[dict[str, Any]]] = {}
    for e in elements:
        rgb = BEV_LAYER_RGB.get(e.layer, (128, 128, 128))
        rings = []
        geoms = getattr(e.geometry, "geoms", [e.geometry])
        for g in geoms:
            rings.append(
                np.asarray(g.coords if e.layer in LINE_LAYERS or g.geom_type == "LineString" else g.exterior.coords)
            )
        if e.centerline is not None:
            rings.append(np.asarray(e.centerline.coords))
        by_layer.setdefault(e.layer.value, []).extend(_line(r[:, :2], rgb, 0.15) for r in rings if len(r) >= 2)
    return _scene_update(
        ns,
        [
            _entity(ns, MAP_FRAME, f"map/{layer}", locked=False, lines=lines)
            for layer, lines in sorted(by_layer.items())
        ],
    )


def _scene_messages(
    ds: Dataset,
    samples: Sequence[Sample],
    predictions: Mapping[str, Prediction],
    maps: Mapping[str, Sequence[MapElement]],
    skipped: list[str],
) -> list[tuple[int, str, Any]]:
    """(log time ns, topic, message) of one scene, in time order."""
    msgs: list[tuple[int, str, Any]] = []
    stream = _pose_stream(samples)
    mounts: dict[int, list[dict[str, Any]]] = {}
    for s in samples:
        ns = s.timestamp_us * 1000
        msgs.append((ns, "/cmmi/sample", _sample_info(s)))
        msgs.append((ns, "/gt/boxes", _gt_boxes(s)))
        for ref in s.sensors:
            mounts.setdefault(ns, []).append(
                {
                    "timestamp": _time(ns),
                    "parent_frame_id": EGO_FRAME,
                    "child_frame_id": ref.channel,
                    "translation": _xyz(ref.sensor_to_ego.translation),
                    "rotation": _xyzw(ref.sensor_to_ego.rotation),
                }
            )
            t = ref.timestamp_us * 1000
            if ref.modality is SensorModality.lidar and ref.format in _POINT_FORMATS:
                # any stored LiDAR format, re-encoded as the .pcd.bin point layout the message declares
                data = encode_pcd_bin(decode_point_cloud(ds.sensor_root / ref.path, ref.format, record=s.token))
                msgs.append(
                    (
                        t,
                        LIDAR_TOPIC,
                        {
                            "timestamp": _time(t),
                            "frame_id": ref.channel,
                            "pose": {"position": _xyz((0, 0, 0)), "orientation": _xyzw((1, 0, 0, 0))},
                            "point_stride": 20,
                            "fields": _PCD_FIELDS,
                            "data": base64.b64encode(data).decode("ascii"),
                        },
                    )
                )
            elif ref.modality is SensorModality.camera and ref.format.lower() in _IMAGE_FORMATS:
                data = _sensor_bytes(ds, s, ref)
                topic = camera_topic(ref.channel)
                msgs.append(
                    (
                        t,
                        topic,
                        {
                            "timestamp": _time(t),
                            "frame_id": ref.channel,
                            "data": base64.b64encode(data).decode("ascii"),
                            "format": _IMAGE_FORMATS[ref.format.lower()],
                        },
                    )
                )
                if ref.intrinsics is not None:
                    k = ref.intrinsics
                    p = np.hstack([k, np.zeros((3, 1))])
                    msgs.append(
                        (
                            t,
                            f"{topic}/calibration",
                            {
                                "timestamp": _time(t),
                                "frame_id": ref.channel,
                                "width": ref.width,
                                "height": ref.height,
                                "distortion_model": "",
                                "D": [],
                                "K": k.ravel().tolist(),
                                "R": np.eye(3).ravel().tolist(),
                                "P": p.ravel().tolist(),
                            },
                        )
                    )
            else:
                skipped.append(f"{s.token}: {ref.channel} ({ref.modality.value}, {ref.format})")
        if s.token in predictions:
            msgs.extend(_prediction_messages(s, predictions[s.token]))
    for t, (trans, rot) in stream.items():
        ego = {
            "timestamp": _time(t),
            "parent_frame_id": MAP_FRAME,
            "child_frame_id": EGO_FRAME,
            "translation": _xyz(trans),
            "rotation": _xyzw(rot),
        }
        msgs.append((t, "/tf", {"transforms": [ego, *mounts.get(t, [])]}))
    start = min(m[0] for m in msgs)
    for map_id in sorted({s.map_id for s in samples if s.map_id is not None and s.map_id in maps}):
        msgs.append((start, "/map", _map_update(start, maps[map_id])))
    msgs.sort(key=lambda m: m[0])
    return msgs


@dataclass(frozen=True, slots=True)
class ExportSummary:
    """What :func:`export_mcap` wrote: counts, and the sensors it could not represent."""

    path: str
    scenes: int
    samples: int
    messages: int
    predictions: int
    skipped_sensors: tuple[str, ...]


def _scene_groups(ds: Dataset, wanted: set[str] | None) -> Iterable[tuple[str, list[Sample]]]:
    for scene, group in itertools.groupby(ds.iter_samples(), key=lambda s: s.scene_token):
        if wanted is None or scene in wanted:
            yield scene, list(group)


def export_mcap(
    dataset: str | Path,
    out: str | Path,
    *,
    predictions: str | Path | None = None,
    scenes: Sequence[str] | None = None,
    progress: bool = True,
) -> ExportSummary:
    """Write the samples of ``dataset`` (and the predictions of a run) as one MCAP file ``out``.

    Parameters
    ----------
    dataset
        A converted dataset folder.
    out
        The ``.mcap`` file to write (atomically).
    predictions
        A run folder or its ``predictions.parquet``: adds ``/pred/boxes`` and ``/plan``.
    scenes
        Scene tokens to export (default: all).
    progress
        Show a progress bar on stderr.
    """
    ds = Dataset(dataset)
    preds = {} if predictions is None else {p.token: p for p in frame_to_predictions(read_predictions(predictions))}
    wanted = None if not scenes else set(scenes)
    if wanted is not None:
        known = set(ds.scan("samples").select("scene_token").unique().collect()["scene_token"].to_list())
        unknown = sorted(wanted - known)
        if unknown:
            raise InputError(
                ds.root, "scene", f"scene tokens of the dataset ({len(known)} scenes)", got=", ".join(unknown[:5])
            )
    total = len(wanted) if wanted is not None else ds.manifest.counts["scenes"]
    skipped: list[str] = []
    n_samples = n_messages = n_preds = n_scenes = 0
    windows: list[tuple[int, int, str]] = []
    map_cache: dict[str, list[MapElement]] = {}
    out = Path(out)
    columns = (TextColumn("export-mcap"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with (
        atomic.atomic_path(out) as tmp,
        open(tmp, "wb") as fh,
        Progress(*columns, console=Console(stderr=True), disable=not progress, transient=True) as bar,
    ):
        task = bar.add_task("scenes", total=total)
        writer = Writer(fh, compression=CompressionType.ZSTD)
        writer.start(profile="", library=f"cmmi-bench {__version__}")
        schema_ids = {
            name: writer.register_schema(name, "jsonschema", json.dumps({"title": name, **schema}).encode())
            for name, schema in SCHEMAS.items()
        }
        channels: dict[str, int] = {}

        def channel(topic: str, schema: str) -> int:
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, "json", schema_ids[schema])
            return channels[topic]

        for scene, samples in _scene_groups(ds, wanted):
            for map_id in {s.map_id for s in samples if s.map_id is not None} - set(map_cache):
                map_cache[map_id] = ds.map_elements(map_id)
            msgs = _scene_messages(ds, samples, preds, map_cache, skipped)
            lo, hi = msgs[0][0], msgs[-1][0]
            clash = next((name for a, b, name in windows if lo <= b and a <= hi), None)
            if clash is not None:
                raise InputError(
                    ds.root,
                    "scene",
                    "scenes whose time ranges do not overlap, to share one MCAP file (export them one at a time with "
                    "--scene)",
                    record=scene,
                    got=f"overlaps scene {clash}",
                )
            windows.append((lo, hi, scene))
            for t, topic, msg in msgs:
                schema = _TOPIC_SCHEMAS.get(topic) or (
                    "foxglove.CameraCalibration" if topic.endswith("/calibration") else "foxglove.CompressedImage"
                )
                data = json.dumps(msg, allow_nan=True).encode()
                writer.add_message(channel(topic, schema), log_time=t, data=data, publish_time=t)
            n_samples += len(samples)
            n_messages += len(msgs)
            n_preds += sum(s.token in preds for s in samples)
            n_scenes += 1
            bar.advance(task)
        for map_id, elements in sorted(map_cache.items()):
            buf = io.BytesIO()
            map_to_frame(elements).write_parquet(buf)
            writer.add_attachment(0, 0, f"map/{map_id}.parquet", MAP_ATTACHMENT_MEDIA_TYPE, buf.getvalue())
        writer.finish()  # type: ignore[no-untyped-call]  # mcap's Writer.finish has no annotations
    return ExportSummary(str(out), n_scenes, n_samples, n_messages, n_preds, tuple(skipped))


_TOPIC_SCHEMAS = {
    "/tf": "foxglove.FrameTransforms",
    LIDAR_TOPIC: "foxglove.PointCloud",
    "/gt/boxes": "foxglove.SceneUpdate",
    "/pred/boxes": "foxglove.SceneUpdate",
    "/plan": "foxglove.SceneUpdate",
    "/map": "foxglove.SceneUpdate",
    "/cmmi/sample": SAMPLE_INFO_SCHEMA,
}
