"""Discrete flow matching over waypoint tokens: the metric-induced path, the CTMC Euler sampler, the losses.

The planner predicts the ``L = 2T`` number tokens ``x1, y1, x2, y2, ...`` of a trajectory
(:func:`sequence_to_waypoints` undoes the interleaving). Following the paper (multi-trajectory
planning section) and the FUDOKI/WAM-Flow code it builds on (Shaul et al., ICLR 2025):

* **Path.** ``p_t(x | x1) = softmax_x(-beta_t d(x, x1))`` independently per token, with
  ``beta_t = c (t / (1 - t))**a`` (``a = 0.9``, ``c = 3``): uniform at ``t = 0``, a delta on
  ``x1`` as ``t -> 1`` (:class:`MetricPath`).
* **Velocity.** The kinetic-optimal rate from the current token ``z`` to ``x`` is
  ``u_t(x, z | x1) = p_t(x | x1) * beta_dot_t * relu(d(z, x1) - d(x, x1))``: only jumps to
  tokens closer to ``x1``.
* **Sampler.** :func:`ctmc_euler_sample` draws ``x1_hat ~ p_{1|t}(. | x_t)`` from the model's
  posterior, jumps with probability ``1 - exp(-sum_x U(x))`` to ``x ~ U``, and sets
  ``x_t = x1_hat`` on the last step; every intermediate state is returned (CMMI's K candidates).
  ``U`` is the rate integrated over the step, ``U(x) = p_t(x | x1_hat) (beta_{t+h} - beta_t)
  relu(d(z, x1_hat) - d(x, x1_hat))``: the schedule factor ``beta_dot`` is integrated exactly
  and the rest is frozen at ``t`` (first order, as Euler). FUDOKI/WAM-Flow/CMMI use ``h
  beta_dot_t`` instead, and with ``a < 1`` ``beta_dot`` diverges at ``t = 0`` (integrably), which
  they take as 0: their first step never jumps, so CMMI's first candidate is the uniform noise
  ``x0`` over the whole token range (+-100 m), a candidate that carries no information. Here
  the first step integrates ``beta`` from 0 to ``h``, and every kept state has moved towards
  the posterior.
* **Losses.** :func:`dfm_loss` (the posterior cross-entropy WAM-Flow trains with),
  :func:`planning_loss` (the paper's ``L_plan`` = match - diversity + monotone consistency over
  decoded candidates), :func:`posterior_planning_loss` (the same made differentiable through
  the candidates' posteriors: the expected distance to the target; what the planner trains
  with) and :func:`planning_proxy_loss` (the public CMMI code's differentiable stand-in: K
  corruptions at sorted random times, soft decoding, capped mean diversity).

Memory: nothing here builds a (B, L, V, V) tensor; the largest are (B, L, V) (82 M floats for
B = 256, L = 16, V = 20,001).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from cmmi_bench.models.tokenizer import WaypointTokenizer


class PathMetric(str, Enum):
    """The token distance ``d(x, x1)`` of the metric-induced path."""

    value = "value"  # (|v(x) - v(x1)| / value_scale) ** value_power on the tokens' metre values
    embedding = "embedding"  # ||e(x) - e(x1)||**4 of L2-normalised embeddings (FUDOKI / WAM-Flow / CMMI code)


class PlanDistance(str, Enum):
    """Per-waypoint dissimilarity of a candidate to the target, averaged over valid waypoints."""

    l1 = "l1"  # |dx| + |dy|: the paper's "sum of coordinate-wise dissimilarities"
    l2 = "l2"  # Euclidean displacement (ADE)


class DiversityReduction(str, Enum):
    """How the pairwise candidate distances enter the diversity term."""

    sum = "sum"  # the paper: sum over ordered pairs i != j
    mean = "mean"  # the public CMMI code: mean over pairs


def _categorical(weights: Tensor, generator: torch.Generator | None) -> Tensor:
    """One draw per row of (..., V) non-negative weights (rows need not sum to 1), long (...)."""
    cdf = weights.cumsum(-1)
    r = torch.rand(cdf.shape[:-1] + (1,), generator=generator, device=cdf.device, dtype=cdf.dtype) * cdf[..., -1:]
    return torch.searchsorted(cdf, r, right=True).squeeze(-1).clamp_max(weights.shape[-1] - 1)


class MetricPath:
    """The metric-induced probability path ``p_t(x | x1) = softmax(-beta_t d(x, x1))`` over number tokens.

    Parameters
    ----------
    tokenizer
        The number tokens; ``V = tokenizer.num_tokens``.
    a, c
        The schedule ``beta_t = c (t / (1 - t))**a`` (FUDOKI/WAM-Flow: 0.9 and 3).
    metric
        ``"value"``: ``d = (|v(x) - v(x1)| / value_scale)**value_power`` on the token values in
        metres. With the default 10 m and power 1, ``p_t`` is a discrete Laplace around ``v(x1)``
        whose mean absolute deviation is ``10 m / beta_t``: 11 m at t = 0.2, 3.3 m at t = 0.5,
        0.5 m at t = 0.9, 5 cm at t = 0.99 (uniform over the whole range at t = 0).
        ``"embedding"``: ``d = ||e(x) - e(x1)||**4`` over the L2-normalised rows of
        ``embedding`` (the public code uses the language model's input embeddings of the
        number tokens); ``d`` lies in [0, 16]. The table is read (detached) at every call, so
        a trained embedding is followed.
    value_scale, value_power
        The metre scale and power of the value metric.
    embedding
        (V, D) table or an ``nn.Embedding`` with V rows, for ``metric="embedding"``.

    Examples
    --------
    >>> path = MetricPath(WaypointTokenizer(-1.0, 1.0, 0.5))
    >>> x1 = torch.tensor([[2]])  # the token of 0.0 m
    >>> [round(p, 6) for p in path.probability(x1, torch.tensor([0.0]))[0, 0].tolist()]
    [0.2, 0.2, 0.2, 0.2, 0.2]
    >>> p = path.probability(x1, torch.tensor([0.999]))[0, 0]
    >>> bool(p[2] > 0.99)
    True
    """

    def __init__(
        self,
        tokenizer: WaypointTokenizer,
        *,
        a: float = 0.9,
        c: float = 3.0,
        metric: PathMetric | str = PathMetric.value,
        value_scale: float = 10.0,
        value_power: float = 1.0,
        embedding: Tensor | nn.Embedding | None = None,
    ) -> None:
        self.tokenizer = tokenizer
        self.a = float(a)
        self.c = float(c)
        self.metric = PathMetric(metric)
        if not value_scale > 0 or not value_power > 0:
            raise ValueError(f"value_scale and value_power must be > 0, got {value_scale!r}, {value_power!r}")
        self.value_scale = float(value_scale)
        self.value_power = float(value_power)
        if self.metric is PathMetric.embedding:
            if embedding is None:
                raise ValueError('metric="embedding" needs an embedding table')
            rows = (embedding.weight if isinstance(embedding, nn.Embedding) else embedding).shape[0]
            if rows != tokenizer.num_tokens:
                raise ValueError(
                    f"the embedding table must have {tokenizer.num_tokens} rows (one per number token), got {rows}"
                )
        self.embedding = embedding

    # -- schedule -----------------------------------------------------------------------
    def beta(self, t: Tensor) -> Tensor:
        """``beta_t = c (t / (1 - t))**a`` (any shape); 0 at t = 0, inf at t = 1."""
        return self.c * (t / (1.0 - t)) ** self.a

    # -- distances ------------------------------------------------------------------------
    def _normalised_embedding(self, device: torch.device) -> Tensor:
        table = self.embedding.weight if isinstance(self.embedding, nn.Embedding) else self.embedding
        assert table is not None
        return F.normalize(table.detach().to(device=device, dtype=torch.float32), dim=-1)

    def distance_to_all(self, x1: Tensor) -> Tensor:
        """(B, L) long target tokens to (B, L, V) ``d(x, x1)`` for every token ``x``."""
        if self.metric is PathMetric.value:
            values = self.tokenizer.values(x1.device)
            delta = (values - values[x1].unsqueeze(-1)).abs() / self.value_scale
            return delta if self.value_power == 1.0 else delta**self.value_power
        table = self._normalised_embedding(x1.device)
        squared = (2.0 - 2.0 * table[x1] @ table.T).clamp_min(0.0)  # ||e(x) - e(x1)||^2 of unit vectors
        # exactly 0 at x1 itself (rounding leaves ~1e-14), so that p_1 is a delta there
        return (squared**2).scatter(-1, x1.unsqueeze(-1), 0.0)

    def distance(self, x: Tensor, x1: Tensor) -> Tensor:
        """``d(x, x1)`` of two (B, L) long token tensors, (B, L)."""
        if self.metric is PathMetric.value:
            delta = (self.tokenizer.decode(x) - self.tokenizer.decode(x1)).abs() / self.value_scale
            return delta if self.value_power == 1.0 else delta**self.value_power
        table = self._normalised_embedding(x.device)
        d = (2.0 - 2.0 * (table[x] * table[x1]).sum(-1)).clamp_min(0.0) ** 2
        return torch.where(x == x1, torch.zeros_like(d), d)

    # -- the path -------------------------------------------------------------------------
    def _log_probability(self, distances: Tensor, t: Tensor) -> Tensor:
        beta = self.beta(t.to(distances.dtype)).view(-1, *([1] * (distances.dim() - 1)))
        logits = torch.where(distances > 0, -beta * distances, torch.zeros_like(distances))  # inf * 0 at t = 1
        return logits.log_softmax(-1)

    def probability(self, x1: Tensor, t: Tensor) -> Tensor:
        """(B, L, V) ``p_t(x | x1)`` for (B, L) long targets and (B,) times in [0, 1]."""
        return self._log_probability(self.distance_to_all(x1), t).exp()

    def sample_xt(self, x1: Tensor, t: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """Draw ``x_t ~ p_t(. | x1)`` per token: (B, L) long targets, (B,) times -> (B, L) long.

        Examples
        --------
        >>> path = MetricPath(WaypointTokenizer())
        >>> x1 = path.tokenizer.encode(torch.tensor([[3.0, 0.5]]))
        >>> bool((path.sample_xt(x1, torch.tensor([1.0])) == x1).all())
        True
        """
        return _categorical(self.probability(x1, t), generator)


@dataclass(frozen=True)
class CTMCSamples:
    """The sampler's kept states and the spread of the posterior behind each.

    ``states[k]`` (B, L) long: the state after step ``k + 1``. ``mean[k]``, ``variance[k]``
    (B, L) metres and m^2: the mean and variance of the token values under the posterior
    ``p_{1|t_k}`` that step ``k + 1`` drew ``x1_hat`` from (after the temperature), i.e. the
    distribution the step moved ``states[k]`` towards; for the last state, a draw from it.
    """

    states: list[Tensor]
    mean: list[Tensor]
    variance: list[Tensor]


def ctmc_euler_sample(
    posterior: Callable[[Tensor, Tensor], Tensor],
    x0: Tensor,
    path: MetricPath,
    steps: int,
    generator: torch.Generator | None = None,
    *,
    temperature: float = 1.0,
) -> CTMCSamples:
    """Integrate the CTMC of the metric-induced path from ``x0`` with ``steps`` Euler steps.

    Parameters
    ----------
    posterior
        ``posterior(x_t (B, L) long, t (B,) float) -> (B, L, V)`` probabilities
        ``p_{1|t}(x1 | x_t)`` (the model's softmax).
    x0
        (B, L) long source tokens (the public code draws them uniformly).
    path
        The probability path (schedule and metric).
    steps
        Number of Euler steps on the uniform grid ``t_k = k / steps``, ``h = 1 / steps``.
    generator
        Random source for the posterior draws, the jumps and their targets.
    temperature
        ``p_{1|t}`` is sharpened to ``p**(1/temperature)`` before drawing ``x1_hat`` (the CMMI
        solver's option; 1 = the posterior as given).

    Returns
    -------
    CTMCSamples
        ``steps`` states (B, L) long, after steps 1..steps; the last is ``x1_hat`` of the
        final step, i.e. the sample; with the mean and variance of each step's posterior.

    Examples
    --------
    >>> tok = WaypointTokenizer(-1.0, 1.0, 0.01)
    >>> target = torch.tensor([[150, 20]])
    >>> def exact(x_t, t):  # a posterior that knows the answer
    ...     return F.one_hot(target, tok.num_tokens).float().expand(len(x_t), -1, -1)
    >>> out = ctmc_euler_sample(exact, torch.zeros(1, 2, dtype=torch.long), MetricPath(tok), 5)
    >>> len(out.states), out.states[-1].tolist(), out.variance[-1].tolist()
    (5, [[150, 20]], [[0.0, 0.0]])
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    h = 1.0 / steps
    x_t = x0
    values = path.tokenizer.values(x0.device)
    out = CTMCSamples([], [], [])
    for k in range(steps):
        t = torch.full((x_t.shape[0],), k * h, device=x_t.device)
        p1 = posterior(x_t, t)
        if temperature != 1.0:  # p**(1/T) up to normalisation, as ratios to the mode: no row underflows to all zeros
            p1 = (p1.clamp_min(0.0) / p1.amax(-1, keepdim=True)) ** (1.0 / temperature)
        weights = p1.to(values.dtype) / p1.sum(-1, keepdim=True).to(values.dtype)
        mean = weights @ values
        out.mean.append(mean)
        out.variance.append((weights * (values - mean.unsqueeze(-1)).square()).sum(-1))
        x1_hat = _categorical(p1, generator)
        if k == steps - 1:
            x_t = x1_hat
        else:
            d_all = path.distance_to_all(x1_hat)
            d_now = d_all.gather(-1, x_t.unsqueeze(-1))
            p_t = path._log_probability(d_all, t).exp()
            schedule = (path.beta(t + h) - path.beta(t)).view(-1, 1, 1)  # the integral of beta_dot over the step
            rate = p_t * schedule * (d_now - d_all).clamp_min(0.0)  # integrated over the step; zero at x_t itself
            total = rate.sum(-1)
            jump = torch.rand(total.shape, generator=generator, device=total.device) < -torch.expm1(-total)
            x_t = torch.where(jump, _categorical(rate, generator), x_t)
        out.states.append(x_t)
    return out


# ----------------------------------------------------------------------------------------
# training objectives
# ----------------------------------------------------------------------------------------


def sequence_to_waypoints(sequence: Tensor) -> Tensor:
    """(..., 2T) interleaved ``x1, y1, x2, y2, ...`` (the answer token order) to (..., T, 2)."""
    return sequence.unflatten(-1, (-1, 2))  # type: ignore[no-untyped-call,no-any-return]  # unannotated in torch


def waypoints_to_sequence(waypoints: Tensor) -> Tensor:
    """(..., T, 2) waypoints to the (..., 2T) interleaved token order."""
    return waypoints.flatten(-2)


def sample_training_times(
    batch: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    t_max: float = 0.999,
) -> Tensor:
    """(batch,) times ``U[0, t_max)`` (WAM-Flow trains with ``rand * (1 - 0.001)``)."""
    return torch.rand(batch, generator=generator, device=device) * t_max


def sorted_training_times(
    batch: int,
    k: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    t_max: float = 0.999,
) -> Tensor:
    """(batch, k) ascending times ``U[0, t_max)``: the public CMMI code's K corruption levels per sample."""
    return (torch.rand(batch, k, generator=generator, device=device) * t_max).sort(dim=-1).values


def dfm_loss(logits: Tensor, x1: Tensor, mask: Tensor | None = None) -> Tensor:
    """Cross-entropy of the posterior logits against the clean tokens, mean over masked tokens.

    Parameters
    ----------
    logits
        (B, L, V) posterior logits ``log p_{1|t}(. | x_t)`` up to a constant.
    x1
        (B, L) long clean tokens.
    mask
        (B, L) bool, the tokens that count (None = all).

    Examples
    --------
    >>> logits = torch.zeros(1, 2, 4)
    >>> round(float(dfm_loss(logits, torch.tensor([[0, 3]]))), 4)  # uniform: log 4
    1.3863
    """
    per_token = F.cross_entropy(logits.flatten(0, -2), x1.flatten(), reduction="none").view(x1.shape)
    if mask is None:
        return per_token.mean()
    weight = mask.to(per_token.dtype)
    return (per_token * weight).sum() / weight.sum().clamp_min(1.0)


@dataclass(frozen=True)
class PlanLoss:
    """The planning loss and its terms (scalars, batch means).

    ``total = match + diversity_weight * diversity + consistency_weight * consistency``;
    ``diversity`` is the term as it enters (``<= 0``: minus the pairwise candidate distances).
    """

    total: Tensor
    match: Tensor
    diversity: Tensor
    consistency: Tensor


def _waypoint_weights(valid: Tensor | None, like: Tensor) -> Tensor:
    """(B, T) weights summing to 1 over the valid waypoints of each sample."""
    if valid is None:
        weight = torch.ones(like.shape[0], like.shape[-2], dtype=like.dtype, device=like.device)
    else:
        weight = valid.to(like.dtype)
    return weight / weight.sum(-1, keepdim=True).clamp_min(1.0)


def _distances_to_target(candidates: Tensor, target: Tensor, weight: Tensor, distance: PlanDistance) -> Tensor:
    """(B, K, T, 2) candidates, (B, T, 2) target, (B, T) weights -> (B, K) weighted dissimilarities."""
    delta = candidates - target.unsqueeze(1)
    per_point = delta.abs().sum(-1) if distance is PlanDistance.l1 else torch.linalg.vector_norm(delta, dim=-1)
    return (per_point * weight.unsqueeze(1)).sum(-1)


def _diversity_term(
    candidates: Tensor, valid: Tensor | None, reduction: DiversityReduction, cap: float | None
) -> Tensor:
    """Minus the pairwise L2 distances of the (B, K, T, 2) candidates (valid waypoints only), (B,)."""
    b, k = candidates.shape[:2]
    if k < 2:
        return candidates.new_zeros(b)
    flat = candidates if valid is None else candidates * valid.to(candidates.dtype)[:, None, :, None]
    pairwise = torch.cdist(flat.flatten(2), flat.flatten(2))  # (B, K, K), zero diagonal
    total = pairwise.sum((-1, -2))
    term = -(total if reduction is DiversityReduction.sum else total / (k * (k - 1)))
    return term if cap is None else term.clamp_min(-cap)


def _consistency_term(distances: Tensor) -> Tensor:
    """``sum_k relu(d_{k+1} - d_k)`` of (B, K) distances, (B,): zero when they never increase."""
    return (distances[:, 1:] - distances[:, :-1]).clamp_min(0.0).sum(-1)


def planning_loss(
    candidates: Tensor,
    target: Tensor,
    valid: Tensor | None = None,
    *,
    diversity_weight: float,
    consistency_weight: float,
    distance: PlanDistance | str = PlanDistance.l1,
    diversity: DiversityReduction | str = DiversityReduction.sum,
    diversity_cap: float | None = None,
) -> PlanLoss:
    """The paper's ``L_plan`` over K decoded candidates.

    ``L = min_k d(tau_k, gt) - sum_{i != j} ||tau_i - tau_j||_2 + sum_k max(0, d_{k+1} - d_k)``,
    each term averaged over the batch.

    Parameters
    ----------
    candidates
        (B, K, T, 2) decoded candidates in denoising order (metres, ego frame); soft-decoded
        (expected values) when the loss must be differentiable.
    target
        (B, T, 2) ground-truth waypoints.
    valid
        (B, T) bool, the target waypoints that count (None = all).
    diversity_weight, consistency_weight
        Weights of the diversity and consistency terms (0 = the ``match-only`` ablation).
    distance
        ``d``: ``"l1"`` (default; the paper's coordinate-wise dissimilarity) or ``"l2"``, per
        waypoint, averaged over the valid waypoints.
    diversity, diversity_cap
        ``"sum"`` over ordered pairs (the paper) or ``"mean"`` (the public code); the public
        code also bounds the term below at ``-1`` (``diversity_cap=1.0``), which keeps the loss
        bounded; the paper's uncapped sum is not.

    Examples
    --------
    >>> target = torch.zeros(1, 2, 2)
    >>> cands = torch.stack([torch.full((2, 2), 2.0), torch.full((2, 2), 1.0)])[None]  # (1, 2, 2, 2)
    >>> loss = planning_loss(cands, target, diversity_weight=0.1, consistency_weight=1.0)
    >>> float(loss.match), float(loss.diversity), float(loss.consistency)
    (2.0, -4.0, 0.0)
    """
    weight = _waypoint_weights(valid, target)
    dist = _distances_to_target(candidates, target, weight, PlanDistance(distance))
    match = dist.min(-1).values.mean()
    div = _diversity_term(candidates, valid, DiversityReduction(diversity), diversity_cap).mean()
    cons = _consistency_term(dist).mean()
    return PlanLoss(match + diversity_weight * div + consistency_weight * cons, match, div, cons)


def expected_waypoint_distance(
    probs: Tensor,
    target: Tensor,
    tokenizer: WaypointTokenizer,
    valid: Tensor | None = None,
    distance: PlanDistance | str = PlanDistance.l1,
) -> Tensor:
    """The posterior's expected dissimilarity to the target, per candidate: (B, K, L, V), (B, T, 2) -> (B, K).

    The tokens of a candidate are independent under the posterior, so the expectation is exact
    per coordinate: ``l1`` = ``E|dx| + E|dy|``; ``l2`` = ``sqrt(E[dx^2] + E[dy^2])``, the root
    mean square displacement (>= ``E||d||`` by Jensen). Either is averaged over the valid
    waypoints. Unlike the distance of the soft-decoded (expected) trajectory, which a posterior
    spread over the whole token range can make zero (mass at -100 m and +100 m averaging to the
    target), it is zero only for a delta on the target's tokens, and it bounds that distance
    from above (Jensen).

    Parameters
    ----------
    probs
        (B, K, L, V) posteriors of K candidates over the ``L = 2T`` interleaved waypoint tokens.
    target
        (B, T, 2) ground-truth waypoints, metres.
    tokenizer
        The number tokens (``V`` values).
    valid
        (B, T) bool valid waypoints (None = all).
    distance
        ``"l1"`` or ``"l2"`` (see above).

    Examples
    --------
    >>> tok = WaypointTokenizer(-2.0, 2.0, 1.0)  # values -2, -1, 0, 1, 2
    >>> split = torch.tensor([0.5, 0.0, 0.0, 0.0, 0.5])  # mean 0 m, but never near it
    >>> probs = torch.stack([split, F.one_hot(torch.tensor(2), 5).float()])[None, None]  # (1, 1, 2, 5)
    >>> expected_waypoint_distance(probs, torch.zeros(1, 1, 2), tok).tolist()
    [[2.0]]
    """
    values = tokenizer.values(probs.device, probs.dtype)
    delta = values - waypoints_to_sequence(target).to(probs.dtype).unsqueeze(-1).unsqueeze(1)  # (B, 1, L, V)
    if PlanDistance(distance) is PlanDistance.l1:
        per_point = sequence_to_waypoints((probs * delta.abs()).sum(-1)).sum(-1)  # (B, K, T)
    else:
        per_point = sequence_to_waypoints((probs * delta.square()).sum(-1)).sum(-1).clamp_min(1e-12).sqrt()
    return (per_point * _waypoint_weights(valid, target).unsqueeze(1)).sum(-1)


def posterior_planning_loss(
    logits: Tensor,
    target: Tensor,
    tokenizer: WaypointTokenizer,
    valid: Tensor | None = None,
    *,
    diversity_weight: float,
    consistency_weight: float,
    distance: PlanDistance | str = PlanDistance.l1,
    diversity: DiversityReduction | str = DiversityReduction.mean,
    diversity_cap: float | None = 1.0,
) -> PlanLoss:
    """The paper's ``L_plan`` made differentiable through the K candidates' posteriors.

    ``d(tau_k, gt)`` of the match and consistency terms is the posterior's expected distance
    (:func:`expected_waypoint_distance`); the diversity term reads the soft-decoded candidates
    (the expected trajectories, as in the public code). Why not ``d`` of the soft-decoded
    trajectory: over a -100..100 m token range a posterior can put its mean on the target while
    its mass sits tens of metres away, and that minimiser is what training then finds (measured:
    overfitting 16 samples, the match went to ~2 m while the sampled plans stayed ~74 m off).

    Parameters
    ----------
    logits
        (B, K, L, V) posterior logits of the K candidates (ascending time); ``L = 2T``.
    target
        (B, T, 2) ground-truth waypoints, metres, ego frame.
    tokenizer
        Decodes tokens to metres.
    valid
        (B, T) bool valid waypoints (None = all).
    diversity_weight, consistency_weight, distance, diversity, diversity_cap
        As in :func:`planning_loss`.

    Examples
    --------
    >>> tok = WaypointTokenizer(-2.0, 2.0, 1.0)
    >>> logits = torch.full((1, 2, 2, 5), -1e4)
    >>> logits[0, 0, :, 2] = 0.0  # candidate 1 sure of (0, 0) m, the target
    >>> logits[0, 1, :, 3] = 0.0  # candidate 2 sure of (1, 1) m: 2 m off, and worse than candidate 1
    >>> loss = posterior_planning_loss(logits, torch.zeros(1, 1, 2), tok, diversity_weight=0.0, consistency_weight=1.0)
    >>> float(loss.match), float(loss.consistency)
    (0.0, 2.0)
    """
    probs = logits.softmax(-1)
    dist = expected_waypoint_distance(probs, target, tokenizer, valid, distance)
    soft = sequence_to_waypoints(tokenizer.soft_decode(probs))  # (B, K, T, 2)
    match = dist.min(-1).values.mean()
    div = _diversity_term(soft, valid, DiversityReduction(diversity), diversity_cap).mean()
    cons = _consistency_term(dist).mean()
    return PlanLoss(match + diversity_weight * div + consistency_weight * cons, match, div, cons)


def planning_proxy_loss(
    logits: Tensor,
    x1: Tensor,
    tokenizer: WaypointTokenizer,
    valid: Tensor | None = None,
    *,
    diversity_weight: float,
    consistency_weight: float,
    distance: PlanDistance | str = PlanDistance.l2,
    diversity: DiversityReduction | str = DiversityReduction.mean,
    diversity_cap: float | None = 1.0,
) -> PlanLoss:
    """The public CMMI code's differentiable ``L_plan``: K corruptions instead of K sampler steps.

    The caller corrupts ``x1`` at K sorted random times (:func:`sorted_training_times`,
    :meth:`MetricPath.sample_xt`) and runs the model on each; here ``match`` is the smallest of
    the K posterior cross-entropies, and diversity and consistency are computed on the soft
    decoded trajectories (the expected value of each token under the posterior).

    Parameters
    ----------
    logits
        (B, K, L, V) posterior logits of the K corruptions, in ascending-time order; ``L = 2T``
        interleaved waypoint tokens.
    x1
        (B, L) long clean tokens.
    tokenizer
        Decodes tokens to metres.
    valid
        (B, T) bool valid waypoints (None = all); invalid ones are left out of every term.
    diversity_weight, consistency_weight, distance, diversity, diversity_cap
        As in :func:`planning_loss`; the defaults are the public code's (L2 distance, mean
        pairwise diversity capped at -1).

    Examples
    --------
    >>> tok = WaypointTokenizer(-1.0, 1.0, 0.5)
    >>> x1 = torch.tensor([[2, 3]])  # one waypoint (0.0, 0.5)
    >>> logits = torch.zeros(1, 3, 2, tok.num_tokens)
    >>> loss = planning_proxy_loss(logits, x1, tok, diversity_weight=0.0, consistency_weight=0.0)
    >>> round(float(loss.match), 4)  # uniform posteriors: log 5
    1.6094
    """
    b, k, length, _ = logits.shape
    token_mask = None if valid is None else valid.repeat_interleave(2, dim=-1)  # (B, L)
    ce = F.cross_entropy(logits.flatten(0, -2), x1.unsqueeze(1).expand(b, k, length).flatten(), reduction="none").view(
        b, k, length
    )
    if token_mask is None:
        ce_k = ce.mean(-1)
    else:
        w = token_mask.to(ce.dtype).unsqueeze(1)
        ce_k = (ce * w).sum(-1) / w.sum(-1).clamp_min(1.0)
    soft = sequence_to_waypoints(tokenizer.soft_decode(logits.softmax(-1)))  # (B, K, T, 2)
    target = sequence_to_waypoints(tokenizer.decode(x1, dtype=soft.dtype))
    weight = _waypoint_weights(valid, target)
    dist = _distances_to_target(soft, target, weight, PlanDistance(distance))
    match = ce_k.min(-1).values.mean()
    div = _diversity_term(soft, valid, DiversityReduction(diversity), diversity_cap).mean()
    cons = _consistency_term(dist).mean()
    return PlanLoss(match + diversity_weight * div + consistency_weight * cons, match, div, cons)
