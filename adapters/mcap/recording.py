"""Reading one recording: its keyframes, their sensors, the ego pose and motion, and the samples.

Frames: the ego frame is ``ego_frame`` (``base_link``, ROS's rear-axle vehicle frame), the
global frame is ``map_frame`` (``map``) or, when the TF tree has no such frame, the root of
the ego frame's tree. The ego pose comes from the TF tree (with odometry added as an edge
``header.frame_id -> child_frame_id``), interpolated linearly (translation) and by slerp
(rotation); sensor mounts are the TF pose of the message's ``frame_id`` in the ego frame.

Keyframes: the ``cmmi_bench.SampleInfo`` messages when present; otherwise the messages of
the lidar (else the first camera, the boxes, the pose stream), thinned to ``rate_hz``. Each
sensor contributes its message nearest to the keyframe within half a keyframe period.
Ego past/future (2 Hz) are read off the pose stream; box futures off the boxes' tracks
(entity ids) unless the box metadata carries them (:mod:`.boxes`). Sensor payloads are
stored in the dataset as the synthetic adapter stores them: LiDAR as nuScenes ``.pcd.bin``
(x, y, z, intensity, ring float32, sensor frame), images as their JPEG/PNG bytes (raw
images as PNG).
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.adapters.mcap.boxes import sample_boxes, tracked_boxes
from cmmi_bench.adapters.mcap.collection import CollectedMessages, MessageRef, collect_messages
from cmmi_bench.adapters.mcap.files import LogTimeWindow, iter_messages
from cmmi_bench.adapters.mcap.messages import (
    NS_PER_S,
    MessageDecoders,
    decode_image,
    decode_point_cloud,
    image_size,
    stamp_and_frame,
    stamp_ns,
)
from cmmi_bench.adapters.mcap.topics import KIND_OF_SCHEMA, TopicListing, TopicRole, list_topics, normalise_schema_name
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import quaternion_to_matrix, se2_to_frame, wrap_angle, yaw_from_quaternion
from cmmi_bench.core.mcap_layout import SAMPLE_INFO_SCHEMA
from cmmi_bench.core.prompt import COMMAND_RULE, command_from_future
from cmmi_bench.core.schema import (
    FUTURE_TIMES_S,
    PAST_TIMES_S,
    ROLE_CHANNELS,
    EgoState,
    MapElement,
    Pose,
    Sample,
    SensorModality,
    SensorRef,
    SensorRole,
    SourceDataset,
    TrafficLight,
    Trajectory,
    default_sensor_role,
)
from cmmi_bench.core.store import payload_path
from cmmi_bench.sensors.point_cloud import PCD_BIN_FORMAT, encode_pcd_bin

#: How far (seconds) past the ends of the pose stream a keyframe's own ego pose may be held.
POSE_HOLD_S = 0.1


@dataclass(frozen=True, slots=True)
class ReadOptions:
    """How a recording is read: ``mapping`` ROLE=TOPIC pairs, keyframe ``rate_hz``, the TF
    frame names of the map and the ego (rear axle), and the ``split`` samples get."""

    mapping: tuple[tuple[str, str], ...] = ()
    rate_hz: float = 2.0
    map_frame: str = "map"
    ego_frame: str = "base_link"
    split: str = "train"

    def to_options(self) -> dict[str, Any]:
        return {
            "topics": [list(p) for p in self.mapping],
            "rate_hz": self.rate_hz,
            "map_frame": self.map_frame,
            "ego_frame": self.ego_frame,
            "split": self.split,
            "command_rule": COMMAND_RULE,
        }


@dataclass(frozen=True, slots=True)
class RecordingData:
    """A converted recording: its samples, their payloads, maps found in attachments, and the topic listing."""

    samples: tuple[Sample, ...]
    payloads: Mapping[str, bytes]
    maps: Mapping[str, Sequence[MapElement]]
    topics: tuple[TopicListing, ...]


def _scene_window(paths: Sequence[Path], listing: Sequence[TopicListing], scene_token: str) -> LogTimeWindow:
    """Log-time range (ns) holding one exported scene: its sample-info times widened by the
    ego past/future horizons and half a second for sensors."""
    topics = [t.topic for t in listing if t.role is TopicRole.sample_info]
    times = [
        m.log_time
        for p in paths
        for _, _, m in iter_messages(p, topics)
        if json.loads(m.data).get("scene_token") == scene_token
    ]
    return padded_scene_window(min(times), max(times)) if times else None


def padded_scene_window(first: int, last: int) -> tuple[int, int]:
    """Log-time window (ns) of a scene whose sample-info messages span ``first`` to ``last``: widened by the
    ego past/future horizons and half a second for sensors."""
    return first + int((PAST_TIMES_S[0] - 0.5) * NS_PER_S), last + int((FUTURE_TIMES_S[-1] + 0.5) * NS_PER_S)


def _keyframe_times(times: Sequence[int], rate_hz: float) -> list[int]:
    """Thin sorted times to at most ``rate_hz``: keep a time once a period (less 10 %) has passed."""
    period = NS_PER_S / rate_hz
    kept: list[int] = []
    for t in sorted(times):
        if not kept or t - kept[-1] >= 0.9 * period:
            kept.append(t)
    return kept


def _nearest(refs: Sequence[MessageRef], times: NDArray[np.int64], t: int, tol_ns: float) -> MessageRef | None:
    """The message of ``refs`` (sorted by log time, ``times``) nearest to ``t``, if within ``tol_ns``."""
    if not len(refs):
        return None
    i = int(np.searchsorted(times, t))
    best = min((j for j in (i - 1, i) if 0 <= j < len(refs)), key=lambda j: abs(int(times[j]) - t))
    return refs[best] if abs(int(times[best]) - t) <= tol_ns else None


def read_recording(
    files: Sequence[str | Path],
    options: ReadOptions = ReadOptions(),
    *,
    scene_token: str | None = None,
    scene_name: str | None = None,
    window: tuple[int, int] | None = None,
) -> RecordingData:
    """Convert one recording (its split files, in order) into samples.

    Parameters
    ----------
    files
        The ``.mcap`` files of the recording.
    options
        Topic mapping, keyframe rate, frame names, split.
    scene_token
        Of a file with several exported scenes: read only the keyframes of this scene.
    scene_name
        The scene token given to samples without sample info (default: the first file's stem).
    window
        Log-time range (ns) holding ``scene_token``'s messages, if known (else found from the sample info).

    Returns
    -------
    RecordingData
        No samples (and the listing) when the recording has no ego pose stream.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from mcap.writer import Writer
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "empty.mcap"
    >>> with open(path, "wb") as fh:
    ...     w = Writer(fh); w.start(); w.finish()
    >>> read_recording([path]).samples
    ()
    """
    paths = [Path(f) for f in files]
    listing = list_topics(paths, options.mapping)
    decoders = MessageDecoders()
    if scene_token is not None and window is None:
        window = _scene_window(paths, listing, scene_token)
    got = collect_messages(paths, listing, decoders, window)
    scene = scene_name or paths[0].stem
    by_role: dict[TopicRole, list[TopicListing]] = defaultdict(list)
    for t in listing:
        if t.role is not None:
            by_role[t.role].append(t)
    ego = options.ego_frame
    if not got.tree.has(ego) and got.odometry_frames:
        ego = got.odometry_frames[0]  # the odometry's child frame is the vehicle
    if not got.tree.has(ego):
        return RecordingData((), {}, {}, listing)
    root = got.tree.root(ego)
    world = options.map_frame if options.map_frame in got.tree.ancestors(ego) else root
    period_ns = NS_PER_S / options.rate_hz
    tol_ns = 0.5 * period_ns

    infos = [(t, i) for t, i in got.infos if scene_token is None or i.get("scene_token") == scene_token]
    if infos:
        keyframes: list[tuple[int, int, dict[str, Any] | None]] = [
            (stamp_ns(i["timestamp"]) if "timestamp" in i else t, t, i) for t, i in infos
        ]
    else:
        reference = next((by_role[r][0].topic for r in (TopicRole.lidar, TopicRole.camera) if by_role.get(r)), None)
        if reference is not None:
            ref_times = [r.log_time for r in got.sensor_times.get(reference, [])]
        elif got.boxes:
            ref_times = [t for t, _ in got.boxes]
        else:
            pose_frames = [f for f in got.tree.ancestors(ego)[:-1] if not got.tree.edges[f].static]
            ref_times = got.tree.times(pose_frames[0]).tolist() if pose_frames else []
        keyframes = [(t, t, None) for t in _keyframe_times(ref_times, options.rate_hz)]

    cameras = sorted(by_role.get(TopicRole.camera, []), key=lambda t: t.channel)
    lidars = by_role.get(TopicRole.lidar, [])
    sensor_refs = {
        top.topic: sorted(got.sensor_times.get(top.topic, []), key=lambda r: r.log_time) for top in [*cameras, *lidars]
    }
    sensor_clock = {topic: np.array([r.log_time for r in refs], dtype=np.int64) for topic, refs in sensor_refs.items()}
    chosen: list[dict[str, tuple[str, int]]] = []  # per keyframe: topic -> (topic, log_time) of its message
    for _, t_log, _ in keyframes:
        picks = {}
        for top in [*cameras, *lidars]:
            ref = _nearest(sensor_refs[top.topic], sensor_clock[top.topic], t_log, tol_ns)
            if ref is not None:
                picks[top.topic] = (ref.topic, ref.log_time)
        chosen.append(picks)
    decoded = _decode_sensors(paths, listing, {key for picks in chosen for key in picks.values()}, decoders, window)

    def ego_pose(t: int, hold_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool] | None:
        return got.tree.pose(ego, world, t, hold_ns)

    drafts = []
    for k, (t_key, t_log, info) in enumerate(keyframes):
        sensors = {topic: decoded[key] for topic, key in chosen[k].items()}
        if infos:
            t_key_sample = t_key
        else:
            ref_topic = next((top.topic for top in [*lidars, *cameras] if top.topic in sensors), None)
            t_key_sample = sensors[ref_topic][0] if ref_topic is not None else t_key
        pose = ego_pose(t_key_sample, int(POSE_HOLD_S * NS_PER_S))
        if pose is None or not pose[2]:
            continue  # no ego pose at this keyframe
        drafts.append((t_key_sample, t_log, info, pose, sensors))

    tokens = [
        str(info["token"]) if info is not None else f"{scene}-{i:04d}" for i, (_, _, info, _, _) in enumerate(drafts)
    ]
    payloads: dict[str, bytes] = {}
    samples = []
    box_tracks = tracked_boxes(got, drafts, tol_ns, ego, world)
    key_times = np.array([d[0] for d in drafts], dtype=np.int64)
    for i, (t_key, t_log, info, (trans, rot, _), sensors) in enumerate(drafts):
        info = info or {}
        scene_tok = str(info.get("scene_token", scene))
        origin = np.array([trans[0], trans[1], float(yaw_from_quaternion(rot))])
        past = _trajectory(ego_pose, t_key, PAST_TIMES_S, origin)
        future = _trajectory(ego_pose, t_key, FUTURE_TIMES_S, origin)
        velocity, accel, yaw_rate = _motion(got, ego_pose, t_key, rot)
        if "velocity" in info:
            velocity, accel, yaw_rate = (
                np.asarray(info["velocity"], float),
                np.asarray(info["acceleration"], float),
                float(info["yaw_rate"]),
            )
        refs = []
        source = info.get("dataset", SourceDataset.mcap.value)
        for top in [*cameras, *lidars]:
            if top.topic not in sensors:
                continue
            t_sensor, frame, data, fmt, size = sensors[top.topic]
            mount = got.tree.pose(frame, ego, t_sensor, -1) if frame else None
            sensor_to_ego = Pose.identity() if mount is None else Pose(mount[0], mount[1])
            rel = f"{scene_tok}/{top.channel}/{tokens[i]}.{fmt}"
            payloads[rel] = data
            if top.role is TopicRole.lidar:
                # the one lidar topic is the reference LiDAR whatever source the recording was exported from
                refs.append(
                    SensorRef(
                        top.channel,
                        SensorModality.lidar,
                        payload_path(rel),
                        fmt,
                        t_sensor // 1000,
                        sensor_to_ego,
                        role=SensorRole.reference_lidar,
                    )
                )
            else:
                calib = got.calibrations.get(top.channel) or got.calibrations.get(frame)
                if calib is None and len(got.calibrations) == 1 and len(cameras) == 1:
                    calib = next(iter(got.calibrations.values()))
                width, height = (calib["width"], calib["height"]) if calib and calib["width"] else size()
                refs.append(
                    SensorRef(
                        top.channel,
                        SensorModality.camera,
                        payload_path(rel),
                        fmt,
                        t_sensor // 1000,
                        sensor_to_ego,
                        width,
                        height,
                        None if calib is None else calib["K"],
                        role=_camera_role(source, top.channel),
                    )
                )
        map_id = info.get("map_id")
        try:
            sample = Sample(
                token=tokens[i],
                dataset=SourceDataset(info.get("dataset", SourceDataset.mcap.value)),
                split=str(info.get("split", options.split)),
                scene_token=scene_tok,
                log_name=str(info.get("log_name", scene)),
                map_location=str(info.get("map_location", "")),
                timestamp_us=t_key // 1000,
                frame_index=int(info.get("frame_index", i)),
                ego=EgoState(Pose(trans, rot), velocity, accel, yaw_rate),
                prev_token=info["prev_token"] if "token" in info else (tokens[i - 1] if i > 0 else None),
                next_token=info["next_token"] if "token" in info else (tokens[i + 1] if i + 1 < len(tokens) else None),
                map_id=map_id if map_id in got.maps else None,
                command=info["command"]
                if "command" in info
                else command_from_future(future),  # a plain recording logs no command
                prompt=str(info.get("prompt", "")),
                ego_past=past,
                ego_future=future,
                route_lane_ids=tuple(info.get("route_lane_ids", ())),
                traffic_lights=tuple(
                    TrafficLight(tl["lane_connector_id"], tl["state"]) for tl in info.get("traffic_lights", ())
                ),
                boxes=tuple(sample_boxes(box_tracks, key_times, i, tokens[i], origin, trans, rot)),
                sensors=tuple(refs),
            )
        except (KeyError, TypeError, ValueError) as exc:  # a hand-edited sample-info or box-metadata field
            raise InputError(
                paths[0],
                SAMPLE_INFO_SCHEMA,
                "sample fields of the schema's types",
                record=tokens[i],
                got=f"{type(exc).__name__}: {exc}"[:200],
            ) from None
        samples.append(sample)
    used_maps = {s.map_id for s in samples if s.map_id is not None}
    return RecordingData(tuple(samples), payloads, {m: got.maps[m] for m in sorted(used_maps)}, listing)


def _decode_sensors(
    paths: Sequence[Path],
    listing: Sequence[TopicListing],
    wanted: set[tuple[str, int]],
    decoders: MessageDecoders,
    window: LogTimeWindow,
) -> dict[tuple[str, int], Any]:
    """(stamp ns, frame id, payload bytes, format, size()) of each wanted sensor message."""
    by_topic = {t.topic: t for t in listing}
    topics = sorted({t for t, _ in wanted})
    out: dict[tuple[str, int], Any] = {}
    if not topics:
        return out
    for path in paths:
        for schema, channel, message in iter_messages(path, topics, window):
            key = (channel.topic, message.log_time)
            if key not in wanted or key in out:
                continue
            msg = decoders.decode(path, schema, channel, message.data, message.log_time)
            kind = KIND_OF_SCHEMA[normalise_schema_name(by_topic[channel.topic].schema_name)]
            try:
                t, frame = stamp_and_frame(msg)
                t = message.log_time if t is None else t
                if by_topic[channel.topic].role is TopicRole.lidar:
                    data, fmt = encode_pcd_bin(decode_point_cloud(kind, msg, path, channel.topic)), PCD_BIN_FORMAT
                    out[key] = (t, frame, data, fmt, lambda: (0, 0))
                else:
                    data, fmt = decode_image(kind, msg, path, channel.topic)
                    out[key] = (t, frame, data, fmt, lambda d=data: image_size(d))
            except InputError:
                raise
            except (KeyError, TypeError, ValueError) as exc:
                raise InputError(
                    path,
                    channel.topic,
                    "a complete sensor message",
                    record=f"log_time {message.log_time}",
                    got=f"missing or bad field {exc}",
                ) from None
    return out


def _camera_role(source: str, channel: str) -> SensorRole:
    """Front camera: the ``cam_front`` topic role (channel ``CAM_FRONT``), or the front channel of the
    source an exported recording came from (``CAM_F0`` of a NAVSIM dataset, say)."""
    if channel == ROLE_CHANNELS[SourceDataset.mcap][SensorRole.front_camera]:
        return SensorRole.front_camera
    try:
        return default_sensor_role(source, channel, SensorModality.camera)
    except ValueError:  # an unknown source name: the Sample constructor reports it
        return SensorRole.other


def _trajectory(
    ego_pose: Callable[[int, int], Any], t_key: int, offsets_s: NDArray[np.float64], origin: NDArray[np.float64]
) -> Trajectory:
    poses = np.zeros((len(offsets_s), 3))
    valid = np.zeros(len(offsets_s), dtype=bool)
    for j, dt in enumerate(offsets_s):
        p = ego_pose(t_key + int(round(dt * NS_PER_S)), 0)
        if p is not None and p[2]:
            poses[j] = [p[0][0], p[0][1], float(yaw_from_quaternion(p[1]))]
            valid[j] = True
    local = se2_to_frame(poses, origin)
    local[~valid] = 0.0
    return Trajectory(local, valid)


def _motion(
    got: CollectedMessages, ego_pose: Callable[[int, int], Any], t: int, rot: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Ego-frame velocity (2,), acceleration (2,) and yaw rate at ``t``: from odometry twists when
    present, else central differences of the pose stream over +-0.25 s; zeros where unknown."""
    half = NS_PER_S // 4
    if got.twists:
        tw = np.asarray(got.twists, dtype=np.float64)
        times = tw[:, 0]

        def at(tt: float) -> NDArray[np.float64]:
            return np.array([np.interp(tt, times, tw[:, c]) for c in (1, 2, 3)])

        v = at(t)
        a = (
            (at(t + half)[:2] - at(t - half)[:2]) / (2 * half / NS_PER_S)
            if times[0] <= t - half and t + half <= times[-1]
            else np.zeros(2)
        )
        return v[:2], a, float(v[2])
    before, after = ego_pose(t - half, 0), ego_pose(t + half, 0)
    if before is None or after is None or not (before[2] and after[2]):
        return np.zeros(2), np.zeros(2), 0.0
    dt = 2 * half / NS_PER_S
    r = quaternion_to_matrix(rot)[:2, :2]
    v_global = (after[0][:2] - before[0][:2]) / dt
    yaw_rate = float(wrap_angle(yaw_from_quaternion(after[1]) - yaw_from_quaternion(before[1]))) / dt
    return r.T @ v_global, np.zeros(2), yaw_rate
