"""mmdetection3d nuScenes / Lyft info pickles: ``cmmi-bench convert nuscenes-infos``.

The info pickles BEVFusion, UniAD, VAD and most camera/LiDAR detectors train from, in both
layouts mmdetection3d has written:

* info version 1.1: ``{'metainfo': {'categories' | 'classes', 'version', ...}, 'data_list': [...]}``,
  each entry with ``token``, ``timestamp`` (seconds), ``ego2global`` (4, 4),
  ``lidar_points`` (``lidar_path``, ``lidar2ego``), ``images`` (per camera ``img_path``,
  ``cam2ego``, ``cam2img``, ``timestamp``), ``instances`` (``bbox_3d``, ``bbox_label_3d``,
  ``velocity``, ``num_lidar_pts``, ``num_radar_pts``) and, in nuScenes files, ``cam_instances``
  (per camera, the instances seen in that image, in the camera frame, with ``attr_label``);
* legacy: ``{'infos': [...], 'metadata': {'version'}}``, each entry with ``timestamp``
  (microseconds), translation + quaternion pairs (``lidar2ego_*``, ``ego2global_*``),
  ``cams`` (``data_path``, ``sensor2ego_*``, ``cam_intrinsic``), ``gt_boxes``, ``gt_names``,
  ``gt_velocity``, ``num_lidar_pts``, ``num_radar_pts``.

Boxes are stored in the keyframe's LiDAR frame, centred on the box centre, as
``(x, y, z, l, w, h, yaw)`` (mmdetection3d >= 1.0 and every 1.1 file). Legacy files written
by mmdetection3d 0.x (and the BEVFusion/UniAD/VAD converters derived from it) store
``(x, y, z, w, l, h, -yaw - pi/2)``: pass ``legacy_boxes="v0"`` for those. The pickles are
loaded with :func:`cmmi_bench.core.safe_pickle.load_pickle`, which never runs code from the file.

Sensors: ``LIDAR_TOP`` with ``lidar2ego``; each camera with its intrinsics and, as
``sensor_to_ego``, its pose at its own exposure in the keyframe's ego frame,
``lidar2ego @ inv(lidar2cam)`` (1.1) or ``lidar2ego @ sensor2lidar`` (legacy), the
motion-compensated transforms mmdetection3d projects with; the rig ``cam2ego`` /
``sensor2ego`` only where a file lacks them. Image sizes are read from the JPEG headers.

Scenes: the ``scene_token`` of each entry when the pickle has one (UniAD/VAD/BEVFormer
infos), otherwise the entries of one log (the LiDAR file's name prefix) in time order,
split wherever consecutive keyframes are more than
:data:`~cmmi_bench.adapters.nuscenes_common.MAX_GAP_S` apart; such a scene is named by its
first sample token. Ego past/future come from the keyframe ego poses of the scene. Agent
futures need track ids, which only some pickles carry (``instance_tokens`` / ``instance_inds``);
without them the boxes' futures are invalid.

Attributes: the ``instances`` of either layout carry none, and neither does the legacy
layout anywhere (mmdetection3d's ``nuscenes_converter`` keeps attributes only for its separate
mono3d COCO JSON). A 1.1 nuScenes file's ``cam_instances`` do: ``attr_label`` indexes
mmdetection3d's ``nus_attributes`` (:data:`NUSCENES_ATTRIBUTES`, the annotation's first
attribute, ``'None'`` when it has none). Each camera record is matched to its instance by
class and centre (its camera-frame centre moved into the LiDAR frame with that camera's
``lidar2cam``; within :data:`CAM_INSTANCE_MATCH_M`), and the instance takes that attribute;
instances no camera record names (none of the 10 classes, or seen by no camera) keep "".
Visibility is in no info pickle.
"""

from __future__ import annotations

import re
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from cmmi_bench.adapters.nuscenes import LIDAR_POINT_BYTES, SWEEP_SUFFIX, sensor_format
from cmmi_bench.adapters.nuscenes_common import (
    MAX_GAP_S,
    Flavour,
    ego_motion,
    file_signature,
    futures_in_ego,
    jpeg_size,
    pose_from_matrix,
    pose_matrix,
    track_futures,
    track_point,
    unify_label,
)
from cmmi_bench.core.adapter import Adapter, SceneData, SensorFiles
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.prompt import COMMAND_RULE, command_from_future
from cmmi_bench.core.safe_pickle import load_pickle
from cmmi_bench.core.schema import (
    Box3D,
    EgoState,
    Sample,
    SensorModality,
    SensorRef,
    SourceDataset,
    Trajectory,
    default_sensor_role,
)
from cmmi_bench.core.store import SourceInfo
from cmmi_bench.core.taxonomy import Category

