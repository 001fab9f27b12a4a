"""``cmmi_bench.models.agot``: L_reg, the plan against POT on the module's own cost, masks, L_ot, fusion.

Eigenvalues for the expected L_reg values come from numpy, plans from POT, squared distances
from scipy, all on copies of the tensors the module sees.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ot.bregman import sinkhorn_log as pot_sinkhorn_log
from scipy.spatial.distance import cdist

from cmmi_bench.models.agot import (
    AffinityGuidedOT,
    CostMap,
    FusionMode,
    KernelForm,
    kernel_regularization,
)

DIM = 8


def random_orthogonal(dim: int, seed: int, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(dim, dim, generator=g, dtype=dtype))
    return q


def product_rounding_bound(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Entry-wise bound (M, N) on the rounding error of ``left @ right`` ((M, K) @ (K, N)).

    The standard dot-product bound ``|fl(x . y) - x . y| <= gamma_K |x| . |y|`` with
    ``gamma_K = K u / (1 - K u)`` and ``u = eps / 2`` of the dtype: whatever order or blocking
    the BLAS sums in, no entry is farther off than this (Higham, Accuracy and Stability of
    Numerical Algorithms, 2nd ed., eq. 3.5).
    """
    k = left.shape[-1]
    u = torch.finfo(left.dtype).eps / 2
    return k * u / (1 - k * u) * (left.abs() @ right.abs())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_regularization_is_exactly_zero_for_symmetric_psd(dtype):
    g = torch.Generator().manual_seed(0)
    factor = torch.randn(6, 6, generator=g, dtype=dtype)
    # A @ A.T is symmetric only up to the BLAS's rounding; (P + P^T) / 2 is bitwise symmetric on
    # every machine (IEEE addition commutes), which is what "exactly 0" needs
    full_rank = factor @ factor.T
    low_rank = factor[:, :2] @ factor[:, :2].T  # PSD with four zero eigenvalues
    q = random_orthogonal(6, 1, dtype)
    spectral = q.T @ torch.diag(torch.tensor([3.0, 1.0, 0.5, 0.1, 0.0, 2.0], dtype=dtype)) @ q
    for weight in (torch.eye(6, dtype=dtype), full_rank, low_rank, spectral):
        symmetric = 0.5 * (weight + weight.T)
        assert torch.equal(symmetric, symmetric.T)
        assert float(kernel_regularization(symmetric)) == 0.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_regularization_of_a_raw_gram_matrix_is_within_its_rounding(dtype):
    """``A @ A.T`` as the BLAS returns it: PSD, symmetric but for rounding, so L_reg is its
    asymmetry alone, bounded by the product's rounding bound (derived from the dtype's eps and
    the inner dimension, not from one machine's result)."""
    g = torch.Generator().manual_seed(0)
    factor = torch.randn(6, 6, generator=g, dtype=dtype)
    weight = factor @ factor.T
    loss = float(kernel_regularization(weight))
    # |W_ij - W_ji| <= 2 gamma_K (|A| |A|^T)_ij: each of the two products is off by at most the bound
    bound = float(2 * product_rounding_bound(factor, factor.T).sum())
    assert 0.0 <= loss <= bound
    assert bound < 1e-4 * float(weight.abs().sum())  # the bound is round-off, not a loose catch-all
    # and the loss is still the formula's: a small negative eigenvalue (-0.05) costs 2 * 0.05, to
    # within the eigenvalues' round-off (D^2 eps |lambda|_max for the rotated diagonal, D = 6)
    q = random_orthogonal(6, 1, dtype)
    indefinite = q.T @ torch.diag(torch.tensor([3.0, 1.0, 0.5, 0.1, -0.05, 2.0], dtype=dtype)) @ q
    loss = float(kernel_regularization(0.5 * (indefinite + indefinite.T)))
    assert loss == pytest.approx(0.1, abs=2 * 6**2 * torch.finfo(dtype).eps * 3.0)


