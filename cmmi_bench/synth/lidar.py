"""The roof LiDAR of the synthetic world: a 32-beam spinning sensor ray-cast against a flat world.

Frames and conventions
----------------------
* **Ego frame** (:mod:`cmmi_bench.core.schema`): origin at the rear axle on the ground, x forward,
  y left, z up, metres. Boxes come in this frame; the ground is the plane z = 0.
* **LiDAR frame**: the sensor's own frame, origin at its optical centre, placed in the ego
  frame by ``LidarConfig.sensor_to_ego``. The default mount is rotation-free (x forward,
  y left, z up, like the ego frame) 1.84 m above the ground, where nuScenes' LIDAR_TOP sits.
  **Returned points are in the LiDAR frame.**
* **Beams**: ``beams`` lasers at elevations evenly spaced from ``elevation_min_deg`` to
  ``elevation_max_deg`` (the HDL-32E of nuScenes: -30.67 to +10.67 deg, 1.33 deg apart);
  ``ring`` 0 is the lowest beam (the ROS velodyne driver's numbering). Azimuth is measured
  counter-clockwise from LiDAR +x, step ``k`` at ``k * azimuth_resolution_deg``.
* **Points** are ``(N, 5)`` float32 rows ``x, y, z, intensity, ring`` (nuScenes ``.pcd.bin``
  layout), ordered by firing: azimuth step by azimuth step, rings 0..31 within a step.
  Intensity is a 0..255 reflectance-like value.

Model: each ray hits the nearest of the ground plane and the boxes (oriented boxes,
yaw only, slab test); returns beyond ``max_range_m`` are lost, each ray drops out with
probability ``dropout_prob``, ranges get Gaussian noise of ``range_noise_std_m`` along
the ray. Intensity is the surface's reflectivity (per category for boxes; for the ground the
map surface's, :mod:`cmmi_bench.synth.ground`, or asphalt everywhere without a map) times the
cosine of the incidence angle (Lambertian). The ego vehicle's own body is not
modelled. Deterministic given the state of the ``rng`` passed in.

Examples
--------
>>> import numpy as np
>>> points = raycast_lidar(default_lidar(), [], np.random.default_rng(0))
>>> points.dtype, points.shape[1]
(dtype('float32'), 5)
>>> from cmmi_bench.sensors.point_cloud import decode_pcd_bin, encode_pcd_bin
>>> bool(np.array_equal(decode_pcd_bin(encode_pcd_bin(points)), points))
True
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmmi_bench.core.schema import Box3D, Pose, SensorModality, SensorRef, SourceDataset, default_sensor_role
from cmmi_bench.core.taxonomy import Category
from cmmi_bench.sensors.point_cloud import PCD_BIN_FORMAT
from cmmi_bench.synth.ground import GroundRaster

#: The channel name of the roof LiDAR (nuScenes naming).
LIDAR_CHANNEL = "LIDAR_TOP"
#: Reflectivity (0..255 intensity at normal incidence) of the ground where no map is given
#: (asphalt), and of each category.
GROUND_REFLECTIVITY = 12.0
CATEGORY_REFLECTIVITY: Mapping[Category, float] = MappingProxyType(
    {
        Category.car: 40.0,
        Category.truck: 45.0,
        Category.bus: 45.0,
        Category.trailer: 40.0,
        Category.construction_vehicle: 50.0,
        Category.emergency_vehicle: 60.0,
        Category.other_vehicle: 40.0,
        Category.motorcycle: 35.0,
        Category.bicycle: 30.0,
        Category.pedestrian: 25.0,
        Category.animal: 20.0,
        Category.traffic_cone: 120.0,  # retro-reflective bands
        Category.barrier: 100.0,
        Category.sign: 200.0,
        Category.static_object: 30.0,
        Category.other: 30.0,
    }
)
# Direction components smaller than this are treated as this (keeps the slab test finite).
_TINY = 1e-12
# Signs of the 8 box corners in the box frame (multiply by half the size).
_CORNER_SIGNS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)


def _default_mount() -> Pose:
    return Pose(np.array([0.94, 0.0, 1.84]), np.array([1.0, 0.0, 0.0, 0.0]))


@dataclass(frozen=True, slots=True)
class LidarConfig:
    """A spinning multi-beam LiDAR (defaults: nuScenes' Velodyne HDL-32E at 20 Hz, rounded).

    Attributes
    ----------
    beams : number of lasers (rings).
    elevation_min_deg, elevation_max_deg : elevations of the lowest and highest beam,
        degrees above the LiDAR's xy plane; the beams are evenly spaced between them.
    azimuth_resolution_deg : angle between two firings, degrees; must divide 360
        (0.36 gives 1000 steps; nuScenes' sensor fires about every 0.33).
    max_range_m : returns farther than this (metres along the ray) are lost.
    sensor_to_ego : the LiDAR frame's pose in the ego frame.
    dropout_prob : probability that a ray returns nothing, in [0, 1).
    range_noise_std_m : standard deviation of the Gaussian range noise, metres.

    Examples
    --------
    >>> cfg = LidarConfig()
    >>> cfg.azimuth_steps, cfg.elevations_deg[[0, -1]].round(2).tolist()
    (1000, [-30.67, 10.67])
    """

    beams: int = 32
    elevation_min_deg: float = -30.67
    elevation_max_deg: float = 10.67
    azimuth_resolution_deg: float = 0.36
    max_range_m: float = 70.0
    sensor_to_ego: Pose = field(default_factory=_default_mount)
    dropout_prob: float = 0.05
    range_noise_std_m: float = 0.02

    def __post_init__(self) -> None:
        if self.beams < 2 or not self.elevation_min_deg < self.elevation_max_deg:
            raise ValueError(
                "need beams >= 2 and elevation_min_deg < elevation_max_deg, "
                f"got {self.beams}, {self.elevation_min_deg}, {self.elevation_max_deg}"
            )
        if self.azimuth_resolution_deg <= 0 or abs(self.azimuth_steps * self.azimuth_resolution_deg - 360.0) > 1e-6:
            raise ValueError(f"azimuth_resolution_deg must divide 360, got {self.azimuth_resolution_deg}")
        if not 0.0 <= self.dropout_prob < 1.0 or self.range_noise_std_m < 0 or self.max_range_m <= 0:
            raise ValueError("need 0 <= dropout_prob < 1, range_noise_std_m >= 0 and max_range_m > 0")

    @property
    def azimuth_steps(self) -> int:
        """Firings per revolution."""
        return int(round(360.0 / self.azimuth_resolution_deg))

    @property
    def elevations_deg(self) -> NDArray[np.float64]:
        """(beams,) elevation of each ring, degrees, ring 0 (lowest) first."""
        return np.linspace(self.elevation_min_deg, self.elevation_max_deg, self.beams)

    def ground_reach_m(self) -> float:
        """Horizontal distance (metres) from the sensor to its farthest possible ground return: the
        ray that meets the ground plane z = 0 (ego frame) farthest out within ``max_range_m``; 0 when
        none does.

        Examples
        --------
        >>> round(LidarConfig().ground_reach_m(), 2)  # the -2.67 deg beam; the -1.33 deg one meets the ground 79 m out
        39.52
        """
        dirs = self.ray_directions() @ self.sensor_to_ego.matrix[:3, :3].T  # ego frame
        down = dirs[:, 2] < 0.0
        t = -self.sensor_to_ego.translation[2] / dirs[down, 2]
        horizontal = t * np.hypot(dirs[down, 0], dirs[down, 1])
        return float(horizontal[t <= self.max_range_m].max(initial=0.0))

    def ray_directions(self) -> NDArray[np.float64]:
        """(azimuth_steps * beams, 3) unit ray directions in the LiDAR frame, firing order."""
        az = np.radians(np.arange(self.azimuth_steps) * self.azimuth_resolution_deg)[:, None]
        el = np.radians(self.elevations_deg)[None, :]
        d = np.stack(
            [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), (az.size, el.size))], axis=-1
        )
        return d.reshape(-1, 3)

    def to_sensor_ref(self, path: str, timestamp_us: int, *, channel: str = LIDAR_CHANNEL) -> SensorRef:
        """The :class:`SensorRef` of a sweep of this sensor stored at ``path`` (``.pcd.bin``).

        Examples
        --------
        >>> ref = default_lidar().to_sensor_ref("sc/lidar_0.pcd.bin", 0)
        >>> ref.channel, ref.modality.value, ref.format
        ('LIDAR_TOP', 'lidar', 'pcd.bin')
        """
        return SensorRef(
            channel,
            SensorModality.lidar,
            path,
            PCD_BIN_FORMAT,
            timestamp_us,
            self.sensor_to_ego,
            role=default_sensor_role(SourceDataset.synthetic, channel, SensorModality.lidar),
        )


def default_lidar() -> LidarConfig:
    """The synthetic world's roof LiDAR: :class:`LidarConfig` with its defaults.

    Examples
    --------
    >>> default_lidar().sensor_to_ego.translation.tolist()
    [0.94, 0.0, 1.84]
    """
    return LidarConfig()


def raycast_lidar(
    config: LidarConfig, boxes: Sequence[Box3D], rng: np.random.Generator, ground: GroundRaster | None = None
) -> NDArray[np.float32]:
    """One LiDAR sweep of a flat world with boxes.

    Parameters
    ----------
    config
        The sensor (beams, resolution, mount in the ego frame, noise).
    boxes
        Obstacles in the **ego frame** (centre, ``(l, w, h)`` size, yaw about +z).
    rng
        Source of dropout and range noise. Exactly ``2 * azimuth_steps * beams`` values are
        drawn (uniforms for dropout, then normals for noise) whatever the scene, so the
        rng's state afterwards does not depend on what was hit.
    ground
        The reflectivity of the ground's surfaces around the ego
        (:func:`cmmi_bench.synth.ground.rasterize_ground`), read where each ray meets the
        ground plane (before range noise); ``None``: :data:`GROUND_REFLECTIVITY` everywhere.

    Returns
    -------
    ``(N, 5)`` float32 points ``x, y, z, intensity, ring`` in the **LiDAR frame**, firing
    order; rays that hit nothing within ``max_range_m`` or dropped out are absent.

    Examples
    --------
    >>> import numpy as np
    >>> from cmmi_bench.core.schema import Box3D
    >>> cfg = LidarConfig(dropout_prob=0.0, range_noise_std_m=0.0)
    >>> wall = Box3D("b", "t", "bus", "bus", (10.94, 0.0, 1.6), (2.0, 12.0, 3.2), 0.0, (0.0, 0.0))
    >>> pts = raycast_lidar(cfg, [wall], np.random.default_rng(0))
    >>> ahead = pts[(pts[:, 0] > 0) & (np.abs(pts[:, 1]) < 1e-6) & (pts[:, 4] == 23)]  # azimuth 0, elevation 0 deg
    >>> ahead[:, :3].round(2).tolist()  # the bus's rear face is 9 m ahead of the sensor
    [[9.0, 0.0, 0.0]]
    """
    dirs_lidar = config.ray_directions()
    n_rays = len(dirs_lidar)
    keep = rng.random(n_rays) >= config.dropout_prob
    noise = rng.normal(0.0, config.range_noise_std_m, n_rays)
    mount = config.sensor_to_ego.matrix
    origin = mount[:3, 3]
    dirs = dirs_lidar @ mount[:3, :3].T  # ego frame
    # Ground plane z = 0 (ego frame), hit only by rays going down from above it.
    with np.errstate(divide="ignore"):
        t_ground = np.where(dirs[:, 2] < 0.0, -origin[2] / dirs[:, 2], np.inf)
    t_box, box_index, box_cos = _nearest_box_hits(config, boxes, dirs)
    hits_box = t_box < t_ground
    t = np.where(hits_box, t_box, t_ground)
    reflectivity = np.full(n_rays, GROUND_REFLECTIVITY)
    if ground is not None:
        on_ground = ~hits_box & np.isfinite(t) & (t <= config.max_range_m)
        reflectivity[on_ground] = ground.at(origin[:2] + t[on_ground, None] * dirs[on_ground, :2])
    cosine = np.abs(dirs[:, 2])
    if boxes:
        box_reflectivity = np.array([CATEGORY_REFLECTIVITY[b.category] for b in boxes])
        reflectivity[hits_box] = box_reflectivity[box_index[hits_box]]
        cosine[hits_box] = box_cos[hits_box]
    valid = keep & (t <= config.max_range_m)
    rng_m = t[valid] + noise[valid]
    ring = np.tile(np.arange(config.beams), config.azimuth_steps)[valid]
    points = np.empty((int(valid.sum()), 5), dtype=np.float32)
    points[:, :3] = dirs_lidar[valid] * rng_m[:, None]
    points[:, 3] = np.clip(reflectivity[valid] * cosine[valid], 0.0, 255.0)
    points[:, 4] = ring
    return points


def points_in_box(points_ego: ArrayLike, box: Box3D, margin_m: float = 0.0) -> NDArray[np.bool_]:
    """``(N,)`` mask of the ``(N, 3)`` ego-frame points inside ``box`` (grown by ``margin_m`` on every side).

    Examples
    --------
    >>> from cmmi_bench.core.schema import Box3D
    >>> box = Box3D("b", "t", "car", "car", (5.0, 0.0, 0.8), (4.0, 2.0, 1.6), np.pi / 2, (0.0, 0.0))
    >>> points_in_box([[5.0, 1.5, 0.5], [6.5, 0.0, 0.5]], box).tolist()  # yawed 90 deg: long along y
    [True, False]
    """
    p = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3) - box.center
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    local = np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]], axis=1)
    inside: NDArray[np.bool_] = np.all(np.abs(local) <= 0.5 * box.size + margin_m, axis=1)
    return inside


def _nearest_box_hits(
    config: LidarConfig, boxes: Sequence[Box3D], dirs: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Nearest box entry along every ray: distance (inf where none), box index, incidence cosine.

    ``dirs`` (M, 3) are the unit rays in the **ego frame**, in firing order, starting at the
    sensor. Two phases, both vectorised over all (ray, box) pairs:

    * broad phase: each box's azimuth and elevation extent seen from the sensor (bounds
      that always contain the box) selects the candidate rays, so a box 30 m away costs a
      few hundred pairs instead of all M rays;
    * narrow phase: the slab test in each box's own frame on the candidate pairs, then the
      nearest entry per ray (ties go to the lower box index).

    A ray that starts inside a box does not hit it (the sensor is never inside an obstacle).
    """
    n_rays = len(dirs)
    t_best = np.full(n_rays, np.inf)
    index = np.zeros(n_rays, dtype=np.int64)
    cosine = np.ones(n_rays)
    if not boxes:
        return t_best, index, cosine
    ray, box = _candidate_pairs(config, boxes)
    if not len(ray):
        return t_best, index, cosine
    centers = np.array([b.center for b in boxes])
    half = 0.5 * np.array([b.size for b in boxes])
    yaws = np.array([b.yaw for b in boxes])
    c, s = np.cos(yaws)[box], np.sin(yaws)[box]
    rel = config.sensor_to_ego.translation - centers[box]
    o = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], axis=1)  # box frame
    dw = dirs[ray]
    d = np.stack([c * dw[:, 0] + s * dw[:, 1], -s * dw[:, 0] + c * dw[:, 1], dw[:, 2]], axis=1)
    d = np.where(np.abs(d) < _TINY, _TINY, d)
    # The ray o + t d is inside slab |x_k| <= h_k for t in [-q - r, -q + r] with q = o_k / d_k and
    # r = h_k / |d_k|; it is inside the box where all three intervals overlap.
    q = o / d
    r = half[box] / np.abs(d)
    entry = -q - r
    t_near = entry.max(axis=1)
    t_far = (r - q).min(axis=1)
    hit = (t_near <= t_far) & (t_near > 0.0)
    ray, box, t_near = ray[hit], box[hit], t_near[hit]
    face_axis = entry[hit].argmax(axis=1)  # the slab entered last is the face the ray enters
    face_cos = np.abs(d[hit][np.arange(len(ray)), face_axis])
    order = np.lexsort((box, t_near, ray))
    first = order[np.concatenate([[True], ray[order][1:] != ray[order][:-1]])] if len(order) else order
    t_best[ray[first]] = t_near[first]
    index[ray[first]] = box[first]
    cosine[ray[first]] = face_cos[first]
    return t_best, index, cosine


