"""The paper's schedule in one command: perception pretraining on one dataset, then planning
fine-tuning on another (``--planning-data``), with the perception checkpoint between the stages.
The planning stage equals a planning-only run on the second dataset started from that checkpoint
(that one reading its batches through two loader workers)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
SMALL = ["--limit", "4", "--batch-size", "2", "--max-steps", "1", "--steps", "2", "--split", "all", "--seed", "2"]


def _ok(*args: object) -> None:
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, (result.output, result.exception)


def _weights(run: Path, name: str = "last.pt") -> dict[str, torch.Tensor]:
    return torch.load(run / "checkpoints" / name, map_location="cpu", weights_only=False)["weights"]


@pytest.fixture(scope="module")
def planning_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("navsim-like") / "ds"
    _ok("convert", "synthetic", out, "--scenes", "1", "--duration", "3", "--seed", "11")
    return out


def test_perception_on_one_dataset_then_planning_on_another(planning_set, tmp_path):
    both = tmp_path / "both"
    _ok("train", "--data", SAMPLES, "--planning-data", planning_set, "--out", both, *SMALL)
    log = json.loads((both / "train.json").read_text())
    assert [(s["stage"], s["data"], s["done"]) for s in log["stages"]] == [
        ("perception", str(SAMPLES), True),
        ("planning", str(planning_set), True),
    ]
    assert [h["stage"] for h in log["history"]] == ["perception", "planning"]
    assert {p.name for p in (both / "checkpoints").iterdir()} == {"perception.pt", "planning.pt", "last.pt"}
    alone = tmp_path / "alone"  # and read by two loader workers: the batches, so the weights, are the same
    _ok(
        "train",
        "--data",
        planning_set,
        "--stage",
        "planning",
        "--init",
        both / "checkpoints" / "perception.pt",
        "--out",
        alone,
        "--workers",
        "2",
        *SMALL,
    )
    a, b = _weights(both), _weights(alone)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    perception = _weights(both, "perception.pt")
    assert any(not torch.equal(perception[k], a[k]) for k in a)  # the planning stage trained on the second set


def test_planning_data_needs_the_planning_stage(planning_set, tmp_path):
    result = CliRunner().invoke(
        app,
        [
            "train",
            "--data",
            str(SAMPLES),
            "--planning-data",
            str(planning_set),
            "--stage",
            "perception",
            "--out",
            str(tmp_path / "x"),
            *SMALL,
        ],
    )
    assert isinstance(result.exception, InputError) and result.exception.field == "--planning-data"


def test_each_stage_trains_its_own_number_of_epochs(tmp_path):
    run = tmp_path / "run"
    _ok("train", "--data", SAMPLES, "--out", run, "--epochs", "1", "--planning-epochs", "2", *SMALL)
    log = json.loads((run / "train.json").read_text())
    assert [(h["stage"], h["epoch"]) for h in log["history"]] == [("perception", 0), ("planning", 0), ("planning", 1)]
    assert (log["epochs"], log["planning_epochs"]) == (1, 2)