LIDAR_CHANNEL = "LIDAR_TOP"
#: mmdetection3d's ``nus_attributes`` (``mmdet3d/datasets/convert_utils.py``): what ``attr_label`` indexes.
NUSCENES_ATTRIBUTES = (
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
    "None",
)
#: A camera record and its instance are one box when their LiDAR-frame centres are this close (m);
#: the real nuScenes keyframe's agree to 2e-6 m (``lidar2cam`` is stored in float32).
CAM_INSTANCE_MATCH_M = 0.01


@dataclass(frozen=True, slots=True)
class CameraInfo:
    """One camera of an info entry: file as stored, (4, 4) rig camera-to-ego, (3, 3) intrinsics, time (us)."""

    channel: str
    path: str
    cam2ego: np.ndarray
    intrinsics: np.ndarray
    timestamp_us: int
    #: (4, 4) camera at its capture time to the keyframe's LiDAR frame (ego motion folded in), if stored
    cam2lidar: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class SweepInfo:
    """An earlier LiDAR sweep of an info entry: file as stored, (4, 4) sweep LiDAR to the keyframe's ego frame, time
    (us)."""

    path: str
    lidar2keyframe_ego: np.ndarray
    timestamp_us: int


@dataclass(frozen=True, slots=True)
class KeyframeInfo:
    """One info entry in a layout-independent form.

    ``boxes`` (N, 7) are LiDAR-frame ``(x, y, z, l, w, h, yaw)`` centred on the box centre;
    ``velocity`` (N, 2) LiDAR-frame m/s (NaN unknown); ``names`` the class names ("" when
    the file marks a box as outside its classes).
    """

    index: int
    token: str
    timestamp_us: int
    ego2global: np.ndarray
    lidar2ego: np.ndarray
    lidar_path: str
    cameras: tuple[CameraInfo, ...]
    boxes: np.ndarray
    names: tuple[str, ...]
    velocity: np.ndarray
    num_lidar: np.ndarray
    num_radar: np.ndarray
    track_ids: tuple[str, ...]
    scene_token: str | None
    map_location: str
    sweeps: tuple[SweepInfo, ...] = ()
    #: nuScenes attribute name per box ("" for none); empty when the file carries no attributes
    attributes: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class InfoFile:
    """A parsed info pickle: its layout (``"1.1"`` or ``"legacy"``), version string and entries."""

    layout: str
    version: str
    dataset: str
    entries: tuple[KeyframeInfo, ...]


def _get(path: Path, entry: Mapping[str, Any], key: str, record: Any) -> Any:
    try:
        return entry[key]
    except (KeyError, TypeError):
        raise InputError(path, key, "a value (the key is missing)", record=record) from None


def _matrix(path: Path, value: Any, key: str, record: Any, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, key, f"a {shape} matrix of numbers", record=record) from None
    if m.shape == (4, 4) and shape == (3, 3):
        m = m[:3, :3]
    if m.shape != shape or not np.isfinite(m).all():
        raise InputError(path, key, f"a finite {shape} matrix", record=record, got=f"shape {m.shape}")
    rotation = m[:3, :3]
    if key not in ("cam2img", "cam_intrinsic") and not (
        np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-5) and np.linalg.det(rotation) > 0
    ):
        raise InputError(
            path,
            key,
            "a rigid transform (its 3 x 3 block a rotation)",
            record=record,
            got=str(rotation.round(4).tolist()),
        )
    return m


def _rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rotation, translation
    return m


def _boxes(path: Path, value: Any, key: str, record: Any, n: int | None = None) -> np.ndarray:
    try:
        boxes = np.asarray(value if len(value) else np.zeros((0, 7)), dtype=np.float64)
    except (TypeError, ValueError):  # ragged or non-numeric rows
        raise InputError(path, key, "an (N, 7+) array of boxes", record=record, got=repr(value)[:80]) from None
    if boxes.ndim != 2 or boxes.shape[1] < 7 or (n is not None and len(boxes) != n):
        raise InputError(path, key, "an (N, 7+) array of boxes", record=record, got=f"shape {boxes.shape}")
    if not np.isfinite(boxes[:, :7]).all():
        raise InputError(
            path,
            key,
            "finite box values",
            record=record,
            got=f"box {int(np.flatnonzero(~np.isfinite(boxes[:, :7]).all(axis=1))[0])} is not",
        )
    return boxes[:, :7]


