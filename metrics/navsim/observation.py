"""Ground-truth agent boxes at 10 Hz, as NAVSIM's metric cache builds them.

``MetricCacheProcessor._interpolate_gt_observation``
(``navsim/planning/metric_caching/metric_cache_processor.py``) takes the annotated objects of
the 2 Hz keyframes at 0, 0.5, ..., H s (H = 5 in v1.1, 4 in v2) and, per track token, runs a
``StateInterpolator`` (``metric_caching_utils.py``): scipy ``interp1d`` (linear) over the
keyframes where the track exists, on (x, y, unwrap(heading), vx, vy), sampled at
``arange(0, H/0.1 + 1) * 0.1`` s. Semantics reproduced here:

* a track exists only for ``first_seen <= t <= last_seen``, compared with the float sample
  times ``j * 0.1`` (the multiples of 0.5 among them are exact);
* keyframes where a track is missing are bridged by the interpolation;
* the heading is wrapped back with ``atan2(sin, cos)``; size is the first detection's;
* **quirk**: a track seen in a single keyframe is inserted, unchanged, into *every* frame;
* the observation's ``unique_objects`` keeps the object of the first frame it appears in, so
  the heading and speed used for collision classification are that frame's.

Examples
--------
>>> import numpy as np
>>> boxes = np.zeros((1, 11, 1, 5)); boxes[..., 3:] = (4.0, 2.0)
>>> boxes[0, :, 0, 0] = np.arange(11) * 5.0          # 10 m/s along x
>>> present = np.zeros((1, 11, 1), bool); present[0, 1:4, 0] = True   # seen at 0.5, 1.0, 1.5 s
>>> obs = interpolate_keyframes(boxes, np.zeros((1, 11, 1, 2)), present, np.ones((1, 1), bool), horizon_s=5.0)
>>> obs.present[0, :, 0].nonzero()[0].tolist()
[5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15]
>>> round(float(obs.boxes[0, 7, 0, 0]), 9)
7.0
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.metrics.navsim.geometry import rectangles_intersect
from cmmi_bench.metrics.navsim.simulation import normalize_angle

KEYFRAME_INTERVAL_S = 0.5
FRAME_INTERVAL_S = 0.1
#: The observation horizon per version: 51 frames (0-5 s) in v1.1, 41 frames (0-4 s) in v2.
HORIZON_V1_S = 5.0
HORIZON_V2_S = 4.0
#: 10 Hz frames interpolated at once (bounds the temporary arrays).
_FRAMES_AT_ONCE = 8


@dataclass(frozen=True, slots=True)
class Observation:
    """Object boxes at 10 Hz for a batch of scenes, global frame.

    Attributes
    ----------
    boxes : (B, T, N, 5) centre x, y (m), heading (rad), length, width (m) at frame t = 0.1 s * index.
    present : (B, T, N) whether object n exists in frame t (padding objects are never present).
    is_agent : (B, N) the object is a nuPlan ``Agent`` (vehicle, pedestrian, bicycle): an
        at-fault collision with it scores 0, with anything else 0.5, and only agents can move.
    first_heading : (B, N) heading (rad) in the first frame the object is present.
    first_speed : (B, N) speed (m/s) in that frame.
    """

    boxes: NDArray[np.float64]
    present: NDArray[np.bool_]
    is_agent: NDArray[np.bool_]
    first_heading: NDArray[np.float64]
    first_speed: NDArray[np.float64]
    _extent: list[NDArray[np.float64]] = field(default_factory=list, init=False, repr=False, compare=False)
    _half_diagonal: list[NDArray[np.float64]] = field(default_factory=list, init=False, repr=False, compare=False)

    @property
    def num_frames(self) -> int:
        return int(self.boxes.shape[1])

    def extent(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Where each object is over the frames it is present in, computed once: the (B, N, 2)
        smallest and largest centre x, y (+inf and -inf if never present, NaN if a present
        centre is) and the (B, N) largest half diagonal (m)."""
        if not self._extent:
            mask = self.present[..., None]
            centres = self.boxes[..., :2]
            self._extent.extend(
                [
                    np.min(centres, axis=1, where=mask, initial=np.inf),
                    np.max(centres, axis=1, where=mask, initial=-np.inf),
                    np.max(self.half_diagonal(), axis=1, where=self.present, initial=0.0),
                ]
            )
        lo, hi, reach = self._extent
        return lo, hi, reach

    def half_diagonal(self) -> NDArray[np.float64]:
        """(B, T, N) half the diagonal of each box (m), computed once (and shared by :meth:`without`)."""
        if not self._half_diagonal:
            self._half_diagonal.append(np.hypot(self.boxes[..., 3], self.boxes[..., 4]) / 2)
        half_diagonal: NDArray[np.float64] = self._half_diagonal[0]
        return half_diagonal

    def without(self, removed: NDArray[np.bool_]) -> Observation:
        """The observation with the objects flagged in ``removed`` (B, N) absent from all frames
        (itself, with what it has computed, if none is)."""
        if not removed.any():
            return self
        out = Observation(
            self.boxes, self.present & ~removed[:, None, :], self.is_agent, self.first_heading, self.first_speed
        )
        out._half_diagonal.extend(self._half_diagonal)  # the same boxes
        return out


