"""Batched entropic optimal transport: a log-domain Sinkhorn solver in torch.

The solver computes, for every batch item, the plan of the entropy-regularised problem

    P* = argmin_P <P, C> - epsilon * H(P),   P 1 = a,  P^T 1 = b,  P >= 0,
    H(P) = -sum_ij P_ij log P_ij,

whose solution is ``P* = diag(exp(f)) exp(-C / epsilon) diag(exp(g))`` (the paper's closed
form ``diag(mu) K diag(nu)``, with the scalings that Sinkhorn's iterations find). The
log scalings ``f`` and ``g`` are updated alternately with log-sum-exp, so costs far larger
than ``epsilon`` neither overflow nor underflow. The update order (``g`` first, then ``f``)
and the meaning of ``epsilon`` are those of POT's ``ot.sinkhorn_log``, so after the same
number of iterations both give the same plan.

Zero-mass entries (padded tokens) are handled exactly: a ``-inf`` bias on their log scaling
excludes them from every log-sum-exp over their axis, so their plan rows or columns are
exactly 0 and the remaining block is the solution of the problem restricted to the
positive-mass entries. Their costs are replaced by 0 through ``torch.where`` and every
log-sum-exp keeps at least one finite term, so no ``-inf - -inf`` or ``0 * inf`` reaches
autograd: no NaN in the forward or backward pass, whatever (even non-finite) cost the padded
entries carry.

Two modes:

* fixed-iteration (``tol=None``): exactly ``iterations`` updates, no host synchronisation in
  the loop (one for input validation), differentiable by unrolling (what the learnable
  modules use);
* tolerance (``tol`` given): iterate until the largest marginal violation of every batch item
  is below ``tol`` or ``max_iterations`` is reached (also differentiable by unrolling, at a
  memory cost proportional to the number of iterations).

The tolerance mode runs the same updates as matrix-vector products: it stores the plan
``S = exp(log K + f + g)`` once and keeps the current plan as ``diag(u) S diag(v)``; a column
update is ``v = b / S^T u`` and a row update ``u = a / S v``, so an iteration reads ``S``
twice and takes no exponential per entry (several times faster on CPU). The first iteration
brings the scalings to their scale: from ``log_u = 0`` it is ``v = b / K^T 1``, ``u = a / K v``
with ``K = exp(-cost / epsilon)``, taken with one exponential per entry where ``K``'s sums are
in floating-point range (:func:`_scaled_first_iteration`) and in the log domain otherwise or
with padding. After it ``u`` and ``v`` stay near 1. Whenever one of them leaves
``[1 / SCALED_PLAN_RANGE, SCALED_PLAN_RANGE]`` (an underflowed sum, say) they are folded into ``(f, g)`` and that
iteration is taken in the log domain, which also recomputes ``S``; so entries that underflowed in ``S`` never matter,
the iterates are those of the log-domain solver to working precision, and the returned plan is
always ``exp(-cost / epsilon + log_u + log_v)`` to working precision. Outside autograd (no
input requires a gradient, or ``torch.no_grad``) on CPU, the batch is taken in cache-sized
slices (:data:`CACHE_SLICE_BYTES`) that stop where the whole batch would, the products run in
numpy on the same memory, and the plan is ``diag(u) S diag(v)`` written over ``K``: the same
numbers to rounding, without the exponential and the fresh matrices that cost more than the
arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from cmmi_bench.core.errors import InputError

#: The range the tolerance mode lets its scalings ``u``, ``v`` take before it folds them into
#: the log scalings and recomputes the stored plan: 2**20 keeps the entries that underflowed
#: in the stored plan below 2**-1000 of the mass in float64 and below 2**-106 in float32,
#: far under any tolerance the solver is asked for.
SCALED_PLAN_RANGE = 2.0**20


@dataclass(frozen=True)
class SinkhornResult:
    """The output of :func:`sinkhorn_log`.

    Attributes
    ----------
    plan
        ``(B, N, M)`` transport plan; rows/columns of zero-mass entries are exactly 0.
    log_u
        ``(B, N)`` row log scalings (dual potentials divided by epsilon); ``-inf`` at zero-mass
        rows, so ``plan == exp(-cost / epsilon + log_u[..., :, None] + log_v[..., None, :])``.
    log_v
        ``(B, M)`` column log scalings, ``-inf`` at zero-mass columns.
    iterations
        Number of Sinkhorn iterations run (one iteration = one column and one row update).
    marginal_error
        ``(B,)`` max absolute violation of the row and of the column marginals of ``plan``
        (detached; a diagnostic).
    """

    plan: Tensor
    log_u: Tensor
    log_v: Tensor
    iterations: int
    marginal_error: Tensor


def _marginal(weights: Tensor | None, shape: tuple[int, int], like: Tensor, name: str) -> Tensor:
    """Validate a ``(B, K)`` marginal (or build the uniform one) in the dtype/device of ``like``."""
    if weights is None:
        return torch.full(shape, 1.0 / shape[1], dtype=like.dtype, device=like.device)
    if tuple(weights.shape) != shape:
        raise InputError(None, name, f"a marginal of shape {shape}", got=f"shape {tuple(weights.shape)}")
    return weights.to(dtype=like.dtype, device=like.device)


def _support_bias(weights: Tensor) -> Tensor:
    """0 where a marginal has mass, ``-inf`` where it has none: excludes padded entries."""
    return torch.where(weights > 0, 0.0, float("-inf")).to(weights.dtype)


def _safe_log(weights: Tensor) -> Tensor:
    """``log(weights)`` with zero-mass entries mapped to 0 (they are excluded by the bias)."""
    return torch.log(torch.where(weights > 0, weights, torch.ones_like(weights)))


def sinkhorn_log(
    cost: Tensor,
    epsilon: float,
    a: Tensor | None = None,
    b: Tensor | None = None,
    *,
    iterations: int = 50,
    tol: float | None = None,
    max_iterations: int = 1000,
) -> SinkhornResult:
    """Solve a batch of entropic OT problems with log-domain Sinkhorn iterations.

    Parameters
    ----------
    cost
        ``(B, N, M)`` cost matrices, non-negative (any finite real works; non-negativity is
        what the AGOT cost map guarantees). Float32 or float64, any device.
    epsilon
        Entropic regularisation strength, > 0, in the units of ``cost`` (POT's ``reg``).
    a, b
        ``(B, N)`` and ``(B, M)`` marginals, non-negative, each summing to 1 per batch item;
        ``None`` means uniform. Zero entries mark padded tokens. Every batch item needs at
        least one positive entry in each.
    iterations
        Number of iterations in the fixed-iteration mode (``tol is None``).
    tol
        Tolerance mode: stop when the largest absolute marginal violation of every batch item
        is below ``tol`` (checked before each iteration, from quantities the update computes
        anyway), or after ``max_iterations``.
    max_iterations
        Iteration cap of the tolerance mode.

    Returns
    -------
    SinkhornResult

    Examples
    --------
    >>> cost = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]], dtype=torch.float64)
    >>> result = sinkhorn_log(cost, 0.1, tol=1e-12)
    >>> result.plan.sum(dim=2)
    tensor([[0.5000, 0.5000]], dtype=torch.float64)
    """
    if cost.ndim != 3:
        raise InputError(None, "cost", "a (B, N, M) tensor", got=f"shape {tuple(cost.shape)}")
    if not epsilon > 0:
        raise InputError(None, "epsilon", "a positive regularisation", got=repr(epsilon))
    batch, rows, cols = cost.shape
    a = _marginal(a, (batch, rows), cost, "a")
    b = _marginal(b, (batch, cols), cost, "b")
    if not bool(((a > 0).any(dim=1) & (b > 0).any(dim=1)).all()):
        raise InputError(None, "a/b", "at least one positive-mass entry per batch item in each marginal")

    row_bias = _support_bias(a)
    col_bias = _support_bias(b)
    padded = not bool((a > 0).all() & (b > 0).all())
    log_a = _safe_log(a)
    log_b = _safe_log(b)
    if tol is None:
        log_kernel = _log_kernel(cost, epsilon, row_bias, col_bias, padded)
        log_u, log_v, run = _log_domain_iterations(log_kernel, log_a, log_b, row_bias, col_bias, iterations)
        log_u = log_u + row_bias
        log_v = log_v + col_bias
        plan = _plan(log_kernel, log_u, log_v)
    else:
        log_u, log_v, run, plan = _scaled_plan_iterations(
            cost, epsilon, a, b, log_a, log_b, row_bias, col_bias, tol, max_iterations, padded
        )
    with torch.no_grad():
        marginal_error = torch.maximum((plan.sum(dim=2) - a).abs().amax(dim=1), (plan.sum(dim=1) - b).abs().amax(dim=1))
    return SinkhornResult(
        plan=plan,
        log_u=log_u,
        log_v=log_v,
        iterations=run,
        marginal_error=marginal_error,
    )


def _log_kernel(cost: Tensor, epsilon: float, row_bias: Tensor, col_bias: Tensor, padded: bool) -> Tensor:
    """``-cost / epsilon`` on the support and 0 outside it.

    Finite outside, so padded costs, even NaN, never reach autograd. A sum over rows adds the
    row bias (drops padded rows), a sum over columns the column bias, so every log-sum-exp keeps
    at least one finite term.
    """
    if not padded:  # the same numbers in one pass over the matrix (x / -e == -(x / e) in IEEE arithmetic)
        return cost / -epsilon
    support = (row_bias[:, :, None] + col_bias[:, None, :]) == 0
    return torch.where(support, -cost / epsilon, torch.zeros_like(cost))


def _plan(log_kernel: Tensor, log_u: Tensor, log_v: Tensor) -> Tensor:
    """``(B, N, M)`` ``exp(log K + log_u + log_v)``: the plan of the given log scalings."""
    return torch.exp(log_kernel + log_u[:, :, None] + log_v[:, None, :])


def _column_update(log_kernel: Tensor, log_u: Tensor, log_b: Tensor, row_bias: Tensor) -> Tensor:
    """The log-domain column update: ``log_v`` that makes the column sums equal ``b``."""
    return log_b - torch.logsumexp(log_kernel + (log_u + row_bias)[:, :, None], dim=1)


def _row_update(log_kernel: Tensor, log_v: Tensor, log_a: Tensor, col_bias: Tensor) -> Tensor:
    """The log-domain row update: ``log_u`` that makes the row sums equal ``a``."""
    return log_a - torch.logsumexp(log_kernel + (log_v + col_bias)[:, None, :], dim=2)


def _log_domain_iterations(
    log_kernel: Tensor, log_a: Tensor, log_b: Tensor, row_bias: Tensor, col_bias: Tensor, iterations: int
) -> tuple[Tensor, Tensor, int]:
    """``iterations`` column-then-row updates through log-sum-exp; no host synchronisation."""
    log_u = torch.zeros_like(log_a)
    log_v = torch.zeros_like(log_b)
    for _ in range(iterations):
        log_v = _column_update(log_kernel, log_u, log_b, row_bias)
        log_u = _row_update(log_kernel, log_v, log_a, col_bias)
    return log_u, log_v, iterations


def _scaled_first_iteration(
    log_kernel: Tensor, a: Tensor, b: Tensor, kernel_out: Tensor | None
) -> tuple[Tensor, Tensor, Tensor] | None:
    """The first column-then-row update from ``log_u = 0`` without log-sum-exp, or ``None`` where it is unsafe.

    From ``log_u = 0`` the log-domain updates are ``v = b / K^T 1`` and ``u = a / K v`` with
    ``K = exp(log K)``, and the stored plan is ``diag(u) K diag(v)``: one exponential per entry
    instead of the three of two log-sum-exps and a plan. Entries of ``K`` that underflow (or
    lose precision as subnormals) are below ``tiny`` each; when every column sum of ``K`` and
    every row sum of ``K diag(v)`` is at least ``count * tiny / eps`` (and finite), they weigh
    less than one rounding error of the sum, so this gives the log-domain iterate to working
    precision. Otherwise (a column whose costs all exceed ~700 epsilon, say) the caller takes
    the iteration in the log domain. Padded problems do not come here (their kernel is 1
    outside the support). With ``kernel_out`` (outside autograd) ``K`` and then the stored plan
    are written there: a fresh matrix costs more in page faults than the arithmetic.
    """
    info = torch.finfo(log_kernel.dtype)
    kernel = torch.exp(log_kernel) if kernel_out is None else torch.exp(log_kernel, out=kernel_out)
    column_sums = kernel.sum(dim=1)
    v = b / column_sums
    row_sums = _times_vector(kernel, v)
    u = a / row_sums
    with torch.no_grad():
        safe = bool(
            (torch.isfinite(column_sums) & (column_sums >= kernel.shape[1] * info.tiny / info.eps)).all()
            & (torch.isfinite(row_sums) & (row_sums >= kernel.shape[2] * info.tiny / info.eps)).all()
        )
    if not safe:
        return None
    stored = (
        u[:, :, None] * kernel * v[:, None, :] if kernel_out is None else kernel.mul_(u[:, :, None]).mul_(v[:, None, :])
    )
    return torch.log(u), torch.log(v), stored


def _times_vector(matrix: Tensor, v: Tensor) -> Tensor:
    """``(B, N)`` ``matrix v`` for ``(B, N, M)`` matrices and ``(B, M)`` vectors.

    Written as a row vector times the transposed matrix: on CPU ``bmm`` with a column vector
    takes a path several times slower than the row-vector product, in float64 and float32.
    """
    return (v[:, None, :] @ matrix.transpose(1, 2)).squeeze(1)


def _transposed_times_vector(matrix: Tensor, u: Tensor) -> Tensor:
    """``(B, M)`` ``matrix^T u`` for ``(B, N, M)`` matrices and ``(B, N)`` vectors (a row vector times the matrix, as
    above)."""
    return (u[:, None, :] @ matrix).squeeze(1)


def _products(stored: Tensor, differentiable: bool) -> tuple[Callable[[Tensor], Tensor], Callable[[Tensor], Tensor]]:
    """The ``(stored^T u, stored v)`` products of the tolerance mode's iterations.

    Outside autograd on CPU they are numpy's batched matrix products on the same memory, which
    take a third to a half of torch's time for these shapes.
    """
    if differentiable or stored.device.type != "cpu":
        return (lambda u: _transposed_times_vector(stored, u)), (lambda v: _times_vector(stored, v))
    matrix = stored.numpy()

    def transposed(u: Tensor) -> Tensor:
        return torch.from_numpy(np.matmul(u.numpy()[:, None, :], matrix)[:, 0])

    def straight(v: Tensor) -> Tensor:
        return torch.from_numpy(np.matmul(matrix, v.numpy()[:, :, None])[:, :, 0])

    return transposed, straight


def _mass_over(mass: Tensor, sums: Tensor) -> Tensor:
    """``mass / sums``, 1 at padded entries (mass 0, sums exactly 0)."""
    has_mass = mass > 0
    return torch.where(has_mass, mass, torch.ones_like(mass)) / torch.where(has_mass, sums, torch.ones_like(sums))


class _ScaledIterate:
    """The tolerance mode's iterate for some batch items: the plan ``diag(u) stored diag(v)``,
    ``stored`` the plan of the log scalings ``(log_u, log_v)`` of the last log-domain iteration.

    Created by the first iteration (:func:`_scaled_first_iteration`, or in the log domain);
    :meth:`converged` and :meth:`step` then run the loop of :func:`_scaled_plan_iterations`.
    """

    def __init__(
        self,
        cost: Tensor,
        epsilon: float,
        a: Tensor,
        b: Tensor,
        log_a: Tensor,
        log_b: Tensor,
        row_bias: Tensor,
        col_bias: Tensor,
        padded: bool,
        differentiable: bool,
        kernel_out: Tensor | None,
    ) -> None:
        self.log_kernel = _log_kernel(cost, epsilon, row_bias, col_bias, padded)
        self.a, self.b, self.log_a, self.log_b = a, b, log_a, log_b
        self.row_bias, self.col_bias, self.differentiable = row_bias, col_bias, differentiable
        first = None if padded else _scaled_first_iteration(self.log_kernel, a, b, kernel_out)
        if first is None:
            first = self._log_domain_iteration(torch.zeros_like(a))
        self.log_u, self.log_v, stored = first
        self._store(stored)
        self.run = 1
        self._transported: Tensor | None = None

    def _log_domain_iteration(self, log_u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        log_v = _column_update(self.log_kernel, log_u, self.log_b, self.row_bias)
        log_u = _row_update(self.log_kernel, log_v, self.log_a, self.col_bias)
        return log_u, log_v, _plan(self.log_kernel, log_u + self.row_bias, log_v + self.col_bias)

    def _store(self, stored: Tensor) -> None:
        self.stored = stored
        self.transposed, self.straight = _products(stored, self.differentiable)
        self.u, self.v = torch.ones_like(self.a), torch.ones_like(self.b)

    def _transported_mass(self) -> Tensor:
        """``(B, M)`` ``stored^T u``: the column sums of the current plan, divided by ``v``."""
        if self._transported is None:
            self._transported = self.transposed(self.u)
        return self._transported

    def converged(self, tol: float) -> bool:
        """Whether every item's column sums are within ``tol`` of ``b`` (the rows are exact after a row update)."""
        with torch.no_grad():
            return bool(((self.v * self._transported_mass() - self.b).abs().amax(dim=1) < tol).all())

    def step(self) -> None:
        """One column-then-row update; in the log domain where a scaling would leave the safe range."""
        new_v = _mass_over(self.b, self._transported_mass())
        new_u = _mass_over(self.a, self.straight(new_v))
        self._transported = None
        with torch.no_grad():
            extent = torch.maximum(new_u.log().abs().amax(), new_v.log().abs().amax())
            safe = bool(torch.isfinite(extent) & (extent <= math.log(SCALED_PLAN_RANGE)))
        if safe:
            self.u, self.v = new_u, new_v
        else:  # fold the factors into the log scalings and take this iteration in the log domain
            self.log_u, self.log_v, stored = self._log_domain_iteration(self.log_u + torch.log(self.u))
            self._store(stored)
        self.run += 1

    def log_scalings(self) -> tuple[Tensor, Tensor]:
        """The ``(log_u, log_v)`` of the current plan, ``-inf`` at zero-mass entries."""
        return self.log_u + torch.log(self.u) + self.row_bias, self.log_v + torch.log(self.v) + self.col_bias