def _column(
    path: Path, entry: Mapping[str, Any], key: str, record: Any, n: int, fill: float, width: int = 0
) -> np.ndarray:
    if key not in entry or entry[key] is None:
        return np.full((n, width) if width else n, fill, dtype=np.float64)
    arr = np.asarray(entry[key], dtype=np.float64)
    if len(arr) != n or (width and arr.shape[1:] != (width,)):
        raise InputError(path, key, f"{n} values, one per box", record=record, got=f"shape {arr.shape}")
    return arr


def _track_ids(entry: Mapping[str, Any], n: int) -> tuple[str, ...]:
    for key in ("instance_tokens", "instance_inds", "gt_ins_tokens"):
        if key in entry and entry[key] is not None and len(entry[key]) == n:
            return tuple(str(v) for v in entry[key])
    return ("",) * n


def _cam_instance_attributes(
    path: Path, token: str, entry: Mapping[str, Any], centres: np.ndarray, labels: np.ndarray
) -> tuple[str, ...]:
    """Per instance ((N, 3) LiDAR-frame centres, (N,) class indices), the attribute its ``cam_instances`` records give
    ("" for none)."""
    attributes: list[str | None] = [None] * len(centres)
    images = dict(entry.get("images") or {})
    for channel, records in sorted(dict(entry.get("cam_instances") or {}).items()):
        where = f"{token}/cam_instances/{channel}"
        records = [r for r in records or () if "attr_label" in r]
        if not records:
            continue
        lidar2cam = (images.get(channel) or {}).get("lidar2cam")
        if lidar2cam is None:
            raise InputError(path, "lidar2cam", "the camera's lidar2cam, to place its cam_instances", record=where)
        cam2lidar = np.linalg.inv(_matrix(path, lidar2cam, "lidar2cam", where, (4, 4)))
        for k, record in enumerate(records):
            here = f"{where}/{k}"
            attr = int(record["attr_label"])
            if not 0 <= attr < len(NUSCENES_ATTRIBUTES):
                raise InputError(
                    path,
                    "attr_label",
                    f"an index below {len(NUSCENES_ATTRIBUTES)} (mmdetection3d's nus_attributes)",
                    record=here,
                    got=str(attr),
                )
            box = np.asarray(_get(path, record, "bbox_3d", here), dtype=np.float64).reshape(-1)
            centre = cam2lidar[:3, :3] @ box[:3] + cam2lidar[:3, 3]
            distance = np.where(
                labels == int(record.get("bbox_label_3d", record.get("bbox_label", -1))),
                np.linalg.norm(centres - centre, axis=1),
                np.inf,
            )
            j = int(np.argmin(distance)) if len(distance) else -1
            if j < 0 or distance[j] > CAM_INSTANCE_MATCH_M:
                nearest = f"{distance[j]:.3f} m" if j >= 0 and np.isfinite(distance[j]) else "none of its class"
                raise InputError(
                    path,
                    "bbox_3d",
                    f"a camera box within {CAM_INSTANCE_MATCH_M} m of an instance of its class",
                    record=here,
                    got=f"nearest {nearest}",
                )
            name = "" if NUSCENES_ATTRIBUTES[attr] == "None" else NUSCENES_ATTRIBUTES[attr]
            if attributes[j] is not None and attributes[j] != name:
                raise InputError(
                    path,
                    "attr_label",
                    f"one attribute per instance (instance {j} has {attributes[j]!r})",
                    record=here,
                    got=repr(name),
                )
            attributes[j] = name
    return tuple(a or "" for a in attributes)