def interpolate_keyframes(
    boxes: NDArray[np.float64],
    velocity: NDArray[np.float64],
    present: NDArray[np.bool_],
    is_agent: NDArray[np.bool_],
    horizon_s: float,
) -> Observation:
    """10 Hz observation from 2 Hz keyframes.

    Parameters
    ----------
    boxes : (B, K, N, 5) centre x, y, heading, length, width per keyframe k (at k * 0.5 s),
        global frame; object n is the same track in every keyframe.
    velocity : (B, K, N, 2) vx, vy (m/s, any frame: only the magnitude is used).
    present : (B, K, N) whether the track is annotated in keyframe k.
    is_agent : (B, N) see :class:`Observation`.
    horizon_s : 5.0 (v1.1) or 4.0 (v2); keyframes beyond it are ignored.
    """
    num_keyframes = int(round(horizon_s / KEYFRAME_INTERVAL_S)) + 1
    boxes = np.asarray(boxes, dtype=np.float64)[:, :num_keyframes]
    velocity = np.asarray(velocity, dtype=np.float64)[:, :num_keyframes]
    present = np.asarray(present, dtype=bool)[:, :num_keyframes]
    b, k, n, _ = boxes.shape
    keyframe_times = np.arange(0, k, dtype=float) * KEYFRAME_INTERVAL_S
    frame_times = np.arange(0, int(horizon_s / FRAME_INTERVAL_S) + 1, dtype=float) * FRAME_INTERVAL_S

    # compact each track's keyframes: the present ones first, in time order; pad with the last
    order = np.argsort(~present, axis=1, kind="stable")  # (B, K, N)
    count = present.sum(axis=1)  # (B, N)
    slot = np.minimum(np.arange(k)[None, :, None], np.maximum(count - 1, 0)[:, None, :])
    order = np.take_along_axis(order, slot, axis=1)
    times = keyframe_times[order]  # (B, K, N)
    state = np.concatenate([boxes[..., :3], velocity], axis=-1)  # x, y, heading, vx, vy
    state = np.take_along_axis(state, order[..., None], axis=1)
    first = state[:, 0].copy()  # (B, N, 5): the first detection, unchanged
    state[..., 2] = np.unwrap(state[..., 2], axis=1)
    size = np.take_along_axis(boxes[..., 3:], order[:, :1, :, None], axis=1)[:, 0]  # (B, N, 2)
    start, end = times[:, 0], np.take_along_axis(times, np.maximum(count - 1, 0)[:, None], axis=1)[:, 0]
    single = count == 1

    out = np.zeros((b, len(frame_times), n, 5))
    out_present = np.zeros((b, len(frame_times), n), dtype=bool)
    out_speed = np.zeros((b, len(frame_times), n))
    last = np.maximum(count - 1, 1)[:, None, :]
    known = np.arange(k)[None, :, None] < count[:, None, :]  # (B, K, N) the compacted keyframes of each track
    # flat rows of (scene, compacted keyframe, track), read a frame block at a time
    scene_row, track = (np.arange(b) * (k * n))[:, None, None], np.arange(n)[None, None, :]
    flat_times, flat_state = times.reshape(-1), state.reshape(-1, 5)
    out[..., 3:] = size[:, None]
    for first_frame in range(0, len(frame_times), _FRAMES_AT_ONCE):
        t = frame_times[first_frame : first_frame + _FRAMES_AT_ONCE][None, :, None]  # (1, F, 1)
        frames = slice(first_frame, first_frame + t.shape[1])
        # per frame: the number of known keyframes strictly before it, the upper knot's index
        before = ((times[:, None] < t[..., None, :]) & known[:, None]).sum(axis=2)  # (B, F, N)
        hi = np.clip(before, 1, last)
        upper = scene_row + hi * n + track
        x_lo, x_hi = flat_times[upper - n], flat_times[upper]
        y_lo, y_hi = flat_state[upper - n], flat_state[upper]  # (B, F, N, 5)
        with np.errstate(invalid="ignore", divide="ignore"):
            value = (y_hi - y_lo) / (x_hi - x_lo)[..., None] * (t - x_lo)[..., None] + y_lo
        value[..., 2] = normalize_angle(value[..., 2])
        value = np.where(single[:, None, :, None], first[:, None], value)
        out[:, frames, :, :3] = value[..., :3]
        out_speed[:, frames] = np.hypot(value[..., 3], value[..., 4])
        out_present[:, frames] = (count > 0)[:, None] & (
            single[:, None] | ((start[:, None] <= t) & (t <= end[:, None]))
        )

    first_frame = np.argmax(out_present, axis=1)[:, None]  # (B, 1, N)
    first_heading = np.take_along_axis(out[..., 2], first_frame, axis=1)[:, 0]
    first_speed = np.take_along_axis(out_speed, first_frame, axis=1)[:, 0]
    return Observation(out, out_present, np.asarray(is_agent, dtype=bool), first_heading, first_speed)


def overlapping_at_start(observation: Observation, ego_boxes: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(B, N) objects whose box meets the ego box in frame 0.

    NAVSIM v2's log-replay policy (``navsim/traffic_agents_policies/log_replay_traffic_agents.py``)
    drops these from every frame before scoring. ``ego_boxes`` is (B, 5): centre x, y,
    heading, length, width of the ego at t0.
    """
    b, n = observation.is_agent.shape
    ego = np.broadcast_to(np.asarray(ego_boxes, dtype=np.float64)[:, None, :], (b, n, 5)).reshape(-1, 5)
    hits = rectangles_intersect(ego, observation.boxes[:, 0].reshape(-1, 5)).reshape(b, n)
    return hits & observation.present[:, 0]
