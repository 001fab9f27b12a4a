"""A torch ``Dataset`` over a converted cmmi-bench dataset: sensor inputs and training targets.

Frames and units
----------------
Everything is in the sample's **ego frame** (rear axle, x forward, y left, z up, metres,
yaw CCW from +x): LiDAR points are moved from the sensor frame with the sensor's
``sensor_to_ego`` pose, boxes and the future trajectory already are in it, the map is
cropped and moved by :meth:`cmmi_bench.core.store.Dataset.local_map`.

BEV rasters (segmentation target and the detection heatmap) follow the
:class:`cmmi_bench.models.refine.BevGridSpec` convention (:func:`bev_grid`, :func:`world_to_cell`):
a square grid of ``2 * bev_range / resolution`` cells per side centred on the rear axle, row
``i`` along +x and column ``j`` along +y (both increasing with the index; ``[0, 0]`` is the
rear-right corner), cell ``i`` covering ``[x_min + i res, x_min + (i + 1) res)``. That is
:func:`~cmmi_bench.core.rasterize.rasterize_map`'s layout, with its grid shifted by
half a cell so that its pixel centres are the cell centres.

One item (a dict of tensors, see :meth:`DrivingDataset.__getitem__`); :func:`collate` stacks
items into a batch. Items are a pure function of the dataset and the config (no randomness),
so two epochs or two runs see identical tensors.

Examples
--------
>>> from cmmi_bench.models.config import preset
>>> ds = DrivingDataset("data_samples/synthetic", preset("tiny"))
>>> item = ds[0]
>>> tuple(item["image"].shape), tuple(item["target"].shape), tuple(item["seg"].shape)
((3, 64, 64), (8, 3), (6, 64, 64))
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import polars as pl
import torch
from torch.utils.data import Dataset as TorchDataset

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.rasterize import BevGrid, rasterize_map
from cmmi_bench.core.schema import ROLE_CHANNELS, DrivingCommand, Sample, SensorRef, SensorRole
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.tables import frames_to_samples
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.sensors.image import read_image
from cmmi_bench.sensors.point_cloud import decode_point_cloud

#: The driving command one-hot order (NAVSIM's: left, straight, right, unknown).
COMMANDS = (DrivingCommand.left, DrivingCommand.straight, DrivingCommand.right, DrivingCommand.unknown)
#: Ego status features: vx, vy (m/s), ax, ay (m/s^2) in the ego frame, then the command one-hot.
EGO_FEATURES = 4 + len(COMMANDS)
#: Per-point LiDAR features: x, y, z (ego frame, metres), intensity.
POINT_FEATURES = 4
#: Box regression channels: dx, dy (offset of the centre in its cell, cells), z (m),
#: log l, log w, log h (m), sin yaw, cos yaw.
BOX_REGRESSION = 8
_WORD = re.compile(r"[a-z]+|[0-9]+(?:\.[0-9]+)?|[^\sa-z0-9]")


def bev_grid(config: ModelConfig, resolution: float | None = None) -> Any:
    """The :class:`~cmmi_bench.models.refine.BevGridSpec` of a config's square ego-frame grid."""
    from cmmi_bench.models.refine import BevGridSpec

    r = config.bev_range
    return BevGridSpec(x_min=-r, x_max=r, y_min=-r, y_max=r, resolution=config.bev_resolution if resolution is None else resolution)


