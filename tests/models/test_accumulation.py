"""Gradient accumulation: N micro-batches of B samples make the same optimiser step as one batch
of N B (each micro-batch's loss scaled by 1/N), for a model without batch statistics."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from cmmi_bench.models.choices import Precision
from cmmi_bench.models.training import optimiser_step


def _net() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(6, 16), nn.Tanh(), nn.Linear(16, 3))


def _loss(net: nn.Module):
    def loss(batch):
        x, y = batch
        out = net(x)
        terms = {"mse": ((out - y) ** 2).mean(), "l1": (out - y).abs().mean()}
        return terms["mse"] + 0.5 * terms["l1"], terms

    return loss


@pytest.mark.parametrize("accumulate", [2, 4])
def test_accumulated_micro_batches_step_like_one_big_batch(accumulate):
    x, y = torch.randn(8 * accumulate, 6, generator=torch.Generator().manual_seed(1)), torch.randn(8 * accumulate, 3)
    big, small = _net(), _net()
    assert all(torch.equal(a, b) for a, b in zip(big.parameters(), small.parameters()))
    cpu = torch.device("cpu")
    for net, batches in ((big, [(x, y)]), (small, [(x[i : i + 8], y[i : i + 8]) for i in range(0, len(x), 8)])):
        optimizer = torch.optim.AdamW(net.parameters(), lr=1e-2, weight_decay=0.01)
        scaler = torch.amp.GradScaler("cpu", enabled=False)
        for _ in range(3):
            result = optimiser_step(batches, _loss(net), list(net.parameters()), optimizer, scaler, Precision.fp32, cpu)
            assert result.applied
        net.logged = result.losses
    for a, b in zip(big.parameters(), small.parameters()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert big.logged.keys() == small.logged.keys() == {"total", "mse", "l1"}
    assert small.logged["total"] == pytest.approx(
        big.logged["total"], rel=1e-5
    )  # the logged loss is the mean over the micro-batches


def test_the_step_clips_the_summed_gradient():
    net = _net()
    reference = copy.deepcopy(net)
    x, y = torch.randn(4, 6), 1000 * torch.randn(4, 3)  # a huge gradient
    optimizer = torch.optim.SGD(net.parameters(), lr=1.0)
    optimiser_step(
        [(x[:2], y[:2]), (x[2:], y[2:])],
        _loss(net),
        list(net.parameters()),
        optimizer,
        torch.amp.GradScaler("cpu", enabled=False),
        Precision.fp32,
        torch.device("cpu"),
    )
    # SGD with lr 1 moves the weights by the clipped gradient: its global norm is 1
    moved = torch.sqrt(
        sum(((a.detach() - b.detach()) ** 2).sum() for a, b in zip(net.parameters(), reference.parameters()))
    )
    assert float(moved) == pytest.approx(1.0, rel=1e-4)
