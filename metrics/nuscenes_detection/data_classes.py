"""Boxes, bike racks, ground truth and predictions, and their JSON loaders (the devkit's ``EvalBoxes``)."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.json_reader import load_json
from cmmi_bench.metrics.nuscenes_detection.config import DETECTION_CVPR_2019, DetectionConfig
from cmmi_bench.metrics.nuscenes_detection.constants import (
    ATTRIBUTE_INDEX,
    ATTRIBUTE_NAMES,
    CLASS_INDEX,
)


@dataclass(frozen=True, slots=True, eq=False)
class DetectionBoxes:
    """Boxes of many samples, one row per box, in file order.

    Attributes
    ----------
    sample_tokens
        The S samples, in file order (a sample may hold no box).
    sample_index
        (N,) int64 index into ``sample_tokens``, non-decreasing.
    translation
        (N, 3) box centres in the global frame, metres.
    size
        (N, 3) width, length, height, metres.
    rotation
        (N, 4) orientation quaternions (w, x, y, z) in the global frame.
    velocity
        (N, 2) vx, vy in the global frame, m/s; NaN where unknown.
    label
        (N,) int64 index into :class:`DetectionClass` order.
    score
        (N,) float64 detection scores (-1 for ground truth).
    attribute
        (N,) int64 index into :data:`ATTRIBUTE_NAMES`, -1 for no attribute.
    num_pts
        (N,) int64 lidar + radar points inside the box (-1 when not given, as for predictions).

    Examples
    --------
    >>> b = GroundTruth.from_json({"s1": []}).boxes
    >>> len(b), b.translation.shape, b.sample_tokens
    (0, (0, 3), ('s1',))
    """

    sample_tokens: tuple[str, ...]
    sample_index: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    rotation: np.ndarray
    velocity: np.ndarray
    label: np.ndarray
    score: np.ndarray
    attribute: np.ndarray
    num_pts: np.ndarray

    def __len__(self) -> int:
        return int(self.sample_index.shape[0])

    def subset(self, keep: np.ndarray | slice) -> DetectionBoxes:
        """The boxes selected by an (N,) bool mask, an index array, or a slice (giving views)."""
        return DetectionBoxes(
            self.sample_tokens,
            self.sample_index[keep],
            self.translation[keep],
            self.size[keep],
            self.rotation[keep],
            self.velocity[keep],
            self.label[keep],
            self.score[keep],
            self.attribute[keep],
            self.num_pts[keep],
        )


@dataclass(frozen=True, slots=True, eq=False)
class BikeRacks:
    """The ``static_object.bicycle_rack`` annotations of the samples.

    Attributes
    ----------
    sample_tokens
        The samples they belong to (``sample_index`` indexes this).
    sample_index
        (R,) int64.
    translation
        (R, 3) rack box centres in the global frame, metres.
    size
        (R, 3) width, length, height, metres.
    rotation
        (R, 4) quaternions (w, x, y, z), global frame.
    """

    sample_tokens: tuple[str, ...]
    sample_index: np.ndarray
    translation: np.ndarray
    size: np.ndarray
    rotation: np.ndarray

    @classmethod
    def empty(cls, sample_tokens: Sequence[str]) -> BikeRacks:
        """No racks anywhere."""
        return cls(tuple(sample_tokens), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))


@dataclass(frozen=True, slots=True, eq=False)
class GroundTruth:
    """Ground truth of one split: the boxes and what the filters need.

    Attributes
    ----------
    boxes
        The annotations mapped to detection classes (``score`` -1).
    ego_translation
        (N, 3) box centre minus the sample's ego position, global frame, metres.
    ego_position
        (S, 3) per sample of ``boxes.sample_tokens``, the ego_pose translation of its LIDAR_TOP
        sample_data, global frame, metres; NaN rows where unknown.
    bike_racks
        The samples' bicycle racks.
    source
        The file it came from, for error messages.
    """

    boxes: DetectionBoxes
    ego_translation: np.ndarray
    ego_position: np.ndarray
    bike_racks: BikeRacks
    source: str | None = None

    @classmethod
    def from_json(cls, content: Mapping[str, Any], source: str | PathLike[str] | None = None) -> GroundTruth:
        """Parse a ground-truth JSON object (see the module docstring for the layout)."""
        path = None if source is None else str(source)
        if not isinstance(content, Mapping):
            raise InputError(path, None, "a JSON object of sample tokens or {'results': ...}")
        results = content["results"] if "results" in content else content
        if not isinstance(results, Mapping):
            raise InputError(path, "results", "an object mapping sample tokens to box lists")
        boxes, rows = _parse_boxes(results, path, ground_truth=True)
        tokens = boxes.sample_tokens
        token_index = {t: i for i, t in enumerate(tokens)}

        ego_position = np.full((len(tokens), 3), np.nan)
        for token, xyz in (content.get("ego_positions") or {}).items():
            if token in token_index:
                ego_position[token_index[token]] = _vector(xyz, 3, path, "ego_positions", token)

        row_tokens = [tokens[i] for i in boxes.sample_index]
        if all("ego_translation" in row for row in rows):
            ego_translation = _column(rows, "ego_translation", 3, path, row_tokens)
        else:
            ego_translation = np.full((len(boxes), 3), np.nan)
            for i, row in enumerate(rows):
                if "ego_translation" in row:
                    ego_translation[i] = _vector(row["ego_translation"], 3, path, "ego_translation", row_tokens[i])
        missing = np.isnan(ego_translation).any(axis=1)
        ego_translation[missing] = boxes.translation[missing] - ego_position[boxes.sample_index[missing]]
        bad = np.flatnonzero(np.isnan(ego_translation).any(axis=1))
        if bad.size:
            raise InputError(
                path,
                "ego_translation",
                "a finite ego_translation per box, or the sample's ego position under 'ego_positions'",
                record=tokens[boxes.sample_index[bad[0]]],
                got=f"{bad.size} boxes without one",
            )

        # Where no position was given, the boxes carry it implicitly: centre - ego_translation.
        derived = boxes.translation - ego_translation
        unknown = np.isnan(ego_position).any(axis=1)
        first_box = np.searchsorted(boxes.sample_index, np.arange(len(tokens)))
        has_box = np.bincount(boxes.sample_index, minlength=len(tokens)) > 0
        fill = unknown & has_box
        ego_position[fill] = derived[first_box[fill]]

        racks = _parse_racks(content.get("bike_racks") or {}, tokens, path)
        return cls(boxes, ego_translation, ego_position, racks, path)


@dataclass(frozen=True, slots=True, eq=False)
class Predictions:
    """A detection results file: the boxes and its ``meta`` object."""

    boxes: DetectionBoxes
    meta: Mapping[str, Any] = field(default_factory=dict)
    source: str | None = None

    @classmethod
    def from_json(cls, content: Mapping[str, Any], source: str | PathLike[str] | None = None) -> Predictions:
        """Parse an official results JSON object ``{"meta": ..., "results": {token: [box, ...]}}``."""
        path = None if source is None else str(source)
        if not isinstance(content, Mapping) or "results" not in content or "meta" not in content:
            raise InputError(path, "results", "a results file with 'meta' and 'results' (nuScenes results format)")
        if not isinstance(content["results"], Mapping):
            raise InputError(path, "results", "an object mapping sample tokens to box lists")
        boxes, _ = _parse_boxes(content["results"], path, ground_truth=False)
        return cls(boxes, dict(content["meta"] or {}), path)


def _read_json(path: str | PathLike[str]) -> Any:
    path = Path(path)
    try:
        return load_json(path)  # json.load's values and errors, read several times faster
    except FileNotFoundError:
        raise InputError(path, None, "an existing JSON file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, None, "valid JSON (UTF-8 text)", got=str(exc)[:200]) from None


def load_predictions(path: str | PathLike[str], config: DetectionConfig = DETECTION_CVPR_2019) -> Predictions:
    """Read a results JSON and apply the devkit's load-time check (at most N boxes per sample)."""
    pred = Predictions.from_json(_read_json(path), path)
    check_box_counts(pred, config)
    return pred


