"""Lift-Splat-Shoot camera-to-BEV transform: BEVFusion's camera branch (the ``bevfusion`` ablation).

Philion & Fidler's LSS as BEVFusion's ``LSSTransform`` uses it (Liu et al., ICRA 2023):

1. **lift**: a 1x1 conv predicts, per image-feature pixel, logits over ``D`` depth bins and
   ``C`` context channels; the softmax over the bins is a categorical depth distribution
   ``alpha`` (B, D, H, W), and the outer product ``alpha[d] * context`` gives a feature per
   frustum point (B, C, D, H, W);
2. **unproject**: the frustum point of feature pixel ``(r, c)`` at bin ``d`` sits at the image
   pixel ``(u, v)`` of the centre of the patch the feature summarises and at depth ``z_d``
   (distance along the optical axis); ``p_camera = z_d K^-1 (u, v, 1)`` and
   ``p_ego = R p_camera + t`` with the camera-to-ego pose ``[R | t]``;
3. **splat**: every frustum point's feature is summed into the BEV cell containing its ego
   ``(x, y)`` (BEVFusion's ``bev_pool`` is a sum as well); points outside the grid or outside the
   height range ``(z_min, z_max)`` are dropped (BEVFusion's single ``zbound`` cell).

Frames and layouts: the camera frame is OpenCV's (x right, y down, z forward; pixel
coordinates integer at pixel centres, as :class:`cmmi_bench.core.schema.SensorRef` intrinsics). The
ego frame: rear axle, x forward, y left, z up, metres. The BEV grid is the LiDAR BEV feature
map's: ``cells`` per side over ``[-bev_range, bev_range)``, row along +x, column along +y
(:mod:`cmmi_bench.models.data`).

Where this departs from BEVFusion: depths are bin centres ``min + (k + 1/2) step`` (BEVFusion
uses the bin starts ``arange(min, max, step)``); the splat lands directly on the LiDAR feature
map's grid (BEVFusion splats at twice that resolution and downsamples with strided convs; its
``downsample=1`` setting is this one); one front camera without image augmentation, so no
post-resize/crop transform is undone.

Examples
--------
>>> import torch
>>> depths = depth_bin_centres((1.0, 5.0, 1.0))
>>> depths.tolist()
[1.5, 2.5, 3.5, 4.5]
>>> frustum_pixels((2, 2), (8, 8), depths).shape
torch.Size([4, 2, 2, 3])
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from cmmi_bench.models.config import ModelConfig


def depth_bin_centres(depth: tuple[float, float, float]) -> Tensor:
    """(D,) float32 centres of the depth bins ``(min, max, step)`` (metres along the optical axis).

    Examples
    --------
    >>> depth_bin_centres((1.0, 2.0, 0.5)).tolist()
    [1.25, 1.75]
    """
    low, high, step = depth
    bins = int(round((high - low) / step))
    return low + (torch.arange(bins, dtype=torch.float32) + 0.5) * step


def frustum_pixels(feature_size: tuple[int, int], image_size: tuple[int, int], depths: Tensor) -> Tensor:
    """The frustum in image coordinates: (D, H, W, 3) ``(u, v, z)`` per depth bin and feature pixel.

    Feature pixel ``(r, c)`` of an (H, W) map over an ``image_size`` (height, width) image
    summarises the image patch of ``stride = image / feature`` pixels starting at
    ``(r stride, c stride)``; its frustum points sit at the patch centre
    ``u = (c + 1/2) stride_w - 1/2``, ``v = (r + 1/2) stride_h - 1/2`` (pixel coordinates are
    integer at pixel centres), depth ``z = depths[d]`` metres.

    Examples
    --------
    >>> frustum_pixels((1, 2), (4, 8), torch.tensor([3.0]))[0].tolist()
    [[[1.5, 1.5, 3.0], [5.5, 1.5, 3.0]]]
    """
    (h, w), (image_h, image_w) = feature_size, image_size
    u = (torch.arange(w, dtype=torch.float32) + 0.5) * (image_w / w) - 0.5
    v = (torch.arange(h, dtype=torch.float32) + 0.5) * (image_h / h) - 0.5
    d = depths.to(torch.float32)
    z, vv, uu = torch.meshgrid(d, v, u, indexing="ij")
    return torch.stack([uu, vv, z], -1)


def unproject(frustum: Tensor, intrinsics: Tensor, camera_to_ego: Tensor) -> Tensor:
    """Frustum points to the ego frame.

    Parameters
    ----------
    frustum
        (D, H, W, 3) ``(u, v, z)``: pixel coordinates and depth along the optical axis (metres).
    intrinsics
        (B, 3, 3) pinhole ``K`` of the image the frustum's pixels refer to.
    camera_to_ego
        (B, 4, 4) camera-frame (OpenCV) to ego-frame transform.

    Returns
    -------
    (B, D, H, W, 3) ego-frame points ``R z K^-1 (u, v, 1) + t``, metres.

    Examples
    --------
    >>> k = torch.tensor([[[10.0, 0, 5], [0, 10.0, 5], [0, 0, 1]]])
    >>> unproject(torch.tensor([[[[5.0, 5.0, 2.0]]]]), k, torch.eye(4)[None])[0, 0, 0, 0].tolist()
    [0.0, 0.0, 2.0]
    """
    uv1 = torch.cat([frustum[..., :2], torch.ones_like(frustum[..., :1])], -1) * frustum[..., 2:3]  # (D, H, W, 3)
    # one (B, 3, 3) matrix R K^-1 per camera, applied to every frustum point
    combined = camera_to_ego[:, :3, :3] @ torch.linalg.inv(intrinsics)
    points = torch.einsum("bij,dhwj->bdhwi", combined, uv1.to(combined.dtype))
    return points + camera_to_ego[:, None, None, None, :3, 3]


def splat(
    features: Tensor, points: Tensor, *, bev_range: float, cells: int, height_range: tuple[float, float]
) -> Tensor:
    """Sum-pool frustum features into the BEV cells their ego points fall in.

    Parameters
    ----------
    features
        (B, C, D, H, W) feature of each frustum point.
    points
        (B, D, H, W, 3) ego-frame position of each frustum point, metres.
    bev_range, cells
        The square grid: ``cells`` per side over ``[-bev_range, bev_range)`` in x and y; cell
        ``(i, j)`` covers ``x in [-bev_range + i cell, ...)``, ``y in [-bev_range + j cell, ...)``.
    height_range
        ``(z_min, z_max)``: points with ``z`` outside ``[z_min, z_max)`` are dropped.

    Returns
    -------
    (B, C, cells, cells) BEV map, row along +x, column along +y; cells nothing lands in are 0.

    Examples
    --------
    >>> f = torch.ones(1, 1, 1, 1, 1)
    >>> grid = splat(f, torch.tensor([[[[[0.5, -1.5, 0.0]]]]]), bev_range=2.0, cells=2, height_range=(-1.0, 1.0))
    >>> grid[0, 0].tolist()  # x = 0.5 -> row 1, y = -1.5 -> column 0
    [[0.0, 0.0], [1.0, 0.0]]
    """
    b, c = features.shape[:2]
    cell = 2.0 * bev_range / cells
    row = torch.floor((points[..., 0] + bev_range) / cell)
    col = torch.floor((points[..., 1] + bev_range) / cell)
    z = points[..., 2]
    inside = (row >= 0) & (row < cells) & (col >= 0) & (col < cells) & (z >= height_range[0]) & (z < height_range[1])
    batch = torch.arange(b, device=points.device).view(b, 1, 1, 1)
    index = batch * cells * cells + row.clamp(0, cells - 1).long() * cells + col.clamp(0, cells - 1).long()
    index = torch.where(inside, index, torch.full_like(index, b * cells * cells)).reshape(
        -1
    )  # dropped points: a dump cell
    flat = features.permute(0, 2, 3, 4, 1).reshape(-1, c)
    total = torch.zeros(b * cells * cells + 1, c, dtype=features.dtype, device=features.device).index_add(
        0, index, flat
    )
    return total[:-1].view(b, cells, cells, c).permute(0, 3, 1, 2).contiguous()


class LiftSplat(nn.Module):
    """Image feature map + calibration -> camera BEV map on the LiDAR BEV feature grid.

    Parameters
    ----------
    config
        ``camera_depth`` (bins), ``camera_bev_channels`` (C), ``camera_height_range``,
        ``image_size`` (the resized image the intrinsics refer to), ``bev_range`` and
        ``feature_cells`` (the grid).
    in_channels
        Channels of the image feature map.

    Examples
    --------
    >>> from cmmi_bench.models.config import preset
    >>> cfg = preset("tiny")
    >>> lift = LiftSplat(cfg, cfg.dim)
    >>> k = torch.tensor([[[40.0, 0, 31.5], [0, 40.0, 31.5], [0, 0, 1]]])
    >>> to_ego = torch.tensor([[[0.0, 0, 1, 1.7], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]]])
    >>> lift(torch.randn(1, cfg.dim, 4, 4), k, to_ego).shape
    torch.Size([1, 16, 32, 32])
    """

    depths: Tensor  # (D,) depth bin centres, m (a buffer)

    def __init__(self, config: ModelConfig, in_channels: int) -> None:
        super().__init__()
        self.bins = config.depth_bins
        self.channels = config.camera_bev_channels
        self.image_size = (config.image_size, config.image_size)
        self.bev_range = config.bev_range
        self.cells = config.feature_cells
        self.height_range = config.camera_height_range
        self.depth_net = nn.Conv2d(in_channels, self.bins + self.channels, 1)
        self.register_buffer("depths", depth_bin_centres(config.camera_depth), persistent=False)

    def depth_and_context(self, feature_map: Tensor) -> tuple[Tensor, Tensor]:
        """(B, D, H, W) depth distribution (softmax over the bins) and (B, C, H, W) context."""
        logits = self.depth_net(feature_map)
        return logits[:, : self.bins].softmax(1), logits[:, self.bins :]

    def forward(
        self, feature_map: Tensor, intrinsics: Tensor, camera_to_ego: Tensor, valid: Tensor | None = None
    ) -> Tensor:
        """Lift, unproject and splat.

        Parameters
        ----------
        feature_map
            (B, Cin, H, W) image features of the ``image_size`` x ``image_size`` image.
        intrinsics
            (B, 3, 3) ``K`` of that (resized) image, pixels.
        camera_to_ego
            (B, 4, 4) camera (OpenCV) to ego transform.
        valid
            (B,) bool: samples without a calibrated camera get an all-zero camera BEV (None: all valid).

        Returns
        -------
        (B, C, F, F) camera BEV map on the LiDAR BEV feature grid.
        """
        depth, context = self.depth_and_context(feature_map)
        features = depth[:, None] * context[:, :, None]  # (B, C, D, H, W): the outer product
        feature_size = (feature_map.shape[-2], feature_map.shape[-1])
        frustum = frustum_pixels(feature_size, self.image_size, self.depths).to(feature_map.device)
        points = unproject(frustum, intrinsics.to(torch.float32), camera_to_ego.to(torch.float32))
        bev = splat(
            features,
            points.to(features.dtype),
            bev_range=self.bev_range,
            cells=self.cells,
            height_range=self.height_range,
        )
        if valid is not None:
            bev = bev * valid.to(bev.dtype).view(-1, 1, 1, 1)
        return bev