def _legacy_entry(path: Path, index: int, entry: Mapping[str, Any], legacy_boxes: str) -> KeyframeInfo:
    token = str(_get(path, entry, "token", index))
    boxes = _boxes(path, entry.get("gt_boxes", np.zeros((0, 7))), "gt_boxes", token)
    if legacy_boxes == "v0":  # (w, l, h, -yaw - pi/2) -> (l, w, h, yaw)
        boxes = boxes[:, [0, 1, 2, 4, 3, 5, 6]]
        boxes[:, 6] = -boxes[:, 6] - np.pi / 2
    n = len(boxes)
    lidar2ego = pose_matrix(
        _get(path, entry, "lidar2ego_translation", token), _get(path, entry, "lidar2ego_rotation", token)
    )
    sweeps = []
    for k, sweep in enumerate(entry.get("sweeps") or ()):
        where = f"{token}/sweeps/{k}"
        rotation = _matrix(
            path, _get(path, sweep, "sensor2lidar_rotation", where), "sensor2lidar_rotation", where, (3, 3)
        )
        translation = np.asarray(_get(path, sweep, "sensor2lidar_translation", where), dtype=np.float64).reshape(3)
        sweeps.append(
            SweepInfo(
                str(_get(path, sweep, "data_path", where)),
                lidar2ego @ _rigid(rotation, translation),
                round(float(_get(path, sweep, "timestamp", where))),
            )
        )
    names = tuple(str(v) for v in entry.get("gt_names", ()))
    if len(names) != n:
        raise InputError(path, "gt_names", f"{n} names, one per box", record=token, got=str(len(names)))
    cameras = []
    for channel, cam in sorted(dict(entry.get("cams", {})).items()):
        where = f"{token}/cams/{channel}"
        cameras.append(
            CameraInfo(
                channel=str(channel),
                path=str(_get(path, cam, "data_path", where)),
                cam2ego=pose_matrix(
                    _get(path, cam, "sensor2ego_translation", where), _get(path, cam, "sensor2ego_rotation", where)
                ),
                intrinsics=_matrix(path, _get(path, cam, "cam_intrinsic", where), "cam_intrinsic", where, (3, 3)),
                timestamp_us=round(float(_get(path, cam, "timestamp", where))),
                cam2lidar=_rigid(
                    _matrix(path, cam["sensor2lidar_rotation"], "sensor2lidar_rotation", where, (3, 3)),
                    np.asarray(cam["sensor2lidar_translation"], dtype=np.float64).reshape(3),
                )
                if "sensor2lidar_rotation" in cam and "sensor2lidar_translation" in cam
                else None,
            )
        )
    return KeyframeInfo(
        index=index,
        token=token,
        timestamp_us=round(float(_get(path, entry, "timestamp", token))),
        ego2global=pose_matrix(
            _get(path, entry, "ego2global_translation", token), _get(path, entry, "ego2global_rotation", token)
        ),
        lidar2ego=lidar2ego,
        lidar_path=str(_get(path, entry, "lidar_path", token)),
        cameras=tuple(cameras),
        boxes=boxes,
        names=names,
        velocity=_column(path, entry, "gt_velocity", token, n, np.nan, 2),
        num_lidar=_column(path, entry, "num_lidar_pts", token, n, -1),
        num_radar=_column(path, entry, "num_radar_pts", token, n, -1),
        track_ids=_track_ids(entry, n),
        scene_token=str(entry["scene_token"]) if entry.get("scene_token") else None,
        map_location=str(entry.get("map_location") or ""),
        sweeps=tuple(sweeps),
    )


def _v11_entry(path: Path, index: int, entry: Mapping[str, Any], classes: Sequence[str]) -> KeyframeInfo:
    token = str(_get(path, entry, "token", index))
    lidar = _get(path, entry, "lidar_points", token)
    instances = list(entry.get("instances") or ())
    boxes = _boxes(
        path,
        [_get(path, inst, "bbox_3d", f"{token}/instances/{i}") for i, inst in enumerate(instances)],
        "bbox_3d",
        token,
    )
    names, labels = [], []
    for i, inst in enumerate(instances):
        label = int(inst.get("bbox_label_3d", inst.get("bbox_label", -1)))
        if label >= len(classes):
            raise InputError(
                path,
                "bbox_label_3d",
                f"a class index below {len(classes)} (metainfo categories)",
                record=f"{token}/instances/{i}",
                got=str(label),
            )
        names.append(classes[label] if label >= 0 else "")
        labels.append(label)
    per_box = {key: [inst.get(key) for inst in instances] for key in ("velocity", "num_lidar_pts", "num_radar_pts")}
    table = {key: values for key, values in per_box.items() if all(v is not None for v in values)}
    cameras = []
    for channel, cam in sorted(dict(entry.get("images") or {}).items()):
        where = f"{token}/images/{channel}"
        if not cam.get("img_path"):
            continue  # mmdetection3d leaves cameras a sample lacks as empty entries
        cameras.append(
            CameraInfo(
                channel=str(channel),
                path=str(cam["img_path"]),
                cam2ego=_matrix(path, _get(path, cam, "cam2ego", where), "cam2ego", where, (4, 4)),
                intrinsics=_matrix(path, _get(path, cam, "cam2img", where), "cam2img", where, (3, 3)),
                timestamp_us=round(1e6 * float(_get(path, cam, "timestamp", where))),
                cam2lidar=np.linalg.inv(_matrix(path, cam["lidar2cam"], "lidar2cam", where, (4, 4)))
                if cam.get("lidar2cam") is not None
                else None,
            )
        )
    n = len(boxes)
    ego2global = _matrix(path, _get(path, entry, "ego2global", token), "ego2global", token, (4, 4))
    global2ego = np.linalg.inv(ego2global)
    sweeps = []
    for k, sweep in enumerate(entry.get("lidar_sweeps") or ()):
        where = f"{token}/lidar_sweeps/{k}"
        points = _get(path, sweep, "lidar_points", where)
        sweep2global = _matrix(path, _get(path, sweep, "ego2global", where), "ego2global", where, (4, 4))
        sweep_lidar2ego = _matrix(path, _get(path, points, "lidar2ego", where), "lidar2ego", where, (4, 4))
        sweeps.append(
            SweepInfo(
                str(_get(path, points, "lidar_path", where)),
                global2ego @ sweep2global @ sweep_lidar2ego,
                round(1e6 * float(_get(path, sweep, "timestamp", where))),
            )
        )
    return KeyframeInfo(
        index=index,
        token=token,
        timestamp_us=round(1e6 * float(_get(path, entry, "timestamp", token))),
        ego2global=ego2global,
        lidar2ego=_matrix(path, _get(path, lidar, "lidar2ego", token), "lidar2ego", token, (4, 4)),
        lidar_path=str(_get(path, lidar, "lidar_path", token)),
        cameras=tuple(cameras),
        boxes=boxes,
        names=tuple(names),
        velocity=_column(path, table, "velocity", token, n, np.nan, 2),
        num_lidar=_column(path, table, "num_lidar_pts", token, n, -1),
        num_radar=_column(path, table, "num_radar_pts", token, n, -1),
        track_ids=_track_ids(
            {"instance_tokens": [inst.get("instance_token") for inst in instances]}
            if all(inst.get("instance_token") for inst in instances)
            else {},
            n,
        ),
        scene_token=str(entry["scene_token"]) if entry.get("scene_token") else None,
        map_location=str(entry.get("map_location") or ""),
        sweeps=tuple(sweeps),
        attributes=_cam_instance_attributes(path, token, entry, boxes[:, :3], np.array(labels, dtype=np.int64))
        if entry.get("cam_instances")
        else (),
    )


