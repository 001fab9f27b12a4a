"""The metric-induced path, the CTMC Euler sampler and the planning losses against direct formulas."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cmmi_bench.models.dfm import (
    MetricPath,
    ctmc_euler_sample,
    dfm_loss,
    planning_loss,
    planning_proxy_loss,
    sequence_to_waypoints,
    sorted_training_times,
    waypoints_to_sequence,
)
from cmmi_bench.models.tokenizer import WaypointTokenizer

SMALL = WaypointTokenizer(-2.0, 2.0, 0.01)  # 401 tokens


def _close(actual: torch.Tensor, expected: torch.Tensor, rtol: float = 1e-6, atol: float = 1e-8) -> None:
    """np.testing.assert_allclose on tensors (torch.testing's first call costs seconds of imports)."""
    np.testing.assert_allclose(actual.detach().cpu().numpy(), expected.detach().cpu().numpy(), rtol=rtol, atol=atol)


def _embedding_path(seed: int = 0) -> tuple[MetricPath, torch.Tensor]:
    table = torch.randn(SMALL.num_tokens, 8, generator=torch.Generator().manual_seed(seed))
    return MetricPath(SMALL, metric="embedding", embedding=table), table


def test_schedule_matches_its_formula() -> None:
    path = MetricPath(SMALL)
    t = torch.tensor([0.0, 0.1, 0.5, 0.9, 0.99], dtype=torch.float64)
    np.testing.assert_allclose(path.beta(t).numpy(), 3.0 * (t.numpy() / (1 - t.numpy())) ** 0.9)
    assert float(path.beta(t[:1])) == 0.0


@pytest.mark.parametrize("metric", ["value", "embedding"])
def test_path_is_uniform_at_zero_and_concentrates_on_the_target(metric: str) -> None:
    path = MetricPath(SMALL) if metric == "value" else _embedding_path()[0]
    x1 = torch.tensor([[0, 200, 400], [17, 333, 250]])
    p0 = path.probability(x1, torch.zeros(2))
    _close(p0, torch.full_like(p0, 1.0 / SMALL.num_tokens))
    on_target = [
        float(path.probability(x1, torch.full((2,), t)).gather(-1, x1.unsqueeze(-1)).min())
        for t in (0.5, 0.9, 0.99, 0.9999)
    ]
    assert all(a < b for a, b in itertools.pairwise(on_target)) and on_target[-1] > 0.99
    assert torch.equal(path.sample_xt(x1, torch.ones(2)), x1)
    assert torch.equal(path.probability(x1, torch.ones(2)).argmax(-1), x1)


def test_value_path_is_the_softmax_of_the_scaled_distance() -> None:
    path = MetricPath(SMALL, value_scale=2.0, value_power=1.5)
    x1 = torch.tensor([[123]])
    t = 0.7
    values = np.round(np.linspace(-2, 2, 401), 2)
    logits = -3.0 * (t / (1 - t)) ** 0.9 * (np.abs(values - values[123]) / 2.0) ** 1.5
    expected = np.exp(logits - logits.max())
    np.testing.assert_allclose(
        path.probability(x1, torch.tensor([t]))[0, 0].numpy(), expected / expected.sum(), rtol=1e-4, atol=1e-7
    )


def test_embedding_distance_is_the_fourth_power_of_normalised_embeddings() -> None:
    path, table = _embedding_path(1)
    e = table.numpy() / np.linalg.norm(table.numpy(), axis=1, keepdims=True)
    x1 = torch.tensor([[5, 77]])
    d = path.distance_to_all(x1)[0].numpy()
    expected = (np.linalg.norm(e[None, :, :] - e[[5, 77]][:, None, :], axis=-1)) ** 4
    np.testing.assert_allclose(d, expected, rtol=1e-4, atol=1e-5)
    pair = path.distance(torch.tensor([[9, 9]]), x1)[0].numpy()
    np.testing.assert_allclose(pair, expected[:, 9], rtol=1e-4, atol=1e-5)


def test_sample_xt_follows_the_path() -> None:
    path = MetricPath(SMALL)
    x1 = torch.full((4000, 1), 200)
    gen = torch.Generator().manual_seed(0)
    t = torch.full((4000,), 0.9)
    draws = path.sample_xt(x1, t, gen)[:, 0]
    counts = torch.bincount(draws, minlength=SMALL.num_tokens).double() / 4000
    p = path.probability(x1[:1], t[:1])[0, 0].double()
    # empirical mean |v - v1| against the path's own expectation (Laplace-like, ~0.46 m)
    values = SMALL.values(dtype=torch.float64)
    mad_emp, mad_true = (
        float((counts * (values - values[200]).abs()).sum()),
        float((p * (values - values[200]).abs()).sum()),
    )
    assert abs(mad_emp - mad_true) < 0.05 * mad_true


def _delta_posterior(target: torch.Tensor):
    def posterior(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return F.one_hot(target, SMALL.num_tokens).float()

    return posterior


@pytest.mark.parametrize("metric", ["value", "embedding"])
def test_sampler_with_the_exact_posterior_ends_at_the_target_monotonically(metric: str) -> None:
    path = MetricPath(SMALL) if metric == "value" else _embedding_path()[0]
    gen = torch.Generator().manual_seed(3)
    target = torch.randint(0, SMALL.num_tokens, (64, 16), generator=gen)
    x0 = torch.randint(0, SMALL.num_tokens, (64, 16), generator=gen)
    states = ctmc_euler_sample(_delta_posterior(target), x0, path, 5, gen).states
    assert len(states) == 5 and torch.equal(states[-1], target)
    distances = [path.distance(s, target) for s in [x0, *states]]
    for before, after in itertools.pairwise(distances):
        assert bool((after <= before + 1e-6).all())  # kinetic-optimal jumps only go closer to x1
    assert float(distances[1].mean()) < float(distances[0].mean())  # the first step moves too (beta integrated from 0)
    assert float(distances[4].mean()) < float(distances[1].mean())  # and so do the later ones


def test_first_kept_state_follows_the_integrated_rate_and_is_no_longer_noise() -> None:
    """The first Euler step from uniform noise, against its transition computed in numpy: stay
    with probability exp(-sum_x U(x)), else jump to x ~ U, U(x) = p_0(x) (beta_h - beta_0)
    relu(d(z, x1) - d(x, x1)) with p_0 uniform. Over +-100 m (the planner's tokens), the first
    candidate is then far closer to the posterior's answer than the noise it started from."""
    tok = WaypointTokenizer(-100.0, 100.0, 1.0)  # 201 tokens, 1 m apart
    path = MetricPath(tok)
    target, start, n = 130, 20, 20_000  # x1 = 30 m; every chain starts at -80 m
    x0 = torch.full((n, 1), start)
    states = ctmc_euler_sample(
        _delta_posterior_of(tok, torch.full((n, 1), target)), x0, path, 5, torch.Generator().manual_seed(0)
    ).states
    values = np.linspace(-100.0, 100.0, 201)
    d = np.abs(values - values[target]) / 10.0  # the value metric, 10 m scale
    beta_h = 3.0 * (0.2 / 0.8) ** 0.9
    u = beta_h * np.maximum(d[start] - d, 0.0) / len(values)
    expected = u / u.sum() * -np.expm1(-u.sum())
    expected[start] += np.exp(-u.sum())
    observed = np.bincount(states[0][:, 0].numpy(), minlength=len(values)) / n
    assert np.abs(np.cumsum(observed) - np.cumsum(expected)).max() < 2.4 / np.sqrt(n)  # Kolmogorov-Smirnov, p < 1e-4
    assert expected[start] < 0.1  # the reference itself: the start is almost surely left
    # from uniform noise over the planner's range, the first kept state has moved most of the way
    uniform = torch.randint(0, tok.num_tokens, (n, 1), generator=torch.Generator().manual_seed(1))
    first = ctmc_euler_sample(
        _delta_posterior_of(tok, torch.full((n, 1), target)), uniform, path, 5, torch.Generator().manual_seed(2)
    ).states[0]
    noise_error, first_error = (float((tok.decode(x) - 30.0).abs().mean()) for x in (uniform, first))
    assert noise_error > 50.0 and first_error < 0.6 * noise_error


def _delta_posterior_of(tok: WaypointTokenizer, target: torch.Tensor):
    def posterior(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return F.one_hot(target, tok.num_tokens).float()

    return posterior


def test_sampler_single_step_and_temperature() -> None:
    path = MetricPath(SMALL)
    target = torch.tensor([[3, 300]])
    states = ctmc_euler_sample(
        _delta_posterior(target), torch.zeros(1, 2, dtype=torch.long), path, 1, temperature=0.5
    ).states
    assert len(states) == 1 and torch.equal(states[0], target)
    with pytest.raises(ValueError):
        ctmc_euler_sample(_delta_posterior(target), target, path, 0)


def _pairwise_sum(c: np.ndarray) -> float:
    k = len(c)
    return sum(np.linalg.norm((c[i] - c[j]).ravel()) for i in range(k) for j in range(k) if i != j)


def test_planning_loss_terms() -> None:
    rng = np.random.default_rng(0)
    target = rng.normal(size=(3, 8, 2))
    cands = target[:, None] + rng.normal(size=(3, 4, 8, 2)) * np.array([3.0, 0.5, 2.0, 1.0])[None, :, None, None]
    loss = planning_loss(
        torch.from_numpy(cands), torch.from_numpy(target), diversity_weight=0.5, consistency_weight=2.0
    )
    d = np.abs(cands - target[:, None]).sum(-1).mean(-1)  # (B, K) mean L1 per waypoint
    div = -np.mean([_pairwise_sum(c) for c in cands])
    cons = np.maximum(d[:, 1:] - d[:, :-1], 0).sum(-1).mean()
    np.testing.assert_allclose(float(loss.match), d.min(1).mean())
    np.testing.assert_allclose(float(loss.diversity), div)
    np.testing.assert_allclose(float(loss.consistency), cons)
    assert cons > 0
    np.testing.assert_allclose(float(loss.total), d.min(1).mean() + 0.5 * div + 2.0 * cons)


def test_consistency_is_zero_for_monotone_candidates_and_options() -> None:
    target = torch.zeros(2, 8, 2)
    scale = torch.tensor([4.0, 2.0, 1.0, 0.5, 0.0]).view(1, 5, 1, 1)
    cands = target[:, None] + scale * torch.ones(2, 5, 8, 2)
    loss = planning_loss(cands, target, diversity_weight=1.0, consistency_weight=1.0, distance="l2")
    assert float(loss.consistency) == 0.0 and float(loss.match) == 0.0
    capped = planning_loss(
        cands, target, diversity_weight=1.0, consistency_weight=1.0, diversity="mean", diversity_cap=1.0
    )
    assert float(capped.diversity) == -1.0
    valid = torch.ones(2, 8, dtype=torch.bool)
    valid[:, 4:] = False
    far = cands.clone()
    far[:, :, 4:] = 1e3  # invalid waypoints must not count anywhere
    masked = planning_loss(far, target, valid, diversity_weight=1.0, consistency_weight=1.0)
    reference = planning_loss(cands[:, :, :4], target[:, :4], diversity_weight=1.0, consistency_weight=1.0)
    for a, b in zip(
        [masked.match, masked.diversity, masked.consistency],
        [reference.match, reference.diversity, reference.consistency],
    ):
        _close(a, b)


def test_dfm_loss_is_the_masked_cross_entropy() -> None:
    gen = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 11, generator=gen, dtype=torch.float64)
    x1 = torch.randint(0, 11, (2, 3), generator=gen)
    mask = torch.tensor([[True, False, True], [False, False, True]])
    logp = logits.numpy() - np.log(np.exp(logits.numpy()).sum(-1, keepdims=True))
    nll = -np.take_along_axis(logp, x1.numpy()[..., None], -1)[..., 0]
    np.testing.assert_allclose(float(dfm_loss(logits, x1)), nll.mean())
    np.testing.assert_allclose(float(dfm_loss(logits, x1, mask)), nll[mask.numpy()].mean())


def test_proxy_loss_min_ce_soft_decode_and_gradients() -> None:
    tok = WaypointTokenizer(-1.0, 1.0, 0.1)  # 21 tokens
    gen = torch.Generator().manual_seed(1)
    x1 = torch.randint(0, 21, (2, 4), generator=gen)  # two waypoints
    t = sorted_training_times(2, 3, generator=gen)
    assert bool((t[:, 1:] >= t[:, :-1]).all()) and bool((t < 0.999).all())
    logits = torch.randn(2, 3, 4, 21, generator=gen, dtype=torch.float64, requires_grad=True)
    loss = planning_proxy_loss(logits, x1, tok, diversity_weight=0.1, consistency_weight=0.1)
    ce = F.cross_entropy(logits.detach().permute(0, 3, 1, 2), x1[:, None].expand(2, 3, 4), reduction="none").mean(-1)
    np.testing.assert_allclose(float(loss.match.detach()), ce.min(1).values.mean().item())
    soft = (logits.detach().softmax(-1) @ tok.values(dtype=torch.float64)).view(2, 3, 2, 2)
    target = tok.decode(x1, dtype=torch.float64).view(2, 2, 2)
    d = torch.linalg.vector_norm(soft - target[:, None], dim=-1).mean(-1)
    np.testing.assert_allclose(
        float(loss.consistency.detach()), (d[:, 1:] - d[:, :-1]).clamp_min(0).sum(-1).mean().item()
    )
    div = -np.mean([_pairwise_sum(s) / 6.0 for s in soft.numpy()])
    np.testing.assert_allclose(float(loss.diversity.detach()), max(div, -1.0))
    loss.total.backward()
    assert logits.grad is not None and bool(torch.isfinite(logits.grad).all())


def test_waypoint_sequence_layout() -> None:
    wp = torch.arange(16.0).view(8, 2)
    assert waypoints_to_sequence(wp).tolist() == list(range(16))
    assert torch.equal(sequence_to_waypoints(waypoints_to_sequence(wp)), wp)