def _candidate_pairs(config: LidarConfig, boxes: Sequence[Box3D]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(ray index, box index) of every ray that may meet a box, from conservative angular bounds.

    In the LiDAR frame, with ``R`` a box's circumradius and ``rho`` the horizontal distance of
    its centre: the box lies within ``rho +- R`` horizontally and between its lowest and
    highest corner vertically, which bounds its elevation; seen from outside the disc of
    radius ``R`` its azimuth span is the span of its corners' azimuths (its horizontal
    projection is convex), widened by one step; closer than that, every azimuth is a
    candidate. Boxes entirely beyond ``max_range_m`` give no pairs.
    """
    mount = config.sensor_to_ego.matrix
    centers = np.array([b.center for b in boxes])
    sizes = np.array([b.size for b in boxes])
    yaws = np.array([b.yaw for b in boxes])
    cos, sin = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    local = _CORNER_SIGNS[None] * (0.5 * sizes[:, None, :])  # (B, 8, 3)
    corners_ego = (
        np.stack(
            [cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1], local[..., 2]],
            axis=-1,
        )
        + centers[:, None, :]
    )
    corners = (corners_ego - mount[:3, 3]) @ mount[:3, :3]  # LiDAR frame
    center = (centers - mount[:3, 3]) @ mount[:3, :3]
    radius = 0.5 * np.linalg.norm(sizes, axis=1)
    rho = np.hypot(center[:, 0], center[:, 1])
    near_r, far_r = np.maximum(rho - radius, 0.0), rho + radius
    z_lo, z_hi = corners[..., 2].min(axis=1), corners[..., 2].max(axis=1)
    el_hi = np.arctan2(z_hi, np.where(z_hi >= 0.0, near_r, far_r))
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0.0, near_r, far_r))
    elevations = np.radians(config.elevations_deg)
    beam_lo = np.searchsorted(elevations, el_lo, side="left")
    beam_hi = np.searchsorted(elevations, el_hi, side="right")  # exclusive
    step = np.radians(config.azimuth_resolution_deg)
    n_az = config.azimuth_steps
    az_center = np.arctan2(center[:, 1], center[:, 0])
    offsets = (np.arctan2(corners[..., 1], corners[..., 0]) - az_center[:, None] + np.pi) % (2 * np.pi) - np.pi
    col_lo = np.floor((az_center + offsets.min(axis=1)) / step).astype(np.int64) - 1
    col_hi = np.ceil((az_center + offsets.max(axis=1)) / step).astype(np.int64) + 1  # inclusive
    surrounds = rho <= radius
    col_lo = np.where(surrounds, 0, col_lo)
    n_cols = np.where(surrounds, n_az, np.minimum(col_hi - col_lo + 1, n_az))
    n_beams = np.maximum(beam_hi - beam_lo, 0)
    reachable = near_r <= config.max_range_m
    per_box = np.where(reachable, n_cols * n_beams, 0)
    box = np.repeat(np.arange(len(boxes)), per_box)
    k = np.arange(len(box)) - np.repeat(np.cumsum(per_box) - per_box, per_box)
    col = (col_lo[box] + k // n_beams[box]) % n_az
    beam = beam_lo[box] + k % n_beams[box]
    return col * config.beams + beam, box
