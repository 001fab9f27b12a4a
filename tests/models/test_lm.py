"""Our batched Levenberg–Marquardt against scipy.optimize.least_squares on the same objectives."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import least_squares

from cmmi_bench.models.lm import batched_jacobian, levenberg_marquardt
from cmmi_bench.models.refine import BevGridSpec, RefinementConfig, potr_residuals


def _close(actual: torch.Tensor, expected: torch.Tensor, rtol: float = 1e-6, atol: float = 1e-8) -> None:
    """np.testing.assert_allclose on tensors (torch.testing's first call costs seconds of imports)."""
    np.testing.assert_allclose(actual.detach().cpu().numpy(), expected.detach().cpu().numpy(), rtol=rtol, atol=atol)


def rosenbrock_plus(x: torch.Tensor) -> torch.Tensor:
    """Rosenbrock with an extra residual that the valley cannot zero: minimum cost > 0."""
    return torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0], 0.3 * (x[:, 0] * x[:, 1] - 2)], dim=-1)


def _scipy_costs(fun, x0: np.ndarray, method: str, exact_jacobian: bool = False) -> np.ndarray:
    """scipy's optimum of each problem alone (the others held at their start), tolerances at their floor."""
    costs = []
    for p, start in enumerate(x0):

        def single(z, p=p):
            x = torch.from_numpy(x0.copy())
            x[p] = torch.from_numpy(z)
            return fun(x)[p].numpy()

        def jac(z, p=p):
            x = torch.from_numpy(x0.copy())
            x[p] = torch.from_numpy(z)
            return batched_jacobian(fun, x)[p].numpy()

        tol = dict(ftol=1e-15, xtol=1e-15, gtol=1e-15)
        costs.append(
            least_squares(
                single, start, jac=jac if exact_jacobian else "2-point", method=method, max_nfev=20000, **tol
            ).cost
        )
    return np.array(costs)


@pytest.mark.parametrize("jacobian", ["autograd", "forward", "finite-difference"])
def test_rosenbrock_batch_reaches_the_scipy_optimum(jacobian: str) -> None:
    x0 = torch.tensor([[-1.2, 1.0], [0.5, 0.5], [3.0, -2.0], [1.15, 1.35]], dtype=torch.float64)
    out = levenberg_marquardt(rosenbrock_plus, x0, jacobian=jacobian, max_iterations=300)
    assert bool(out.converged.all())
    assert len(set(out.iterations.tolist())) > 1  # problems finish at their own pace
    for method in ("lm", "trf"):
        reference = _scipy_costs(rosenbrock_plus, x0.numpy(), method)
        np.testing.assert_allclose(out.cost.numpy(), reference, rtol=1e-6)


def test_exponential_fits_with_different_data() -> None:
    gen = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 4, 25, dtype=torch.float64)
    truth = torch.tensor([[2.0, 0.7, 0.1], [5.0, 1.5, -0.3], [0.5, 0.2, 1.0]], dtype=torch.float64)
    y = (
        truth[:, :1] * torch.exp(-truth[:, 1:2] * t)
        + truth[:, 2:]
        + 0.05 * torch.randn(3, 25, generator=gen, dtype=torch.float64)
    )

    def fit(x: torch.Tensor) -> torch.Tensor:
        return x[:, :1] * torch.exp(-x[:, 1:2] * t) + x[:, 2:] - y

    x0 = torch.tensor([[1.0, 1.0, 0.0]] * 3, dtype=torch.float64)
    for mode in ("identity", "marquardt"):
        out = levenberg_marquardt(fit, x0, damping_mode=mode, max_iterations=200)
        assert bool(out.converged.all())
        np.testing.assert_allclose(out.cost.numpy(), _scipy_costs(fit, x0.numpy(), "lm"), rtol=1e-6)