def test_kernel_regularization_is_positive_and_matches_numpy_otherwise():
    q = random_orthogonal(5, 2)
    eigenvalues = np.array([2.0, 1.0, -0.3, 0.5, -1.2])
    indefinite = q.T @ torch.diag(torch.from_numpy(eigenvalues)) @ q
    indefinite = 0.5 * (indefinite + indefinite.T)
    loss = float(kernel_regularization(indefinite))
    assert loss > 0
    assert loss == pytest.approx(2 * 1.5, rel=1e-9)  # sum |l - |l|| = 2 * (0.3 + 1.2)

    g = torch.Generator().manual_seed(3)
    factor = torch.randn(5, 5, generator=g, dtype=torch.float64)
    skew = torch.zeros(5, 5, dtype=torch.float64)
    skew[0, 1], skew[1, 0] = 0.25, -0.25
    nonsymmetric = factor @ factor.T + skew  # symmetric part PSD, but W != W^T
    w = nonsymmetric.numpy()
    symmetric_eigs = np.linalg.eigvalsh(0.5 * (w + w.T))
    expected = np.abs(w.T - w).sum() + np.abs(symmetric_eigs - np.abs(symmetric_eigs)).sum()
    assert float(kernel_regularization(nonsymmetric)) == pytest.approx(expected, rel=1e-9)
    assert float(kernel_regularization(nonsymmetric)) > 0


def test_kernel_regularization_gradient_is_finite_at_repeated_eigenvalues():
    weight = torch.eye(4, dtype=torch.float64).requires_grad_(True)
    (kernel_regularization(weight) + weight.sum()).backward()
    assert torch.isfinite(weight.grad).all()
    indefinite = torch.diag(torch.tensor([1.0, -1.0, -1.0, 2.0], dtype=torch.float64)).requires_grad_(True)
    kernel_regularization(indefinite).backward()
    assert torch.isfinite(indefinite.grad).all() and indefinite.grad.abs().sum() > 0


def test_module_regularization_tracks_its_kernel_form():
    torch.manual_seed(0)
    full = AffinityGuidedOT(DIM, heads=2)
    assert float(full.regularization_loss().detach()) == 0.0  # starts at W = I
    with torch.no_grad():
        full.kernel_weight[0, 1] += 0.1
    assert float(full.regularization_loss().detach()) > 0

    spectral = AffinityGuidedOT(DIM, heads=2, kernel=KernelForm.SPECTRAL)
    with torch.no_grad():
        spectral.kernel_basis.add_(0.3 * torch.randn(DIM, DIM))  # U not orthogonal: W still symmetric
    w = spectral.kernel_matrix().detach()
    assert torch.equal(w, w.T)
    assert float(spectral.regularization_loss().detach()) == 0.0
    with torch.no_grad():
        spectral.kernel_spectrum[2] = -0.5
    assert float(spectral.regularization_loss().detach()) > 0


def tokens(seed: int, batch: int = 2, rows: int = 6, cols: int = 4):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, rows, DIM, generator=g), torch.randn(batch, cols, DIM, generator=g)


@pytest.mark.parametrize("cost_map", list(CostMap))
def test_plan_is_the_sinkhorn_plan_of_the_module_cost(cost_map):
    torch.manual_seed(1)
    agot = AffinityGuidedOT(DIM, heads=2, epsilon=0.1, tol=1e-7, max_iterations=5000, cost_map=cost_map).double()
    query, key = (t.double() for t in tokens(1))
    with torch.no_grad():
        out = agot(query, key)
    assert (out.cost >= 0).all()
    np.testing.assert_allclose(out.plan.sum(2).numpy(), 1 / 6, atol=1e-6)
    np.testing.assert_allclose(out.plan.sum(1).numpy(), 1 / 4, atol=1e-6)
    expected_cost = (
        np.logaddexp(0.0, -out.affinity.numpy()) if cost_map is CostMap.SOFTPLUS else np.exp(-out.affinity.numpy())
    )
    np.testing.assert_allclose(out.cost.numpy(), expected_cost, rtol=1e-12)
    for i in range(2):
        expected = pot_sinkhorn_log(
            np.full(6, 1 / 6), np.full(4, 1 / 4), out.cost[i].numpy(), 0.1, numItermax=100_000, stopThr=1e-15
        )
        np.testing.assert_allclose(out.plan[i].numpy(), expected, atol=1e-6)