def read_infos(path: Path, legacy_boxes: str = "v1") -> InfoFile:
    """Parse an info pickle of either layout (cached per process while the file is unchanged)."""
    return _read_infos(path, legacy_boxes, file_signature(path))


@lru_cache(maxsize=2)
def _read_infos(path: Path, legacy_boxes: str, signature: tuple[tuple[int, int], ...]) -> InfoFile:
    try:
        info = _parse_infos(path, legacy_boxes)
    except (
        TypeError,
        ValueError,
        KeyError,
        IndexError,
        AttributeError,
    ) as exc:  # a value of the wrong type somewhere in an entry
        if isinstance(exc, InputError):
            raise
        raise InputError(
            path,
            None,
            "entries with the types of the mmdetection3d info layout",
            got=f"{type(exc).__name__}: {exc}"[:200],
        ) from None
    tokens = [e.token for e in info.entries]
    if len(set(tokens)) != len(tokens):
        duplicate = next(t for i, t in enumerate(tokens) if t in tokens[:i])
        raise InputError(path, "token", "one entry per sample token", record=duplicate, got="the token twice")
    return info


def _parse_infos(path: Path, legacy_boxes: str) -> InfoFile:
    data = load_pickle(path)
    if isinstance(data, dict) and "data_list" in data:
        meta = dict(data.get("metainfo") or {})
        categories = meta.get("categories")
        if isinstance(categories, dict):
            classes = [name for name, _ in sorted(categories.items(), key=lambda kv: kv[1])]
        else:
            classes = list(meta.get("classes") or meta.get("CLASSES") or ())
        entries = tuple(_v11_entry(path, i, e, classes) for i, e in enumerate(data["data_list"]))
        return InfoFile("1.1", str(meta.get("version", "")), str(meta.get("dataset", meta.get("DATASET", ""))), entries)
    if isinstance(data, dict) and "infos" in data:
        meta = dict(data.get("metadata") or {})
        entries = tuple(_legacy_entry(path, i, e, legacy_boxes) for i, e in enumerate(data["infos"]))
        return InfoFile("legacy", str(meta.get("version", "")), "", entries)
    raise InputError(
        path,
        None,
        "an info pickle: {'metainfo', 'data_list'} (v1.1) or {'infos', 'metadata'} (legacy)",
        got=type(data).__name__,
    )


def log_name_of(lidar_path: str) -> str:
    """The log a LiDAR file belongs to, from its name (``n015-...+0800__LIDAR_TOP__t.pcd.bin``,
    ``host-a017_lidar1_t.bin``)."""
    name = PurePosixPath(lidar_path).name
    if "__" in name:
        return name.split("__", 1)[0]
    match = re.match(r"(.+?)_lidar\d*_", name)
    return match.group(1) if match else name