def test_iteration_cap_and_user_jacobian() -> None:
    x0 = torch.tensor([[-1.2, 1.0], [1.1597, 1.3454]], dtype=torch.float64)
    capped = levenberg_marquardt(rosenbrock_plus, x0, max_iterations=3)
    assert capped.iterations.tolist()[0] == 3 and not bool(capped.converged[0])

    def analytic(x: torch.Tensor) -> torch.Tensor:
        zero = torch.zeros_like(x[:, 0])
        rows = [
            [-20 * x[:, 0], torch.full_like(zero, 10.0)],
            [torch.full_like(zero, -1.0), zero],
            [0.3 * x[:, 1], 0.3 * x[:, 0]],
        ]
        return torch.stack([torch.stack(r, -1) for r in rows], 1)

    _close(batched_jacobian(rosenbrock_plus, x0), analytic(x0))
    out = levenberg_marquardt(rosenbrock_plus, x0, jacobian=analytic, max_iterations=300)
    reference = levenberg_marquardt(rosenbrock_plus, x0, max_iterations=300)
    _close(out.cost, reference.cost, rtol=1e-9, atol=0)

    def normal_equations(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        r, jac = rosenbrock_plus(x), analytic(x)
        return r, jac.transpose(1, 2) @ jac, (jac.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1)

    fused = levenberg_marquardt(rosenbrock_plus, x0, normal_equations=normal_equations, max_iterations=300)
    _close(fused.x, out.x, rtol=1e-12, atol=1e-12)  # the same iterates, each point evaluated once
    assert torch.equal(fused.iterations, out.iterations)


def test_bounds_project_the_iterates_onto_the_box() -> None:
    def pull(x: torch.Tensor) -> torch.Tensor:  # minimum at (5, 0.5): outside the box in x only
        return torch.stack([x[:, 0] - 5.0, 2.0 * (x[:, 1] - 0.5)], -1)

    x0 = torch.tensor([[0.0, 0.0], [3.0, 0.9]], dtype=torch.float64)
    out = levenberg_marquardt(pull, x0, bounds=(-1.0, 1.0), max_iterations=100)
    _close(
        out.x, torch.tensor([[1.0, 0.5], [1.0, 0.5]], dtype=torch.float64), rtol=0, atol=1e-6
    )  # x0[1] starts projected
    assert bool(out.converged.all())
    free = levenberg_marquardt(pull, x0, max_iterations=100)
    _close(free.x, torch.tensor([[5.0, 0.5], [5.0, 0.5]], dtype=torch.float64), rtol=0, atol=1e-6)
    inside = levenberg_marquardt(rosenbrock_plus, x0, bounds=(-10.0, 10.0), max_iterations=300)
    _close(inside.x, levenberg_marquardt(rosenbrock_plus, x0, max_iterations=300).x, rtol=0, atol=0)


def test_indexed_residuals_see_only_the_running_problems_and_give_the_same_result() -> None:
    x0 = torch.tensor([[-1.2, 1.0], [1.1597, 1.3454], [0.0, 0.0], [3.0, -2.0]], dtype=torch.float64)
    seen: list[int] = []

    def indexed(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        assert x.shape == (len(index), 2)
        seen.append(len(index))
        return rosenbrock_plus(x)  # each problem's residuals depend on its own row only

    for jacobian in ("autograd", "finite-difference"):
        seen.clear()
        out = levenberg_marquardt(indexed, x0, jacobian=jacobian, max_iterations=300, indexed=True)
        whole = levenberg_marquardt(rosenbrock_plus, x0, jacobian=jacobian, max_iterations=300)
        _close(out.x, whole.x, rtol=1e-12, atol=1e-12)
        assert out.iterations.tolist() == whole.iterations.tolist() and bool(out.converged.all())
        assert seen[0] == 4 and min(seen) < 4  # finished problems leave the batch


def _potr_problem(smooth_field: bool, b: int = 2):
    gen = torch.Generator().manual_seed(5)
    bev = BevGridSpec(-10.0, 30.0, -10.0, 10.0, 0.5)  # 80 x 40
    k, t = 3, 8
    if smooth_field:  # class probabilities affine in (x, y): bilinear sampling is exact, the cost is smooth
        x, y = (torch.from_numpy(c) for c in bev.pixel_centres())
        walk = (0.5 + 0.04 * y[None, :] + 0.005 * x[:, None]).clamp(0, 1).to(torch.float64)
        seg = torch.zeros(b, 6, *bev.shape, dtype=torch.float64)
        seg[:, 2], seg[:, 0] = walk, 1 - walk
    else:  # a random (piecewise-bilinear, kinked) field
        raw = torch.rand(b, 6, *bev.shape, generator=gen, dtype=torch.float64)
        seg = torch.nn.functional.avg_pool2d(raw, 5, stride=1, padding=2)
        seg = seg / seg.sum(1, keepdim=True)
    boxes = torch.tensor(
        [[[8.0, 0.5, 0.0, 4.5, 1.9, 1.5, 0.1], [16.0, -3.0, 0.0, 4.0, 1.8, 1.5, 0.0]]] * b, dtype=torch.float64
    )
    boxes[-1, :, 1] += 1.0
    base = torch.stack([torch.linspace(2.5, 20, t), torch.zeros(t)], -1).to(torch.float64)
    cands = base + 0.4 * torch.randn(b, k, t, 2, generator=gen, dtype=torch.float64)
    config = RefinementConfig(drcm_decay=1.5, drcm_weight=2.0)

    def residuals(x: torch.Tensor) -> torch.Tensor:
        return potr_residuals(x.view(b, k, t, 2), cands, seg, boxes, None, bev, config).view(b * k, -1)

    return residuals, cands.reshape(b * k, 2 * t)


def test_small_potr_problem_reaches_the_scipy_optimum() -> None:
    residuals, x0 = _potr_problem(smooth_field=True)
    ours = levenberg_marquardt(residuals, x0, max_iterations=200)
    assert bool(ours.converged.all())
    assert float((ours.cost / (0.5 * (residuals(x0) ** 2).sum(-1))).max()) < 0.99  # every candidate improved
    for method in ("lm", "trf"):
        np.testing.assert_allclose(
            ours.cost.numpy(), _scipy_costs(residuals, x0.numpy(), method, exact_jacobian=True), rtol=1e-6
        )


def test_potr_on_a_kinked_risk_field_is_no_worse_than_scipy() -> None:
    # bilinear sampling has kinks at pixel edges; MINPACK may stop on one, ours must not end higher
    residuals, x0 = _potr_problem(smooth_field=False, b=1)
    ours = levenberg_marquardt(residuals, x0, jacobian="finite-difference", fd_step=1e-6, max_iterations=100)
    reference = _scipy_costs(residuals, x0.numpy(), "lm")
    assert bool((ours.cost.numpy() <= reference * (1 + 1e-6)).all())
    np.testing.assert_allclose(ours.cost.numpy(), reference, rtol=1e-4)  # the same minima, up to the kinks


def test_the_solution_takes_part_in_autograd() -> None:
    """The loop runs in inference mode; what it hands back is ordinary tensors all the same."""
    x0 = torch.tensor([[-1.2, 1.0]], dtype=torch.float64)
    out = levenberg_marquardt(lambda x: torch.stack([10 * (x[:, 1] - x[:, 0] ** 2), 1 - x[:, 0]], dim=-1), x0)
    weight = torch.ones(2, dtype=torch.float64, requires_grad=True)
    (out.x * weight).sum().backward()  # an inference tensor cannot be saved for backward
    assert weight.grad is not None and not any(t.is_inference() for t in (out.x, out.cost, out.iterations))