def test_padded_tokens_change_nothing_and_get_no_mass():
    torch.manual_seed(2)
    agot = AffinityGuidedOT(DIM, heads=2)
    query, key = tokens(2)
    query_mask = torch.tensor([[True] * 6, [True, True, True, True, False, False]])
    key_mask = torch.tensor([[True, True, False, True], [True, True, True, True]])
    out = agot(query, key, query_mask, key_mask)
    noisy_query = torch.where(query_mask[:, :, None], query, 1e3 * torch.randn_like(query))
    noisy_key = torch.where(key_mask[:, :, None], key, 1e3 * torch.randn_like(key))
    again = agot(noisy_query, noisy_key, query_mask, key_mask)
    for field in ("query", "key", "plan", "affinity", "cost"):
        np.testing.assert_allclose(
            getattr(again, field).detach().numpy(), getattr(out, field).detach().numpy(), atol=1e-6
        )
    assert (out.plan[0, :, 2] == 0).all() and (out.plan[1, 4:, :] == 0).all()
    assert float(agot.transport_loss(again).detach()) == pytest.approx(
        float(agot.transport_loss(out).detach()), rel=1e-6
    )
    changed = agot(query, torch.where(key_mask[:, :, None], key + 1.0, key), query_mask, key_mask)
    assert not torch.allclose(changed.query, out.query)  # valid keys do matter


def test_transport_loss_equals_the_paper_formula():
    torch.manual_seed(3)
    agot = AffinityGuidedOT(DIM, heads=2, iterations=5).double()  # few iterations: marginals violated
    query, key = (t.double() for t in tokens(3))
    key_mask = torch.tensor([[True, True, True, False], [True] * 4])
    out = agot(query, key, key_mask=key_mask)
    expected = []
    for i in range(2):
        plan = out.plan[i].detach().numpy()
        valid = key_mask[i].numpy()
        mu = np.full(6, 1 / 6)
        nu = valid / valid.sum()
        distance = cdist(query[i].numpy(), key[i].numpy(), "sqeuclidean")
        positive = plan > 0
        entropy = -np.sum(plan[positive] * np.log(plan[positive]))
        expected.append(
            ((plan.sum(1) - mu) ** 2).sum()
            + ((plan.sum(0) - nu) ** 2).sum()
            + (plan * np.where(valid[None, :], distance, 0.0)).sum()
            + entropy
        )
    loss = agot.transport_loss(out)
    assert float(loss.detach()) == pytest.approx(np.mean(expected), rel=1e-10)
    assert float(((out.plan.detach().sum(2) - 1 / 6) ** 2).sum()) > 0  # the marginal terms are live
    loss.backward()
    affinity_branch = [(n, p) for n, p in agot.named_parameters() if "fusion" not in n]
    assert affinity_branch and all(p.grad is not None and torch.isfinite(p.grad).all() for _, p in affinity_branch)
    assert agot.kernel_weight.grad.abs().sum() > 0


def test_add_fusion_is_the_barycentric_projection():
    torch.manual_seed(4)
    agot = AffinityGuidedOT(DIM, heads=2, fusion=FusionMode.ADD).double()
    query, key = (t.double() for t in tokens(4))
    out = agot(query, key)
    plan = out.plan.detach().numpy()
    expected_query = query.numpy() + 6 * plan @ key.numpy()
    expected_key = key.numpy() + 4 * plan.transpose(0, 2, 1) @ query.numpy()
    np.testing.assert_allclose(out.query.detach().numpy(), expected_query, rtol=1e-12)
    np.testing.assert_allclose(out.key.detach().numpy(), expected_key, rtol=1e-12)
    concat = AffinityGuidedOT(DIM, heads=2).double()
    concat.load_state_dict({k: v for k, v in agot.state_dict().items()}, strict=False)
    out_concat = concat(query, key)  # the concat projection starts as the sum
    np.testing.assert_allclose(out_concat.query.detach().numpy(), expected_query, rtol=1e-10)