def world_to_cell(xy: np.ndarray, x_min: float, y_min: float, resolution: float) -> np.ndarray:
    """(N, 2) ego-frame x, y (metres) -> (N, 2) float (row, column) in the BevGridSpec layout
    (row along +x, column along +y): cell ``(r, c)`` spans ``[r, r + 1) x [c, c + 1)``, i.e.
    ``row = (x - x_min) / res``, ``col = (y - y_min) / res``."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.column_stack([(xy[:, 0] - x_min) / resolution, (xy[:, 1] - y_min) / resolution])


def resized_intrinsics(intrinsics: np.ndarray, source_size: tuple[int, int], target_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) float32 pinhole ``K`` of an image resized from ``source_size`` to ``target_size`` (width, height).

    Pixel coordinates are integer at pixel centres (as :class:`~cmmi_bench.core.schema.SensorRef`'s),
    and the resize maps pixel edges to pixel edges (``cv2.resize``), so
    ``u' = (u + 1/2) s_x - 1/2`` and ``v' = (v + 1/2) s_y - 1/2`` with ``s = target / source``:
    ``K' = A K``, ``A = [[s_x, 0, (s_x - 1) / 2], [0, s_y, (s_y - 1) / 2], [0, 0, 1]]``.

    Examples
    --------
    >>> k = np.array([[200.0, 0, 127.5], [0, 200.0, 127.5], [0, 0, 1]])
    >>> resized_intrinsics(k, (256, 256), (64, 64)).tolist()
    [[50.0, 0.0, 31.5], [0.0, 50.0, 31.5], [0.0, 0.0, 1.0]]
    """
    sx, sy = target_size[0] / source_size[0], target_size[1] / source_size[1]
    scale = np.array([[sx, 0.0, (sx - 1.0) / 2.0], [0.0, sy, (sy - 1.0) / 2.0], [0.0, 0.0, 1.0]])
    return (scale @ np.asarray(intrinsics, dtype=np.float64)).astype(np.float32)


def hash_words(text: str, vocab: int, length: int) -> tuple[np.ndarray, np.ndarray]:
    """Word-hash token ids of ``text``: (length,) int64 ids in 1..vocab-1 (0 = padding) and a mask.

    Lower-cased words, numbers and punctuation are the tokens; each is mapped by CRC-32 (stable
    across runs and machines, unlike ``hash``). Truncated to ``length``.

    Examples
    --------
    >>> ids, mask = hash_words("Turn left.", 100, 4)
    >>> mask.tolist(), bool(ids[0] == hash_words("turn", 100, 1)[0][0])
    ([True, True, True, False], True)
    """
    words = _WORD.findall(text.lower())[:length]
    ids = np.zeros(length, dtype=np.int64)
    for i, word in enumerate(words):
        ids[i] = 1 + zlib.crc32(word.encode("utf-8")) % (vocab - 1)
    mask = np.zeros(length, dtype=bool)
    mask[: len(words)] = True
    return ids, mask


def ego_status(sample: Sample) -> np.ndarray:
    """(8,) float32: velocity (2,) m/s, acceleration (2,) m/s^2 (ego frame), command one-hot (4,)."""
    onehot = np.zeros(len(COMMANDS), dtype=np.float32)
    onehot[COMMANDS.index(sample.command)] = 1.0
    return np.concatenate([sample.ego.velocity, sample.ego.acceleration, onehot]).astype(np.float32)


def gaussian_radius(length: float, width: float, cell: float) -> int:
    """Heatmap Gaussian radius in cells: half the larger box side, at least 1 cell (the CMMI code's rule)."""
    return int(max(1, min(round(max(length, width) / (2 * cell)), 15)))


