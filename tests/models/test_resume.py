"""Resuming: a run stopped after 2 of 4 optimiser steps (mid-epoch) and resumed with ``--resume``
ends with the weights, optimiser, scaler and schedule states and loss history of a run of 4
steps straight (CPU, fp32); a resume that would mix runs is refused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

import cmmi_bench.models.training as training
from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
# 8 samples in batches of 2: one epoch of 4 optimiser steps, with a schedule whose state matters
RUN = [
    "train",
    "--data",
    str(SAMPLES),
    "--stage",
    "planning",
    "--limit",
    "8",
    "--batch-size",
    "2",
    "--steps",
    "2",
    "--seed",
    "5",
    "--lr-schedule",
    "cosine",
    "--warmup-steps",
    "1",
]


class _Stopped(Exception):
    pass


def _invoke(*args: object):
    return CliRunner().invoke(app, [*RUN, *map(str, args)])


def _checkpoint(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)


def _equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight") / "run"
    result = _invoke("--out", out)
    assert result.exit_code == 0, (result.output, result.exception)
    return out


def test_two_steps_then_resume_equals_four_straight(straight, tmp_path, monkeypatch):
    calls = []
    step = training.optimiser_step

    def stop_at_the_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise _Stopped  # as if the process died after step 2's checkpoint
        return step(*args, **kwargs)

    monkeypatch.setattr(training, "optimiser_step", stop_at_the_third)
    stopped = _invoke("--out", tmp_path / "a", "--checkpoint-every", "2")
    assert isinstance(stopped.exception, _Stopped)
    monkeypatch.setattr(training, "optimiser_step", step)
    partial = _checkpoint(tmp_path / "a")
    assert (partial["state"]["stage"], partial["state"]["epoch"], partial["state"]["step"]) == ("planning", 0, 2)
    assert partial["optimisation"]["scheduler"]["last_epoch"] == 2 and partial["rng"]["torch"] is not None

    resumed = _invoke("--out", tmp_path / "b", "--resume", tmp_path / "a")
    assert resumed.exit_code == 0, (resumed.output, resumed.exception)
    ours, theirs = _checkpoint(tmp_path / "b"), _checkpoint(straight)
    assert _equal(ours["weights"], theirs["weights"])
    assert _equal(ours["optimisation"], theirs["optimisation"])  # AdamW moments, scaler, schedule
    log = json.loads((tmp_path / "b" / "train.json").read_text())
    assert (
        log["history"] == json.loads((straight / "train.json").read_text())["history"]
        and log["history"][0]["steps"] == 4
    )
    assert log["resumed_from"] == str(tmp_path / "a" / "checkpoints" / "last.pt")


def test_a_resume_that_would_mix_runs_is_refused(straight, tmp_path):
    other = _invoke("--out", tmp_path / "x", "--resume", straight, "--precision", "bf16")
    assert (
        isinstance(other.exception, InputError) and other.exception.field == "training"
    )  # another precision: other weights
    missing = _invoke("--out", tmp_path / "y", "--resume", tmp_path / "nowhere")
    assert isinstance(missing.exception, InputError) and missing.exception.field == "--resume"
    (tmp_path / "z" / "checkpoints").mkdir(parents=True)
    (tmp_path / "z" / "checkpoints" / "last.pt").write_bytes((straight / "checkpoints" / "last.pt").read_bytes())
    clash = _invoke("--out", tmp_path / "z", "--resume", straight)
    assert isinstance(clash.exception, InputError) and clash.exception.field == "--out"
