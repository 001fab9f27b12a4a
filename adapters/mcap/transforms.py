"""The TF tree: transforms ``parent <- child`` over time, and the pose of one frame in another
at any time.

Between the samples of an edge the translation is interpolated linearly and the rotation by
slerp; a transform published once, or on a static topic, holds for all times.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from cmmi_bench.adapters.mcap.messages import NS_PER_S
from cmmi_bench.core.geometry import quaternion_multiply, quaternion_to_matrix

#: Largest gap (seconds) of the pose stream that is interpolated across; wider gaps make poses invalid.
MAX_POSE_GAP_S = 1.0


@dataclass
class _Edge:
    parent: str
    static: bool
    times: list[int] = field(default_factory=list)
    translations: list[NDArray[np.float64]] = field(default_factory=list)
    rotations: list[NDArray[np.float64]] = field(default_factory=list)


def _slerp(q0: NDArray[np.float64], q1: NDArray[np.float64], f: float) -> NDArray[np.float64]:
    """Spherical interpolation of unit quaternions, ``f`` in [0, 1]; equal ends come back exactly."""
    if np.array_equal(q0, q1):
        return q0
    if float(np.dot(q0, q1)) < 0.0:
        q1 = -q1
    d = min(1.0, float(np.dot(q0, q1)))
    theta = np.arccos(d)
    if theta < 1e-9:
        q = q0 + f * (q1 - q0)
    else:
        q = (np.sin((1 - f) * theta) * q0 + np.sin(f * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)


class FrameTree:
    """Transforms ``parent <- child`` over time; poses of one frame in another at any time."""

    def __init__(self) -> None:
        self.edges: dict[str, _Edge] = {}
        self._arrays: dict[str, tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]] = {}

    def add(
        self,
        t_ns: int,
        parent: str,
        child: str,
        translation: NDArray[np.float64],
        rotation: NDArray[np.float64],
        static: bool,
    ) -> None:
        edge = self.edges.get(child)
        if edge is None:
            edge = self.edges[child] = _Edge(parent, static)
        elif edge.parent != parent:
            return  # a frame has one parent in a TF tree; the first one seen wins
        edge.times.append(int(t_ns))
        edge.translations.append(translation)
        norm = float(np.linalg.norm(rotation))
        edge.rotations.append(
            rotation if abs(norm - 1.0) < 1e-9 else rotation / norm
        )  # keep exact unit quaternions exact

    def freeze(self) -> None:
        for child, e in self.edges.items():
            order = np.argsort(np.asarray(e.times, dtype=np.int64), kind="stable")
            self._arrays[child] = (
                np.asarray(e.times, dtype=np.int64)[order],
                np.asarray(e.translations)[order],
                np.asarray(e.rotations)[order],
            )

    def has(self, frame: str) -> bool:
        return frame in self.edges or any(e.parent == frame for e in self.edges.values())

    def root(self, frame: str) -> str:
        seen = {frame}
        while frame in self.edges:
            frame = self.edges[frame].parent
            if frame in seen:
                break
            seen.add(frame)
        return frame

    def ancestors(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.edges and self.edges[chain[-1]].parent not in chain:
            chain.append(self.edges[chain[-1]].parent)
        return chain

    def times(self, frame: str) -> NDArray[np.int64]:
        return self._arrays[frame][0] if frame in self._arrays else np.zeros(0, dtype=np.int64)

    def _edge_at(self, child: str, t: int, hold_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        times, trans, rots = self._arrays[child]
        # a transform published once (a mount, a map->odom fix) holds for all times, as on /tf_static
        static = self.edges[child].static or len(times) == 1
        i = int(np.searchsorted(times, t))
        if i < len(times) and times[i] == t:
            return trans[i], rots[i], True
        if i == 0 or i == len(times):
            j = 0 if i == 0 else len(times) - 1
            return trans[j], rots[j], static or hold_ns < 0 or abs(int(times[j]) - t) <= hold_ns
        t0, t1 = int(times[i - 1]), int(times[i])
        f = (t - t0) / (t1 - t0)
        ok = static or (t1 - t0) <= MAX_POSE_GAP_S * NS_PER_S
        return trans[i - 1] + f * (trans[i] - trans[i - 1]), _slerp(rots[i - 1], rots[i], f), ok

    def pose(
        self, frame: str, target: str, t: int, hold_ns: int = -1
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], bool] | None:
        """Pose (translation, rotation w-x-y-z, valid) of ``frame`` in ``target`` at ``t`` ns, or
        ``None`` if the frames are not connected. Past the ends of an edge's samples the
        nearest is held; it counts as valid only within ``hold_ns`` (``-1``: always)."""
        up, down = self.ancestors(frame), self.ancestors(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            return None
        a = self._compose(up[: up.index(common)], t, hold_ns)
        if common == target:
            return a
        b = self._compose(down[: down.index(common)], t, hold_ns)
        rb = quaternion_to_matrix(b[1])
        inv_q = b[1] * np.array([1.0, -1.0, -1.0, -1.0])
        return rb.T @ (a[0] - b[0]), quaternion_multiply(inv_q, a[1]), a[2] and b[2]

    def _compose(self, chain: list[str], t: int, hold_ns: int) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
        """Pose of ``chain[0]`` in the parent of ``chain[-1]`` (identity for an empty chain)."""
        if not chain:
            return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), True
        trans, rot, ok = self._edge_at(chain[0], t, hold_ns)
        for child in chain[1:]:
            pt, pr, pok = self._edge_at(child, t, hold_ns)
            trans, rot, ok = pt + quaternion_to_matrix(pr) @ trans, quaternion_multiply(pr, rot), ok and pok
        return trans, rot, ok
