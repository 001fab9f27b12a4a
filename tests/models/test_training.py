"""End to end through the CLI: train (two stages) -> checkpoint -> resume -> run -> NAVSIM eval;
determinism under a seed; the checkpoint-free baseline; the `models` listing and CLI errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import read_predictions, read_run
from cmmi_bench.core.schema import FUTURE_TIMES_S
from cmmi_bench.core.store import Dataset
from cmmi_bench.models.registry import ABLATIONS

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
SMALL = ["--limit", "4", "--max-steps", "1", "--steps", "2", "--batch-size", "4"]


def invoke(*args: object):
    result = CliRunner().invoke(app, [str(a) for a in args])
    return result


def ok(*args: object):
    result = invoke(*args)
    assert result.exit_code == 0, (result.output, result.exception)
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "cmmi"
    ok("train", "--data", SAMPLES, "--out", out, "--seed", "3", *SMALL)
    return out


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=False)["weights"]


def test_train_writes_both_stages_and_a_resume_gives_the_same_weights(trained, tmp_path):
    ckpt = trained / "checkpoints"
    assert {p.name for p in ckpt.iterdir()} == {"last.pt", "perception.pt", "planning.pt"}
    history = json.loads((trained / "train.json").read_text())["history"]
    assert [h["stage"] for h in history] == ["perception", "planning"]
    assert {"det", "seg", "ot", "unf", "consist"} <= set(history[0]) and {"dfm", "plan"} <= set(history[1])
    # interrupted after the perception stage, then resumed: the same weights as in one go
    resumed = tmp_path / "resumed"
    ok("train", "--data", SAMPLES, "--out", resumed, "--seed", "3", "--stage", "perception", *SMALL)
    assert not (resumed / "checkpoints" / "planning.pt").exists()
    ok("train", "--data", SAMPLES, "--out", resumed, "--seed", "3", *SMALL)
    a, b = _weights(ckpt / "last.pt"), _weights(resumed / "checkpoints" / "last.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # the planning stage alone, started from the perception checkpoint: the same weights again
    staged = tmp_path / "staged"
    ok(
        "train",
        "--data",
        SAMPLES,
        "--out",
        staged,
        "--seed",
        "3",
        "--stage",
        "planning",
        "--init",
        ckpt / "perception.pt",
        *SMALL,
    )
    c = _weights(staged / "checkpoints" / "last.pt")
    assert all(torch.equal(a[k], c[k]) for k in a)
    # a resume with another seed is refused rather than mixing runs
    result = invoke("train", "--data", SAMPLES, "--out", resumed, "--seed", "4", *SMALL)
    assert isinstance(result.exception, InputError)


def test_run_writes_the_run_format_scored_by_navsim_and_is_deterministic(trained, tmp_path):
    ckpt = trained / "checkpoints" / "last.pt"
    runs = []
    for name, workers in (("a", "0"), ("b", "2")):
        ok(
            "run",
            "--data",
            SAMPLES,
            "--checkpoint",
            ckpt,
            "--out",
            tmp_path / name,
            "--seed",
            "1",
            "--limit",
            "2",
            "--workers",
            workers,
        )
        runs.append(read_predictions(tmp_path / name))
    assert runs[0].equals(
        runs[1]
    )  # same checkpoint, data and seed: identical predictions, with or without loader workers
    assert read_run(tmp_path / "b")["options"]["workers"] == 2
    frame = runs[0]
    assert frame.height == 2
    cands = np.asarray(frame["candidates"].to_list())
    assert cands.shape == (2, 2, 8, 3) and np.asarray(frame["candidate_scores"].to_list()).shape == (2, 2)
    info = read_run(tmp_path / "a")
    assert info["model"] == "cmmi" and info["seed"] == 1 and info["steps"] == 2 and info["checkpoint"] == str(ckpt)
    assert {"table": "abl-manner", "row": "Ours"} in info["options"]["paper_rows"]
    assert {"table": "fig-abl-speed", "row": "Ours (2 steps)"} in info["options"]["paper_rows"]
    seg = np.load(tmp_path / "a" / frame["bev_seg_path"][0])
    assert seg.dtype == np.float16 and list(seg.shape) == info["bev_seg"]["shape"]
    ok(
        "eval",
        "navsim",
        "--data",
        SAMPLES,
        "--pred",
        tmp_path / "a" / "predictions.parquet",
        "--version",
        "v1",
        "--out",
        tmp_path / "eval",
    )
    summary = json.loads((tmp_path / "eval" / "metrics.json").read_text())["summary"]
    assert summary["scenes"] == 2 and 0.0 <= summary["pdms"] <= 100.0
    other = invoke(
        "run", "--data", SAMPLES, "--checkpoint", ckpt, "--out", tmp_path / "c", "--seed", "2", "--limit", "2"
    )
    assert other.exit_code == 0 and not read_predictions(tmp_path / "c").equals(frame)  # the seed drives the sampler


def test_inference_only_ablation_runs_a_full_checkpoint(trained, tmp_path):
    ok(
        "run",
        "--data",
        SAMPLES,
        "--ablation",
        "no-refine",
        "--checkpoint",
        trained / "checkpoints" / "last.pt",
        "--out",
        tmp_path / "r",
        "--limit",
        "2",
    )
    scores = np.asarray(read_predictions(tmp_path / "r")["candidate_scores"].to_list())
    assert (scores[:, -1] == 1).all() and (scores[:, :-1] == 0).all()
    assert read_run(tmp_path / "r")["variant"] == "no-refine"
    assert (
        read_run(tmp_path / "r")["options"]["refine_score_prior"] == "given"
    )  # the default the checkpoint was trained with
    ok(
        "run",
        "--data",
        SAMPLES,
        "--checkpoint",
        trained / "checkpoints" / "last.pt",
        "--out",
        tmp_path / "t",
        "--limit",
        "2",
        "--temperature",
        "0.5",
        "--score-prior",
        "candidate",
    )
    options = read_run(tmp_path / "t")["options"]
    assert (options["sample_temperature"], options["refine_score_prior"]) == (0.5, "candidate")
    assert (
        invoke(
            "run",
            "--data",
            SAMPLES,
            "--checkpoint",
            trained / "checkpoints" / "last.pt",
            "--out",
            tmp_path / "z",
            "--temperature",
            "0",
        ).exit_code
        == 2
    )
    trained_only = invoke(
        "run",
        "--data",
        SAMPLES,
        "--ablation",
        "no-dcmt",
        "--checkpoint",
        trained / "checkpoints" / "last.pt",
        "--out",
        tmp_path / "x",
        "--limit",
        "2",
    )
    assert isinstance(trained_only.exception, InputError)  # no-dcmt changes the weights: needs its own checkpoint


def test_constant_velocity_needs_no_checkpoint_and_keeps_the_velocity(tmp_path):
    ok("run", "--model", "constant-velocity", "--data", SAMPLES, "--out", tmp_path / "cv", "--limit", "3")
    frame = read_predictions(tmp_path / "cv")
    samples = pl.read_parquet(sorted((SAMPLES / "samples").glob("*.parquet"))).select("token", "ego_velocity")
    velocity = dict(zip(samples["token"].to_list(), samples["ego_velocity"].to_list()))
    for token, traj in zip(frame["token"].to_list(), frame["trajectory"].to_list()):
        vx, vy = velocity[token]
        np.testing.assert_allclose(np.asarray(traj)[:, 0], vx * FUTURE_TIMES_S, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(np.asarray(traj)[:, 1], vy * FUTURE_TIMES_S, rtol=1e-5, atol=1e-5)
    missing = invoke("run", "--model", "cmmi", "--data", SAMPLES, "--out", tmp_path / "x")
    assert isinstance(missing.exception, InputError) and "--checkpoint" in str(missing.exception)
    assert len(Dataset(SAMPLES)) == 60


def test_models_lists_every_model_and_ablation_with_its_row():
    out = ok("models", "--format", "csv").output
    for name in ["cmmi", "dfm", "ego-mlp", "constant-velocity", *ABLATIONS]:
        assert name in out
    assert "abl-manner: w/o DCMT" in out and "abl-refine: w/o Prior" in out


def test_plan_loss_option_reaches_the_checkpoint(tmp_path):
    ok(
        "train",
        "--model",
        "dfm",
        "--data",
        SAMPLES,
        "--out",
        tmp_path / "public",
        "--plan-loss",
        "public",
        "--stage",
        "planning",
        *SMALL,
    )
    config = torch.load(tmp_path / "public" / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)[
        "config"
    ]
    assert config["plan_loss"] == "public"
    assert (
        invoke("train", "--model", "dfm", "--data", SAMPLES, "--out", tmp_path / "x", "--plan-loss", "mean").exit_code
        == 2
    )