def load_ground_truth(path: str | PathLike[str]) -> GroundTruth:
    """Read a ground-truth JSON (see the module docstring for the layout)."""
    return GroundTruth.from_json(_read_json(path), path)


def _vector(value: Any, width: int, path: str | None, name: str, token: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if arr.shape != (width,):
        raise InputError(path, name, f"a list of {width} numbers", record=token, got=repr(value)[:80])
    return arr


def _column(rows: list[Mapping[str, Any]], key: str, width: int, path: str | None, tokens: list[str]) -> np.ndarray:
    """Stack ``row[key]`` (a list of ``width`` numbers) of every row into an (N, width) array."""
    if not rows:
        return np.zeros((0, width))
    try:
        arr = np.array([row[key] for row in rows], dtype=float)
        if arr.shape == (len(rows), width):
            return arr
    except (KeyError, TypeError, ValueError):
        pass
    for row, token in zip(rows, tokens):
        if key not in row:
            raise InputError(path, key, "a field present in every box", record=token)
        _vector(row[key], width, path, key, token)
    raise InputError(path, key, f"a list of {width} numbers in every box")


def _numbers(values: list[Any], key: str, path: str | None, tokens: list[str]) -> np.ndarray:
    """(N,) float64 of one scalar field of every box; values ``float()`` refuses are an error."""
    try:
        arr = np.array(values, dtype=float)
        if arr.shape == (len(values),):
            return arr
    except (TypeError, ValueError):
        pass
    for value, token in zip(values, tokens):
        try:
            float(value)
        except (TypeError, ValueError):
            raise InputError(path, key, "a number", record=token, got=repr(value)[:80]) from None
    raise InputError(path, key, "a number in every box")


def _parse_boxes(
    results: Mapping[str, Any], path: str | None, *, ground_truth: bool
) -> tuple[DetectionBoxes, list[Mapping[str, Any]]]:
    sample_tokens = tuple(results)
    for token, boxes in results.items():
        if not isinstance(boxes, list):
            raise InputError(path, "results", "a list of boxes per sample", record=token, got=type(boxes).__name__)
    counts = np.array([len(boxes) for boxes in results.values()], np.int64)
    rows: list[Mapping[str, Any]] = [box for boxes in results.values() for box in boxes]
    row_tokens = [token for token, boxes in results.items() for _ in boxes]
    for box, token in zip(rows, row_tokens):
        # The devkit matches a box against the ground truth of box['sample_token'] but filters
        # it with the key's ego pose; a box filed under another sample is refused.
        if type(box) is not dict or box.get("sample_token") != token:
            got = repr(box.get("sample_token")) if isinstance(box, dict) else type(box).__name__
            raise InputError(
                path, "sample_token", f"a box object of the sample it is filed under ({token!r})", record=token, got=got
            )

    translation = _column(rows, "translation", 3, path, row_tokens)
    size = _column(rows, "size", 3, path, row_tokens)
    rotation = _column(rows, "rotation", 4, path, row_tokens)
    velocity = _column(rows, "velocity", 2, path, row_tokens)
    for name, arr in (("translation", translation), ("size", size), ("rotation", rotation)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))  # NaN or inf: a broken box, never a silent miss
        if bad.size:
            raise InputError(
                path, name, "finite numbers (no NaN or inf)", record=row_tokens[bad[0]], got=str(arr[bad[0]].tolist())
            )

    label = np.array(
        [
            CLASS_INDEX.get(name, -1) if isinstance(name, str) else -1
            for name in (row.get("detection_name") for row in rows)
        ],
        np.int64,
    )
    if (label < 0).any():
        first = int(np.flatnonzero(label < 0)[0])
        raise InputError(
            path,
            "detection_name",
            "one of " + ", ".join(CLASS_INDEX),
            record=row_tokens[first],
            got=repr(rows[first].get("detection_name")),
        )
    # -1 is the empty attribute, -2 an unknown one.
    attribute = np.array(
        [
            -1 if name == "" else ATTRIBUTE_INDEX.get(name, -2) if isinstance(name, str) else -2
            for name in (row.get("attribute_name") for row in rows)
        ],
        np.int64,
    )
    if (attribute < -1).any():
        first = int(np.flatnonzero(attribute < -1)[0])
        raise InputError(
            path,
            "attribute_name",
            "'' or one of " + ", ".join(ATTRIBUTE_NAMES),
            record=row_tokens[first],
            got=repr(rows[first].get("attribute_name")),
        )

    if not ground_truth:
        lacking = [token for row, token in zip(rows, row_tokens) if "detection_score" not in row]
        if lacking:
            raise InputError(path, "detection_score", "a score on every predicted box", record=lacking[0])
    # The devkit applies float() to scores and int() to point counts, and refuses NaN scores.
    score = _numbers([row.get("detection_score", -1.0) for row in rows], "detection_score", path, row_tokens)
    if np.isnan(score).any():
        raise InputError(
            path, "detection_score", "a number, not NaN", record=row_tokens[int(np.flatnonzero(np.isnan(score))[0])]
        )
    points = _numbers([row.get("num_pts", -1) for row in rows], "num_pts", path, row_tokens)
    if not np.isfinite(points).all():
        raise InputError(path, "num_pts", "an integer", record=row_tokens[int(np.flatnonzero(~np.isfinite(points))[0])])
    num_pts = points.astype(np.int64)

    boxes = DetectionBoxes(
        sample_tokens=sample_tokens,
        sample_index=np.repeat(np.arange(len(sample_tokens)), counts),
        translation=translation,
        size=size,
        rotation=rotation,
        velocity=velocity,
        label=label,
        score=score,
        attribute=attribute,
        num_pts=num_pts,
    )
    return boxes, rows


