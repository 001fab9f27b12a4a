"""The streaming loader: with worker processes it delivers the same batches, in the same order,
as without (the batches are drawn in the main process and items are a pure function of the
dataset), and it never draws from torch's global generator."""

from __future__ import annotations

from pathlib import Path

import torch

from cmmi_bench.models.config import preset
from cmmi_bench.models.data import BatchPlan, DrivingDataset, make_loader

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"


def _first_batches(workers: int, plan: list[list[int]]) -> list[dict]:
    ds = DrivingDataset(SAMPLES, preset("tiny"))
    batches = BatchPlan()
    loader = make_loader(ds, batches, workers=workers, seed=7)
    out = []
    for epoch in range(2):  # one loader serves every epoch (persistent workers), each with its plan
        batches.set(plan[epoch::2])
        out += list(loader)
    return out


def test_zero_and_two_workers_give_identical_batches():
    order = torch.randperm(60, generator=torch.Generator().manual_seed(3)).tolist()
    plan = [order[i : i + 4] for i in range(0, 16, 4)]
    torch.manual_seed(0)
    serial = _first_batches(0, plan)
    state = torch.get_rng_state()
    parallel = _first_batches(2, plan)
    assert torch.equal(torch.get_rng_state(), state)  # the loaders' seeds come from their own generator
    assert len(serial) == len(parallel) == 4
    for a, b in zip(serial, parallel):
        assert a["token"] == b["token"] and a.keys() == b.keys()
        assert all(torch.equal(a[k].nan_to_num(-1.0), b[k].nan_to_num(-1.0)) for k in a if k != "token")
    dataset = DrivingDataset(SAMPLES, preset("tiny"))
    assert serial[0]["token"] == [dataset.tokens[i] for i in plan[0]] and serial[2]["token"] == [
        dataset.tokens[i] for i in plan[1]
    ]
