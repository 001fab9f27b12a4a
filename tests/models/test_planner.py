"""The DFM planner's training signal: L_plan on the candidates' posteriors, and that the planner
can fit a handful of plans at all (decoded through its CTMC sampler, as ``cmmi-bench run`` does)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from cmmi_bench.models.config import preset
from cmmi_bench.models.dfm import (
    ctmc_euler_sample,
    expected_waypoint_distance,
    planning_proxy_loss,
    posterior_planning_loss,
    sequence_to_waypoints,
    sorted_training_times,
    waypoints_to_sequence,
)
from cmmi_bench.models.planner import T_MAX, DFMPlanner
from cmmi_bench.models.tokenizer import WaypointTokenizer

CONFIG = replace(preset("tiny"), layers=1, steps=5)


def test_expected_distance_is_the_expectation_over_the_token_values() -> None:
    gen = torch.Generator().manual_seed(0)
    tok = WaypointTokenizer(-3.0, 3.0, 0.5)
    probs = torch.rand(2, 3, 4, tok.num_tokens, generator=gen).softmax(-1).double()  # (B, K, L = 2T, V)
    target = torch.randn(2, 2, 2, generator=gen).double()
    valid = torch.tensor([[True, True], [True, False]])
    got = expected_waypoint_distance(probs, target, tok, valid).numpy()
    got_l2 = expected_waypoint_distance(probs, target, tok, valid, distance="l2").numpy()
    values = np.linspace(-3.0, 3.0, 13)  # the 13 token values, independently of the tokenizer
    p, g = probs.numpy(), target.numpy()
    for b in range(2):
        for k in range(3):
            l1, l2 = [], []
            for w in range(2 if b == 0 else 1):
                ex = sum(p[b, k, 2 * w, i] * abs(values[i] - g[b, w, 0]) for i in range(13))
                ey = sum(p[b, k, 2 * w + 1, i] * abs(values[i] - g[b, w, 1]) for i in range(13))
                l1.append(ex + ey)
                sq = sum(
                    p[b, k, 2 * w, i] * (values[i] - g[b, w, 0]) ** 2
                    + p[b, k, 2 * w + 1, i] * (values[i] - g[b, w, 1]) ** 2
                    for i in range(13)
                )
                l2.append(np.sqrt(sq))
            assert got[b, k] == pytest.approx(np.mean(l1), rel=1e-12)
            assert got_l2[b, k] == pytest.approx(np.mean(l2), rel=1e-12)


def test_planner_match_is_not_fooled_by_a_posterior_whose_mean_is_the_target() -> None:
    # Regression: L_plan's match read the soft-decoded (expected) candidate, so a posterior with
    # half its mass at -100 m and half at +100 m had match 0 m for a (0, 0) target, and training
    # found such posteriors (plans sampled ~74 m off after 100 overfitting steps on 16 samples).
    planner = DFMPlanner(CONFIG)
    tok = planner.tokenizer
    split = torch.full((tok.num_tokens,), -1e4)
    split[[0, tok.num_tokens - 1]] = 0.0  # the range ends, -100 m and +100 m
    planner.logits = lambda context, mask, x_t, t: split.expand(x_t.shape[0], x_t.shape[1], -1)
    target = torch.zeros(1, 8, 2)
    losses = planner.losses(
        torch.zeros(1, 1, CONFIG.dim), torch.ones(1, 1, dtype=torch.bool), target, torch.ones(1, 8, dtype=torch.bool)
    )
    assert float(losses.match) == pytest.approx(200.0, rel=1e-6)  # E|dx| + E|dy| = 100 + 100 m per waypoint


def test_posterior_loss_pulls_mass_onto_the_target() -> None:
    tok = WaypointTokenizer(-2.0, 2.0, 1.0)
    logits = torch.zeros(1, 1, 2, 5, requires_grad=True)  # uniform over -2..2 for x and y: mean on the (0, 0) target
    loss = posterior_planning_loss(logits, torch.zeros(1, 1, 2), tok, diversity_weight=0.0, consistency_weight=0.0)
    assert float(loss.match.detach()) == pytest.approx(2 * 1.2)  # E|v| = (2 + 1 + 0 + 1 + 2) / 5 per coordinate
    loss.total.backward()
    assert bool((logits.grad[..., 2] < 0).all()) and bool((logits.grad[..., [0, 4]] > 0).all())


def test_planner_overfits_a_few_plans_through_its_sampler() -> None:
    # Regression: with the soft-decoded match (and logits / sqrt(D)) the planner could
    # not fit 4 plans: after 200 steps the sampled plans were 79 m off (ADE) and the posterior
    # cross-entropy 7.35, near log(2001) = 7.60; now 3.1 m and 1.96. Each context token names its plan.
    torch.manual_seed(0)
    planner = DFMPlanner(CONFIG)
    gen = torch.Generator().manual_seed(0)
    speeds = torch.tensor([4.0, 8.0, 12.0, 6.0])
    bends = torch.tensor([0.0, 0.5, -0.5, 0.2])
    t = torch.arange(1, 9) * 0.5
    target = torch.stack([speeds[:, None] * t, bends[:, None] * t**2], -1)  # (4, 8, 2) metres
    context = torch.nn.functional.one_hot(torch.arange(4), CONFIG.dim).float()[:, None] * 3.0  # (4, 1, D)
    mask = torch.ones(4, 1, dtype=torch.bool)
    valid = torch.ones(4, 8, dtype=torch.bool)
    optimizer = torch.optim.AdamW(planner.parameters(), lr=CONFIG.lr, weight_decay=CONFIG.weight_decay)
    for _ in range(200):
        losses = planner.losses(context, mask, target, valid, generator=gen)
        optimizer.zero_grad()
        (losses.dfm + losses.plan).backward()
        torch.nn.utils.clip_grad_norm_(planner.parameters(), 1.0)
        optimizer.step()
    planner.eval()
    plans = planner.sample(context, mask, CONFIG.steps, generator=torch.Generator().manual_seed(1))[:, -1]
    ade = float((plans - target).norm(dim=-1).mean())
    assert float(losses.dfm.detach()) < 3.0
    assert ade < 6.0, ade


def test_sample_temperature_sharpens_the_sampler_posterior() -> None:
    """``sample_temperature`` reaches the CTMC sampler: the planner's candidates equal the
    sampler's run by hand at that temperature, and a cold sampler ends at the posterior's mode."""
    torch.manual_seed(0)
    cold = DFMPlanner(replace(CONFIG, sample_temperature=1e-3)).eval()
    context, mask = torch.randn(2, 6, CONFIG.dim), torch.ones(2, 6, dtype=torch.bool)
    with torch.no_grad():
        got = cold.sample(context, mask, 3, generator=torch.Generator().manual_seed(1))
        gen = torch.Generator().manual_seed(1)
        x0 = torch.randint(0, cold.tokenizer.num_tokens, (2, 16), generator=gen)

        def posterior(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return torch.softmax(cold.logits(context, mask, x_t, t), -1)

        states = ctmc_euler_sample(posterior, x0, cold.path, 3, generator=gen, temperature=1e-3).states
        expected = torch.stack([sequence_to_waypoints(cold.tokenizer.decode(s)) for s in states], 1)
        assert torch.equal(got, expected)
        t_last = torch.full((2,), 1.0 - 1.0 / 3)  # the last step's posterior decides the final state
        mode = sequence_to_waypoints(cold.tokenizer.decode(posterior(states[-2], t_last).argmax(-1)))
    assert torch.equal(got[:, -1], mode)
    with pytest.raises(ValueError, match="sample_temperature"):
        replace(CONFIG, sample_temperature=0.0)


def test_plan_loss_public_is_the_cmmi_code_form() -> None:
    """``plan_loss="public"`` trains on :func:`planning_proxy_loss` (match: the smallest posterior
    cross-entropy), the default on the posterior expected distances; the DFM term is the same."""
    target = torch.stack([torch.linspace(1.0, 8.0, 8), torch.zeros(8)], -1)[None].repeat(2, 1, 1)
    valid = torch.ones(2, 8, dtype=torch.bool)
    context, mask = torch.randn(2, 6, CONFIG.dim), torch.ones(2, 6, dtype=torch.bool)
    out = {}
    for form in ("posterior", "public"):
        torch.manual_seed(0)
        planner = DFMPlanner(replace(CONFIG, plan_loss=form, steps=3))
        out[form] = planner.losses(context, mask, target, valid, generator=torch.Generator().manual_seed(3))
    assert torch.equal(out["posterior"].dfm, out["public"].dfm)  # same weights, same corruptions
    # the public match is a cross-entropy: at least the smallest of the K mean posterior CEs, which the DFM term
    # averages
    assert float(out["public"].match.detach()) <= float(out["public"].dfm.detach()) + 1e-6
    assert float(out["posterior"].match.detach()) > 1.0  # metres: an untrained posterior is spread over +-100 m
    torch.manual_seed(0)
    planner = DFMPlanner(replace(CONFIG, plan_loss="public", steps=3))
    gen = torch.Generator().manual_seed(3)
    x1 = planner.tokenizer.encode(waypoints_to_sequence(target))
    times = sorted_training_times(2, 3, generator=gen, t_max=T_MAX)
    logits = torch.stack(
        [
            planner.logits(context, mask, planner.path.sample_xt(x1, times[:, i], generator=gen), times[:, i])
            for i in range(3)
        ],
        1,
    )
    expected = planning_proxy_loss(
        logits,
        x1,
        planner.tokenizer,
        valid,
        diversity_weight=CONFIG.diversity_weight,
        consistency_weight=CONFIG.consistency_weight,
        diversity=CONFIG.diversity_reduction,
        diversity_cap=CONFIG.diversity_cap,
    )
    assert torch.allclose(out["public"].plan, expected.total, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError):
        replace(CONFIG, plan_loss="mean")


def test_sample_with_covariance_is_the_posterior_spread_of_each_step() -> None:
    """Each candidate's covariance is diag(Var x_i, Var y_i) of the posterior its step drew from,
    computed here in numpy from the posteriors of the sampler run by hand, plus res^2 / 12."""
    torch.manual_seed(0)
    planner = DFMPlanner(CONFIG).eval()
    context, mask = torch.randn(2, 6, CONFIG.dim), torch.ones(2, 6, dtype=torch.bool)
    with torch.no_grad():
        got = planner.sample_with_covariance(context, mask, 3, generator=torch.Generator().manual_seed(1))
        gen = torch.Generator().manual_seed(1)
        x0 = torch.randint(0, planner.tokenizer.num_tokens, (2, 16), generator=gen)
        seen = []

        def posterior(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            p = torch.softmax(planner.logits(context, mask, x_t, t), -1)
            seen.append(p.double().numpy())
            return p

        states = ctmc_euler_sample(posterior, x0, planner.path, 3, generator=gen).states
    assert torch.equal(
        got.candidates, torch.stack([sequence_to_waypoints(planner.tokenizer.decode(s)) for s in states], 1)
    )
    values = np.linspace(-100.0, 100.0, 2001)  # the tiny preset's tokens, 0.1 m apart
    for k, p in enumerate(seen):
        p = p / p.sum(-1, keepdims=True)
        mean = (p * values).sum(-1, keepdims=True)
        var = (p * (values - mean) ** 2).sum(-1).reshape(2, 8, 2) + 0.1**2 / 12
        np.testing.assert_allclose(got.covariance[:, k].diagonal(dim1=-2, dim2=-1).numpy(), var, rtol=1e-4)
    assert float(got.covariance[..., 0, 1].abs().max()) == 0.0  # x and y tokens are independent under the posterior
    assert float(got.covariance.diagonal(dim1=-2, dim2=-1).min()) > 1.0  # an untrained posterior is wide: a weak prior