def _parse_racks(content: Mapping[str, Any], sample_tokens: tuple[str, ...], path: str | None) -> BikeRacks:
    token_index = {t: i for i, t in enumerate(sample_tokens)}
    rows = [(token, rack) for token, racks in content.items() if token in token_index for rack in racks]
    if not rows:
        return BikeRacks.empty(sample_tokens)
    tokens = [t for t, _ in rows]
    racks = [r for _, r in rows]
    return BikeRacks(
        sample_tokens,
        np.array([token_index[t] for t in tokens], np.int64),
        _column(racks, "translation", 3, path, tokens),
        _column(racks, "size", 3, path, tokens),
        _column(racks, "rotation", 4, path, tokens),
    )


def check_box_counts(pred: Predictions, config: DetectionConfig) -> None:
    counts = np.bincount(pred.boxes.sample_index, minlength=len(pred.boxes.sample_tokens))
    over = np.flatnonzero(counts > config.max_boxes_per_sample)
    if over.size:
        raise InputError(
            pred.source,
            "results",
            f"at most {config.max_boxes_per_sample} boxes per sample",
            record=pred.boxes.sample_tokens[over[0]],
            got=f"{counts[over[0]]} boxes ({over.size} samples over the limit)",
        )


def check_samples(gt: GroundTruth, pred: Predictions) -> None:
    gt_tokens = set(gt.boxes.sample_tokens)
    pred_tokens = set(pred.boxes.sample_tokens)
    missing = [t for t in gt.boxes.sample_tokens if t not in pred_tokens]
    if missing:
        raise InputError(
            pred.source,
            "results",
            f"an entry (possibly an empty list) for each of the {len(gt_tokens)} ground-truth samples",
            record=missing[0],
            got=f"{len(missing)} samples missing",
        )
    extra = [t for t in pred.boxes.sample_tokens if t not in gt_tokens]
    if extra:
        raise InputError(
            pred.source,
            "results",
            "only samples of the ground truth",
            record=extra[0],
            got=f"{len(extra)} samples not in the ground truth ({gt.source or 'ground truth'})",
        )
