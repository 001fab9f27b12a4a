"""``cmmi_bench.models.sinkhorn`` against POT (``ot.bregman.sinkhorn_log``, ``ot.batch``) on the same problems.

POT runs on numpy float64 copies of the inputs; every expected plan below comes from POT, and
every marginal from summing the returned plan here.
"""

from __future__ import annotations

import numpy as np
import ot
import pytest
import torch
from ot.bregman import sinkhorn_log as pot_sinkhorn_log

from cmmi_bench.core.errors import InputError
from cmmi_bench.models import sinkhorn as sinkhorn_module
from cmmi_bench.models.sinkhorn import plan_entropy, sinkhorn_distance, sinkhorn_log

EPSILON = 0.1


def random_problem(seed: int, batch: int = 3, rows: int = 7, cols: int = 5, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    cost = torch.rand(batch, rows, cols, generator=g, dtype=dtype)
    a = torch.rand(batch, rows, generator=g, dtype=dtype) + 0.1
    b = torch.rand(batch, cols, generator=g, dtype=dtype) + 0.1
    return cost, a / a.sum(1, keepdim=True), b / b.sum(1, keepdim=True)


def pot_plan(cost: torch.Tensor, a: torch.Tensor, b: torch.Tensor, **kw) -> np.ndarray:
    return pot_sinkhorn_log(a.numpy(), b.numpy(), cost.numpy(), EPSILON, **kw)


def test_tolerance_mode_meets_both_marginals_float64():
    cost, a, b = random_problem(0)
    result = sinkhorn_log(cost, EPSILON, a, b, tol=1e-10, max_iterations=10_000)
    plan = result.plan.numpy()
    row_error = np.abs(plan.sum(axis=2) - a.numpy()).max()
    col_error = np.abs(plan.sum(axis=1) - b.numpy()).max()
    assert row_error < 1e-6 and col_error < 1e-6
    assert col_error < 1e-10 and row_error < 1e-10  # what tol asked for
    np.testing.assert_allclose(
        result.marginal_error.numpy(),
        np.maximum(np.abs(plan.sum(axis=2) - a.numpy()).max(axis=1), np.abs(plan.sum(axis=1) - b.numpy()).max(axis=1)),
        atol=1e-15,
    )  # torch and numpy sum in different orders: errors ~1e-17 differ by round-off
    assert 0 < result.iterations < 10_000


def test_converged_plan_equals_pot_sinkhorn_log():
    cost, a, b = random_problem(1)
    ours = sinkhorn_log(cost, EPSILON, a, b, tol=1e-13, max_iterations=10_000).plan.numpy()
    for i in range(cost.shape[0]):
        expected = pot_plan(cost[i], a[i], b[i], numItermax=100_000, stopThr=1e-15)
        np.testing.assert_allclose(ours[i], expected, rtol=1e-6, atol=1e-12)
        via_solve = ot.sinkhorn(
            a[i].numpy(),
            b[i].numpy(),
            cost[i].numpy(),
            EPSILON,
            method="sinkhorn_log",
            numItermax=100_000,
            stopThr=1e-15,
        )
        np.testing.assert_allclose(ours[i], via_solve, rtol=1e-6, atol=1e-12)


def test_fixed_iterations_equal_pot_after_the_same_number_of_iterations():
    cost, a, b = random_problem(2)
    for iterations in (1, 3, 12):
        result = sinkhorn_log(cost, EPSILON, a, b, iterations=iterations)
        assert result.iterations == iterations
        for i in range(cost.shape[0]):
            expected = pot_plan(cost[i], a[i], b[i], numItermax=iterations, stopThr=0.0, warn=False)
            np.testing.assert_allclose(result.plan[i].numpy(), expected, rtol=1e-10, atol=1e-15)


@pytest.mark.parametrize("scaling_range", [1.0 + 1e-12, sinkhorn_module.SCALED_PLAN_RANGE, float("inf")])
def test_tolerance_mode_iterates_equal_pot_whether_or_not_it_falls_back_to_the_log_domain(monkeypatch, scaling_range):
    # range ~1: every iteration is taken in the log domain; inf: never (pure matrix-vector products)
    monkeypatch.setattr(sinkhorn_module, "SCALED_PLAN_RANGE", scaling_range)
    cost, a, b = random_problem(8)
    cost = cost * 20.0  # cost / epsilon up to 200: the first scalings are far from their limit
    for iterations in (2, 7, 40):
        # tol 0: runs every iteration; Sinkhorn's iterations, not over-relaxed ones
        result = sinkhorn_log(cost, EPSILON, a, b, tol=0.0, max_iterations=iterations, overrelax=False)
        assert result.iterations == iterations
        for i in range(cost.shape[0]):
            expected = pot_plan(cost[i], a[i], b[i], numItermax=iterations, stopThr=0.0, warn=False)
            np.testing.assert_allclose(result.plan[i].numpy(), expected, rtol=1e-9, atol=1e-15)


def test_over_relaxed_iterations_are_the_same_whether_or_not_they_fall_back_to_the_log_domain(monkeypatch):
    cost, a, b = random_problem(8)
    cost = cost * 20.0
    tol = 1e-12
    plain = sinkhorn_log(cost, EPSILON, a, b, tol=tol, max_iterations=10_000, overrelax=False)
    results = []
    for scaling_range in (1.0 + 1e-12, float("inf")):  # every iteration in the log domain, or none
        monkeypatch.setattr(sinkhorn_module, "SCALED_PLAN_RANGE", scaling_range)
        results.append(sinkhorn_log(cost, EPSILON, a, b, tol=tol, max_iterations=10_000))
    # the same relaxations, so the same iteration count (fewer than Sinkhorn's: they were over-relaxed);
    # over-relaxed transients amplify the two forms' different rounding, so the plans agree to the tolerance
    assert results[0].iterations == results[1].iterations < plain.iterations
    np.testing.assert_allclose(results[0].plan.numpy(), results[1].plan.numpy(), rtol=0, atol=10 * tol)
    np.testing.assert_allclose(results[1].plan.numpy(), plain.plan.numpy(), rtol=0, atol=10 * tol)


def test_over_relaxation_gives_pot_plan_in_fewer_iterations():
    cost, a, b = random_problem(12, batch=4, rows=30, cols=20)
    cost = cost * 3.0  # cost / epsilon up to 30: Sinkhorn's iteration needs hundreds of iterations here
    over = sinkhorn_log(cost, EPSILON, a, b, tol=1e-12, max_iterations=100_000)
    plain = sinkhorn_log(cost, EPSILON, a, b, tol=1e-12, max_iterations=100_000, overrelax=False)
    assert 2 * over.iterations < plain.iterations
    assert (over.marginal_error < 1e-12).all()
    for i in range(cost.shape[0]):
        expected = pot_plan(cost[i], a[i], b[i], numItermax=100_000, stopThr=1e-15)
        np.testing.assert_allclose(over.plan[i].numpy(), expected, rtol=1e-6, atol=1e-12)


def test_each_item_stops_at_its_own_iteration():
    cost, a, b = random_problem(13, batch=3)
    cost[1] *= 8.0  # item 1 needs many more iterations than the others
    together = sinkhorn_log(cost, EPSILON, a, b, tol=1e-12, max_iterations=10_000)
    alone = [
        sinkhorn_log(cost[i : i + 1], EPSILON, a[i : i + 1], b[i : i + 1], tol=1e-12, max_iterations=10_000)
        for i in range(3)
    ]
    assert together.iterations == max(r.iterations for r in alone) > min(r.iterations for r in alone)
    for i, result in enumerate(alone):
        np.testing.assert_allclose(together.plan[i].numpy(), result.plan[0].numpy(), rtol=1e-12, atol=1e-18)


def settled_control(rate: float):
    """A controller fed Sinkhorn errors decaying at ``rate`` until it over-relaxes; its omegas and last error."""
    control = sinkhorn_module._Overrelaxation()
    omegas = [control.next(rate**k) for k in range(control.SETTLE_RATIOS + 1)]
    return control, omegas, rate**control.SETTLE_RATIOS


def test_over_relaxation_starts_at_the_optimum_for_the_settled_rate():
    rate = 0.5
    control, omegas, _ = settled_control(rate)
    assert omegas[:-1] == [1.0] * control.SETTLE_RATIOS  # Sinkhorn's iterations until the ratios settle
    assert omegas[-1] == pytest.approx(2.0 / (1.0 + np.sqrt(1.0 - rate)))


def test_over_relaxation_returns_to_sinkhorn_when_its_errors_fall_behind():
    rate = 0.5
    control, omegas, start = settled_control(rate)
    envelope = control.OVERSHOOT * start
    assert control.next(0.99 * envelope * rate) == omegas[-1]  # under Sinkhorn's decay with the allowance
    assert control.next(1.01 * envelope * rate**2) == 1.0  # above it: back to Sinkhorn's iteration
    assert control.failures == 1
    control.failures = control.ATTEMPTS  # after the last failure: Sinkhorn's iteration whatever the errors
    assert all(control.next(rate**k) == 1.0 for k in range(20))
    control, _, _ = settled_control(rate)
    assert control.next(float("nan")) == 1.0 and control.failures == 1


def test_tolerance_mode_converges_when_every_over_relaxed_stretch_fails(monkeypatch):
    monkeypatch.setattr(sinkhorn_module._Overrelaxation, "OVERSHOOT", 0.0)  # the first check of each stretch fails
    cost, a, b = random_problem(12, batch=4, rows=30, cols=20)
    cost = cost * 3.0
    result = sinkhorn_log(cost, EPSILON, a, b, tol=1e-12, max_iterations=100_000)
    assert (result.marginal_error < 1e-12).all()
    for i in range(cost.shape[0]):
        expected = pot_plan(cost[i], a[i], b[i], numItermax=100_000, stopThr=1e-15)
        np.testing.assert_allclose(result.plan[i].numpy(), expected, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("slice_bytes", [1, sinkhorn_module.CACHE_SLICE_BYTES])
def test_tolerance_mode_gives_the_same_plan_under_autograd_and_outside_it(monkeypatch, slice_bytes):
    # outside autograd the batch is taken in slices (1 byte: one item each), with numpy's products,
    # and the plan is diag(u) S diag(v); under autograd in one piece, torch's products and the
    # exponential of the log scalings
    monkeypatch.setattr(sinkhorn_module, "CACHE_SLICE_BYTES", slice_bytes)
    cost, a, b = random_problem(10, batch=4, rows=9, cols=6)
    cost[0] *= 8.0  # item 0 converges in many more iterations than the others: the slices stop apart
    plain = sinkhorn_log(cost, EPSILON, a, b, tol=1e-12, max_iterations=10_000)
    tracked = sinkhorn_log(cost.clone().requires_grad_(True), EPSILON, a, b, tol=1e-12, max_iterations=10_000)
    assert tracked.plan.requires_grad and not plain.plan.requires_grad
    assert tracked.iterations == plain.iterations
    np.testing.assert_allclose(plain.plan.numpy(), tracked.plan.detach().numpy(), rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(plain.log_u.numpy(), tracked.log_u.detach().numpy(), rtol=1e-12)


def test_a_column_beyond_the_exponential_range_takes_the_first_iteration_in_the_log_domain():
    cost, a, b = random_problem(11)
    shifted = cost.clone()
    shifted[:, :, 2] += 80.0  # cost / epsilon ~ 800 down a whole column: exp underflows to 0 there
    log_kernel = shifted / -EPSILON
    assert sinkhorn_module._scaled_first_iteration(log_kernel, a, b, None) is None
    in_range = log_kernel - log_kernel.amax(dim=1, keepdim=True)  # every column's largest entry 1
    assert sinkhorn_module._scaled_first_iteration(in_range, a, b, None) is not None
    # a constant added to a column is absorbed by its scaling: the plan is that of the unshifted costs
    ours = sinkhorn_log(shifted, EPSILON, a, b, tol=1e-11, max_iterations=10_000).plan.numpy()
    for i in range(cost.shape[0]):
        np.testing.assert_allclose(
            ours[i], pot_plan(cost[i], a[i], b[i], numItermax=100_000, stopThr=1e-15), rtol=1e-6, atol=1e-12
        )


def test_uniform_marginals_equal_pot_batch_solver():
    cost, _, _ = random_problem(3, batch=4, rows=6, cols=9)
    ours = sinkhorn_log(cost, EPSILON, tol=1e-13, max_iterations=10_000).plan.numpy()
    expected = ot.batch.solve_batch(cost.numpy(), EPSILON, max_iter=100_000, tol=1e-14, method="log_sinkhorn").plan
    np.testing.assert_allclose(ours, expected, rtol=1e-6, atol=1e-12)


def test_zero_mass_entries_give_zero_rows_and_the_unmasked_solution():
    cost, a, b = random_problem(4)
    keep_rows = np.array([0, 1, 3, 4, 6])
    keep_cols = np.array([0, 2, 3])
    a = torch.zeros_like(a).index_copy(1, torch.from_numpy(keep_rows), a[:, keep_rows])
    b = torch.zeros_like(b).index_copy(1, torch.from_numpy(keep_cols), b[:, keep_cols])
    a, b = a / a.sum(1, keepdim=True), b / b.sum(1, keepdim=True)
    padded_cost = cost.clone()
    padded_cost[:, 2, :] = float("nan")  # padded rows/cols may hold anything
    padded_cost[:, :, 4] = float("inf")
    padded_cost.requires_grad_(True)
    result = sinkhorn_log(padded_cost, EPSILON, a, b, tol=1e-13, max_iterations=10_000)
    plan = result.plan.detach().numpy()
    assert np.isfinite(plan).all()
    assert (plan[:, [2, 5], :] == 0).all() and (plan[:, :, [1, 4]] == 0).all()
    assert torch.isneginf(result.log_u[:, [2, 5]]).all() and torch.isfinite(result.log_u[:, keep_rows]).all()
    for i in range(cost.shape[0]):
        sub = cost[i][keep_rows][:, keep_cols]
        expected = pot_plan(sub, a[i, keep_rows], b[i, keep_cols], numItermax=100_000, stopThr=1e-15)
        np.testing.assert_allclose(plan[i][np.ix_(keep_rows, keep_cols)], expected, rtol=1e-6, atol=1e-12)
    finite_cost = torch.nan_to_num(padded_cost.detach(), nan=0.0, posinf=0.0)
    ((result.plan * finite_cost).sum() + plan_entropy(result.plan).sum()).backward()
    assert torch.isfinite(padded_cost.grad).all()
    assert (padded_cost.grad[:, 2, :] == 0).all() and (padded_cost.grad[:, :, 4] == 0).all()


def test_gradcheck_through_the_plan_float64():
    cost, a, b = random_problem(5, batch=1, rows=3, cols=2)
    a[:, 1] = 0.0  # a zero-mass row: its gradient must be exactly 0, the others finite and correct
    a = a / a.sum(1, keepdim=True)
    cost.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda c: sinkhorn_log(c, EPSILON, a, b, iterations=10).plan, (cost,))
    pair = cost.detach()[:, :, :1].expand(1, 3, 2).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: sinkhorn_distance(x, x.flip(1)[:, :2], 0.5, iterations=10), (pair,))


def test_float32_agrees_with_float64_and_survives_large_cost_over_epsilon():
    cost, a, b = random_problem(6)
    reference = sinkhorn_log(cost, EPSILON, a, b, iterations=200).plan
    single = sinkhorn_log(cost.float(), EPSILON, a.float(), b.float(), iterations=200).plan
    assert single.dtype == torch.float32
    np.testing.assert_allclose(single.numpy(), reference.numpy(), atol=1e-6)
    extreme = sinkhorn_log(cost.float() * 100.0, 1e-3, a.float(), b.float(), iterations=50)  # cost/eps ~ 1e5
    assert torch.isfinite(extreme.plan).all() and torch.isfinite(extreme.log_u).all()
    # rows are exact after the row update up to float32 rounding of log values ~1e5 (ulp ~1e-2)
    np.testing.assert_allclose(extreme.plan.sum(2).numpy(), a.float().numpy(), rtol=2e-2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu():
    cost, a, b = random_problem(7)
    cpu = sinkhorn_log(cost, EPSILON, a, b, tol=1e-12)
    gpu = sinkhorn_log(cost.cuda(), EPSILON, a.cuda(), b.cuda(), tol=1e-12)
    assert gpu.plan.device.type == "cuda"
    np.testing.assert_allclose(gpu.plan.cpu().numpy(), cpu.plan.numpy(), atol=1e-12)


def test_sinkhorn_distance_equals_pot_sinkhorn2_on_the_valid_tokens():
    g = torch.Generator().manual_seed(8)
    x = torch.randn(2, 6, 4, generator=g, dtype=torch.float64)
    y = torch.randn(2, 5, 4, generator=g, dtype=torch.float64)
    x_mask = torch.tensor([[True] * 6, [True, True, True, False, True, False]])
    y_mask = torch.tensor([[True, False, True, True, True], [True] * 5])
    padded_x = torch.where(x_mask[:, :, None], x, torch.full_like(x, 1e6))
    ours = sinkhorn_distance(padded_x, y, 0.2, x_mask, y_mask, tol=1e-13, max_iterations=10_000).numpy()
    for i in range(2):
        xs, ys = x[i][x_mask[i]].numpy(), y[i][y_mask[i]].numpy()
        cost = ot.dist(xs, ys) / xs.shape[1]  # squared Euclidean, normalised by D
        uniform_x, uniform_y = np.full(len(xs), 1 / len(xs)), np.full(len(ys), 1 / len(ys))
        expected = ot.sinkhorn2(
            uniform_x, uniform_y, cost, 0.2, method="sinkhorn_log", numItermax=100_000, stopThr=1e-15
        )
        np.testing.assert_allclose(ours[i], expected, rtol=1e-9)


def test_bad_marginals_raise_input_error():
    cost, a, b = random_problem(9)
    with pytest.raises(InputError, match="positive-mass"):
        sinkhorn_log(cost, EPSILON, torch.zeros_like(a), b)
    with pytest.raises(InputError, match="shape"):
        sinkhorn_log(cost, EPSILON, a[:, :3], b)
    with pytest.raises(InputError, match="epsilon"):
        sinkhorn_log(cost, 0.0, a, b)
