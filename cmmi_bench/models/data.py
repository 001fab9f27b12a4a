"""A torch ``Dataset`` over a converted cmmi-bench dataset: sensor inputs and training targets.

Frames and units
----------------
Everything is in the sample's **ego frame** (rear axle, x forward, y left, z up, metres,
yaw CCW from +x): LiDAR points are moved from the sensor frame with the sensor's
``sensor_to_ego`` pose, boxes and the future trajectory already are in it, the map is
cropped and moved as :meth:`cmmi_bench.core.store.Dataset.local_map` does it.

BEV rasters (segmentation target and the detection heatmap) follow the
:class:`cmmi_bench.models.refine.BevGridSpec` convention (:func:`bev_grid`, :func:`world_to_cell`):
a square grid of ``2 * bev_range / resolution`` cells per side centred on the rear axle, row
``i`` along +x and column ``j`` along +y (both increasing with the index; ``[0, 0]`` is the
rear-right corner), cell ``i`` covering ``[x_min + i res, x_min + (i + 1) res)``. That is
:func:`~cmmi_bench.core.rasterize.rasterize_map`'s layout, with its grid shifted by
half a cell so that its pixel centres are the cell centres.

One item (a dict of tensors, see :func:`item_tensors`); :func:`collate` stacks items into a
batch. Items are a pure function of the dataset and the config (no randomness), so two
epochs, two runs, or two loaders with different numbers of workers see identical tensors.

Streaming
---------
Nothing is held per item: :class:`DrivingDataset` reads a sample's rows from its own scene's
part files when it is indexed, and each process decodes a map once (:class:`_MapLayers`) and
crops it for every sample on it, where reading and decoding the map table per sample cost more
than the rasterisation. :func:`make_loader` runs that in worker processes over the batches of a
:class:`BatchPlan`; an :class:`ItemCache` (opt-in) keeps built items on disk, keyed by the
inputs they depend on (:func:`input_key`).

Examples
--------
>>> from cmmi_bench.models.config import preset
>>> ds = DrivingDataset("data_samples/synthetic", preset("tiny"))
>>> item = ds[0]
>>> tuple(item["image"].shape), tuple(item["target"].shape), tuple(item["seg"].shape)
((3, 64, 64), (8, 3), (6, 64, 64))
"""

from __future__ import annotations

import hashlib
import json
import random
import re
import zipfile
import zlib
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np
import shapely
import torch
from numpy.typing import NDArray
from torch.utils.data import DataLoader, Sampler
from torch.utils.data import Dataset as TorchDataset

from cmmi_bench.core import atomic
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.geometry import se2_to_frame
from cmmi_bench.core.rasterize import NUSCENES_CLASS_LAYERS, BevGrid, rasterize_map
from cmmi_bench.core.schema import ROLE_CHANNELS, DrivingCommand, MapElement, MapLayer, Sample, SensorRef, SensorRole
from cmmi_bench.core.store import MANIFEST_FILE, Dataset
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
    return BevGridSpec(
        x_min=-r, x_max=r, y_min=-r, y_max=r, resolution=config.bev_resolution if resolution is None else resolution
    )


