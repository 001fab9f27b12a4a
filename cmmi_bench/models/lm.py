"""Batched Levenberg–Marquardt: P independent nonlinear least-squares problems solved at once in torch.

Each problem ``p`` minimises ``cost_p = 1/2 ||r_p(x_p)||^2`` over ``x_p`` (n variables, m
residuals). One iteration, for every problem still running:

1. the Jacobian ``J`` (P, m, n) at the current point (reverse- or forward-mode autograd,
   central finite differences, or a user callable), or straight away the products ``J^T J``
   and ``J^T r`` from a user callable;
2. the damped normal equations ``(J^T J + lambda D) delta = -J^T r``, one batched solve, with
   ``D = I`` (the public CMMI refiner) or ``D = diag(J^T J)`` (Marquardt's scaling);
3. accept the step if it lowers the cost (``lambda *= 0.1``, not below ``damping_min``), reject
   it otherwise (``lambda *= 10``).

A problem stops when an accepted step lowers its cost by at most ``ftol`` times the cost,
when ``||J^T r||_inf <= gtol``, or when ``lambda`` exceeds ``damping_max`` (no step, however
short, lowers the cost any more: a minimum to working precision; the public code's
``lambda > 1e6`` exit); all three count as converged. Problems that are done keep their
state while the others go on; ``iterations`` counts each problem's own iterations.

Problem ``p``'s residuals must depend on ``x[p]`` only (the batched Jacobians rely on it).
By default the residual function is called on the whole batch, so it may close over
per-problem data of batch size P. With ``indexed=True`` it is called as ``residuals(x, index)``
on the problems still running only (``x`` (A, n) holds problems ``index`` (A,)), so finished
problems cost nothing: in POTR most candidates converge in a few iterations while a few take
three times as many.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import torch
from torch import Tensor
from torch.func import jacrev, jvp, vmap


class JacobianMethod(str, Enum):
    """How the residual Jacobian is computed."""

    autograd = "autograd"  # reverse mode: torch.func.jacrev, one vmapped backward per residual
    forward = "forward"  # forward mode: torch.func.jvp vmapped over the n unit tangents (needs forward-AD support)
    finite_difference = "finite-difference"  # central differences, 2n residual calls (the public CMMI code)


class DampingMode(str, Enum):
    """The damping matrix ``D`` of ``(J^T J + lambda D)``."""

    identity = "identity"  # lambda I: the public CMMI refiner
    marquardt = "marquardt"  # lambda diag(J^T J): scale-invariant


@dataclass(frozen=True)
class LMResult:
    """The outcome of :func:`levenberg_marquardt` for P problems.

    Attributes
    ----------
    x
        (P, n) the solutions.
    cost
        (P,) ``1/2 ||r(x)||^2`` at ``x``.
    iterations
        (P,) long, iterations run for each problem (one Jacobian and one trial step each).
    converged
        (P,) bool, stopped by ``ftol``, ``gtol`` or ``damping_max`` rather than ``max_iterations``.
    damping
        (P,) the final ``lambda``.
    """

    x: Tensor
    cost: Tensor
    iterations: Tensor
    converged: Tensor
    damping: Tensor


def batched_jacobian(
    residuals: Callable[[Tensor], Tensor],
    x: Tensor,
    method: JacobianMethod | str = JacobianMethod.autograd,
    *,
    fd_step: float = 1e-4,
) -> Tensor:
    """(P, m, n) Jacobians of P independent residual functions at ``x`` (P, n).

    ``"autograd"`` differentiates ``sum_p r_p`` in reverse mode (exact because problem ``p``
    only sees ``x[p]``); ``"forward"`` pushes the n unit tangents, each set in every problem at
    once; ``"finite-difference"`` takes central differences with the absolute step ``fd_step``.

    Examples
    --------
    >>> f = lambda x: torch.stack([x[:, 0] ** 2, x[:, 0] * x[:, 1]], dim=-1)
    >>> batched_jacobian(f, torch.tensor([[1.0, 2.0], [3.0, 4.0]])).tolist()
    [[[2.0, 0.0], [2.0, 1.0]], [[6.0, 0.0], [4.0, 3.0]]]
    """
    method = JacobianMethod(method)
    n = x.shape[-1]
    # torch.func types the transformed functions' results as Any; here they are Tensors.
    if method is JacobianMethod.autograd:
        per_output: Tensor = jacrev(lambda z: residuals(z).sum(0))(x)  # (m, P, n)
        return per_output.permute(1, 0, 2)
    if method is JacobianMethod.forward:
        tangents = torch.eye(n, dtype=x.dtype, device=x.device).unsqueeze(1).expand(n, *x.shape)
        per_tangent: Tensor = vmap(lambda e: jvp(residuals, (x,), (e,))[1])(tangents)  # (n, P, m)
        return per_tangent.permute(1, 2, 0)
    columns = []
    for i in range(n):
        step = torch.zeros_like(x)
        step[:, i] = fd_step
        columns.append((residuals(x + step) - residuals(x - step)) / (2.0 * fd_step))
    return torch.stack(columns, dim=-1)


def levenberg_marquardt(
    residuals: Callable[[Tensor], Tensor],
    x0: Tensor,
    *,
    jacobian: JacobianMethod | str | Callable[[Tensor], Tensor] = JacobianMethod.autograd,
    max_iterations: int = 50,
    damping: float = 1e-2,
    damping_mode: DampingMode | str = DampingMode.identity,
    damping_min: float = 1e-7,
    damping_max: float = 1e6,
    damping_decrease: float = 0.1,
    damping_increase: float = 10.0,
    ftol: float | None = None,
    gtol: float = 1e-10,
    fd_step: float = 1e-4,
    indexed: bool = False,
    normal_equations: Callable[..., tuple[Tensor, Tensor, Tensor]] | None = None,
    bounds: tuple[float, float] | None = None,
) -> LMResult:
    """Minimise ``1/2 ||r_p(x_p)||^2`` for P problems at once.

    Parameters
    ----------
    residuals
        ``(P, n) -> (P, m)``; problem ``p``'s residuals depend on ``x[p]`` only. With
        ``jacobian="autograd"``/``"forward"`` it must be traceable by ``torch.func``
        (no in-place updates of its input, no ``.item()``).
    x0
        (P, n) starting points; the dtype and device of the whole computation.
    jacobian
        ``"autograd"``, ``"forward"``, ``"finite-difference"`` (see :func:`batched_jacobian`),
        or a callable ``(P, n) -> (P, m, n)``.
    max_iterations
        Upper bound on each problem's iterations.
    damping, damping_mode, damping_min, damping_max, damping_decrease, damping_increase
        Initial ``lambda`` (per problem from then on), the damping matrix, its bounds and the
        factors applied on an accepted and on a rejected step (defaults: the public CMMI
        refiner, 1e-2, lambda I, [1e-7, 1e6], 0.1 and 10).
    ftol
        Relative cost decrease below which an accepted step ends the problem; default
        ``max(1e-10, 10 eps)`` of the dtype (1e-10 in float64, 1.2e-6 in float32).
    gtol
        Gradient (``J^T r``) infinity norm that ends the problem.
    fd_step
        Absolute step of the central differences (the public code: 1e-4).
    indexed
        ``residuals`` (and a callable ``jacobian`` or ``normal_equations``) take
        ``(x (A, n), index (A,) long)``, the problems still running, instead of the whole
        ``(P, n)`` batch.
    normal_equations
        Instead of ``jacobian`` (and of ``residuals``, which is then not called): a callable
        ``x -> (r (P, m), J^T J (P, n, n), J^T r (P, n))`` at ``x``, for problems whose
        Jacobian is structured enough that the products are cheaper than the matrix (POTR's is
        block-diagonal but for its smoothness rows). The solver then evaluates every trial
        point once, products included, and keeps those of the accepted ones.
    bounds
        ``(lower, upper)`` for every variable: every trial point (and ``x0``) is projected onto
        this box, and a step is judged by the point it lands on. For problems whose
        minimiser may run off to infinity along a flat direction; inside the box, plain LM.

    Returns
    -------
    LMResult

    Examples
    --------
    >>> def rosenbrock(x):  # minimum 0 at (1, 1)
    ...     return torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], dim=-1)
    >>> x0 = torch.tensor([[-1.2, 1.0], [0.5, 0.5]], dtype=torch.float64)
    >>> out = levenberg_marquardt(rosenbrock, x0, max_iterations=200)
    >>> out.x.round(decimals=6).tolist(), out.converged.tolist()
    ([[1.0, 1.0], [1.0, 1.0]], [True, True])
    """
    if x0.dim() != 2:
        raise ValueError(f"x0 must be (P, n), got shape {tuple(x0.shape)}")
    x = x0.detach().clone()
    if bounds is not None:
        x = x.clamp(*bounds)

    def running(fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` as a function of the running problems, ``(z (A, n), index (A,)) -> rows index``."""
        if indexed:
            return fn

        def on_running(z: Tensor, index: Tensor) -> Any:
            out = fn(x.index_copy(0, index, z))  # the whole batch with the running problems' rows replaced
            return tuple(part[index] for part in out) if isinstance(out, tuple) else out[index]

        return on_running

    residuals_of = running(residuals)
    evaluate: Callable[[Tensor, Tensor], tuple[Tensor, Tensor | None, Tensor | None]]
    normal_of: Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]] | None = None
    if normal_equations is not None:
        evaluate = running(normal_equations)
    else:
        evaluate = lambda z, index: (residuals_of(z, index), None, None)  # noqa: E731
        if callable(jacobian) and not isinstance(jacobian, str):
            jacobian_of = running(jacobian)
        else:
            method = JacobianMethod(jacobian)
            jacobian_of = lambda z, index: batched_jacobian(  # noqa: E731
                lambda w: residuals_of(w, index), z, method, fd_step=fd_step
            )

        def normal_of(z: Tensor, index: Tensor, r: Tensor) -> tuple[Tensor, Tensor]:
            jac = jacobian_of(z, index)
            return jac.transpose(-1, -2) @ jac, (jac.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)

    if ftol is None:
        ftol = max(1e-10, 10.0 * torch.finfo(x0.dtype).eps)

    # the solver itself is not differentiated (torch.func ignores this for the Jacobians); in inference mode
    # torch skips the autograd bookkeeping of every operation (POTR's bench case: 8 % faster)
    with torch.inference_mode():
        result = _solve(
            evaluate,
            normal_of,
            x,
            DampingMode(damping_mode),
            max_iterations,
            float(damping),
            damping_min,
            damping_max,
            damping_decrease,
            damping_increase,
            ftol,
            gtol,
            bounds,
        )
    # tensors made in inference mode cannot take part in autograd later: hand back ordinary ones
    return LMResult(**{field.name: getattr(result, field.name).clone() for field in dataclasses.fields(result)})