def detection_targets(
    centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray, velocities: np.ndarray, labels: np.ndarray, config: ModelConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """CenterPoint-style targets on the BEV feature map.

    Parameters
    ----------
    centers : (J, 3) box centres, ego frame, metres. sizes : (J, 3) l, w, h. yaws : (J,) rad.
    velocities : (J, 2) vx, vy in the ego frame, m/s; NaN where the source cannot tell.
    labels : (J,) index into ``config.detection_classes`` (boxes of other classes are dropped
        by the caller).

    Returns
    -------
    heatmap : (C, F, F) float32 in [0, 1], a Gaussian of peak 1 at each centre's cell.
    regression : (8, F, F) float32 (:data:`BOX_REGRESSION`) at centre cells, 0 elsewhere.
    mask : (F, F) bool, True at centre cells.
    velocity : (2, F, F) float32 m/s at centre cells, NaN elsewhere and where unknown (the
        velocity loss counts only finite targets at centre cells).
    """
    cells = config.feature_cells
    cell = 2 * config.bev_range / cells
    heat = np.zeros((len(config.detection_classes), cells, cells), dtype=np.float32)
    reg = np.zeros((BOX_REGRESSION, cells, cells), dtype=np.float32)
    mask = np.zeros((cells, cells), dtype=bool)
    velocity = np.full((2, cells, cells), np.nan, dtype=np.float32)
    if len(centers) == 0:
        return heat, reg, mask, velocity
    rc = world_to_cell(centers[:, :2], -config.bev_range, -config.bev_range, cell)
    rows, cols = np.arange(cells)[:, None], np.arange(cells)[None, :]
    for j in range(len(centers)):
        r, c = int(np.floor(rc[j, 0])), int(np.floor(rc[j, 1]))
        if not (0 <= r < cells and 0 <= c < cells):
            continue
        radius = gaussian_radius(sizes[j, 0], sizes[j, 1], cell)
        sigma = (2 * radius + 1) / 6.0
        g = np.exp(-((rows - r) ** 2 + (cols - c) ** 2) / (2 * sigma**2)).astype(np.float32)
        g[np.abs(rows - r).repeat(cells, 1) > radius] = 0.0
        g[np.abs(cols - c).repeat(cells, 0) > radius] = 0.0
        heat[labels[j]] = np.maximum(heat[labels[j]], g)
        reg[:, r, c] = [rc[j, 0] - r, rc[j, 1] - c, centers[j, 2], *np.log(np.maximum(sizes[j], 1e-3)), np.sin(yaws[j]), np.cos(yaws[j])]
        mask[r, c] = True
        velocity[:, r, c] = velocities[j]
    return heat, reg, mask, velocity


class DrivingDataset(TorchDataset):
    """The samples of a converted dataset as model inputs and targets.

    Parameters
    ----------
    root
        A converted dataset folder (or an open :class:`~cmmi_bench.core.store.Dataset`).
    config
        Decides image size, point budget, grids, detection and segmentation classes.
    split
        Keep only samples of this split (``None``: all).
    tokens
        Keep only these sample tokens, in this order (overrides ``split``).
    limit
        Keep only the first ``limit`` samples (smoke runs, tests).
    cache
        Keep built items in memory (the synthetic sets are small; epochs then cost no I/O).
    allow_missing_sensors
        A sample without a sensor the config needs (the front camera with ``use_camera``, the
        reference LiDAR with ``use_lidar``; :class:`~cmmi_bench.core.schema.SensorRole`) is bad input
        (:class:`InputError` naming the sample and the channel) unless this is set: then the
        sensor's input is zeros, and :meth:`missing_sensors` counts such samples.
    """

    def __init__(
        self,
        root: str | Path | Dataset,
        config: ModelConfig,
        *,
        split: str | None = None,
        tokens: Sequence[str] | None = None,
        limit: int | None = None,
        cache: bool = True,
        allow_missing_sensors: bool = False,
    ) -> None:
        self.dataset = root if isinstance(root, Dataset) else Dataset(root)
        self.config = config
        self.allow_missing_sensors = allow_missing_sensors
        frame = self.dataset.scan("samples").select("token", "split").collect()
        if tokens is not None:
            self.tokens = list(tokens)
        else:
            self.tokens = [t for t, s in zip(frame["token"].to_list(), frame["split"].to_list()) if split is None or s == split]
        self.tokens = self.tokens[:limit]
        self._cache: dict[int, dict[str, Any]] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def needed_roles(self) -> tuple[SensorRole, ...]:
        """The sensor roles the config reads: the front camera (``use_camera``), the reference LiDAR (``use_lidar``)."""
        return tuple(r for r, used in ((SensorRole.front_camera, self.config.use_camera), (SensorRole.reference_lidar, self.config.use_lidar)) if used)

    def missing_sensors(self) -> dict[str, int]:
        """Per needed role (:attr:`needed_roles`), how many of the samples (:attr:`tokens`) lack that sensor.

        Read from the samples and sensors tables only (no payload is opened); with
        ``allow_missing_sensors`` unset, the first sample lacking one raises :class:`InputError`
        (:meth:`check_sensor`), so a run fails before its first step rather than mid-epoch.
        """
        counts = {role.value: 0 for role in self.needed_roles}
        if not counts:
            return counts
        wanted = pl.Series("token", self.tokens, dtype=pl.String).implode()
        samples = self.dataset.scan("samples").filter(pl.col("token").is_in(wanted)).collect()
        sensors = self.dataset.scan("sensors").filter(pl.col("sample_token").is_in(wanted)).collect()
        for sample in frames_to_samples(samples, self.dataset.scan("boxes").head(0).collect(), sensors):
            for role in self.needed_roles:
                if self.check_sensor(sample, role) is None:
                    counts[role.value] += 1
        return counts

    def check_sensor(self, sample: Sample, role: SensorRole) -> SensorRef | None:
        """``sample``'s sensor of ``role``; ``None`` when it has none and that is allowed (the role is
        not needed, or ``allow_missing_sensors``), else :class:`InputError` naming the sample and channel."""
        ref = sample.sensor(role)
        if ref is None and role in self.needed_roles and not self.allow_missing_sensors:
            channel = ROLE_CHANNELS[sample.dataset][role]
            raise InputError(self.dataset.root, channel, f"the {role.value} sensor ({sample.dataset.value} channel {channel}) the model reads; "
                             "--allow-missing-sensors feeds zeros instead and counts them", record=sample.token, got="no such sensor in the sample")  # fmt: skip
        return ref

    def __getitem__(self, index: int) -> dict[str, Any]:
        """One sample's tensors.

        ``image`` (3, S, S) float32 RGB in [0, 1] (zeros when there is no camera; ``has_image``);
        ``intrinsics`` (3, 3) float32 ``K`` of the front camera scaled to that S x S image (the
        image is resized without keeping its aspect ratio), ``camera_to_ego`` (4, 4) float32
        camera (OpenCV: x right, y down, z forward) to ego transform, ``has_calibration`` bool
        (identity placeholders when False);
        ``points`` (P, 4) float32 x, y, z, intensity (ego frame, inside the grid) and
        ``point_mask`` (P,) bool; ``text`` (L,) int64 and ``text_mask`` (L,) bool; ``ego``
        (8,) float32 (:func:`ego_status`); ``target`` (8, 3) float32 future x, y, heading (ego
        frame) and ``target_valid`` (8,) bool; ``seg`` (C, H, W) float32 in {0, 1};
        ``heatmap`` (K, F, F), ``box_regression`` (8, F, F), ``box_mask`` (F, F), ``box_velocity`` (2, F, F) m/s
        (NaN where unknown or off centre); ``token`` str.
        """
        if self._cache is not None and index in self._cache:
            return self._cache[index]
        sample = self.dataset.sample(self.tokens[index])
        item = self._build(sample)
        if self._cache is not None:
            self._cache[index] = item
        return item

    def _build(self, sample: Sample) -> dict[str, Any]:
        cfg = self.config
        image, source_size = self._image(sample)
        intrinsics, camera_to_ego, has_calibration = self._camera_calibration(sample, source_size)
        points, point_mask = self._points(sample)
        text, text_mask = hash_words(sample.prompt, cfg.text_vocab, cfg.text_len)
        seg = self._segmentation(sample)
        keep = [j for j, b in enumerate(sample.boxes) if b.category in cfg.detection_classes]
        boxes = [sample.boxes[j] for j in keep]
        heat, reg, mask, velocity = detection_targets(
            np.array([b.center for b in boxes]).reshape(-1, 3),
            np.array([b.size for b in boxes]).reshape(-1, 3),
            np.array([b.yaw for b in boxes]),
            np.array([b.velocity for b in boxes]).reshape(-1, 2),
            np.array([cfg.detection_classes.index(b.category) for b in boxes], dtype=np.int64),
            cfg,
        )
        return {
            "token": sample.token,
            "image": torch.from_numpy(image),
            "has_image": torch.tensor(source_size is not None),
            "intrinsics": torch.from_numpy(intrinsics),
            "camera_to_ego": torch.from_numpy(camera_to_ego),
            "has_calibration": torch.tensor(has_calibration),
            "points": torch.from_numpy(points),
            "point_mask": torch.from_numpy(point_mask),
            "text": torch.from_numpy(text),
            "text_mask": torch.from_numpy(text_mask),
            "ego": torch.from_numpy(ego_status(sample)),
            "target": torch.from_numpy(sample.ego_future.poses.astype(np.float32)),
            "target_valid": torch.from_numpy(sample.ego_future.valid.copy()),
            "seg": torch.from_numpy(seg),
            "heatmap": torch.from_numpy(heat),
            "box_regression": torch.from_numpy(reg),
            "box_mask": torch.from_numpy(mask),
            "box_velocity": torch.from_numpy(velocity),
        }

    def _image(self, sample: Sample) -> tuple[np.ndarray, tuple[int, int] | None]:
        """(3, S, S) float32 RGB in [0, 1] resized to ``image_size`` and the decoded (width, height), or zeros and None."""
        size = self.config.image_size
        ref = self.check_sensor(sample, SensorRole.front_camera)
        if ref is None:
            return np.zeros((3, size, size), dtype=np.float32), None
        rgb = read_image(self.dataset.sensor_root / ref.path, record=sample.token)
        source_size = (int(rgb.shape[1]), int(rgb.shape[0]))
        rgb = cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)
        return np.ascontiguousarray(rgb.transpose(2, 0, 1), dtype=np.float32) / 255.0, source_size

    def _camera_calibration(self, sample: Sample, source_size: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray, bool]:
        """The front camera's (3, 3) ``K`` scaled to the resized image (:func:`resized_intrinsics`
        from the decoded size ``source_size``), its (4, 4) camera-to-ego transform, and whether both
        exist; identity placeholders and False without an image or intrinsics."""
        ref = sample.front_camera
        if source_size is None or ref is None or ref.intrinsics is None:
            return np.eye(3, dtype=np.float32), np.eye(4, dtype=np.float32), False
        size = self.config.image_size
        return resized_intrinsics(ref.intrinsics, source_size, (size, size)), ref.sensor_to_ego.matrix.astype(np.float32), True

    def _points(self, sample: Sample) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        out = np.zeros((cfg.max_points, POINT_FEATURES), dtype=np.float32)
        mask = np.zeros(cfg.max_points, dtype=bool)
        ref = self.check_sensor(sample, SensorRole.reference_lidar)
        if ref is None:
            return out, mask
        raw = decode_point_cloud(self.dataset.sensor_root / ref.path, ref.format, record=sample.token)
        m = ref.sensor_to_ego.matrix
        xyz = raw[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        inside = (np.abs(xyz[:, 0]) < cfg.bev_range) & (np.abs(xyz[:, 1]) < cfg.bev_range)
        xyz, intensity = xyz[inside], raw[inside, 3]
        if len(xyz) > cfg.max_points:  # deterministic, evenly spaced subsample
            pick = np.linspace(0, len(xyz) - 1, cfg.max_points).round().astype(np.int64)
            xyz, intensity = xyz[pick], intensity[pick]
        out[: len(xyz), :3] = xyz
        out[: len(xyz), 3] = intensity
        mask[: len(xyz)] = True
        return out, mask

    def _segmentation(self, sample: Sample) -> np.ndarray:
        cfg = self.config
        r, res = cfg.bev_range, cfg.bev_resolution
        if sample.map_id is None:
            return np.zeros((len(cfg.seg_classes), cfg.seg_cells, cfg.seg_cells), dtype=np.float32)
        elements = self.dataset.local_map(sample, radius=r * 1.5)
        # rasterize_map's pixel i is centred at x = x0 + res * i; shift by half a cell so that
        # pixel centres are the BevGridSpec cell centres (x0 + res * (i + 0.5)).
        grid = BevGrid(xbound=(-r + res / 2, r + res / 2, res), ybound=(-r + res / 2, r + res / 2, res))
        label = rasterize_map(elements, grid)
        return label.astype(np.float32)


def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack items into a batch: tensors gain a leading batch axis, ``token`` becomes a list."""
    batch: dict[str, Any] = {"token": [it["token"] for it in items]}
    for key in items[0]:
        if key != "token":
            batch[key] = torch.stack([it[key] for it in items])
    return batch


def to_device(batch: dict[str, Any], device: torch.device | str) -> dict[str, Any]:
    """The batch with every tensor on ``device``."""
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