def world_to_cell(xy: np.ndarray, x_min: float, y_min: float, resolution: float) -> np.ndarray:
    """(N, 2) ego-frame x, y (metres) -> (N, 2) float (row, column) in the BevGridSpec layout
    (row along +x, column along +y): cell ``(r, c)`` spans ``[r, r + 1) x [c, c + 1)``, i.e.
    ``row = (x - x_min) / res``, ``col = (y - y_min) / res``."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.column_stack([(xy[:, 0] - x_min) / resolution, (xy[:, 1] - y_min) / resolution])


def resized_intrinsics(
    intrinsics: np.ndarray, source_size: tuple[int, int], target_size: tuple[int, int]
) -> np.ndarray:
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
    resized: np.ndarray = (scale @ np.asarray(intrinsics, dtype=np.float64)).astype(np.float32)
    return resized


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
    centers: np.ndarray,
    sizes: np.ndarray,
    yaws: np.ndarray,
    velocities: np.ndarray,
    labels: np.ndarray,
    config: ModelConfig,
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
    for j in range(len(centers)):
        r, c = int(np.floor(rc[j, 0])), int(np.floor(rc[j, 1]))
        if not (0 <= r < cells and 0 <= c < cells):
            continue
        radius = gaussian_radius(sizes[j, 0], sizes[j, 1], cell)
        sigma = (2 * radius + 1) / 6.0
        # the Gaussian is cut to the (2 radius + 1)^2 window around the centre: evaluate it there only
        r0, r1, c0, c1 = max(r - radius, 0), min(r + radius + 1, cells), max(c - radius, 0), min(c + radius + 1, cells)
        rows, cols = np.arange(r0, r1)[:, None], np.arange(c0, c1)[None, :]
        g = np.exp(-((rows - r) ** 2 + (cols - c) ** 2) / (2 * sigma**2)).astype(np.float32)
        window = heat[labels[j], r0:r1, c0:c1]
        np.maximum(window, g, out=window)
        reg[:, r, c] = [
            rc[j, 0] - r,
            rc[j, 1] - c,
            centers[j, 2],
            *np.log(np.maximum(sizes[j], 1e-3)),
            np.sin(yaws[j]),
            np.cos(yaws[j]),
        ]
        mask[r, c] = True
        velocity[:, r, c] = velocities[j]
    return heat, reg, mask, velocity


#: Bump when what an item holds or how it is built changes: the on-disk cache keys include it.
ITEM_FORMAT = 1

#: The :class:`~cmmi_bench.models.config.ModelConfig` fields an item depends on (sizes, grids,
#: classes, which sensors are read); the on-disk cache key hashes exactly these.
INPUT_FIELDS = (
    "image_size",
    "use_camera",
    "use_lidar",
    "max_points",
    "bev_range",
    "bev_resolution",
    "pillar_resolution",
    "bev_stride",
    "text_len",
    "text_vocab",
    "detection_classes",
    "seg_classes",
)

#: The map layers :func:`~cmmi_bench.core.rasterize.rasterize_map` draws: all a segmentation target reads.
SEG_LAYERS = tuple(dict.fromkeys(layer for layers in NUSCENES_CLASS_LAYERS.values() for layer in layers))

#: Scene parts :meth:`DrivingDataset.missing_sensors` reads in one query (memory: that many scenes' rows).
PARTS_PER_READ = 64

#: Decoded maps each process keeps (:class:`_MapLayers`); a shuffled epoch moves between a few
#: maps at a time in a city-map dataset, and between many small ones in the synthetic sets.
MAPS_KEPT = 8


def input_key(config: ModelConfig, dataset: Dataset, allow_missing_sensors: bool) -> str:
    """16 hex digits naming what an item is a function of: :data:`INPUT_FIELDS` of ``config``, the
    dataset's manifest (every part file's sha256: a rewritten dataset gets a new key), whether
    missing sensors become zeros, and :data:`ITEM_FORMAT`. Sensor files are not hashed (reading
    them is what the cache saves): one replaced under the same name needs a fresh cache folder.

    Examples
    --------
    >>> from dataclasses import replace
    >>> from cmmi_bench.models.config import preset
    >>> ds = Dataset("data_samples/synthetic")
    >>> input_key(preset("tiny"), ds, False) == input_key(replace(preset("tiny"), lr=0.5), ds, False)
    True
    >>> input_key(preset("tiny"), ds, False) == input_key(preset("paper"), ds, False)
    False
    """
    fields = {name: value for name, value in config.to_json().items() if name in INPUT_FIELDS}
    manifest = hashlib.sha256((dataset.root / MANIFEST_FILE).read_bytes()).hexdigest()
    text = json.dumps(
        {"format": ITEM_FORMAT, "config": fields, "manifest": manifest, "allow_missing_sensors": allow_missing_sensors},
        sort_keys=True,
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class ItemCache:
    """Built items on disk: ``root/<input key>/<sha1 of the token>.npz``, one file per sample.

    The arrays are those :func:`item_tensors` expands (the image as uint8, the segmentation as
    bool, the valid points only: about half of an item's tensors), so a cached item is the
    same tensors as a freshly built one. Each file is written to a temporary name and renamed
    (``core.atomic``): a killed run or two processes filling the same cache leave only whole files.
    """

    root: Path
    key: str

    def path(self, token: str) -> Path:
        return self.root / self.key / f"{hashlib.sha1(token.encode('utf-8')).hexdigest()}.npz"

    def load(self, token: str) -> dict[str, np.ndarray] | None:
        """The arrays of ``token``, or ``None`` when not cached (or unreadable: it is then rebuilt)."""
        try:
            with np.load(self.path(token), allow_pickle=False) as z:
                return {name: z[name] for name in z.files}
        except (OSError, ValueError, KeyError, zipfile.BadZipFile):  # FileNotFoundError included
            return None

    def store(self, token: str, arrays: dict[str, np.ndarray]) -> None:
        with atomic.atomic_path(self.path(token)) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub matches **arrays to allow_pickle too


class _MapLayers:
    """One map's :data:`SEG_LAYERS` elements, decoded once per process: geometries (global frame,
    stored order), layers and bounds, cropped and moved into a sample's ego frame in one
    vectorised call (:meth:`local`) where :meth:`Dataset.local_map` reads and decodes the map
    table for every sample."""

    def __init__(self, dataset: Dataset, map_id: str) -> None:
        rows = (
            dataset.map_rows(map_id, layers=SEG_LAYERS)
            .select("layer", "geometry", "min_x", "min_y", "max_x", "max_y")
            .collect()
        )
        self.map_id = map_id
        self.layers = [MapLayer(v) for v in rows["layer"].to_list()]
        self.geometries = shapely.from_wkb(rows["geometry"].to_numpy()) if rows.height else np.zeros(0, dtype=object)
        self.bounds = rows.select("min_x", "min_y", "max_x", "max_y").to_numpy()

    def local(self, sample: Sample, radius: float) -> list[MapElement]:
        """The elements :meth:`Dataset.local_map` gives for ``sample`` and ``radius`` (same selection
        by bounding box, same order, same coordinates), restricted to :data:`SEG_LAYERS`."""
        x, y = sample.ego.pose.translation[:2]
        x0, y0, x1, y1 = x - radius, y - radius, x + radius, y + radius
        b = self.bounds
        keep = np.flatnonzero((b[:, 2] >= x0) & (b[:, 0] <= x1) & (b[:, 3] >= y0) & (b[:, 1] <= y1))
        origin = np.array([x, y, sample.ego.pose.yaw])

        def to_ego(xy: np.ndarray) -> np.ndarray:
            return se2_to_frame(np.column_stack([xy, np.zeros(len(xy))]), origin)[:, :2]

        moved = shapely.transform(self.geometries[keep], to_ego)
        return [MapElement(self.map_id, "", self.layers[i], g) for i, g in zip(keep, moved)]


class DrivingDataset(TorchDataset[dict[str, Any]]):
    """The samples of a converted dataset as model inputs and targets, read lazily per index.

    Building the dataset reads one small index (token, split and scene part of every sample);
    ``dataset[i]`` then reads that sample's rows from its scene's part files only, its sensor
    files, and its map from a per-process cache of decoded maps. Nothing is kept per item, so
    memory does not grow with the dataset. Under a :class:`~torch.utils.data.DataLoader` with
    workers, each worker process builds its own map cache (the dataset pickles without it).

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
    cache_dir
        Keep built items on disk under this folder (:class:`ItemCache`, keyed by :func:`input_key`),
        so that later epochs and runs with the same inputs read them instead of decoding sensors
        and rasterising maps; ``None``: build every item every time.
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
        cache_dir: str | Path | None = None,
        allow_missing_sensors: bool = False,
    ) -> None:
        self.dataset = root if isinstance(root, Dataset) else Dataset(root)
        self.config = config
        self.allow_missing_sensors = allow_missing_sensors
        index = self.dataset.sample_parts()
        self._parts: list[str] = list(dict.fromkeys(index["part"].to_list()))
        number = {key: i for i, key in enumerate(self._parts)}
        self._part_of: dict[str, int] = {
            t: number[k] for t, k in zip(index["token"].to_list(), index["part"].to_list())
        }
        if tokens is not None:
            self.tokens = list(tokens)
        else:
            self.tokens = [
                t for t, s in zip(index["token"].to_list(), index["split"].to_list()) if split is None or s == split
            ]
        self.tokens = self.tokens[:limit]
        self.cache = (
            None
            if cache_dir is None
            else ItemCache(Path(cache_dir), input_key(config, self.dataset, allow_missing_sensors))
        )
        self._maps: OrderedDict[str, _MapLayers] = OrderedDict()

    def __getstate__(self) -> dict[str, Any]:
        # a worker process decodes the maps it needs itself
        return {**self.__dict__, "_maps": OrderedDict()}

    def __len__(self) -> int:
        return len(self.tokens)

    @property
    def needed_roles(self) -> tuple[SensorRole, ...]:
        """The sensor roles the config reads: the front camera (``use_camera``), the reference LiDAR (``use_lidar``)."""
        return tuple(
            r
            for r, used in (
                (SensorRole.front_camera, self.config.use_camera),
                (SensorRole.reference_lidar, self.config.use_lidar),
            )
            if used
        )

    def missing_sensors(self) -> dict[str, int]:
        """Per needed role (:attr:`needed_roles`), how many of the samples (:attr:`tokens`) lack that sensor.

        Read from the samples and sensors tables only (no payload is opened), :data:`PARTS_PER_READ`
        scenes a query (memory bounded by those scenes' rows); with ``allow_missing_sensors`` unset,
        the first sample found lacking one raises :class:`InputError` (:meth:`check_sensor`), so a
        run fails before its first step rather than mid-epoch.
        """
        counts = {role.value: 0 for role in self.needed_roles}
        if not counts:
            return counts
        groups = list(self._by_part(self.tokens).items())
        for i in range(0, len(groups), PARTS_PER_READ):
            chunk = groups[i : i + PARTS_PER_READ]
            tokens = [t for _, part_tokens in chunk for t in part_tokens]
            for sample in self.dataset.samples_in_parts([self._parts[part] for part, _ in chunk], tokens, boxes=False):
                for role in self.needed_roles:
                    if self.check_sensor(sample, role) is None:
                        counts[role.value] += 1
        return counts

    def _by_part(self, tokens: Sequence[str]) -> dict[int, list[str]]:
        try:
            groups: dict[int, list[str]] = {}
            for token in tokens:
                groups.setdefault(self._part_of[token], []).append(token)
            return groups
        except KeyError as exc:
            raise KeyError(f"token {exc.args[0]!r} not in {self.dataset.root}") from None

    def check_sensor(self, sample: Sample, role: SensorRole) -> SensorRef | None:
        """``sample``'s sensor of ``role``; ``None`` when it has none and that is allowed (the role is
        not needed, or ``allow_missing_sensors``), else :class:`InputError` naming the sample and channel."""
        ref = sample.sensor(role)
        if ref is None and role in self.needed_roles and not self.allow_missing_sensors:
            channel = ROLE_CHANNELS[sample.dataset][role]
            raise InputError(
                self.dataset.root,
                channel,
                f"the {role.value} sensor ({sample.dataset.value} channel {channel}) the model reads; "
                "--allow-missing-sensors feeds zeros instead and counts them",
                record=sample.token,
                got="no such sensor in the sample",
            )
        return ref

    def __getitem__(self, index: int) -> dict[str, Any]:
        """One sample's tensors (:func:`item_tensors`), from the on-disk cache when it has them."""
        return self.__getitems__([index])[0]

    def __getitems__(self, indices: Sequence[int]) -> list[dict[str, Any]]:
        """The items of ``indices`` (a loader's batch), in that order: the batch's rows are read in
        one query per table over the part files of the scenes it draws from."""
        tokens = [self.tokens[i] for i in indices]
        arrays = {t: a for t in tokens if self.cache is not None and (a := self.cache.load(t)) is not None}
        wanted = [t for t in dict.fromkeys(tokens) if t not in arrays]
        parts = [self._parts[part] for part in self._by_part(wanted)]
        for sample in self.dataset.samples_in_parts(parts, wanted) if wanted else ():
            arrays[sample.token] = self.build(sample)
            if self.cache is not None:
                self.cache.store(sample.token, arrays[sample.token])
        return [item_tensors(t, arrays[t], self.config) for t in tokens]

    def build(self, sample: Sample) -> dict[str, np.ndarray]:
        """The arrays of one item, in the compact form :func:`item_tensors` expands and :class:`ItemCache` stores."""
        cfg = self.config
        image, source_size = self._image(sample)
        intrinsics, camera_to_ego, has_calibration = self._camera_calibration(sample, source_size)
        points = self._points(sample)
        text, text_mask = hash_words(sample.prompt, cfg.text_vocab, cfg.text_len)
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
            "image": image,
            "has_image": np.array(source_size is not None),
            "intrinsics": intrinsics,
            "camera_to_ego": camera_to_ego,
            "has_calibration": np.array(has_calibration),
            "points": points,
            "text": text,
            "text_mask": text_mask,
            "ego": ego_status(sample),
            "target": sample.ego_future.poses.astype(np.float32),
            "target_valid": sample.ego_future.valid.copy(),
            "seg": self._segmentation(sample),
            "heatmap": heat,
            "box_regression": reg,
            "box_mask": mask,
            "box_velocity": velocity,
        }

    def _image(self, sample: Sample) -> tuple[np.ndarray, tuple[int, int] | None]:
        """(3, S, S) uint8 RGB resized to ``image_size`` and the decoded (width, height), or zeros and None."""
        size = self.config.image_size
        ref = self.check_sensor(sample, SensorRole.front_camera)
        if ref is None:
            return np.zeros((3, size, size), dtype=np.uint8), None
        rgb = read_image(self.dataset.sensor_root / ref.path, record=sample.token)
        source_size = (int(rgb.shape[1]), int(rgb.shape[0]))
        rgb = cast("NDArray[np.uint8]", cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA))  # dtype kept
        return np.ascontiguousarray(rgb.transpose(2, 0, 1)), source_size

    def _camera_calibration(
        self, sample: Sample, source_size: tuple[int, int] | None
    ) -> tuple[np.ndarray, np.ndarray, bool]:
        """The front camera's (3, 3) ``K`` scaled to the resized image (:func:`resized_intrinsics`
        from the decoded size ``source_size``), its (4, 4) camera-to-ego transform, and whether both
        exist; identity placeholders and False without an image or intrinsics."""
        ref = sample.front_camera
        if source_size is None or ref is None or ref.intrinsics is None:
            return np.eye(3, dtype=np.float32), np.eye(4, dtype=np.float32), False
        size = self.config.image_size
        return (
            resized_intrinsics(ref.intrinsics, source_size, (size, size)),
            ref.sensor_to_ego.matrix.astype(np.float32),
            True,
        )

    def _points(self, sample: Sample) -> np.ndarray:
        """(n, 4) float32 x, y, z (ego frame, inside the grid), intensity; n <= ``max_points`` (none without a
        LiDAR)."""
        cfg = self.config
        ref = self.check_sensor(sample, SensorRole.reference_lidar)
        if ref is None:
            return np.zeros((0, POINT_FEATURES), dtype=np.float32)
        raw = decode_point_cloud(self.dataset.sensor_root / ref.path, ref.format, record=sample.token)
        m = ref.sensor_to_ego.matrix
        xyz = raw[:, :3].astype(np.float64) @ m[:3, :3].T + m[:3, 3]
        inside = (np.abs(xyz[:, 0]) < cfg.bev_range) & (np.abs(xyz[:, 1]) < cfg.bev_range)
        xyz, intensity = xyz[inside], raw[inside, 3]
        if len(xyz) > cfg.max_points:  # deterministic, evenly spaced subsample
            pick = np.linspace(0, len(xyz) - 1, cfg.max_points).round().astype(np.int64)
            xyz, intensity = xyz[pick], intensity[pick]
        out = np.empty((len(xyz), POINT_FEATURES), dtype=np.float32)
        out[:, :3] = xyz
        out[:, 3] = intensity
        return out

    def _segmentation(self, sample: Sample) -> np.ndarray:
        """(C, H, W) bool: :func:`~cmmi_bench.core.rasterize.rasterize_map` of the map around the ego."""
        cfg = self.config
        r, res = cfg.bev_range, cfg.bev_resolution
        if sample.map_id is None:
            return np.zeros((len(cfg.seg_classes), cfg.seg_cells, cfg.seg_cells), dtype=bool)
        elements = self._map(sample.map_id).local(sample, radius=r * 1.5)
        # rasterize_map's pixel i is centred at x = x0 + res * i; shift by half a cell so that
        # pixel centres are the BevGridSpec cell centres (x0 + res * (i + 0.5)).
        grid = BevGrid(xbound=(-r + res / 2, r + res / 2, res), ybound=(-r + res / 2, r + res / 2, res))
        return rasterize_map(elements, grid)

    def _map(self, map_id: str) -> _MapLayers:
        """The decoded map ``map_id`` of this process, the :data:`MAPS_KEPT` most recently used kept."""
        layers = self._maps.pop(map_id, None)
        if layers is None:
            layers = _MapLayers(self.dataset, map_id)
        self._maps[map_id] = layers
        while len(self._maps) > MAPS_KEPT:
            self._maps.popitem(last=False)
        return layers


