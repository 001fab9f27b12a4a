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
* tolerance (``tol`` given): each batch item iterates until the largest violation of its
  row and column marginals is below ``tol``, or ``max_iterations`` (also differentiable by
  unrolling, at a memory cost proportional to the number of iterations).

The tolerance mode runs the updates as matrix-vector products with a stored plan ``S``,
keeping the current plan as ``diag(u) S diag(v)``: a column update is ``v = b / S^T u`` and a
row update ``u = a / S v``, so an iteration reads ``S`` twice and takes no exponential per
entry (several times faster on CPU). The first iteration, from ``log_u = 0``, is
``v = b / K^T 1``, ``u = a / K v`` with ``K = exp(-cost / epsilon)``, taken with one
exponential per entry where ``K``'s sums are in floating-point range
(:func:`_scaled_first_iteration`; ``S`` is then ``K``) and in the log domain otherwise or
with padding (``S = exp(log K + f + g)``, ``u = v = 1``). Whenever ``u`` or ``v`` would move
further than ``SCALED_PLAN_RANGE`` from its value when ``S`` was stored (an underflowed sum,
say) the factors are folded into ``(f, g)`` and that iteration is taken in the log domain,
which also recomputes ``S``; so entries that underflowed in ``S`` never matter, the iterates
are those of the log-domain solver to working precision, and the returned plan is always
``exp(-cost / epsilon + log_u + log_v)`` to working precision.

Over-relaxation (``overrelax=True``, the default of the tolerance mode). An iteration with
relaxation ``omega`` moves each log scaling ``omega`` times as far as Sinkhorn's update
would: ``v <- v (b / (v * S^T u)) ** omega``, then ``u <- u (a / (u * S v)) ** omega``, that
is ``g <- g + omega (g_sinkhorn - g)``; ``omega = 1`` is Sinkhorn's iteration (POT's order).
It is the over-relaxed Sinkhorn-Knopp iteration (Thibault, Chizat, Dossal and Papadakis;
Lehmann, von Renesse, Sambale and Uschmajew for the choice of ``omega``). Why it is safe, and
what it converges to: every iterate is still a plan ``diag(exp(f)) K diag(exp(g))`` of the
same kernel, and its fixed points are Sinkhorn's (``v (b / c) ** omega = v`` only where the
column sums ``c`` equal ``b``), so an item that stops with both marginals within ``tol`` has
the same entropic plan, to the same tolerance, as Sinkhorn's iteration stopping there; only
the number of iterations changes. Each item's ``omega`` starts at 1 and is raised towards the
optimum once its rate of convergence settles (:class:`_Overrelaxation`), and an item whose
errors fall behind Sinkhorn's estimated decay is returned to ``omega = 1`` (for good after
a few such failures), so it converges whenever Sinkhorn's iteration does. With ``overrelax=False`` the
tolerance mode's iterates are POT's after the same number of iterations.