#: Outside autograd on CPU the tolerance mode takes the batch in slices of about this many
#: bytes of plan, each on its own until it converges, so that a slice's matrix stays in cache
#: across its iterations: batch-wide passes run from memory once the batch outgrows the cache
#: (3-4x slower per iteration for 32 x 576 x 196 in float64 on a 1 MiB L2, 32 MiB L3; slices of
#: 2 to 8 MiB measured alike, smaller ones pay more per-iteration overhead).
CACHE_SLICE_BYTES = 2**22


def _scaled_plan_iterations(
    cost: Tensor,
    epsilon: float,
    a: Tensor,
    b: Tensor,
    log_a: Tensor,
    log_b: Tensor,
    row_bias: Tensor,
    col_bias: Tensor,
    tol: float,
    max_iterations: int,
    padded: bool,
) -> tuple[Tensor, Tensor, int, Tensor]:
    """Column-then-row updates as matrix-vector products with a stored plan until the column
    sums of every item are within ``tol`` of ``b`` (see the module docstring). Returns the log
    scalings (``-inf`` at zero-mass entries), the iterations run and the plan.

    Outside autograd on CPU the batch is split into slices of :data:`CACHE_SLICE_BYTES`, each
    taken from its costs to its plan on its own, iterated until it has converged itself, and
    then every slice is brought to the first iteration at which all have (where the whole
    batch would stop): the same iterates, to working precision, as the batch in one piece (a
    slice's fallbacks to the log domain are its own, which changes nothing beyond rounding).
    """
    if max_iterations == 0:
        return row_bias, col_bias, 0, _plan(_log_kernel(cost, epsilon, row_bias, col_bias, padded), row_bias, col_bias)
    differentiable = torch.is_grad_enabled() and any(t.requires_grad for t in (cost, a, b))
    batch = cost.shape[0]
    sliced = not differentiable and cost.device.type == "cpu"
    width = max(1, CACHE_SLICE_BYTES // (cost[0].numel() * cost.element_size())) if sliced else batch
    plan = torch.empty_like(cost) if sliced else None
    parts = [slice(start, start + width) for start in range(0, batch, width)]
    iterates = []
    for part in parts:
        iterate = _ScaledIterate(
            cost[part],
            epsilon,
            a[part],
            b[part],
            log_a[part],
            log_b[part],
            row_bias[part],
            col_bias[part],
            padded,
            differentiable,
            None if plan is None else plan[part],
        )
        while iterate.run < max_iterations and not iterate.converged(tol):
            iterate.step()
        iterates.append(iterate)
    run = max(it.run for it in iterates)
    while True:
        for iterate in iterates:
            while iterate.run < run:
                iterate.step()
        if run >= max_iterations or all(it.converged(tol) for it in iterates):
            break
        run += 1  # a slice that had converged earlier is above tol again here: the batch goes on
    scalings = [it.log_scalings() for it in iterates]
    log_u, log_v = torch.cat([u for u, _ in scalings]), torch.cat([v for _, v in scalings])
    if plan is None:  # under autograd: the exponential, so that the plan's gradient is that of the log scalings
        return log_u, log_v, run, _plan(iterates[0].log_kernel, log_u, log_v)
    # Outside autograd the plan is diag(u) stored diag(v), which is exp(log K + log_u + log_v) to
    # working precision (module docstring), written slice by slice: two passes in cache instead
    # of an exponential.
    for part, iterate in zip(parts, iterates):
        torch.mul(iterate.stored, iterate.u[:, :, None], out=plan[part]).mul_(iterate.v[:, None, :])
    return log_u, log_v, run, plan


def plan_entropy(plan: Tensor) -> Tensor:
    """``(B,)`` entropy ``H(P) = -sum_ij P_ij log P_ij`` of ``(B, N, M)`` plans, 0 log 0 = 0.

    Written with ``where`` so that exact zeros (padded entries) give a zero gradient rather
    than ``0 * log 0 = NaN``.

    Examples
    --------
    >>> float(plan_entropy(torch.full((1, 2, 2), 0.25))[0])  # log 4
    1.3862943649291992
    """
    positive = plan > 0
    safe = torch.where(positive, plan, torch.ones_like(plan))
    return -torch.where(positive, plan * torch.log(safe), torch.zeros_like(plan)).sum(dim=(1, 2))


def uniform_marginal(mask: Tensor | None, batch: int, size: int, like: Tensor) -> Tensor:
    """``(B, K)`` uniform marginal over the valid entries of a ``(B, K)`` bool ``mask``.

    ``mask`` True marks a real token, False a padded one (mass 0); ``None`` means all valid.

    Examples
    --------
    >>> uniform_marginal(torch.tensor([[True, True, False, True]]), 1, 4, torch.zeros(1))
    tensor([[0.3333, 0.3333, 0.0000, 0.3333]])
    """
    if mask is None:
        return torch.full((batch, size), 1.0 / size, dtype=like.dtype, device=like.device)
    weights = mask.to(dtype=like.dtype, device=like.device)
    return weights / weights.sum(dim=1, keepdim=True).clamp_min(1.0)


def squared_euclidean_cost(x: Tensor, y: Tensor, *, normalize: bool = True) -> Tensor:
    """``(B, N, M)`` squared Euclidean distances between ``(B, N, D)`` and ``(B, M, D)`` tokens.

    With ``normalize`` the distances are divided by ``D`` (the mean squared difference per
    feature), which keeps ``cost / epsilon`` of the same order whatever the token width.
    Computed as ``|x|^2 + |y|^2 - 2 x.y`` (one matmul), clamped at 0 against round-off.

    Examples
    --------
    >>> squared_euclidean_cost(torch.zeros(1, 1, 2), torch.ones(1, 1, 2), normalize=False)
    tensor([[[2.]]])
    """
    cost = (x * x).sum(-1)[:, :, None] + (y * y).sum(-1)[:, None, :] - 2.0 * torch.bmm(x, y.transpose(1, 2))
    cost = cost.clamp_min(0.0)
    return cost / x.shape[-1] if normalize else cost


def sinkhorn_distance(
    x: Tensor,
    y: Tensor,
    epsilon: float,
    x_mask: Tensor | None = None,
    y_mask: Tensor | None = None,
    *,
    normalize: bool = True,
    **kw: object,
) -> Tensor:
    """``(B,)`` Sinkhorn distance ``<P*, C>`` between two batches of token sets.

    ``C`` is the squared Euclidean cost of :func:`squared_euclidean_cost` (divided by the
    token width ``D`` when ``normalize``), the marginals are uniform over the valid tokens,
    and ``P*`` is the entropic plan of :func:`sinkhorn_log` at ``epsilon`` (the "Sinkhorn
    distance" of Cuturi 2013: the transport cost of the regularised plan, entropy excluded).

    Parameters
    ----------
    x, y
        ``(B, N, D)`` and ``(B, M, D)`` tokens.
    epsilon
        Entropic regularisation, in units of the (normalised) cost.
    x_mask, y_mask
        ``(B, N)`` / ``(B, M)`` bool, True for real tokens; padded tokens get zero mass and
        their features never reach the result (not even as NaN).
    normalize
        Divide the squared distances by ``D``.
    **kw
        Passed to :func:`sinkhorn_log` (``iterations``, ``tol``, ``max_iterations``).

    Examples
    --------
    >>> x = torch.randn(2, 5, 3)
    >>> sinkhorn_distance(x, x.flip(1), 0.05, tol=1e-6).shape
    torch.Size([2])
    """
    batch = x.shape[0]
    if x_mask is not None:
        x = torch.where(x_mask[:, :, None], x, torch.zeros_like(x))
    if y_mask is not None:
        y = torch.where(y_mask[:, :, None], y, torch.zeros_like(y))
    cost = squared_euclidean_cost(x, y, normalize=normalize)
    a = uniform_marginal(x_mask, batch, x.shape[1], cost)
    b = uniform_marginal(y_mask, batch, y.shape[1], cost)
    plan = sinkhorn_log(cost, epsilon, a, b, **kw).plan  # type: ignore[arg-type]
    return (plan * cost).sum(dim=(1, 2))
