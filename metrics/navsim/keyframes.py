"""The keyframe samples a batch of NAVSIM scenes needs, read from a converted dataset as columns.

A batch of scenes needs, for each scored sample, the samples along ``next_token`` (its
observation's keyframes) and ``prev_token`` (v2 history, the previous frame), and the
annotated boxes of the forward ones. Scenes of one log share most of them, so each is read
once, straight from the Parquet tables into arrays (no :class:`~cmmi_bench.core.schema.Sample`
objects), and each box is moved to the global frame once, for all boxes at a time.

When the caller knows which scene parts (:meth:`~cmmi_bench.core.store.Dataset.sample_parts`)
hold the scenes, only those part files are read; chains that leave them (a dataset whose
``next_token`` links cross parts) are completed from the whole dataset.

Examples
--------
>>> from pathlib import Path
>>> import cmmi_bench
>>> from cmmi_bench.core.store import Dataset
>>> from cmmi_bench.core.scenes import navtest_tokens
>>> ds = Dataset(Path(cmmi_bench.__file__).resolve().parents[1] / "data_samples" / "synthetic")  # a source checkout's
>>> token = navtest_tokens(ds)[0]
>>> frames = read_keyframes(ds, [token], forward=8, backward=3)
>>> chain = frames.forward[0]
>>> frames.tokens[chain[0]] == token, len(chain), frames.pose.shape[1]
(True, 9, 3)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl
from numpy.typing import NDArray

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import wrap_angle, yaw_from_quaternion
from cmmi_bench.core.schema import FUTURE_STEPS
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.taxonomy import Category

_SAMPLE_COLUMNS = (
    "token",
    "timestamp_us",
    "prev_token",
    "next_token",
    "map_id",
    "ego_translation",
    "ego_rotation",
    "ego_velocity",
    "ego_acceleration",
    "ego_future",
    "ego_future_valid",
    "route_lane_ids",
    "traffic_lights",
)
_BOX_COLUMNS = (
    "sample_token",
    "box_index",
    "track_id",
    "category",
    "center",
    "size",
    "yaw",
    "velocity",
    "future",
    "future_valid",
)
_AGENT_CATEGORIES = frozenset({Category.pedestrian, Category.bicycle, Category.motorcycle})


def is_agent_category(category: Category | str) -> bool:
    """Whether a unified category is one of nuPlan's ``AGENT_TYPES`` (vehicle, pedestrian, bicycle).

    Examples
    --------
    >>> is_agent_category("car"), is_agent_category("traffic_cone")
    (True, False)
    """
    category = Category(category)
    return category.is_vehicle or category in _AGENT_CATEGORIES


@dataclass(frozen=True, slots=True)
class GlobalBoxes:
    """The annotated boxes of the read samples, global frame, grouped by sample row.

    Attributes
    ----------
    start : (S + 1,) the boxes of sample row ``s`` are rows ``start[s] : start[s + 1]``, in
        ``box_index`` order.
    track : (n,) the boxes' ``track_id`` as integer codes (equal ids, equal codes).
    boxes : (n, 5) centre x, y, heading, length, width; ``velocity`` (n, 2) vx, vy (m/s, NaN as 0).
    is_agent : (n,) nuPlan agent types.
    future : (n, 8, 5) the boxes at 0.5 ... 4.0 s (``Box3D.future`` moved to the global frame,
        the box's size) and ``future_valid`` (n, 8).
    """

    start: NDArray[np.int64]
    track: NDArray[np.int64]
    boxes: NDArray[np.float64]
    velocity: NDArray[np.float64]
    is_agent: NDArray[np.bool_]
    future: NDArray[np.float64]
    future_valid: NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class Keyframes:
    """S samples, one row each, and the chains of the scored ones.

    Attributes
    ----------
    tokens : (S,) sample tokens.
    forward, backward : per scored token, its row and the rows of the ``forward`` samples
        along ``next_token`` / ``backward`` along ``prev_token``, -1 past the end of the log.
    timestamp_us : (S,) µs. ``pose`` (S, 3) rear-axle x, y, yaw (global frame);
        ``velocity``, ``acceleration`` (S, 2) ego frame.
    future, future_valid : (S, 8, 3) ``ego_future`` poses (ego frame) and (S, 8) their validity.
    map_id, route_lane_ids : per sample.
    traffic_lights : per sample, ``(lane_connector_id, state)`` pairs.
    boxes : the boxes of every sample on a forward chain (rows of other samples have none).
    """

    tokens: tuple[str, ...]
    forward: NDArray[np.int64]
    backward: NDArray[np.int64]
    timestamp_us: NDArray[np.int64]
    pose: NDArray[np.float64]
    velocity: NDArray[np.float64]
    acceleration: NDArray[np.float64]
    future: NDArray[np.float64]
    future_valid: NDArray[np.bool_]
    map_id: tuple[str | None, ...]
    route_lane_ids: tuple[tuple[str, ...], ...]
    traffic_lights: tuple[tuple[tuple[str, str], ...], ...]
    boxes: GlobalBoxes


def read_keyframes(
    dataset: Dataset, tokens: Sequence[str], *, forward: int, backward: int, parts: Sequence[str] | None = None
) -> Keyframes:
    """The samples of ``tokens`` and of their chains, ``forward`` steps along ``next_token`` and
    ``backward`` along ``prev_token``, with the boxes of the forward ones.

    ``parts``: the scene parts holding ``tokens`` (read those files first); ``None`` reads the
    samples from the whole dataset. Raises :class:`~cmmi_bench.core.errors.InputError` for
    tokens that are not in the dataset.
    """
    rows = _read(dataset, "samples", "token", parts, None, _SAMPLE_COLUMNS) if parts is not None else None
    links = rows if rows is not None else dataset.scan("samples").select("token", "prev_token", "next_token").collect()
    chains = _chain_tokens(links, tokens, forward, backward)
    if chains is None and rows is not None:  # a chain leaves the parts: the whole dataset, then
        rows, parts = None, None
        links = dataset.scan("samples").select("token", "prev_token", "next_token").collect()
        chains = _chain_tokens(links, tokens, forward, backward)
    if chains is None:
        known = set(links["token"].to_list())
        missing = [t for t in tokens if t not in known]
        raise InputError(
            dataset.root, "token", "tokens of samples in the dataset", record=missing[0], got=f"{len(missing)} unknown"
        )
    ahead, behind = chains
    needed = sorted({t for chain in ahead + behind for t in chain if t is not None})
    if rows is None:
        rows = _read(dataset, "samples", "token", None, needed, _SAMPLE_COLUMNS)
    else:
        rows = rows.filter(pl.col("token").is_in(pl.Series(needed, dtype=pl.String).implode()))
    rows = rows.sort("token")
    row_of = {token: i for i, token in enumerate(rows["token"].to_list())}
    forward_rows = np.array([[row_of.get(t, -1) if t is not None else -1 for t in c] for c in ahead], dtype=np.int64)
    backward_rows = np.array([[row_of.get(t, -1) if t is not None else -1 for t in c] for c in behind], dtype=np.int64)

    with_boxes = sorted({t for chain in ahead for t in chain if t is not None})
    box_rows = _read(dataset, "boxes", "sample_token", parts, with_boxes, _BOX_COLUMNS)
    pose = np.column_stack(
        [_matrix(rows["ego_translation"], (3,))[:, :2], yaw_from_quaternion(_matrix(rows["ego_rotation"], (4,)))]
    ).reshape(-1, 3)
    return Keyframes(
        tokens=tuple(rows["token"].to_list()),
        forward=forward_rows.reshape(len(tokens), forward + 1),
        backward=backward_rows.reshape(len(tokens), backward + 1),
        timestamp_us=rows["timestamp_us"].to_numpy().astype(np.int64),
        pose=pose,
        velocity=_matrix(rows["ego_velocity"], (2,)),
        acceleration=_matrix(rows["ego_acceleration"], (2,)),
        future=_matrix(rows["ego_future"], (FUTURE_STEPS, 3)),
        future_valid=_matrix(rows["ego_future_valid"], (FUTURE_STEPS,)).astype(bool),
        map_id=tuple(rows["map_id"].to_list()),
        route_lane_ids=tuple(tuple(ids or ()) for ids in rows["route_lane_ids"].to_list()),
        traffic_lights=tuple(
            tuple((light["lane_connector_id"], light["state"]) for light in lights or ())
            for lights in rows["traffic_lights"].to_list()
        ),
        boxes=_global_boxes(box_rows, row_of, pose),
    )


def _read(
    dataset: Dataset,
    table: str,
    column: str,
    parts: Sequence[str] | None,
    tokens: Sequence[str] | None,
    columns: Sequence[str],
) -> pl.DataFrame:
    """Rows of ``table`` from the part files of ``parts`` (``None``: every part) whose ``column``
    is in ``tokens`` (``None``: all)."""
    frame = dataset.scan_parts(table, parts) if parts is not None else dataset.scan(table)
    if tokens is not None:
        frame = frame.filter(pl.col(column).is_in(pl.Series(list(tokens), dtype=pl.String).implode()))
    return frame.select(columns).collect()


def _chain_tokens(
    links: pl.DataFrame, tokens: Sequence[str], forward: int, backward: int
) -> tuple[list[list[str | None]], list[list[str | None]]] | None:
    """Each token followed by ``forward`` tokens along ``next_token`` and ``backward`` along
    ``prev_token`` (``None`` past the end); ``None`` when a token or a link is not in ``links``."""
    known = links["token"].to_list()
    following = dict(zip(known, links["next_token"].to_list()))
    preceding = dict(zip(known, links["prev_token"].to_list()))
    out = []
    for link, steps in ((following, forward), (preceding, backward)):
        chains = []
        for token in tokens:
            if token not in link:
                return None
            chain: list[str | None] = [token]
            for _ in range(steps):
                last = chain[-1]
                if last is not None and last not in link:
                    return None
                chain.append(link[last] if last is not None else None)
            chains.append(chain)
        out.append(chains)
    return out[0], out[1]


def _matrix(column: pl.Series, shape: tuple[int, ...]) -> NDArray[Any]:
    """A fixed-shape array column (``Array`` dtype, no nulls) as one (rows, *shape) array."""
    return np.asarray(column.to_numpy()).reshape(-1, *shape)


def _global_boxes(rows: pl.DataFrame, row_of: Mapping[str, int], pose: NDArray[np.float64]) -> GlobalBoxes:
    """The boxes of ``rows`` (the ``boxes`` table) moved to the global frame of their sample's ego pose.

    The arithmetic is that of a box's own transform (centre ``x + c cx - s cy``, ...), done
    for all boxes at once.
    """
    sample_row = np.array([row_of[t] for t in rows["sample_token"].to_list()], dtype=np.int64)
    order = np.lexsort((rows["box_index"].to_numpy(), sample_row))
    rows, sample_row = rows[order], sample_row[order]
    n = len(sample_row)
    start = np.searchsorted(sample_row, np.arange(len(pose) + 1)).astype(np.int64)
    track = rows["track_id"].rank("dense").to_numpy().astype(np.int64) if n else np.zeros(0, dtype=np.int64)
    x, y, yaw = (pose[sample_row, i] for i in range(3))
    c, s = np.cos(yaw), np.sin(yaw)
    centre = _matrix(rows["center"], (3,))[:, :2]
    vel = np.nan_to_num(_matrix(rows["velocity"], (2,)))
    size = _matrix(rows["size"], (3,))[:, :2]
    boxes = np.column_stack(
        [
            x + c * centre[:, 0] - s * centre[:, 1],
            y + s * centre[:, 0] + c * centre[:, 1],
            yaw + rows["yaw"].to_numpy(),
            size,
        ]
    ).reshape(n, 5)
    velocity = np.column_stack([c * vel[:, 0] - s * vel[:, 1], s * vel[:, 0] + c * vel[:, 1]]).reshape(n, 2)
    poses = _matrix(rows["future"], (FUTURE_STEPS, 3))
    future = np.zeros((n, FUTURE_STEPS, 5))
    cc, ss = c[:, None], s[:, None]
    future[..., 0] = x[:, None] + cc * poses[..., 0] - ss * poses[..., 1]
    future[..., 1] = y[:, None] + ss * poses[..., 0] + cc * poses[..., 1]
    future[..., 2] = wrap_angle(poses[..., 2] + yaw[:, None])
    future[..., 3:] = size[:, None]
    categories = rows["category"].to_list()
    agent = {category: is_agent_category(category) for category in set(categories)}
    return GlobalBoxes(
        start=start,
        track=track,
        boxes=boxes,
        velocity=velocity,
        is_agent=np.array([agent[category] for category in categories], dtype=bool),
        future=future,
        future_valid=_matrix(rows["future_valid"], (FUTURE_STEPS,)).astype(bool),
    )