def _solve(
    evaluate: Callable[[Tensor, Tensor], tuple[Tensor, Tensor | None, Tensor | None]],
    normal_of: Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]] | None,
    x: Tensor,
    mode: DampingMode,
    max_iterations: int,
    damping: float,
    damping_min: float,
    damping_max: float,
    damping_decrease: float,
    damping_increase: float,
    ftol: float,
    gtol: float,
    bounds: tuple[float, float] | None,
) -> LMResult:
    """The LM loop on the running problems; ``x`` (P, n) is updated in place.

    ``evaluate`` gives the residuals at a point, with ``J^T J`` and ``J^T r`` there or Nones;
    then ``normal_of(x, index, r)`` forms them at the current point of each iteration.
    """
    problems = x.shape[0]
    # the running problems' state lives in a compact working set (rows aligned with ``index``);
    # a problem's row is written back to the full arrays when it stops
    index = torch.arange(problems, device=x.device)
    x_a = x.clone()
    r_a: Tensor | None
    r_a, jtj_a, grad_a = evaluate(x_a.clone(), index)
    cost_a = 0.5 * (r_a * r_a).sum(-1)
    if normal_of is None:
        r_a = None  # every evaluation brings J^T J and J^T r along: the residuals only give the cost
    lam_a = torch.full((problems,), damping, dtype=x.dtype, device=x.device)
    iterations_a = torch.zeros(problems, dtype=torch.long, device=x.device)
    cost, lam, iterations = cost_a.clone(), lam_a.clone(), iterations_a.clone()
    converged = torch.zeros(problems, dtype=torch.bool, device=x.device)

    def write_back(rows: Tensor, done: bool) -> None:
        where = index[rows]
        x[where], cost[where], lam[where], iterations[where] = x_a[rows], cost_a[rows], lam_a[rows], iterations_a[rows]
        converged[where] = done

    for _ in range(max_iterations):
        if normal_of is None:
            assert jtj_a is not None and grad_a is not None
            jtj, grad = jtj_a, grad_a
        else:
            assert r_a is not None
            jtj, grad = normal_of(x_a, index, r_a)
        flat = grad.abs().amax(-1) <= gtol
        going = ~flat
        damped = jtj.clone()  # J^T J + lambda D, D diagonal: one copy of J^T J with lambda D added in place
        diagonal = damped.diagonal(dim1=-2, dim2=-1)
        diagonal.add_(
            lam_a.unsqueeze(-1) if mode is DampingMode.identity else lam_a.unsqueeze(-1) * diagonal.clamp_min(1e-12)
        )
        delta, info = torch.linalg.solve_ex(damped, -grad)
        solved = (info == 0) & torch.isfinite(delta).all(-1)
        delta = torch.where((going & solved).unsqueeze(-1), delta, torch.zeros_like(delta))
        x_trial = x_a + delta
        if bounds is not None:
            x_trial = x_trial.clamp(*bounds)
            delta = x_trial - x_a
        r_trial, jtj_trial, grad_trial = evaluate(x_trial, index)
        cost_trial = 0.5 * (r_trial * r_trial).sum(-1)
        accept = going & solved & torch.isfinite(cost_trial) & (cost_trial < cost_a)
        # MINPACK's rule: the actual and the predicted (linear model) reductions are both small,
        # so a step that gained little only because the model was poor does not end the problem
        predicted = -((grad * delta).sum(-1) + 0.5 * (delta.unsqueeze(-2) @ jtj @ delta.unsqueeze(-1)).view(-1))
        small = accept & (cost_a - cost_trial <= ftol * cost_a) & (predicted <= ftol * cost_a)
        lam_a = torch.where(
            accept,
            (lam_a * damping_decrease).clamp_min(damping_min),
            torch.where(going, lam_a * damping_increase, lam_a),
        )
        x_a = torch.where(accept.unsqueeze(-1), x_trial, x_a)
        if r_a is not None:
            r_a = torch.where(accept.unsqueeze(-1), r_trial, r_a)
        cost_a = torch.where(accept, cost_trial, cost_a)
        if jtj_trial is not None and grad_trial is not None:
            jtj_a = torch.where(accept.view(-1, 1, 1), jtj_trial, jtj)
            grad_a = torch.where(accept.unsqueeze(-1), grad_trial, grad)
        iterations_a = iterations_a + going.long()
        done = flat | small | (going & (lam_a > damping_max))
        if bool(done.any()):
            write_back(done, True)
            keep = ~done
            index, x_a, cost_a, lam_a, iterations_a = (
                index[keep],
                x_a[keep],
                cost_a[keep],
                lam_a[keep],
                iterations_a[keep],
            )
            if r_a is not None:
                r_a = r_a[keep]
            if jtj_a is not None and grad_a is not None:
                jtj_a, grad_a = jtj_a[keep], grad_a[keep]
            if index.numel() == 0:
                break
    if index.numel():
        write_back(torch.ones_like(index, dtype=torch.bool), False)  # stopped by the iteration cap
    return LMResult(x=x, cost=cost, iterations=iterations, converged=converged, damping=lam)
