"""The multi-trajectory planner: discrete flow matching over 16 numeric waypoint tokens.

The backbone reads the context tokens [V^, B^, T, E] and the current waypoint tokens x_t
(x1, y1, ..., x8, y8 in metres, ego rear-axle frame, through
:class:`~cmmi_bench.models.tokenizer.WaypointTokenizer`) and returns the posterior
p_{1|t}(. | x_t, Z) over the numeric tokens (20,001 in the paper preset) at each of the 16 positions.

Token embeddings are a function of the token's **value** (Fourier features of the metres
through an MLP), tied between input and output (logits = h . e(v), like a tied language-model
head): neighbouring values get neighbouring embeddings, which is what the metric-induced path
assumes and what lets a small model learn a 20,001-way output from a few hundred samples. (No
1/sqrt(D) on the logits: with it, overfitting 16 synthetic samples with the tiny preset, 150
steps left the posterior cross-entropy at 3.3 instead of 2.7 and the sampled plans 6.3 m off
(ADE) instead of 4.4 m.)

Training (:meth:`DFMPlanner.losses`) follows the CMMI code's differentiable proxy of K
sequential CTMC steps: K sorted times t_1 < ... < t_K, x_t^k ~ p_t(. | x1) for each, the
posterior cross-entropy at every k (the DFM objective), and L_plan (match - diversity +
monotone consistency, :func:`~cmmi_bench.models.dfm.posterior_planning_loss`) on the K
candidates' posteriors: match and consistency on each posterior's expected distance to the
target, diversity on the soft-decoded candidates (``plan_loss="public"``: the CMMI code's own
form, :func:`~cmmi_bench.models.dfm.planning_proxy_loss`, whose match is the smallest of the K
posterior cross-entropies). Inference (:meth:`DFMPlanner.sample`) runs M2's CTMC Euler sampler
and keeps every intermediate state as a candidate (K = steps).

Examples
--------
>>> import torch
>>> headings_from_waypoints(torch.tensor([[[1.0, 0.0], [2.0, 1.0]]])).tolist()
[[0.0, 0.7853981852531433]]
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypedDict

import torch
from torch import Tensor, nn

from cmmi_bench.core.schema import FUTURE_STEPS
from cmmi_bench.models.backbone import build_backbone
from cmmi_bench.models.choices import PlanLossForm
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.dfm import (
    MetricPath,
    ctmc_euler_sample,
    dfm_loss,
    planning_proxy_loss,
    posterior_planning_loss,
    sequence_to_waypoints,
    sorted_training_times,
    waypoints_to_sequence,
)
from cmmi_bench.models.tokenizer import WaypointTokenizer

#: 8 waypoints x (x, y).
WAYPOINT_TOKENS = 2 * FUTURE_STEPS
_FREQUENCIES = 16
#: Training times are drawn in [0, T_MAX) (beta_t diverges at t = 1; WAM-Flow: 1 - 0.001).
T_MAX = 0.999


def headings_from_waypoints(xy: Tensor, min_step: float = 0.1) -> Tensor:
    """(..., T, 2) waypoints (ego frame, metres; the current pose is the origin) -> (..., T) heading, rad.

    The heading of waypoint i is the direction of the segment from waypoint i-1 (the origin for
    i = 0); steps shorter than ``min_step`` metres keep the previous heading (0 before the first).
    """
    prev = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], -2)
    d = xy - prev
    heading = torch.atan2(d[..., 1], d[..., 0])
    moving = d.norm(dim=-1) >= min_step
    out = []
    last = torch.zeros_like(heading[..., 0])
    for i in range(xy.shape[-2]):
        last = torch.where(moving[..., i], heading[..., i], last)
        out.append(last)
    return torch.stack(out, -1)


class ValueEmbedding(nn.Module):
    """Metres -> (..., D): Fourier features of v / 100 at 16 octaves (down to the 0.01 m
    resolution), through an MLP."""

    freq: Tensor  # (16,) angular frequencies pi 2^i, i = 0 .. 15 (a buffer)

    def __init__(self, dim: int, scale: float = 100.0) -> None:
        super().__init__()
        self.scale = scale
        self.register_buffer("freq", math.pi * 2.0 ** torch.arange(_FREQUENCIES, dtype=torch.float32), persistent=False)
        self.mlp = nn.Sequential(nn.Linear(2 * _FREQUENCIES + 1, dim), nn.GELU(), nn.Linear(dim, dim))

    def forward(self, value: Tensor) -> Tensor:
        v = (value / self.scale)[..., None]
        embedded: Tensor = self.mlp(torch.cat([v, torch.sin(v * self.freq), torch.cos(v * self.freq)], -1))
        return embedded


class _PlanTerms(TypedDict):
    """The L_plan options from the model config, the same for either loss form."""

    diversity_weight: float
    consistency_weight: float
    diversity: str
    diversity_cap: float | None


@dataclass(frozen=True)
class PlannerLosses:
    """Scalar tensors: ``dfm`` posterior cross-entropy, ``plan`` = L_plan total and its parts."""

    dfm: Tensor
    plan: Tensor
    match: Tensor
    diversity: Tensor
    consistency: Tensor


@dataclass(frozen=True)
class PlannerSamples:
    """``candidates`` (B, K, 8, 2) waypoints in the ego rear-axle frame, metres, in denoising
    order; ``covariance`` (B, K, 8, 2, 2) m^2, the DFM posterior's covariance of each waypoint
    (:meth:`DFMPlanner.sample_with_covariance`)."""

    candidates: Tensor
    covariance: Tensor


class DFMPlanner(nn.Module):
    """Discrete-flow-matching waypoint planner over a context of (B, N, D) tokens."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.tokenizer = WaypointTokenizer(config.token_low, config.token_high, config.token_resolution)
        self.path = MetricPath(self.tokenizer)
        self.backbone = build_backbone(config)
        d = config.dim
        self.value = ValueEmbedding(d)
        self.slot = nn.Parameter(torch.zeros(1, WAYPOINT_TOKENS, d))
        nn.init.normal_(self.slot, std=0.02)
        self.time = nn.Sequential(nn.Linear(1, d), nn.GELU(), nn.Linear(d, d))
        self.out = nn.Linear(d, d)

    def logits(self, context: Tensor, context_mask: Tensor, x_t: Tensor, t: Tensor) -> Tensor:
        """Posterior logits (B, 16, V) given x_t (B, 16) long token ids and t (B,)."""
        values = self.tokenizer.values(device=context.device)
        table: Tensor = self.value(values)  # (V, D)
        queries = table[x_t] + self.slot + self.time(t[:, None, None].expand(-1, 1, 1))
        h: Tensor = self.out(self.backbone(context, context_mask, queries))
        return h @ table.T

    def losses(
        self,
        context: Tensor,
        context_mask: Tensor,
        target_xy: Tensor,
        valid: Tensor,
        generator: torch.Generator | None = None,
    ) -> PlannerLosses:
        """DFM cross-entropy and L_plan on K = ``config.steps`` candidates at sorted times.

        ``target_xy`` (B, 8, 2) metres, ego frame; ``valid`` (B, 8) bool (invalid waypoints are
        excluded from both losses).
        """
        cfg = self.config
        b, k = target_xy.shape[0], cfg.steps
        x1 = self.tokenizer.encode(waypoints_to_sequence(target_xy))
        token_mask = valid.repeat_interleave(2, dim=1)
        times = sorted_training_times(
            b, k, generator=generator, device=_gen_device(generator, context), t_max=T_MAX
        ).to(context.device)
        ce, logits = [], []
        for i in range(k):
            t = times[:, i]
            logits.append(self.logits(context, context_mask, self.path.sample_xt(x1, t, generator=generator), t))
            ce.append(dfm_loss(logits[-1], x1, token_mask))
        terms: _PlanTerms = {
            "diversity_weight": cfg.diversity_weight,
            "consistency_weight": cfg.consistency_weight,
            "diversity": cfg.diversity_reduction,
            "diversity_cap": cfg.diversity_cap,
        }
        if PlanLossForm(cfg.plan_loss) is PlanLossForm.public:
            plan = planning_proxy_loss(torch.stack(logits, 1), x1, self.tokenizer, valid, **terms)
        else:
            plan = posterior_planning_loss(torch.stack(logits, 1), target_xy, self.tokenizer, valid, **terms)
        return PlannerLosses(torch.stack(ce).mean(), plan.total, plan.match, plan.diversity, plan.consistency)

    @torch.no_grad()
    def sample(
        self, context: Tensor, context_mask: Tensor, steps: int, generator: torch.Generator | None = None
    ) -> Tensor:
        """(B, K = steps, 8, 2) candidate waypoints (metres, ego frame), every intermediate CTMC state decoded."""
        return self.sample_with_covariance(context, context_mask, steps, generator).candidates

    @torch.no_grad()
    def sample_with_covariance(
        self, context: Tensor, context_mask: Tensor, steps: int, generator: torch.Generator | None = None
    ) -> PlannerSamples:
        """The K = ``steps`` candidates of :meth:`sample` and the covariance of each candidate's waypoints.

        POTR's Mahalanobis prior (paper: "the trajectory distribution generated by Discrete Flow
        Matching as an optimization prior") needs a ``Sigma_i`` per waypoint. The planner's
        distribution over the final trajectory at step k is its posterior ``p_{1|t_k}``, which
        factorises over the 16 tokens, so ``Sigma_i = diag(Var x_i, Var y_i)`` of the posterior
        step k drew ``x1_hat`` from (the state it moved candidate k towards; the last candidate
        is a draw from it), plus ``resolution^2 / 12``, the variance of a value known only to
        its token's cell, so that a posterior that is a delta on one token still gives a finite
        precision.
        """
        b = context.shape[0]
        x0 = torch.randint(
            0,
            self.tokenizer.num_tokens,
            (b, WAYPOINT_TOKENS),
            generator=generator,
            device=_gen_device(generator, context),
        ).to(context.device)

        def posterior(x_t: Tensor, t: Tensor) -> Tensor:
            return torch.softmax(self.logits(context, context_mask, x_t, t), -1)

        out = ctmc_euler_sample(
            posterior, x0, self.path, steps, generator=generator, temperature=self.config.sample_temperature
        )
        candidates = torch.stack([sequence_to_waypoints(self.tokenizer.decode(s)) for s in out.states], 1)
        variance = (
            sequence_to_waypoints(torch.stack(out.variance, 1)) + self.tokenizer.resolution**2 / 12.0
        )  # (B, K, 8, 2)
        return PlannerSamples(candidates, torch.diag_embed(variance))


def _gen_device(generator: torch.Generator | None, like: Tensor) -> torch.device:
    """Where random numbers are drawn: the generator's device (CPU generators give the same
    numbers on every machine), else the tensor's."""
    return generator.device if generator is not None else like.device
