"""Planning baselines measured the same way as CMMI: constant velocity and an ego-status MLP.

(The third baseline, ``dfm``, is the WAM-Flow-style configuration of
:class:`cmmi_bench.models.cmmi.CMMIModel`: camera + prompt + ego tokens into the DFM planner,
no LiDAR, no AGOT/DCMT, no POTR; see :mod:`cmmi_bench.models.registry`.)

Examples
--------
>>> import torch
>>> constant_velocity(torch.tensor([[10.0, 0.0, 0, 0, 0, 1, 0, 0]]))[0, :2].tolist()
[[5.0, 0.0, 0.0], [10.0, 0.0, 0.0]]
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cmmi_bench.core.schema import FUTURE_STEPS, FUTURE_TIMES_S
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.data import EGO_FEATURES


def constant_velocity(ego: Tensor) -> Tensor:
    """(B, 8) ego status (:func:`cmmi_bench.models.data.ego_status`) -> (B, 8, 3) poses at
    ``FUTURE_TIMES_S`` keeping the current ego-frame velocity (vx, vy): x = vx t, y = vy t,
    heading = atan2(vy, vx) (0 when standing still)."""
    t = torch.as_tensor(FUTURE_TIMES_S, dtype=ego.dtype, device=ego.device)
    v = ego[:, :2]
    heading = torch.where(v.norm(dim=-1) > 1e-3, torch.atan2(v[:, 1], v[:, 0]), torch.zeros_like(v[:, 0]))
    xy = v[:, None, :] * t[None, :, None]
    return torch.cat([xy, heading[:, None, None].expand(-1, FUTURE_STEPS, 1)], -1)


class EgoMLP(nn.Module):
    """Ego status only (velocity, acceleration, command) -> 8 waypoints (x, y) by an MLP; L1 loss."""

    def __init__(self, config: ModelConfig, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(EGO_FEATURES, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, 2 * FUTURE_STEPS),
        )

    def forward(self, ego: Tensor) -> Tensor:
        """(B, 8) -> (B, 8, 2) waypoints, metres, ego frame (scaled by 10 m so outputs start O(1))."""
        features = torch.cat([ego[:, :2] / 10.0, ego[:, 2:4] / 3.0, ego[:, 4:]], -1)
        flat: Tensor = self.net(features)  # (B, 2 * 8)
        return 10.0 * flat.view(-1, FUTURE_STEPS, 2)

    def loss(self, ego: Tensor, target_xy: Tensor, valid: Tensor) -> Tensor:
        """Mean L1 over the valid waypoints."""
        m = valid[..., None].float()
        return (F.l1_loss(self(ego), target_xy, reduction="none") * m).sum() / (2 * m.sum()).clamp(min=1.0)