Convergence check: before each iteration, from the column sums ``v * S^T u`` (the product
the next column update needs) and the row sums ``u * S v`` of the last row update (exact
after Sinkhorn's), so it costs no pass over the matrix. An item stops at its first check
below ``tol`` and keeps its scalings from then on; ``iterations`` is the most any item took.
Outside autograd (no input requires a gradient, or ``torch.no_grad``) on CPU, the batch is
taken in cache-sized slices (:data:`CACHE_SLICE_BYTES`), the vector operations and the
products run in numpy on the same memory, and the plan ``diag(u) S diag(v)`` is written over
``K`` while the slice is in cache: the same numbers to rounding, without the exponential and
the fresh matrices that cost more than the arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor

from cmmi_bench.core.errors import InputError

#: The factor by which the tolerance mode lets its scalings ``u``, ``v`` move from their values
#: when the plan was stored before it folds them into the log scalings and recomputes the
#: stored plan: 2**20 keeps the entries that underflowed in the stored plan below 2**-1000 of
#: the mass in float64 and below 2**-106 in float32, far under any tolerance the solver is
#: asked for.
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
        Number of Sinkhorn iterations run (one iteration = one column and one row update); in
        the tolerance mode the most that any batch item took.
    marginal_error
        ``(B,)`` max absolute violation of the row and of the column marginals of ``plan``
        (detached; a diagnostic). In the tolerance mode, the one its last check measured on
        ``diag(u) S diag(v)`` (module docstring), which the written plan equals to rounding.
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
    overrelax: bool = True,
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
        Tolerance mode: each batch item stops at its first check with the largest absolute
        violation of its row and column marginals below ``tol`` (checked before each
        iteration, from quantities the update computes anyway), or after ``max_iterations``.
    max_iterations
        Iteration cap of the tolerance mode.
    overrelax
        Tolerance mode only: over-relax the iterations of each item once its rate of
        convergence is known, with the safeguard of the module docstring (the same plan to
        ``tol``, in fewer iterations). ``False``: Sinkhorn's iterations, whose iterates are
        POT's after the same number of iterations.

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
        marginal_error = _marginal_error(plan, a, b)
    else:
        log_u, log_v, run, plan, marginal_error = _scaled_plan_iterations(
            cost, epsilon, a, b, log_a, log_b, row_bias, col_bias, tol, max_iterations, padded, overrelax
        )
    return SinkhornResult(
        plan=plan,
        log_u=log_u,
        log_v=log_v,
        iterations=run,
        marginal_error=marginal_error,
    )


def _marginal_error(plan: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """``(B,)`` max absolute violation of the row and of the column marginals of ``plan``, detached."""
    with torch.no_grad():
        return torch.maximum((plan.sum(dim=2) - a).abs().amax(dim=1), (plan.sum(dim=1) - b).abs().amax(dim=1))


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


def _relaxed(current: Tensor, sinkhorn: Tensor, omega: float | Tensor) -> Tensor:
    """The over-relaxed log scaling ``current + omega (sinkhorn - current)``: Sinkhorn's update at ``omega = 1``."""
    if isinstance(omega, float) and omega == 1.0:
        return sinkhorn
    return current + omega * (sinkhorn - current)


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


#: A ``torch.Tensor``, or outside autograd on CPU a ``numpy.ndarray`` on the same memory: the
#: tolerance mode's vectors are either (:class:`_TorchVectors`, :class:`_NumpyVectors`).
Array = Any


class _TorchVectors:
    """The tolerance mode's vector operations on tensors: under autograd, or off the CPU."""

    xp: Any = torch

    @staticmethod
    def array(tensor: Tensor) -> Array:
        return tensor

    @staticmethod
    def tensor(array: Array) -> Tensor:
        return cast(Tensor, array)

    @staticmethod
    def row_max(array: Array) -> Array:
        """``(B,)`` largest entry of each row of a ``(B, K)`` array, detached."""
        return array.detach().amax(dim=1)

    @staticmethod
    def extremes(*arrays: Array) -> tuple[float, float]:
        """The smallest and the largest entry of all ``arrays`` (one host synchronisation)."""
        low, high = torch.stack([torch.stack([x.detach().amin(), x.detach().amax()]) for x in arrays]).T.tolist()
        return min(low), max(high)

    @staticmethod
    def column(values: list[float], like: Array) -> Array:
        """``(B, 1)`` ``values`` in the dtype and on the device of ``like``."""
        return torch.tensor(values, dtype=like.dtype, device=like.device)[:, None]

    @staticmethod
    def products(stored: Tensor) -> tuple[Callable[[Array], Array], Callable[[Array], Array]]:
        """The ``(stored^T u, stored v)`` products."""
        return (lambda u: _transposed_times_vector(stored, u)), (lambda v: _times_vector(stored, v))


class _NumpyVectors:
    """The same operations in numpy, outside autograd on CPU: on vectors of a few hundred
    entries each takes a fifth of torch's time, and numpy's batched matrix products a third
    to a half of torch's for these shapes."""

    xp: Any = np

    @staticmethod
    def array(tensor: Tensor) -> Array:
        return tensor.numpy()

    @staticmethod
    def tensor(array: Array) -> Tensor:
        return torch.from_numpy(np.asarray(array))

    @staticmethod
    def row_max(array: Array) -> Array:
        return array.max(axis=1)

    @staticmethod
    def extremes(*arrays: Array) -> tuple[float, float]:
        return float(min(np.minimum.reduce(x, axis=None) for x in arrays)), float(
            max(np.maximum.reduce(x, axis=None) for x in arrays)
        )

    @staticmethod
    def column(values: list[float], like: Array) -> Array:
        return np.asarray(values, dtype=like.dtype)[:, None]

    @staticmethod
    def products(stored: Tensor) -> tuple[Callable[[Array], Array], Callable[[Array], Array]]:
        matrix = stored.numpy()
        return (lambda u: np.matmul(u[:, None, :], matrix)[:, 0]), (lambda v: np.matmul(matrix, v[:, :, None])[:, :, 0])


def _scaled_first_iteration(
    log_kernel: Tensor, a: Tensor, b: Tensor, kernel_out: Tensor | None
) -> tuple[Array, Array, Tensor] | None:
    """The first column-then-row update from ``log_u = 0`` without log-sum-exp, or ``None`` where it is unsafe.

    From ``log_u = 0`` the log-domain updates are ``v = b / K^T 1`` and ``u = a / K v`` with
    ``K = exp(log K)``; returns ``(u, v, K)``, the plan being ``diag(u) K diag(v)``: one
    exponential per entry instead of the three of two log-sum-exps and a plan. Entries of
    ``K`` that underflow (or lose precision as subnormals) are below ``tiny`` each; when every
    column sum of ``K`` and every row sum of ``K diag(v)`` is at least ``count * tiny / eps``
    (and finite), they weigh less than one rounding error of the sum, so this gives the
    log-domain iterate to working precision. Otherwise (a column whose costs all exceed ~700
    epsilon, say) the caller takes the iteration in the log domain. Padded problems do not come
    here (their kernel is 1 outside the support). With ``kernel_out`` (outside autograd, on CPU; it may be
    ``log_kernel`` itself) ``K`` is written there, and ``u``, ``v`` are numpy arrays
    (:class:`_NumpyVectors`; torch's exponential takes several times numpy's on CPU): a fresh
    matrix costs more in page faults than the arithmetic.
    """
    info = torch.finfo(log_kernel.dtype)
    ops = _TorchVectors if kernel_out is None else _NumpyVectors
    if kernel_out is None:
        kernel = torch.exp(log_kernel)
    else:
        kernel = kernel_out
        np.exp(log_kernel.numpy(), out=kernel.numpy())
    transposed, straight = ops.products(kernel)
    mass_a, mass_b = ops.array(a), ops.array(b)
    column_sums = transposed(ops.xp.ones_like(mass_a))
    v = mass_b / column_sums
    row_sums = straight(v)
    u = mass_a / row_sums
    xp = ops.xp
    safe = bool(
        xp.isfinite(column_sums).all()
        and (column_sums >= kernel.shape[1] * info.tiny / info.eps).all()
        and xp.isfinite(row_sums).all()
        and (row_sums >= kernel.shape[2] * info.tiny / info.eps).all()
    )
    return (u, v, kernel) if safe else None


class _Overrelaxation:
    """The relaxation ``omega`` of one batch item's next iteration, from its marginal errors so far.

    An over-relaxed iteration (module docstring) with ``omega = 1`` is Sinkhorn's. Near the
    solution Sinkhorn's iteration converges linearly, at a rate ``theta2`` per iteration, and
    is a two-block Gauss-Seidel iteration, for which the theory of successive over-relaxation
    gives the fastest ``omega* = 2 / (1 + sqrt(1 - theta2))`` (rate ``omega* - 1``) and, for
    ``1 <= omega <= omega*``, the rate ``r`` with ``sqrt(theta2) = (r + omega - 1) / (omega
    sqrt(r))``. So ``theta2`` is estimated from the ratio ``r`` of successive errors, once the
    last :data:`SETTLE_RATIOS` ratios agree to :data:`SETTLE_SPREAD` (the linear regime),
    under Sinkhorn's iteration and under over-relaxation alike, and ``omega`` rises towards
    ``omega*`` as the estimates improve. It never falls, and it is re-estimated only while
    ``r`` exceeds :data:`REAL_MARGIN` times ``omega - 1``: near ``omega*`` the rate is
    ``omega - 1`` whatever ``theta2``, and noise there would push ``omega`` towards 2.

    Safeguard: from the iteration at which an item is first over-relaxed, with error ``e0`` and
    Sinkhorn's estimated rate ``r0``, its error must stay under ``OVERSHOOT * e0 * r0 ** k``
    after ``k`` more iterations, that is never fall behind Sinkhorn's iteration at that rate by
    more than the transient allowance :data:`OVERSHOOT`. The first error above it returns
    the item to ``omega = 1``; it then needs twice as many settled ratios before it tries
    again, and after :data:`ATTEMPTS` failures it stays at ``omega = 1``. So an over-relaxed
    stretch either falls geometrically to ``tol`` or ends, at most :data:`ATTEMPTS` of them
    end, and the rest is Sinkhorn's iteration, which converges from any positive scalings: an
    item converges whenever Sinkhorn's iteration does.
    """

    #: Relative spread of the last error ratios under which they count as settled.
    SETTLE_SPREAD = 0.1
    #: How many settled ratios an estimate of ``theta2`` needs (doubled after each failure).
    SETTLE_RATIOS = 3
    #: ``omega`` is re-estimated only while the ratio exceeds this many times ``omega - 1``.
    REAL_MARGIN = 1.5
    #: How far an over-relaxed stretch may rise above Sinkhorn's estimated decay: an
    #: over-relaxed row update leaves the rows inexact, so the first errors of a stretch exceed
    #: Sinkhorn's (about 5x where ``omega`` nears 1.5) before they fall faster.
    OVERSHOOT = 10.0
    #: Failed stretches after which the item stays at ``omega = 1``.
    ATTEMPTS = 4

    def __init__(self) -> None:
        self.omega = 1.0
        self.previous: float | None = None
        self.ratios: list[float] = []
        self.failures = 0
        self.envelope: float | None = None
        self.decay = 1.0

    def next(self, error: float) -> float:
        """``omega`` for the iteration that follows a check with this (max absolute marginal) ``error``."""
        previous, self.previous = self.previous, error
        if previous is None or not previous > 0 or self.failures >= self.ATTEMPTS:
            return self.omega
        if self.envelope is not None:
            self.envelope *= self.decay
            if not error <= self.envelope:  # also NaN: back to Sinkhorn's iteration
                self.omega, self.envelope, self.ratios = 1.0, None, []
                self.failures += 1
                return self.omega
        ratio = error / previous
        needed = self.SETTLE_RATIOS << self.failures
        self.ratios = [*self.ratios, ratio][-needed:]
        if len(self.ratios) < needed or not max(self.ratios) - min(self.ratios) <= self.SETTLE_SPREAD * ratio:
            return self.omega
        omega = self.omega
        if not self.REAL_MARGIN * (omega - 1.0) < ratio < 1.0:
            return omega
        theta = (ratio + omega - 1.0) / (omega * math.sqrt(ratio))
        if not theta < 1.0:
            return omega
        if self.envelope is None:  # ratio is Sinkhorn's here (omega == 1)
            self.envelope, self.decay = self.OVERSHOOT * error, ratio
        best = 2.0 / (1.0 + math.sqrt(1.0 - theta * theta))
        if best > omega:
            self.omega, self.ratios = best, []  # the ratios under the new omega settle anew
        return self.omega


class _ScaledIterate:
    """The tolerance mode's iterate for some batch items: the plan ``diag(u) stored diag(v)``,
    ``stored`` the plan of the log scalings ``(log_u, log_v)``: ``K`` after the first iteration
    (log scalings 0), the plan of the last log-domain iteration after one.

    Created by the first iteration (:func:`_scaled_first_iteration`, or in the log domain);
    :meth:`advance` then runs the loop of :func:`_scaled_plan_iterations`. The vectors ``u``,
    ``v``, ``a``, ``b`` are numpy arrays outside autograd on CPU (:class:`_NumpyVectors`),
    tensors elsewhere; ``log_u``, ``log_v`` and ``stored`` are always tensors.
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
        overrelax: bool,
    ) -> None:
        self.cost, self.epsilon, self.padded = cost, epsilon, padded
        self.log_a, self.log_b, self.row_bias, self.col_bias = log_a, log_b, row_bias, col_bias
        self.a_tensor = a
        self.ops = _NumpyVectors if not differentiable and cost.device.type == "cpu" else _TorchVectors
        xp = self.ops.xp
        self.a, self.b = self.ops.array(a), self.ops.array(b)
        if padded:  # 1 / 1 at zero-mass entries in _mass_over: their scalings stay 1
            self.a_safe, self.b_safe = xp.where(self.a > 0, self.a, 1.0), xp.where(self.b > 0, self.b, 1.0)
        self._kernel: Tensor | None = None
        first = None
        if not padded:
            if kernel_out is None:
                first = _scaled_first_iteration(self.log_kernel, a, b, None)
            else:  # -cost / epsilon written where K and then the plan go; log K is recomputed if a fallback needs it
                np.divide(cost.numpy(), -epsilon, out=kernel_out.numpy())
                first = _scaled_first_iteration(kernel_out, a, b, kernel_out)
        if first is None:
            self.log_u, self.log_v, stored, _ = self._log_domain_iteration(
                torch.zeros_like(a), torch.zeros_like(b), 1.0
            )
            self._store(stored, xp.ones_like(self.a), xp.ones_like(self.b))
        else:  # K itself is stored, with the log scalings 0 (no pass over the matrix to fold u and v into it)
            self.log_u, self.log_v = torch.zeros_like(a), torch.zeros_like(b)
            self._store(first[2], first[0], first[1])
        items = cost.shape[0]
        self.row_error = xp.zeros_like(self.a[:, 0])  # a Sinkhorn row update leaves the rows exact
        self.controls = [_Overrelaxation() for _ in range(items)] if overrelax else None
        self.runs = [1] * items
        self.done = [False] * items
        self.errors = [math.inf] * items
        self._transported: Array | None = None

    @property
    def log_kernel(self) -> Tensor:
        """``-cost / epsilon`` (see :func:`_log_kernel`), computed on first use."""
        if self._kernel is None:
            self._kernel = _log_kernel(self.cost, self.epsilon, self.row_bias, self.col_bias, self.padded)
        return self._kernel

    def _log_domain_iteration(
        self, log_u: Tensor, log_v: Tensor, omega: float | Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One over-relaxed iteration through log-sum-exp from the log scalings ``(log_u, log_v)``.

        Returns the new log scalings, their plan and its row sums.
        """
        log_v = _relaxed(log_v, _column_update(self.log_kernel, log_u, self.log_b, self.row_bias), omega)
        sinkhorn_u = _row_update(self.log_kernel, log_v, self.log_a, self.col_bias)
        log_u = _relaxed(log_u, sinkhorn_u, omega)
        rows = self.a_tensor * torch.exp(log_u - sinkhorn_u)  # a after Sinkhorn's row update; 0 at zero-mass rows
        return log_u, log_v, _plan(self.log_kernel, log_u + self.row_bias, log_v + self.col_bias), rows

    def _store(self, stored: Tensor, u: Array, v: Array) -> None:
        """Store a plan ``stored`` of the log scalings ``(log_u, log_v)`` with the current factors ``u``, ``v``.

        The factors' safe range is measured from these (see :data:`SCALED_PLAN_RANGE`).
        """
        self.stored = stored
        self.transposed, self.straight = self.ops.products(stored)
        self.u, self.v = u, v
        self.stored_u, self.stored_v = u, v

    def _mass_over(self, mass: Array, safe_mass: Array | None, sums: Array) -> Array:
        """``mass / sums``; 1 at zero-mass entries (``safe_mass`` 1 there, the sums exactly 0)."""
        if safe_mass is None:
            return mass / sums
        return safe_mass / self.ops.xp.where(mass > 0, sums, 1.0)

    def advance(self, tol: float, max_iterations: int) -> bool:
        """Check every item's marginals and take one more iteration for those not yet done; False once all are.

        An item is done from its first check with a marginal error below ``tol``, or after
        ``max_iterations``; its scalings stay as they are from then on (``omega = 0``).
        """
        if self._transported is None:
            self._transported = self.transposed(self.u)
        columns = self.v * self._transported  # the column sums of the current plan
        xp = self.ops.xp
        errors = xp.maximum(self.ops.row_max(xp.abs(columns - self.b)), self.row_error).tolist()
        omegas = []
        for item, error in enumerate(errors):
            if not self.done[item]:
                self.errors[item] = error
                self.done[item] = error < tol or self.runs[item] >= max_iterations
            if self.done[item]:
                omegas.append(0.0)
            else:
                omegas.append(1.0 if self.controls is None else self.controls[item].next(error))
                self.runs[item] += 1
        if all(self.done):
            return False
        self._step(omegas, columns)
        return True

    def _step(self, omegas: list[float], columns: Array) -> None:
        """One over-relaxed column-then-row update; in the log domain where a scaling would leave the safe range."""
        # one Python number where all items agree: x ** 1.0 is a copy in both libraries
        omega = omegas[0] if omegas.count(omegas[0]) == len(omegas) else self.ops.column(omegas, self.a)
        new_v = self.v * self._mass_over(self.b, self.b_safe if self.padded else None, columns) ** omega
        transported = self.straight(new_v)
        new_u = self.u * self._mass_over(self.a, self.a_safe if self.padded else None, self.u * transported) ** omega
        low, high = self.ops.extremes(new_u / self.stored_u, new_v / self.stored_v)
        self._transported = None
        if 1.0 / SCALED_PLAN_RANGE <= low and high <= SCALED_PLAN_RANGE:  # False for NaN too
            self.u, self.v = new_u, new_v
            if isinstance(omega, float) and omega == 1.0:  # Sinkhorn's row update leaves the rows exact (to rounding)
                self.row_error = self.ops.xp.zeros_like(self.row_error)
            else:
                self.row_error = self.ops.row_max(self.ops.xp.abs(new_u * transported - self.a))
            return
        # fold the factors into the log scalings and take this iteration in the log domain
        log_u = self.log_u + torch.log(self.ops.tensor(self.u))
        log_v = self.log_v + torch.log(self.ops.tensor(self.v))
        self.log_u, self.log_v, stored, rows = self._log_domain_iteration(
            log_u, log_v, omega if isinstance(omega, float) else self.ops.tensor(omega)
        )
        self._store(stored, self.ops.xp.ones_like(self.a), self.ops.xp.ones_like(self.b))
        self.row_error = self.ops.array((rows - self.a_tensor).detach().abs().amax(dim=1))

    def log_scalings(self) -> tuple[Tensor, Tensor]:
        """The ``(log_u, log_v)`` of the current plan, ``-inf`` at zero-mass entries."""
        return (
            self.log_u + torch.log(self.ops.tensor(self.u)) + self.row_bias,
            self.log_v + torch.log(self.ops.tensor(self.v)) + self.col_bias,
        )


#: Outside autograd on CPU the tolerance mode takes the batch in slices of about this many
#: bytes of plan, each on its own until it converges, so that a slice's matrix stays in cache
#: across its iterations: batch-wide passes run from memory once the batch outgrows the cache
#: (3-4x slower per iteration for 32 x 576 x 196 in float64 on a 1 MiB L2, 32 MiB L3). There,
#: 8 MiB slices (8 items) took 0.89x the time of 4 MiB ones, 2 MiB 1.06x and 16 MiB 1.18x:
#: smaller slices pay their per-iteration vector operations more often, larger ones leave the
#: cache that the machine's other processes share.
CACHE_SLICE_BYTES = 2**23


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
    overrelax: bool,
) -> tuple[Tensor, Tensor, int, Tensor, Tensor]:
    """Over-relaxed column-then-row updates as matrix-vector products with a stored plan until the
    marginals of each item are within ``tol`` (see the module docstring). Returns the log
    scalings (``-inf`` at zero-mass entries), the iterations run (the most any item took), the
    plan, and each item's marginal error at its last check.

    Outside autograd on CPU the batch is split into slices of :data:`CACHE_SLICE_BYTES`, each
    taken from its costs to its plan on its own. Every item stops at its own first check under
    ``tol``, so the slices give the iterates of the batch in one piece, to working precision (a
    slice's fallbacks to the log domain are its own, which changes nothing beyond rounding).
    """
    if max_iterations == 0:
        log_kernel = _log_kernel(cost, epsilon, row_bias, col_bias, padded)
        plan = _plan(log_kernel, row_bias, col_bias)
        return row_bias, col_bias, 0, plan, _marginal_error(plan, a, b)
    differentiable = torch.is_grad_enabled() and any(t.requires_grad for t in (cost, a, b))
    batch = cost.shape[0]
    sliced = not differentiable and cost.device.type == "cpu"
    width = max(1, CACHE_SLICE_BYTES // (cost[0].numel() * cost.element_size())) if sliced else batch
    written = torch.empty_like(cost) if sliced else None
    parts = [slice(start, start + width) for start in range(0, batch, width)]
    runs, errors, scalings = [], [], []
    for part in parts:
        # an out-of-range sum or step is detected and retaken in the log domain: numpy's warnings
        # for its infinities would only be noise
        with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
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
                None if written is None else written[part],
                overrelax,
            )
            while iterate.advance(tol, max_iterations):
                pass
        runs.extend(iterate.runs)
        errors.extend(iterate.errors)
        scalings.append(iterate.log_scalings())
        if written is not None:
            # Outside autograd the plan is diag(u) stored diag(v), which is exp(log K + log_u + log_v)
            # to working precision (module docstring), written while the slice is in cache: two
            # passes instead of an exponential.
            u, v = iterate.ops.tensor(iterate.u), iterate.ops.tensor(iterate.v)
            torch.mul(iterate.stored, u[:, :, None], out=written[part]).mul_(v[:, None, :])
    log_u, log_v = torch.cat([u for u, _ in scalings]), torch.cat([v for _, v in scalings])
    # under autograd (or off the CPU, in one piece): the exponential, so that the plan's gradient is
    # that of the log scalings
    plan = _plan(iterate.log_kernel, log_u, log_v) if written is None else written
    return log_u, log_v, max(runs), plan, torch.tensor(errors, dtype=cost.dtype, device=cost.device)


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
        Passed to :func:`sinkhorn_log` (``iterations``, ``tol``, ``max_iterations``, ``overrelax``).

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
