"""Perception-Oriented Trajectory Refinement (POTR): LM on ``Gamma = prior + risk + smooth`` per candidate.

For each of the K candidate trajectories ``tau`` (T waypoints, ego frame, metres) of each sample,
the paper minimises

* ``Gamma_prior = sum_i (tau_i - tau~_i)^T Sigma_i^-1 (tau_i - tau~_i)``: Mahalanobis distance to
  the DFM trajectory ``tau~`` (``Sigma = I`` as in the public code, or a given covariance), times
  ``prior_weight``;
* ``Gamma_risk = SRCM + DRCM``: the semantic risk ``sum_i sum_c omega_c P(c | x_i, y_i)`` read
  bilinearly (:func:`sample_bev`, ``grid_sample``'s values) from the predicted BEV class probabilities, and the detection risk
  ``sum_i sum_j sigma_j exp(-D_j(x_i, y_i) / sigma)`` over the distance ``D_j`` from the waypoint
  to box j's footprint (signed: negative inside, so a waypoint inside a box is pushed out);
* ``Gamma_smooth = sum_i ||kappa_i||^2 + sum_i ||tau_{i+1} - 2 tau_i + tau_{i-1}||^2`` with the
  origin prepended as ``tau_0``; ``kappa_i`` is the change of the unit tangent between
  consecutive segments (the public code's curvature term, ``2 sin(dtheta / 2)``); each part with
  its weight,

written as a residual vector ``r`` with ``||r||^2 = Gamma`` (plus ``srcm_epsilon`` per waypoint
under the square roots of the SRCM residuals, which the reported costs leave out), solved for all
``B * K`` candidates at once by :func:`cmmi_bench.models.lm.levenberg_marquardt`, which gets
``J^T J`` and ``J^T r`` from the closed-form derivatives of every term (:func:`_potr_blocks`,
:func:`_normal_equations`: the prior, SRCM and DRCM rows are local to one waypoint, so most of
``J^T J`` is 2 x 2 blocks on the diagonal). Then ``score = exp(-Gamma)`` of every refined
candidate and the best is the argmax.

Where the public CMMI code departs from the paper, :class:`RefinementConfig` has the option:
the heatmap form of the detection term (``drcm_source="heatmap"``), its central-difference
Jacobians (``jacobian="finite-difference"``), and scoring every refined candidate against one
common prior (the final DFM state, ``score_prior="given"``). Defaults of the weights are the
public code's; the paper gives none.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
import torch
from torch import Tensor

from cmmi_bench.models.config import ModelConfig, PriorSource
from cmmi_bench.models.lm import DampingMode, JacobianMethod, levenberg_marquardt

#: The public CMMI code's BEV segmentation classes, in channel order.
CMMI_SEG_CLASSES = ("drivable_area", "ped_crossing", "walkway", "lane_divider", "vehicle", "background")
#: The public CMMI code's semantic risk weights omega_c for :data:`CMMI_SEG_CLASSES`.
CMMI_CLASS_WEIGHTS = (0.0, 0.5, 1.0, 0.3, 2.0, 0.0)


@dataclass(frozen=True)
class BevGridSpec:
    """A BEV raster in the ego frame (rear axle, x forward, y left), metres.

    Array layout ``(..., H, W)``: **row i runs along +x** (forward), **column j along +y**
    (left), both increasing with the index, so ``[..., 0, 0]`` is the rear-right corner. This is
    the layout of :class:`cmmi_bench.core.rasterize.BevGrid` (BEVFusion's), so a
    predicted map in this convention is scored as it is.

    Pixel ``(i, j)`` is centred at ``x = x_min + (i + pixel_centre) * resolution``,
    ``y = y_min + (j + pixel_centre) * resolution``. The default ``pixel_centre = 0.5`` makes
    cell ``i`` cover ``[x_min + i res, x_min + (i + 1) res)``; the nuScenes devkit / BEVFusion
    raster (``core.rasterize.rasterize_map``) centres pixel ``i`` at ``x_min + i res``,
    i.e. ``pixel_centre = 0.0`` (:meth:`from_bev_grid`).

    The default grid is the public CMMI code's: +-54 m at 0.6 m, 180 x 180.

    Examples
    --------
    >>> grid = BevGridSpec()
    >>> grid.shape
    (180, 180)
    >>> grid.metres_to_pixels(torch.tensor([[-53.7, 0.3]])).tolist()  # the centre of pixel (0, 90)
    [[0.0, 90.0]]
    >>> grid.pixels_to_metres(np.array([[0.0, 90.0]])).round(6).tolist()
    [[-53.7, 0.3]]
    """

    x_min: float = -54.0
    x_max: float = 54.0
    y_min: float = -54.0
    y_max: float = 54.0
    resolution: float = 0.6
    pixel_centre: float = 0.5

    def __post_init__(self) -> None:
        if not self.resolution > 0 or not self.x_max > self.x_min or not self.y_max > self.y_min:
            raise ValueError(f"BevGridSpec needs x_max > x_min, y_max > y_min and resolution > 0, got {self}")
        for extent in (self.x_max - self.x_min, self.y_max - self.y_min):
            if abs(extent / self.resolution - round(extent / self.resolution)) > 1e-6:
                raise ValueError(f"the extents of {self} are not whole multiples of the resolution")

    @classmethod
    def from_bev_grid(cls, grid: Any) -> BevGridSpec:
        """The spec of a :class:`cmmi_bench.core.rasterize.BevGrid` (devkit pixel centres)."""
        (x0, x1, dx), (y0, y1, dy) = grid.xbound, grid.ybound
        if dx != dy:
            raise ValueError(f"BevGridSpec needs square pixels, got steps {dx} and {dy}")
        return cls(float(x0), float(x1), float(y0), float(y1), float(dx), pixel_centre=0.0)

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``: rows along x, columns along y."""
        return round((self.x_max - self.x_min) / self.resolution), round((self.y_max - self.y_min) / self.resolution)

    def _origin_and_scale(self, like: Tensor | np.ndarray) -> tuple[Any, float]:
        offset = (self.x_min + self.pixel_centre * self.resolution, self.y_min + self.pixel_centre * self.resolution)
        origin = like.new_tensor(offset) if isinstance(like, Tensor) else np.asarray(offset)
        return origin, self.resolution

    def metres_to_pixels(self, xy: Tensor | np.ndarray) -> Tensor | np.ndarray:
        """(..., 2) ego ``(x, y)`` metres to continuous ``(row, col)`` pixel coordinates (pixel centres at integers)."""
        origin, res = self._origin_and_scale(xy)
        return (xy - origin) / res

    def pixels_to_metres(self, rc: Tensor | np.ndarray) -> Tensor | np.ndarray:
        """(..., 2) ``(row, col)`` pixel coordinates to ego ``(x, y)`` metres."""
        origin, res = self._origin_and_scale(rc)
        return rc * res + origin

    def pixel_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """``(x (H,), y (W,))`` metres of the row and column centres, for rasterising in this convention."""
        rows, cols = self.shape
        return (
            self.x_min + (np.arange(rows) + self.pixel_centre) * self.resolution,
            self.y_min + (np.arange(cols) + self.pixel_centre) * self.resolution,
        )


def sample_bev(
    maps: Tensor, xy: Tensor, bev: BevGridSpec, padding: str = "border", map_index: Tensor | None = None, weights: Tensor | None = None
) -> Tensor:
    """Bilinear values of (B, C, H, W) maps at (A, N, 2) ego points (metres): (A, N, C).

    Row ``a`` of ``xy`` reads map ``map_index[a]`` ((A,) long; default ``A = B`` and row ``a``
    reads map ``a``), so points of any subset of problems sample their own sample's map. The
    values are ``grid_sample(mode="bilinear", align_corners=True)``'s over the pixel centres:
    with ``padding="border"`` a point outside the grid takes the value at the nearest edge
    (its coordinates are clamped), with ``"zeros"`` pixels outside the grid read 0. With
    ``weights`` (C,) the result is the weighted sum of the channels, (A, N, 1), and only the
    channels of non-zero weight are read (POTR's semantic risk, without combining whole maps).

    Examples
    --------
    >>> grid = BevGridSpec(0.0, 4.0, 0.0, 4.0, 1.0)  # pixel centres at 0.5, 1.5, 2.5, 3.5 m
    >>> maps = torch.arange(16.0).view(1, 1, 4, 4)  # value = 4 * row + col
    >>> sample_bev(maps, torch.tensor([[[1.0, 2.5]]]), grid).tolist()  # row 0.5, col 2
    [[[4.0]]]
    >>> sample_bev(maps, torch.tensor([[[1.0, 2.5]], [[9.0, 2.5]]]), grid, map_index=torch.tensor([0, 0])).tolist()
    [[[4.0]], [[14.0]]]
    >>> sample_bev(torch.cat([maps, 10 * maps, maps]), torch.tensor([[[1.0, 2.5]]]), grid, weights=torch.tensor([0.5, 0.0, 2.0])).tolist()
    [[[10.0]]]
    """
    return _bilinear_corners(maps, xy, bev, padding, map_index, weights).values()


def sample_bev_gradient(
    maps: Tensor, xy: Tensor, bev: BevGridSpec, padding: str = "border", map_index: Tensor | None = None, weights: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """:func:`sample_bev`'s (A, N, C) values and their (A, N, C, 2) gradient in ``(x, y)``, per metre.

    The gradient is the bilinear interpolant's within the pixel cell the point lies in (on a
    cell boundary, the cell above it); along a coordinate that ``padding="border"`` clamps it
    is 0, as the clamped value does not change there.

    Examples
    --------
    >>> grid = BevGridSpec(0.0, 4.0, 0.0, 4.0, 1.0)
    >>> maps = torch.arange(16.0).view(1, 1, 4, 4)  # value = 4 * row + col: 4 per metre in x, 1 in y
    >>> value, gradient = sample_bev_gradient(maps, torch.tensor([[[1.0, 2.5], [9.0, 2.5]]]), grid)
    >>> value.tolist(), (gradient + 0.0).tolist()  # x of the second point is clamped
    ([[[4.0], [14.0]]], [[[[4.0, 1.0]], [[0.0, 1.0]]]])
    """
    corners = _bilinear_corners(maps, xy, bev, padding, map_index, weights)
    return corners.values(), corners.gradient()


@dataclass(frozen=True)
class _BilinearCorners:
    """The four pixel values around each point and the point's place between them."""

    corner: Tensor  # (4, A, N, C): (row0, col0), (row0, col0 + 1), (row0 + 1, col0), (row0 + 1, col0 + 1); 0 outside the grid
    row_frac: Tensor  # (A, N, 1)
    col_frac: Tensor  # (A, N, 1)
    row_free: Tensor  # (A, N, 1) 1.0 where the row coordinate was not clamped, else 0.0
    col_free: Tensor  # (A, N, 1)
    resolution: float

    def values(self) -> Tensor:
        v00, v01, v10, v11 = self.corner
        rf, cf = self.row_frac, self.col_frac
        return (1 - rf) * ((1 - cf) * v00 + cf * v01) + rf * ((1 - cf) * v10 + cf * v11)

    def gradient(self) -> Tensor:
        v00, v01, v10, v11 = self.corner
        rf, cf = self.row_frac, self.col_frac
        d_row = ((1 - cf) * (v10 - v00) + cf * (v11 - v01)) * self.row_free
        d_col = ((1 - rf) * (v01 - v00) + rf * (v11 - v10)) * self.col_free
        return torch.stack([d_row, d_col], dim=-1) / self.resolution  # rows run along x, columns along y


def _bilinear_corners(
    maps: Tensor, xy: Tensor, bev: BevGridSpec, padding: str, map_index: Tensor | None, weights: Tensor | None = None
) -> _BilinearCorners:
    _, channels, rows, cols = maps.shape
    if map_index is None:
        map_index = torch.arange(xy.shape[0], device=xy.device)
    rc = bev.metres_to_pixels(xy.to(maps.dtype))
    row, col = rc[..., 0], rc[..., 1]
    if padding == "border":
        row_free = ((row >= 0) & (row <= rows - 1)).to(maps.dtype)
        col_free = ((col >= 0) & (col <= cols - 1)).to(maps.dtype)
        row, col = row.clamp(0.0, rows - 1.0), col.clamp(0.0, cols - 1.0)
    elif padding == "zeros":
        row_free = col_free = torch.ones_like(row)
    else:
        raise ValueError(f'padding must be "border" or "zeros", got {padding!r}')
    row0, col0 = torch.floor(row), torch.floor(col)
    r = torch.stack([row0, row0, row0 + 1, row0 + 1])
    c = torch.stack([col0, col0 + 1, col0, col0 + 1])
    inside = (r >= 0) & (r <= rows - 1) & (c >= 0) & (c <= cols - 1)
    read = torch.arange(channels, device=maps.device) if weights is None else weights.nonzero().squeeze(1)
    # flat indices into the (B, C, H, W) layout as it is: no copy of the maps
    pixel = map_index[:, None] * (channels * rows * cols) + r.clamp(0, rows - 1).long() * cols + c.clamp(0, cols - 1).long()  # (4, A, N)
    index = pixel.unsqueeze(-1) + read * (rows * cols)  # (4, A, N, C_read)
    corner = maps.reshape(-1).index_select(0, index.flatten()).view(index.shape) * inside.unsqueeze(-1)
    if weights is not None:
        corner = corner @ weights[read].to(corner.dtype).unsqueeze(-1)  # (4, A, N, 1)
    return _BilinearCorners(corner, (row - row0).unsqueeze(-1), (col - col0).unsqueeze(-1),
                            row_free.unsqueeze(-1), col_free.unsqueeze(-1), bev.resolution)  # fmt: skip


class BoxDistance(str, Enum):
    """How ``D_j`` measures a point against a box footprint."""

    signed = "signed"  # Euclidean distance outside, minus the depth inside
    unsigned = "unsigned"  # 0 inside (no gradient there)


def box_distance(points: Tensor, boxes: Tensor, kind: BoxDistance | str = BoxDistance.signed) -> Tensor:
    """Distance from (B, N, 2) points to the footprints of (B, J, 7) boxes, (B, N, J) metres.

    Boxes are ``(x, y, z, length, width, height, yaw)`` in the points' frame, centred on the
    box centre, length along the heading. Differentiable in the points (and boxes) everywhere
    except on the medial axes inside.

    Examples
    --------
    >>> box = torch.tensor([[[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]])
    >>> box_distance(torch.tensor([[[5.0, 0.0], [0.0, 0.5], [5.0, 5.0]]]), box).squeeze(-1).tolist()
    [[3.0, -0.5, 5.0]]
    """
    return _box_distance(points, boxes, BoxDistance(kind), gradient=False)[0]


def box_distance_gradient(points: Tensor, boxes: Tensor, kind: BoxDistance | str = BoxDistance.signed) -> tuple[Tensor, Tensor]:
    """:func:`box_distance` (B, N, J) and its (B, N, J, 2) gradient in the points' ``(x, y)``.

    Outside a box the gradient is the unit vector from the nearest footprint point; inside a
    signed distance moves with the nearer pair of sides (the length's on a tie), an unsigned
    one not at all.

    Examples
    --------
    >>> box = torch.tensor([[[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]])
    >>> _, gradient = box_distance_gradient(torch.tensor([[[5.0, 0.0], [0.0, 0.5], [5.0, 5.0]]]), box)
    >>> (gradient.squeeze(2).double().round(decimals=6) + 0.0).tolist()  # away from the box ahead, towards the left side inside, diagonal
    [[[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]]]
    """
    distance, gradient = _box_distance(points, boxes, BoxDistance(kind), gradient=True)
    assert gradient is not None
    return distance, gradient


def _box_distance(points: Tensor, boxes: Tensor, kind: BoxDistance, gradient: bool) -> tuple[Tensor, Tensor | None]:
    cos, sin = torch.cos(boxes[..., 6]).unsqueeze(1), torch.sin(boxes[..., 6]).unsqueeze(1)  # (B, 1, J)
    dx = points[..., 0:1] - boxes[..., 0].unsqueeze(1)  # (B, N, J)
    dy = points[..., 1:2] - boxes[..., 1].unsqueeze(1)
    along_signed, across_signed = cos * dx + sin * dy, -sin * dx + cos * dy  # coordinates in the box frame
    along = along_signed.abs() - 0.5 * boxes[..., 3].unsqueeze(1)
    across = across_signed.abs() - 0.5 * boxes[..., 4].unsqueeze(1)
    along_out, across_out = along.clamp_min(0.0), across.clamp_min(0.0)
    outside_sq = along_out**2 + across_out**2
    outside = torch.sqrt(outside_sq.clamp_min(1e-18))  # finite gradient on the boundary
    outside = torch.where(outside_sq > 0, outside, torch.zeros_like(outside))
    distance = outside if kind is BoxDistance.unsigned else outside + torch.maximum(along, across).clamp_max(0.0)
    if not gradient:
        return distance, None
    # the gradient is alpha (cos, sin) + beta (-sin, cos): d along / d p = sign(along_signed) (cos, sin),
    # d across / d p = sign(across_signed) (-sin, cos)
    along_sign, across_sign = torch.sign(along_signed), torch.sign(across_signed)
    inverse = torch.where(outside_sq > 0, 1.0 / outside, torch.zeros_like(outside))
    alpha, beta = along_out * along_sign * inverse, across_out * across_sign * inverse
    if kind is BoxDistance.signed:
        inside = outside_sq == 0
        nearer_end = inside & (along >= across)
        alpha = torch.where(nearer_end, along_sign, alpha)
        beta = torch.where(inside & ~nearer_end, across_sign, beta)
    return distance, torch.stack([alpha * cos - beta * sin, alpha * sin + beta * cos], dim=-1)


class DetectionSource(str, Enum):
    """What the detection risk term reads."""

    boxes = "boxes"  # the paper: sum_j sigma_j exp(-D_j / sigma) over the predicted boxes
    heatmap = "heatmap"  # the public code: drcm_weight * (predicted obstacle heatmap at the waypoint)


class RefinementJacobian(str, Enum):
    """How POTR's LM forms the residual Jacobian."""

    analytic = "analytic"  # the closed-form derivatives of every term (_potr_blocks), one pass per Jacobian
    banded_finite_difference = "banded-finite-difference"  # central differences exploiting the sparsity (_banded_fd_jacobian)
    finite_difference = "finite-difference"  # plain central differences, 4 T residual calls (the public code)
    autograd = "autograd"  # reverse mode through the residuals
    forward = "forward"  # forward mode through the residuals


@dataclass(frozen=True)
class RefinementConfig:
    """What POTR minimises and how.

    The four flags switch one term each (the ablations ``no-prior``, ``no-drcm``, ``no-srcm``,
    ``no-smooth``); ``no-refine`` is the caller not calling :func:`refine_candidates`.

    Attributes
    ----------
    prior, drcm, srcm, smooth
        Terms on/off.
    prior_weight
        Multiplies the Mahalanobis prior (public ``W_PRIOR = 1``).
    class_weights, seg_classes
        ``omega_c`` per channel of the segmentation probabilities, and the channel names
        (public code: :data:`CMMI_CLASS_WEIGHTS` over :data:`CMMI_SEG_CLASSES`).
    srcm_weight
        Multiplies the semantic risk.
    srcm_epsilon
        Added under the square root of each SRCM residual so its Jacobian stays finite where the
        risk is 0; not part of the reported cost.
    drcm_weight, drcm_decay
        ``sigma_j`` (the same for every box unless ``box_weights`` is given; public
        ``SIGMA_DET = 1``) and the decay length ``sigma`` in metres (public ``SIGMA_DECAY = 3``).
    drcm_source, box_distance
        Boxes (paper) or heatmap (public code); signed or unsigned box distance.
    curvature_weight, second_difference_weight, tangent_epsilon
        Weights of the two smoothness parts (public ``W_SMOOTH_C = W_SMOOTH_A = 0.1``), and the
        segment length (m) below which a unit tangent fades to zero (stationary trajectories).
    seg_padding
        Padding outside the BEV grid, as ``grid_sample``'s (``"border"``: the edge value continues; ``"zeros"``).
    refine_prior, score_prior
        The ``tau~`` of the prior during refinement and when scoring (paper: the candidate
        itself for both; public code: ``score_prior="given"`` with the final DFM state).
    iterations, damping, damping_mode, fd_step
        Levenberg–Marquardt settings (public code: 50 iterations, 1e-2, lambda I, central
        differences with step 1e-4).
    ftol
        A candidate is done when an accepted step lowers its cost, actually and as predicted,
        by at most ``ftol`` times the cost (:func:`cmmi_bench.models.lm.levenberg_marquardt`;
        1e-8 is ``scipy.optimize.least_squares``' default; the public code has no such test
        and runs until ``lambda > 1e6`` or the iteration cap). Raised to 10 eps of the
        candidates' dtype (1.2e-6 in float32), below which no decrease is resolved.
    jacobian
        How the residual Jacobian is formed (:class:`RefinementJacobian`): closed form by
        default; the public code's central differences with ``"finite-difference"`` (or
        ``"banded-finite-difference"``, the same numbers up to rounding in far fewer calls).
    waypoint_range
        ``(low, high)`` metres: LM's iterates are projected onto this square in both
        coordinates (default: the planner tokenizer's -100..100 m, what a planned waypoint can
        be); ``None``: unbounded, as the public code. With the prior on it does not bind in
        practice. Without it (``no-prior``) the smoothness terms are flat along constant-
        velocity lines from the origin and the risk terms stop changing off the BEV grid, so
        unbounded LM carries a candidate hundreds of metres away.
    """

    prior: bool = True
    drcm: bool = True
    srcm: bool = True
    smooth: bool = True
    prior_weight: float = 1.0
    class_weights: tuple[float, ...] = CMMI_CLASS_WEIGHTS
    seg_classes: tuple[str, ...] = CMMI_SEG_CLASSES
    srcm_weight: float = 1.0
    srcm_epsilon: float = 1e-6
    drcm_weight: float = 1.0
    drcm_decay: float = 3.0
    drcm_source: DetectionSource = DetectionSource.boxes
    box_distance: BoxDistance = BoxDistance.signed
    curvature_weight: float = 0.1
    second_difference_weight: float = 0.1
    tangent_epsilon: float = 1e-3
    seg_padding: str = "border"
    refine_prior: PriorSource = PriorSource.candidate
    score_prior: PriorSource = PriorSource.candidate
    iterations: int = 50
    ftol: float = 1e-8
    damping: float = 1e-2
    damping_mode: DampingMode = DampingMode.identity
    jacobian: RefinementJacobian = RefinementJacobian.analytic
    fd_step: float = 1e-4
    waypoint_range: tuple[float, float] | None = (-100.0, 100.0)

    def __post_init__(self) -> None:
        if len(self.class_weights) != len(self.seg_classes):
            raise ValueError(f"{len(self.class_weights)} class weights for {len(self.seg_classes)} segmentation classes")
        # accept the enums' string values too ("heatmap", "given", ...)
        object.__setattr__(self, "drcm_source", DetectionSource(self.drcm_source))
        object.__setattr__(self, "box_distance", BoxDistance(self.box_distance))
        object.__setattr__(self, "refine_prior", PriorSource(self.refine_prior))
        object.__setattr__(self, "score_prior", PriorSource(self.score_prior))
        object.__setattr__(self, "damping_mode", DampingMode(self.damping_mode))
        object.__setattr__(self, "jacobian", RefinementJacobian(self.jacobian))
        if not self.drcm_decay > 0:
            raise ValueError(f"drcm_decay must be > 0, got {self.drcm_decay!r}")
        if self.waypoint_range is not None:
            low, high = (float(v) for v in self.waypoint_range)
            if not low < high:
                raise ValueError(f"waypoint_range must be (low, high) with low < high, got {self.waypoint_range!r}")
            object.__setattr__(self, "waypoint_range", (low, high))



def model_refinement_config(config: ModelConfig) -> RefinementConfig:
    """POTR's settings from a model config: its term switches (the refinement ablations), class
    weights and channels, scoring prior, iteration budget and the tokenizer's waypoint range;
    the rest at the defaults."""
    return RefinementConfig(prior=config.refine_prior, drcm=config.refine_drcm, srcm=config.refine_srcm, smooth=config.refine_smooth,
                            class_weights=config.seg_class_weights, seg_classes=config.seg_classes,
                            score_prior=config.refine_score_prior, iterations=config.refine_iterations,
                            waypoint_range=(config.token_low, config.token_high))  # fmt: skip

@dataclass(frozen=True)
class PotrCost:
    """The terms of ``Gamma`` per candidate, each (B, K); a switched-off term is 0."""

    total: Tensor
    prior: Tensor
    srcm: Tensor
    drcm: Tensor
    smooth: Tensor


@dataclass(frozen=True)
class RefinementResult:
    """The refined candidates and their scores.

    Attributes
    ----------
    refined
        (B, K, T, 2) refined candidates, metres, ego frame.
    cost
        (B, K) ``Gamma`` of each refined candidate (against the ``score_prior``).
    score
        (B, K) ``exp(-Gamma)``.
    best
        (B, T, 2) the refined candidate with the highest score.
    best_index
        (B,) long, its index in K.
    terms
        The parts of ``cost``.
    iterations, converged
        (B, K) LM iterations and convergence flags.
    """

    refined: Tensor
    cost: Tensor
    score: Tensor
    best: Tensor
    best_index: Tensor
    terms: PotrCost
    iterations: Tensor
    converged: Tensor


@dataclass(frozen=True)
class _Scene:
    """The inputs of the risk terms, prepared once per sample and then taken per problem.

    Straight from :func:`_prepare_scene` the leading dimension is the sample (B); after
    :meth:`for_problems` it is the problem (A), and ``map_index`` says which sample's maps
    each problem reads (the maps themselves are never copied).
    """

    bev: BevGridSpec
    seg_probs: Tensor | None  # (B, C, H, W) class probabilities; the risk is sum_c omega_c P_c
    class_weights: Tensor | None  # (C,) omega_c
    det_map: Tensor | None  # (B, 1, H, W) heatmap (drcm_source="heatmap")
    boxes: Tensor | None  # (B | A, J, 7)
    box_sigma: Tensor | None  # (B | A, J) sigma_j, 0 for masked boxes
    precision_factor: Tensor | None  # (B | A, T, 2, 2) L with Sigma^-1 = L L^T, or None for I
    map_index: Tensor | None = None  # (A,) the sample of each problem; None: one problem per sample

    def for_problems(self, sample: Tensor) -> _Scene:
        """The scene of problems ``0..A-1`` that belong to samples ``sample`` (A,) long."""

        def take(t: Tensor | None) -> Tensor | None:
            return None if t is None else t[sample]

        return dataclasses.replace(self, boxes=take(self.boxes), box_sigma=take(self.box_sigma),
                                   precision_factor=take(self.precision_factor), map_index=sample)


def _prepare_scene(
    seg_probs: Tensor | None,
    boxes: Tensor | None,
    box_mask: Tensor | None,
    bev: BevGridSpec,
    config: RefinementConfig,
    batch: int,
    like: Tensor,
    prior_covariance: Tensor | None,
    det_heatmap: Tensor | None,
    box_weights: Tensor | None,
) -> _Scene:
    class_weights = det_map = sigma = factor = None
    if config.srcm:
        if seg_probs is None:
            raise ValueError("RefinementConfig.srcm needs seg_probs (B, C, H, W)")
        if seg_probs.dim() != 4 or seg_probs.shape[0] != batch or seg_probs.shape[1] != len(config.class_weights):
            raise ValueError(f"seg_probs must be ({batch}, {len(config.class_weights)}, H, W), got {tuple(seg_probs.shape)}")
        if tuple(seg_probs.shape[-2:]) != bev.shape:
            raise ValueError(f"seg_probs is {tuple(seg_probs.shape[-2:])} pixels but the BEV grid is {bev.shape}")
        seg_probs = seg_probs.to(like.dtype)  # sampled as it is: the risk is combined per sampled point
        class_weights = torch.tensor(config.class_weights, dtype=like.dtype, device=like.device)
    if config.drcm and config.drcm_source is DetectionSource.heatmap:
        if det_heatmap is None or det_heatmap.dim() != 4 or det_heatmap.shape[:2] != (batch, 1):
            raise ValueError(f'drcm_source="heatmap" needs det_heatmap ({batch}, 1, H, W)')
        if tuple(det_heatmap.shape[-2:]) != bev.shape:
            raise ValueError(f"det_heatmap is {tuple(det_heatmap.shape[-2:])} pixels but the BEV grid is {bev.shape}")
        det_map = det_heatmap.to(like.dtype)
    if config.drcm and config.drcm_source is DetectionSource.boxes:
        if boxes is None or boxes.dim() != 3 or boxes.shape[0] != batch or boxes.shape[-1] != 7:
            raise ValueError(f"RefinementConfig.drcm needs boxes ({batch}, J, 7)")
        boxes = boxes.to(like.dtype)
        sigma = torch.full(boxes.shape[:2], config.drcm_weight, dtype=like.dtype, device=like.device)
        if box_weights is not None:
            sigma = sigma * box_weights.to(like.dtype)
        if box_mask is not None:
            sigma = sigma * box_mask.to(like.dtype)
    if config.prior and prior_covariance is not None:
        cov = prior_covariance.to(like.dtype)
        factor = torch.linalg.cholesky(torch.linalg.inv(cov)).expand(batch, *like.shape[-2:], 2)
    return _Scene(bev, seg_probs if config.srcm else None, class_weights, det_map, boxes if config.drcm else None, sigma, factor)


def _residual_blocks(traj: Tensor, prior: Tensor, scene: _Scene, config: RefinementConfig) -> dict[str, Tensor]:
    """The residual blocks of (A, T, 2) trajectories against (A, T, 2) priors, each (A, m_term);
    ``scene`` is aligned with the A problems (:meth:`_Scene.for_problems`)."""
    return _potr_blocks(traj, prior, scene, config, jacobian=False)[0]


def _potr_blocks(
    traj: Tensor, prior: Tensor, scene: _Scene, config: RefinementConfig, jacobian: bool
) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
    """:func:`_residual_blocks` and, with ``jacobian``, each block's closed-form derivatives in
    the waypoints' ``(x, y)`` (else an empty dict).

    Every term but the smoothness has q residuals per waypoint that depend on that waypoint
    only: its entry is their (A, T, q, 2) derivative in it. The smoothness block has two
    entries: ``"curvature"``, the (A, 2 (T - 1), T, 2) Jacobian of its first half, and
    ``"second"``, the constant (2 (T - 1), T, 2) matrix of the second differences (its second
    half is linear in the waypoints). :func:`_normal_equations` turns them into ``J^T J`` and
    ``J^T r``.
    """
    blocks: dict[str, Tensor] = {}
    jacobians: dict[str, Tensor] = {}
    a, t = traj.shape[:2]
    if config.prior:
        delta = traj - prior
        factor = None if scene.precision_factor is None else scene.precision_factor.transpose(-1, -2)  # ||L^T delta||^2 = delta^T Sigma^-1 delta
        if factor is not None:
            delta = (factor @ delta.unsqueeze(-1)).squeeze(-1)
        blocks["prior"] = (config.prior_weight**0.5) * delta.flatten(1)
        if jacobian:
            eye = torch.eye(2, dtype=traj.dtype, device=traj.device).expand(a, t, 2, 2)
            jacobians["prior"] = (config.prior_weight**0.5) * (eye if factor is None else factor)
    maps = []
    if config.srcm:
        assert scene.seg_probs is not None
        maps.append(("srcm", scene.seg_probs, scene.class_weights, config.srcm_weight))
    if config.drcm and config.drcm_source is DetectionSource.heatmap:
        assert scene.det_map is not None
        maps.append(("drcm", scene.det_map, None, config.drcm_weight))
    for name, risk_map, channel_weights, weight in maps:  # r = sqrt(w max(risk, 0) + eps)
        if jacobian:
            risk, gradient = sample_bev_gradient(risk_map, traj, scene.bev, config.seg_padding, scene.map_index, channel_weights)
        else:
            risk = sample_bev(risk_map, traj, scene.bev, config.seg_padding, scene.map_index, channel_weights)
        r = torch.sqrt((weight * risk).clamp_min(0.0) + config.srcm_epsilon)  # (A, T, 1)
        blocks[name] = r.squeeze(-1)
        if jacobian:
            slope = torch.where(risk > 0, weight / (2.0 * r), torch.zeros_like(r))
            jacobians[name] = slope.unsqueeze(-1) * gradient
    if config.drcm and config.drcm_source is DetectionSource.boxes:
        assert scene.boxes is not None and scene.box_sigma is not None
        dist, gradient = _box_distance(traj, scene.boxes, config.box_distance, gradient=jacobian)  # (A, T, J)
        r = scene.box_sigma.sqrt().unsqueeze(1) * torch.exp(-dist / (2.0 * config.drcm_decay))
        blocks["drcm"] = r.flatten(1)
        if gradient is not None:
            jacobians["drcm"] = (-r / (2.0 * config.drcm_decay)).unsqueeze(-1) * gradient
    if config.smooth:
        path = torch.cat([traj.new_zeros(a, 1, 2), traj], dim=1)  # the ego origin as tau_0
        second = path[:, 2:] - 2.0 * path[:, 1:-1] + path[:, :-2]
        seg = path[:, 1:] - path[:, :-1]  # seg[s] = traj[s] - traj[s - 1]
        norm = torch.sqrt((seg * seg).sum(-1, keepdim=True) + config.tangent_epsilon**2)
        unit = seg / norm
        kappa = unit[:, 1:] - unit[:, :-1]
        curvature_scale, second_scale = config.curvature_weight**0.5, config.second_difference_weight**0.5
        blocks["smooth"] = torch.cat([curvature_scale * kappa.flatten(1), second_scale * second.flatten(1)], dim=-1)
        if jacobian:
            jacobians["curvature"] = curvature_scale * _curvature_jacobian(seg, norm)
            jacobians["second"] = second_scale * _second_difference_matrix(t, traj.dtype, traj.device)
    return blocks, jacobians


def _normal_equations(blocks: dict[str, Tensor], derivatives: dict[str, Tensor], like: Tensor) -> tuple[Tensor, Tensor]:
    """``J^T J`` (A, 2T, 2T) and ``J^T r`` (A, 2T) at (A, T, 2) trajectories ``like`` from
    :func:`_potr_blocks`' residuals and derivatives there, without forming ``J``: the
    waypoint-local rows add a 2 x 2 block per waypoint on the diagonal, the smoothness rows
    their products (the second differences' ``S^T S`` is a constant)."""
    a, t = like.shape[:2]
    n = 2 * t
    if "curvature" in derivatives:
        curvature, second = derivatives["curvature"].flatten(2), derivatives["second"].flatten(1)  # (A, 2(T-1), 2T), (2(T-1), 2T)
        r_curvature, r_second = blocks["smooth"].split([curvature.shape[1], second.shape[0]], dim=-1)
        jtj = torch.baddbmm(second.T @ second, curvature.transpose(1, 2), curvature)
        jtr = (curvature.transpose(1, 2) @ r_curvature.unsqueeze(-1)).squeeze(-1) + r_second @ second
    else:
        jtj, jtr = like.new_zeros(a, n, n), like.new_zeros(a, n)
    local = [name for name in derivatives if name not in ("curvature", "second")]
    if local:
        d = torch.cat([derivatives[name] for name in local], dim=2)  # (A, T, Q, 2)
        r = torch.cat([blocks[name].view(a, t, -1) for name in local], dim=2)  # (A, T, Q), waypoint-major in each block
        jtj.view(a, t, 2, t, 2).diagonal(dim1=1, dim2=3).add_(torch.einsum("atqc,atqd->acdt", d, d))
        jtr = jtr + torch.einsum("atqc,atq->atc", d, r).reshape(a, n)
    return jtj, jtr


def _curvature_jacobian(seg: Tensor, norm: Tensor) -> Tensor:
    """(A, 2 (T - 1), T, 2) Jacobian of the curvature residuals ``kappa`` from their (A, T, 2)
    segments and (A, T, 1) softened lengths.

    ``unit_s = seg_s / n_s`` with ``n_s = sqrt(|seg_s|^2 + eps^2)`` has ``d unit_s / d seg_s =
    M_s = I / n_s - seg_s seg_s^T / n_s^3``, and ``seg_s = tau_s - tau_{s-1}``, so
    ``kappa_i = unit_{i+1} - unit_i`` moves with ``tau_{i+1}`` by ``M_{i+1}``, with ``tau_i``
    by ``-(M_{i+1} + M_i)`` and with ``tau_{i-1}`` by ``M_i``.
    """
    a, t, _ = seg.shape
    m = torch.eye(2, dtype=seg.dtype, device=seg.device) / norm.unsqueeze(-1) - seg.unsqueeze(-1) * seg.unsqueeze(-2) / norm.unsqueeze(-1) ** 3
    m = m.transpose(0, 1)  # (T, A, 2, 2): indexing below puts the waypoint axis first
    jac = seg.new_zeros(a, t - 1, 2, t, 2)
    i = torch.arange(t - 1, device=seg.device)
    jac[:, i, :, i + 1] = m[1:]
    jac[:, i, :, i] = -(m[1:] + m[:-1])
    jac[:, i[1:], :, i[1:] - 1] = m[1:-1]
    return jac.view(a, 2 * (t - 1), t, 2)


@functools.lru_cache(maxsize=8)
def _second_difference_matrix(t: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(2 (T - 1), T, 2) the linear map from T waypoints to the second differences
    ``tau_{i+1} - 2 tau_i + tau_{i-1}`` (``tau_0`` the fixed origin), per coordinate."""
    ones = torch.ones(t - 1, dtype=dtype, device=device)
    band = torch.diag(ones, 1)[: t - 1] - 2.0 * torch.eye(t, dtype=dtype, device=device)[: t - 1] + torch.diag(ones, -1)[: t - 1]
    return torch.einsum("is,cd->icsd", band, torch.eye(2, dtype=dtype, device=device)).reshape(2 * (t - 1), t, 2)


def _candidate_blocks(trajectories: Tensor, prior: Tensor, scene: _Scene, config: RefinementConfig) -> dict[str, Tensor]:
    """:func:`_residual_blocks` of (B, K, T, 2) trajectories and priors, each block (B, K, m_term)."""
    b, k, t, _ = trajectories.shape
    sample = torch.arange(b, device=trajectories.device).repeat_interleave(k)
    blocks = _residual_blocks(trajectories.reshape(b * k, t, 2), prior.reshape(b * k, t, 2), scene.for_problems(sample), config)
    return {name: r.view(b, k, -1) for name, r in blocks.items()}


def _owner_rows(blocks: dict[str, Tensor], t: int, like: Tensor) -> Tensor:
    """(m, T) one-hot: the waypoint each residual of the waypoint-local blocks depends on."""
    eye = torch.eye(t, dtype=like.dtype, device=like.device)
    return torch.cat([eye.repeat_interleave(r.shape[-1] // t, dim=0) for r in blocks.values()])


def _smooth_dependencies(t: int, like: Tensor) -> Tensor:
    """(4 (T - 1), T) bool: smoothness row i (curvature, then second differences) sees waypoints i - 1, i, i + 1."""
    rows = torch.arange(t - 1, device=like.device)
    cols = torch.arange(t, device=like.device)
    window = (cols[None, :] - rows[:, None]).abs() <= 1
    pair = window.repeat_interleave(2, dim=0)
    return torch.cat([pair, pair])


def _banded_fd_jacobian(local: Any, smooth: Any, owner: Tensor | None, t: int, step: float) -> Any:
    """A ``(x (A, 2T), index (A,)) -> (A, m, 2T)`` central-difference Jacobian that exploits the
    sparsity of POTR; ``local`` and ``smooth`` take ``(x, index)`` too.

    The prior, SRCM and DRCM residuals depend on one waypoint each, so moving every waypoint
    along x (then y) at once gives all their derivatives: 4 evaluations of ``local``. A
    smoothness residual sees three consecutive waypoints, so waypoints ``0, 3, 6, ...`` (then
    ``1, 4, ...`` and ``2, 5, ...``) move together: 12 evaluations of ``smooth``. The
    perturbed copies of the A problems are stacked into one batch, so that is one call of
    each (the same arithmetic per element as separate calls). The rows come out in the order
    local, smooth, as the residual vector has them.
    """
    colour = torch.arange(t) % 3

    def central_differences(fn: Any, x: Tensor, index: Tensor, directions: Tensor) -> Tensor:
        """(D, A, m) ``(fn(x + e_d) - fn(x - e_d)) / 2 step`` for the (D, 2T) directions ``e_d``."""
        d, a = directions.shape[0], x.shape[0]
        shifted = torch.cat([x[None] + directions[:, None], x[None] - directions[:, None]]).reshape(2 * d * a, -1)
        r = fn(shifted, index.repeat(2 * d)).view(2, d, a, -1)
        return (r[0] - r[1]) / (2.0 * step)

    def jacobian(x: Tensor, index: Tensor) -> Tensor:
        parts = []
        if local is not None:
            assert owner is not None
            axes = torch.zeros(2, t, 2, dtype=x.dtype, device=x.device)
            axes[0, :, 0] = axes[1, :, 1] = step  # every waypoint along x, then along y
            diffs = central_differences(local, x, index, axes.flatten(1)).permute(1, 0, 2)  # (A, axis, m_local)
            parts.append(torch.einsum("pam,mi->pmia", diffs, owner).flatten(2))
        if smooth is not None:
            deps = _smooth_dependencies(t, x)
            groups = torch.zeros(3, 2, t, 2, dtype=x.dtype, device=x.device)
            for c in range(3):
                for axis in range(2):
                    groups[c, axis, colour == c, axis] = step
            by_group = central_differences(smooth, x, index, groups.flatten(2).flatten(0, 1))  # (colour * axis, A, m)
            by_group = by_group.permute(1, 0, 2).reshape(x.shape[0], 3, 2, -1)  # (A, colour, axis, m_smooth)
            # waypoint i's column is its colour's difference, kept on the rows whose window holds i
            per_waypoint = by_group[:, colour.to(x.device)] * deps.T.to(x.dtype)[None, :, None, :]  # (A, T, 2, m)
            parts.append(per_waypoint.permute(0, 3, 1, 2).reshape(x.shape[0], -1, 2 * t))
        return torch.cat(parts, dim=1)

    return jacobian


def _cost_from_blocks(blocks: dict[str, Tensor], config: RefinementConfig, like: Tensor) -> PotrCost:
    zero = like.new_zeros(like.shape[:2])
    terms = {name: (r * r).sum(-1) for name, r in blocks.items()}
    if "srcm" in terms:
        terms["srcm"] = terms["srcm"] - config.srcm_epsilon * blocks["srcm"].shape[-1]
    if "drcm" in terms and config.drcm_source is DetectionSource.heatmap:
        terms["drcm"] = terms["drcm"] - config.srcm_epsilon * blocks["drcm"].shape[-1]
    parts = {name: terms.get(name, zero) for name in ("prior", "srcm", "drcm", "smooth")}
    return PotrCost(total=sum(parts.values(), zero), **parts)


def _prior_for(source: PriorSource, candidates: Tensor, prior: Tensor | None) -> Tensor:
    if source is PriorSource.candidate:
        return candidates
    if prior is None or prior.shape != candidates.shape[:1] + candidates.shape[2:]:
        raise ValueError(f"a given prior must be (B, T, 2) = {tuple(candidates.shape[:1] + candidates.shape[2:])}")
    return prior.to(candidates.dtype).unsqueeze(1).expand_as(candidates)


def _check_candidates(candidates: Tensor) -> None:
    if candidates.dim() != 4 or candidates.shape[-1] != 2:
        raise ValueError(f"candidates must be (B, K, T, 2), got {tuple(candidates.shape)}")


def potr_residuals(
    trajectories: Tensor,
    prior: Tensor,
    seg_probs: Tensor | None,
    boxes: Tensor | None,
    box_mask: Tensor | None,
    bev: BevGridSpec,
    config: RefinementConfig,
    *,
    prior_covariance: Tensor | None = None,
    det_heatmap: Tensor | None = None,
    box_weights: Tensor | None = None,
) -> Tensor:
    """(B, K, m) the POTR residual vector of (B, K, T, 2) trajectories against (B, K, T, 2) priors.

    ``||r||^2`` is ``Gamma`` plus ``srcm_epsilon`` per SRCM residual; blocks in the order prior
    (2T), SRCM (T), DRCM (T * J, or T for the heatmap), smooth (4 (T - 1)), switched-off terms
    left out. Arguments as in :func:`refine_candidates`.
    """
    _check_candidates(trajectories)
    scene = _prepare_scene(seg_probs, boxes, box_mask, bev, config, trajectories.shape[0], trajectories, prior_covariance, det_heatmap, box_weights)
    return torch.cat(list(_candidate_blocks(trajectories, prior, scene, config).values()), dim=-1)


def potr_cost(
    trajectories: Tensor,
    prior: Tensor,
    seg_probs: Tensor | None,
    boxes: Tensor | None,
    box_mask: Tensor | None,
    bev: BevGridSpec,
    config: RefinementConfig,
    *,
    prior_covariance: Tensor | None = None,
    det_heatmap: Tensor | None = None,
    box_weights: Tensor | None = None,
) -> PotrCost:
    """``Gamma`` and its terms for (B, K, T, 2) trajectories against (B, K, T, 2) priors, each (B, K).

    Examples
    --------
    >>> traj = torch.tensor([[[[1.0, 0.0], [2.0, 0.0], [3.0, 0.5]]]])  # B = K = 1, T = 3
    >>> config = RefinementConfig(srcm=False, drcm=False)
    >>> cost = potr_cost(traj, torch.zeros_like(traj), None, None, None, BevGridSpec(), config)
    >>> round(float(cost.prior), 4), round(float(cost.smooth), 4)  # 1 + 4 + 9.25; 0.1 (0.2111 + 0.25)
    (14.25, 0.0461)
    """
    _check_candidates(trajectories)
    scene = _prepare_scene(seg_probs, boxes, box_mask, bev, config, trajectories.shape[0], trajectories, prior_covariance, det_heatmap, box_weights)
    return _cost_from_blocks(_candidate_blocks(trajectories, prior, scene, config), config, trajectories)


def refine_candidates(
    candidates: Tensor,
    prior: Tensor | None,
    seg_probs: Tensor | None,
    boxes: Tensor | None,
    box_mask: Tensor | None,
    bev: BevGridSpec,
    config: RefinementConfig,
    *,
    prior_covariance: Tensor | None = None,
    det_heatmap: Tensor | None = None,
    box_weights: Tensor | None = None,
) -> RefinementResult:
    """Refine every candidate with LM on ``Gamma``, score them, pick the best.

    Parameters
    ----------
    candidates
        (B, K, T, 2) DFM candidates (metres, ego frame), in denoising order.
    prior
        (B, T, 2) the planner's trajectory (in CMMI the final DFM state ``candidates[:, -1]``);
        used where ``refine_prior`` / ``score_prior`` is ``"given"``, may be None otherwise.
    seg_probs
        (B, C, H, W) predicted BEV class probabilities on ``bev``, channels as
        ``config.seg_classes`` (needed when ``config.srcm``).
    boxes, box_mask
        (B, J, 7) predicted boxes ``(x, y, z, l, w, h, yaw)`` in the ego frame and (B, J) bool
        validity (None = all valid); needed when ``config.drcm`` reads boxes.
    bev
        The grid of ``seg_probs`` and ``det_heatmap``.
    config
        Terms, weights and solver settings.
    prior_covariance
        (T, 2, 2) or (B, T, 2, 2) covariance ``Sigma_i`` of the prior (None = identity).
    det_heatmap
        (B, 1, H, W) obstacle heatmap for ``drcm_source="heatmap"``.
    box_weights
        (B, J) per-box ``sigma_j`` factors (None = 1).

    Returns
    -------
    RefinementResult

    Examples
    --------
    >>> cands = torch.tensor([[[[3.0, 0.0], [6.0, 0.5], [9.0, 0.0]], [[3.0, 0.0], [6.0, 2.0], [9.0, 0.0]]]])
    >>> box = torch.tensor([[[6.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]]])  # a car on the first candidate's path
    >>> config = RefinementConfig(srcm=False, drcm_weight=10.0, drcm_decay=1.0)
    >>> out = refine_candidates(cands, None, None, box, None, BevGridSpec(), config)
    >>> out.refined.shape, out.best_index.tolist()
    (torch.Size([1, 2, 3, 2]), [1])
    >>> bool(box_distance(out.refined[:, 0], box).min() > box_distance(cands[:, 0], box).min())  # pushed out
    True
    """
    _check_candidates(candidates)
    b, k, t, _ = candidates.shape
    scene = _prepare_scene(seg_probs, boxes, box_mask, bev, config, b, candidates, prior_covariance, det_heatmap, box_weights)
    anchor = _prior_for(config.refine_prior, candidates, prior)

    anchors = anchor.reshape(b * k, t, 2)
    taken: dict[str, Any] = {}

    def scene_of(index: Tensor) -> _Scene:
        """The scene of problems ``index`` (candidate ``index % K`` of sample ``index // K``): LM
        keeps one index tensor while its working set is unchanged, and the finite differences call
        the residuals several times on it, so the scene is taken once per index set."""
        if taken.get("index") is not index:
            taken["index"], taken["scene"] = index, scene.for_problems(index // k)
        return taken["scene"]

    def residuals_for(part: RefinementConfig) -> Any:
        """``(x (A, 2T), index (A,)) -> (A, m)``: the residuals of problems ``index`` with ``part``'s terms."""

        def fn(x: Tensor, index: Tensor) -> Tensor:
            blocks = _residual_blocks(x.view(-1, t, 2), anchors[index], scene_of(index), part)
            return torch.cat(list(blocks.values()), dim=-1)

        return fn

    jacobian: Any = JacobianMethod.autograd  # unused when the analytic normal equations are given
    normal_equations: Any = None
    if config.jacobian is RefinementJacobian.analytic:

        def normal_equations(x: Tensor, index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            traj = x.view(-1, t, 2)
            blocks, derivatives = _potr_blocks(traj, anchors[index], scene_of(index), config, jacobian=True)
            return (torch.cat(list(blocks.values()), dim=-1), *_normal_equations(blocks, derivatives, traj))

    elif config.jacobian is RefinementJacobian.banded_finite_difference:
        local_config = dataclasses.replace(config, smooth=False)
        smooth_config = dataclasses.replace(config, prior=False, srcm=False, drcm=False)
        has_local = config.prior or config.srcm or config.drcm
        owner = _owner_rows(_candidate_blocks(candidates[:1, :1], anchor[:1, :1], scene, local_config), t, candidates) if has_local else None
        jacobian = _banded_fd_jacobian(
            residuals_for(local_config) if has_local else None, residuals_for(smooth_config) if config.smooth else None, owner, t, config.fd_step
        )
    else:
        jacobian = JacobianMethod(config.jacobian.value)
    solution = levenberg_marquardt(
        residuals_for(config),
        candidates.detach().reshape(b * k, t * 2),
        jacobian=jacobian,
        max_iterations=config.iterations,
        ftol=max(config.ftol, 10.0 * torch.finfo(candidates.dtype).eps),
        damping=config.damping,
        damping_mode=config.damping_mode,
        fd_step=config.fd_step,
        indexed=True,
        normal_equations=normal_equations,
        bounds=config.waypoint_range,
    )
    refined = solution.x.view(b, k, t, 2)
    with torch.no_grad():
        terms = _cost_from_blocks(_candidate_blocks(refined, _prior_for(config.score_prior, candidates, prior), scene, config), config, refined)
    score = torch.exp(-terms.total)
    best_index = terms.total.argmin(-1)  # = argmax of exp(-cost), without underflow ties
    best = refined[torch.arange(b, device=refined.device), best_index]
    return RefinementResult(
        refined=refined,
        cost=terms.total,
        score=score,
        best=best,
        best_index=best_index,
        terms=terms,
        iterations=solution.iterations.view(b, k),
        converged=solution.converged.view(b, k),
    )