class NuScenesInfosAdapter(Adapter):
    """An mmdetection3d info pickle with the sensor files under ``data_root``.

    Parameters
    ----------
    info_path
        The ``.pkl`` file.
    data_root
        Folder the sensor files are looked up in (default: the pickle's folder). A stored
        path is tried as given and with its leading folders dropped one by one
        (``./data/nuscenes/samples/CAM_FRONT/x.jpg`` -> ``samples/CAM_FRONT/x.jpg`` ...), and a
        bare file name also under ``samples/<CHANNEL>/``.
    flavour
        ``nuscenes`` or ``lyft``; default from the pickle's version (``v1.01-*`` is Lyft).
    legacy_boxes
        Box convention of a legacy-layout file: ``v1`` (mmdetection3d >= 1.0) or ``v0`` (0.x).
    split
        ``Sample.split`` (default: the pickle's file name without extension).
    check_files
        Look the sensor files up (a found LiDAR file must hold whole points); ``False`` keeps
        every reference as stored, unchecked.
    require_sensors
        A sensor file that is not found is bad input (the scene is skipped); by default the
        keyframe is kept without it and the absence counted in the manifest.
    sweeps
        Also reference up to this many earlier LiDAR sweeps of each entry (``lidar_sweeps`` /
        ``sweeps``, newest first) as ``LIDAR_TOP_SWEEP_1`` ..., each with its pose in the
        keyframe's ego frame.
    """

    name = "nuscenes-infos"

    def __init__(
        self,
        info_path: str | Path,
        data_root: str | Path | None = None,
        *,
        flavour: Flavour | str | None = None,
        legacy_boxes: str = "v1",
        split: str | None = None,
        check_files: bool = True,
        sweeps: int = 0,
        require_sensors: bool = False,
    ) -> None:
        if sweeps < 0:
            raise ValueError(f"sweeps must be >= 0, got {sweeps}")
        self.sweeps = sweeps
        self.info_path = Path(info_path).resolve()
        self.data_root = Path(data_root).resolve() if data_root is not None else self.info_path.parent
        if legacy_boxes not in ("v0", "v1"):
            raise ValueError(f"legacy_boxes must be 'v0' or 'v1', got {legacy_boxes!r}")
        self.legacy_boxes = legacy_boxes
        self._flavour = None if flavour is None else Flavour(flavour)
        self.split = split if split is not None else self.info_path.stem
        self.check_files = check_files
        self.require_sensors = require_sensors
        self._resolved_rules: dict[tuple[int, str, str], int] = {}

    def _infos(self) -> InfoFile:
        return read_infos(self.info_path, self.legacy_boxes)

    @property
    def flavour(self) -> Flavour:
        if self._flavour is not None:
            return self._flavour
        infos = self._infos()
        return (
            Flavour.lyft if infos.version.startswith("v1.01") or infos.dataset.lower() == "lyft" else Flavour.nuscenes
        )

    @property
    def dataset(self) -> SourceDataset:
        return SourceDataset.lyft if self.flavour is Flavour.lyft else SourceDataset.nuscenes

    @property
    def sensor_root(self) -> Path:
        return self.data_root

    def source_info(self) -> SourceInfo:
        infos = self._infos()
        options = {
            "layout": infos.layout,
            "flavour": self.flavour.value,
            "split": self.split,
            "check_files": self.check_files,
            "sweeps": self.sweeps,
            "require_sensors": self.require_sensors,
            "command_rule": COMMAND_RULE,
        }
        if infos.layout == "legacy":
            options["legacy_boxes"] = self.legacy_boxes
        return SourceInfo(self.dataset.value, infos.version, str(self.info_path), options)

    def _scene_groups(self) -> dict[str, list[KeyframeInfo]]:
        entries = self._infos().entries
        if entries and all(e.scene_token for e in entries):
            groups: dict[str, list[KeyframeInfo]] = defaultdict(list)
            for e in entries:
                groups[str(e.scene_token)].append(e)
            return {k: sorted(v, key=lambda e: e.timestamp_us) for k, v in groups.items()}
        by_log: dict[str, list[KeyframeInfo]] = defaultdict(list)
        for e in entries:
            by_log[log_name_of(e.lidar_path)].append(e)
        scenes: dict[str, list[KeyframeInfo]] = {}
        for log in sorted(by_log):
            run: list[KeyframeInfo] = []
            for e in sorted(by_log[log], key=lambda e: e.timestamp_us):
                if run and e.timestamp_us - run[-1].timestamp_us > MAX_GAP_S * 1e6:
                    scenes[run[0].token] = run
                    run = []
                run.append(e)
            if run:
                scenes[run[0].token] = run
        return scenes

    def scenes(self) -> list[str]:
        return sorted(self._scene_groups())

    def _resolve(self, stored: str, channel: str, lidar: bool, record: str) -> tuple[str, bool]:
        """The sensor file's path relative to ``data_root``, and whether it was found there.

        Tried in order: the stored path, then with its leading folders dropped one by one,
        then the bare name under mmdetection3d's default prefixes (``samples/<CHANNEL>/``,
        and Lyft's ``lidar/`` or ``images/``). A file found nowhere
        gets the stored path from its ``samples``/``sweeps`` folder on.
        """
        parts = [p for p in PurePosixPath(stored.replace("\\", "/")).parts if p not in (".", "/")]
        if not parts:
            raise InputError(self.info_path, "path", "a sensor file name", record=record, got=repr(stored))
        default = f"samples/{channel}/{parts[-1]}"
        candidates = ["/".join(parts[i:]) for i in range(len(parts) - 1)]
        candidates += [default, f"{'lidar' if lidar else 'images'}/{parts[-1]}", parts[-1]]
        # files stored alike resolve alike: try the rule that found the previous one first
        rule = (len(parts), parts[-2] if len(parts) > 1 else "", channel)
        hit = self._resolved_rules.get(rule)
        for index in ([hit] if hit is not None else []) + list(range(len(candidates))):
            if (self.data_root / candidates[index]).is_file():
                self._resolved_rules[rule] = index
                return candidates[index], True
        for i, part in enumerate(parts):
            if part in ("samples", "sweeps"):
                return "/".join(parts[i:]), False
        return ("/".join(parts) if len(parts) > 1 else default), False

    def _check(self, rel: str, lidar: bool, record: str) -> None:
        if not self.check_files:
            return
        size = (self.data_root / rel).stat().st_size
        if size == 0 or (lidar and rel.endswith(".bin") and size % LIDAR_POINT_BYTES):
            raise InputError(
                self.data_root / rel,
                None,
                f"a whole sensor file ({LIDAR_POINT_BYTES}-byte points for a LiDAR .bin)",
                record=record,
                got=f"{size} bytes",
            )

    def _located(
        self, stored: str, channel: str, lidar: bool, token: str, record: str, files: SensorFiles
    ) -> str | None:
        """The path of a sensor the keyframe stores, relative to ``data_root``; ``None`` when its file is absent."""
        rel, found = self._resolve(stored, channel, lidar, record)
        if self.check_files and not found:
            files.missing(
                self.data_root / rel,
                sample_token=token,
                channel=channel,
                rel=rel,
                record=record,
                expected=f"the sensor file the info pickle names ({stored!r}, looked for under {self.data_root})",
            )
            return None
        self._check(rel, lidar, record)
        return rel

    def _sensors(self, info: KeyframeInfo, files: SensorFiles) -> tuple[SensorRef, ...]:
        refs = []
        lidar_rel = self._located(info.lidar_path, LIDAR_CHANNEL, True, info.token, info.token, files)
        if lidar_rel is not None:
            refs.append(
                SensorRef(
                    LIDAR_CHANNEL,
                    SensorModality.lidar,
                    lidar_rel,
                    sensor_format(lidar_rel),
                    info.timestamp_us,
                    pose_from_matrix(info.lidar2ego),
                    role=default_sensor_role(self.dataset, LIDAR_CHANNEL, SensorModality.lidar),
                )
            )
        for cam in info.cameras:
            rel = self._located(cam.path, cam.channel, False, info.token, f"{info.token}/{cam.channel}", files)
            if rel is None:
                continue
            file = self.data_root / rel
            size = jpeg_size(file) if file.is_file() else None
            width, height = size if size is not None else (0, 0)
            # the camera in the keyframe's ego frame with the ego motion since its exposure, where the file has it
            cam2ego = cam.cam2ego if cam.cam2lidar is None else info.lidar2ego @ cam.cam2lidar
            refs.append(
                SensorRef(
                    cam.channel,
                    SensorModality.camera,
                    rel,
                    sensor_format(rel),
                    cam.timestamp_us,
                    pose_from_matrix(cam2ego),
                    width,
                    height,
                    cam.intrinsics,
                    role=default_sensor_role(self.dataset, cam.channel, SensorModality.camera),
                )
            )
        refs.sort(key=lambda r: r.channel)
        for k, sweep in enumerate(info.sweeps[: self.sweeps], start=1):
            rel = self._located(
                sweep.path, f"{LIDAR_CHANNEL}{SWEEP_SUFFIX}{k}", True, info.token, f"{info.token}/sweep {k}", files
            )
            if rel is None:
                continue
            refs.append(
                SensorRef(
                    f"{LIDAR_CHANNEL}{SWEEP_SUFFIX}{k}",
                    SensorModality.lidar,
                    rel,
                    sensor_format(rel),
                    sweep.timestamp_us,
                    pose_from_matrix(sweep.lidar2keyframe_ego),
                )
            )
        return tuple(refs)

    @staticmethod
    def _boxes_in(info: KeyframeInfo, lidar2frame: np.ndarray) -> np.ndarray:
        """(N, 4) (x, y, z, yaw) of the LiDAR-frame boxes in the frame ``lidar2frame`` (4, 4) leads to."""
        b = info.boxes
        centre = b[:, :3] @ lidar2frame[:3, :3].T + lidar2frame[:3, 3]
        heading = np.stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))], axis=1) @ lidar2frame[:3, :3].T
        return np.column_stack([centre, np.arctan2(heading[:, 1], heading[:, 0])])

    def convert_scene(self, scene_id: str) -> SceneData:
        groups = self._scene_groups()
        if scene_id not in groups:
            raise InputError(self.info_path, "scene", "a scene of the info file", got=repr(scene_id))
        infos = groups[scene_id]
        track_t = np.array([1e-6 * e.timestamp_us for e in infos])
        ego_track = np.array([track_point(pose_from_matrix(e.ego2global)) for e in infos]).reshape(-1, 4)
        tracks: dict[str, list[tuple[float, np.ndarray]]] = defaultdict(list)
        for e in infos:
            for track_id, row in zip(e.track_ids, self._boxes_in(e, e.ego2global @ e.lidar2ego)):
                if track_id:
                    tracks[track_id].append((1e-6 * e.timestamp_us, row))
        futures = track_futures(
            {k: (np.array([t for t, _ in v]), np.array([p for _, p in v])) for k, v in tracks.items()}
        )
        samples = []
        files = SensorFiles(self.require_sensors)
        for index, info in enumerate(infos):
            pose = pose_from_matrix(info.ego2global)
            t0 = 1e-6 * info.timestamp_us
            past, future, velocity, acceleration, yaw_rate = ego_motion(track_t, ego_track, t0, pose)
            samples.append(
                Sample(
                    token=info.token,
                    dataset=self.dataset,
                    split=self.split,
                    scene_token=scene_id,
                    log_name=log_name_of(info.lidar_path),
                    map_location=info.map_location,
                    timestamp_us=info.timestamp_us,
                    frame_index=index,
                    ego=EgoState(pose, velocity, acceleration, yaw_rate),
                    prev_token=infos[index - 1].token if index > 0 else None,
                    next_token=infos[index + 1].token if index + 1 < len(infos) else None,
                    command=command_from_future(future),  # the info pickles carry no command
                    ego_past=past,
                    ego_future=future,
                    boxes=self._boxes(info, futures_in_ego(futures, info.track_ids, t0, pose)),
                    sensors=self._sensors(info, files),
                )
            )
        return SceneData(samples, absent_sensors=tuple(files.absent))

    def _boxes(self, info: KeyframeInfo, futures: Sequence[Trajectory | None]) -> tuple[Box3D, ...]:
        flavour = self.flavour
        lidar2ego = info.lidar2ego
        centres = info.boxes[:, :3] @ lidar2ego[:3, :3].T + lidar2ego[:3, 3]
        yaws = self._boxes_in(info, lidar2ego)[:, 3]
        velocity = np.column_stack([info.velocity, np.zeros(len(info.velocity))]) @ lidar2ego[:3, :3].T
        boxes = []
        for i, name in enumerate(info.names):
            category = unify_label(flavour, name) if name else Category.other
            if category is None:
                raise InputError(
                    self.info_path,
                    "names",
                    f"a {flavour.value} class name of the taxonomy",
                    record=f"{info.token}/{i}",
                    got=repr(name),
                )
            future = futures[i]
            future_field: dict[str, Any] = {} if future is None else {"future": future}  # None: the default, no future
            boxes.append(
                Box3D(
                    token=f"{info.token}-{i}",
                    track_id=info.track_ids[i],
                    category=category,
                    source_label=name,
                    center=centres[i],
                    size=info.boxes[i, 3:6],
                    yaw=float(yaws[i]),
                    velocity=velocity[i, :2],
                    num_lidar_points=int(info.num_lidar[i]),
                    num_radar_points=int(info.num_radar[i]),
                    attribute=info.attributes[i] if info.attributes else "",
                    **future_field,
                )
            )
        return tuple(boxes)