def item_tensors(token: str, arrays: dict[str, np.ndarray], config: ModelConfig) -> dict[str, Any]:
    """One sample's tensors from its :meth:`DrivingDataset.build` arrays.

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
    n = len(arrays["points"])
    points = np.zeros((config.max_points, POINT_FEATURES), dtype=np.float32)
    points[:n] = arrays["points"]
    point_mask = np.zeros(config.max_points, dtype=bool)
    point_mask[:n] = True
    return {
        "token": token,
        "image": torch.from_numpy(np.ascontiguousarray(arrays["image"], dtype=np.float32) / 255.0),
        **{
            name: torch.from_numpy(arrays[name])
            for name in ("has_image", "intrinsics", "camera_to_ego", "has_calibration")
        },
        "points": torch.from_numpy(points),
        "point_mask": torch.from_numpy(point_mask),
        **{name: torch.from_numpy(arrays[name]) for name in ("text", "text_mask", "ego", "target", "target_valid")},
        "seg": torch.from_numpy(arrays["seg"].astype(np.float32)),
        **{name: torch.from_numpy(arrays[name]) for name in ("heatmap", "box_regression", "box_mask", "box_velocity")},
    }


def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack items into a batch: tensors gain a leading batch axis, ``token`` becomes a list."""
    batch: dict[str, Any] = {"token": [it["token"] for it in items]}
    for key in items[0]:
        if key != "token":
            batch[key] = torch.stack([it[key] for it in items])
    return batch


def to_device(batch: dict[str, Any], device: torch.device | str) -> dict[str, Any]:
    """The batch with every tensor on ``device`` (asynchronously from a loader's pinned memory)."""
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


class BatchPlan(Sampler[list[int]]):
    """The batches (lists of dataset indices) of a :class:`~torch.utils.data.DataLoader`'s next pass.

    Set before each pass (:meth:`set`): one loader, and its persistent worker processes, then
    serves every epoch of a training stage, each epoch with its own order. The batches are
    drawn in the main process, so they do not depend on the number of workers.
    """

    def __init__(self) -> None:
        self.batches: list[list[int]] = []

    def set(self, batches: Sequence[Sequence[int]]) -> None:
        self.batches = [list(b) for b in batches]

    def __iter__(self) -> Iterator[list[int]]:
        return iter(list(self.batches))

    def __len__(self) -> int:
        return len(self.batches)


def seed_worker(worker_id: int) -> None:
    """A loader worker's set-up: one torch thread (the workers share the cores with the training
    process) and numpy's and ``random``'s generators seeded from the worker's torch seed, which
    the loader derives from its own generator (:func:`make_loader`) and the worker id."""
    torch.set_num_threads(1)
    seed = torch.initial_seed() % 2**32
    np.random.seed(seed)
    random.seed(seed)


def make_loader(
    dataset: DrivingDataset, plan: BatchPlan, *, workers: int = 0, seed: int = 0, pin_memory: bool = False
) -> DataLoader[Any]:
    """A loader of ``dataset`` over the batches of ``plan``, collated by :func:`collate`.

    ``workers`` > 0 starts that many worker processes for the loader's lifetime (``spawn``: a
    forked child of a process that has run polars' thread pool can deadlock), each reading
    items on its own; the batches and their order are the plan's either way, and items are a
    pure function of the dataset, so the batches are the same for any ``workers``. ``seed``
    seeds the loader's generator (the workers' seeds come from it, not from torch's global
    generator, which the loader would otherwise draw from). ``pin_memory`` for a CUDA device.
    """
    options: dict[str, Any] = {}
    if workers > 0:
        options = {"multiprocessing_context": "spawn", "persistent_workers": True, "worker_init_fn": seed_worker}
    return DataLoader(
        dataset,
        batch_sampler=plan,
        collate_fn=collate,
        num_workers=workers,
        pin_memory=pin_memory,
        generator=torch.Generator().manual_seed(seed),
        **options,
    )
