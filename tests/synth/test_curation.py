"""NAVSIM curation of a converted dataset: the rule against computations made here, the splits and
counts it writes, ``eval navsim`` on the curated dataset, byte-identical output for any workers."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.executors import LocalExecutor
from cmmi_bench.core.store import Dataset
from cmmi_bench.evaluation.navsim import navsim_dataset
from cmmi_bench.metrics.protocols import NavsimVersion
from cmmi_bench.models.baselines import constant_velocity
from cmmi_bench.models.data import ego_status
from cmmi_bench.synth.adapter import generate_dataset
from cmmi_bench.synth.curation import CurationRule, SceneScores, apply_rule, curate_navsim
from cmmi_bench.synth.world import SynthConfig

CONFIG = SynthConfig(duration_s=8.0, sensors=False)
SCENES, SEED = 3, 5


def _digests(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.glob("*/part-*.parquet"))
    }


@pytest.fixture(scope="module")
def curated(tmp_path_factory) -> tuple[Path, Path]:
    """The same world curated twice: scored here, and in two worker processes."""
    roots = []
    for name, executor in (("here", None), ("workers", LocalExecutor(2))):
        root = tmp_path_factory.mktemp(name)
        generate_dataset(root, SCENES, seed=SEED, config=CONFIG, progress=False)
        curate_navsim(root, executor=executor)
        roots.append(root)
    return roots[0], roots[1]


def test_the_rule_drops_trivial_scenes_then_scenes_the_expert_fails():
    cv = np.array([0.95, 0.80, 0.85, 0.79, 0.10, 0.0, 0.5])
    expert = np.array([1.00, 1.00, 0.20, 0.80, 0.79, 0.99, 0.5])
    pdm = np.linspace(0.5, 1.0, 7)
    tokens = tuple("abcdefg")
    split_of = {t: "val" if t in "ef" else "train" for t in tokens} | {
        "x": "train"
    }  # x: no NAVSIM scene (a first frame)
    splits, record = apply_rule(
        [SceneScores(tokens[:4], cv[:4], expert[:4], pdm[:4]), SceneScores(tokens[4:], cv[4:], expert[4:], pdm[4:])],
        split_of,
    )
    kept = {t for t, c, e in zip(tokens, cv, expert) if c < 0.8 and e >= 0.8}  # computed here: d and f
    assert kept == {"d", "f"}
    assert splits == {
        t: ("navtest" if split_of[t] == "val" else "navtrain") + ("" if t in kept else "-context") for t in split_of
    }
    assert record["counts"]["all"] == {
        "scenes": 7,
        "dropped_trivial": 3,
        "dropped_expert_fails": 2,
        "kept": 2,
    }  # a b c; e g; d f
    assert record["counts"]["navtrain"] == {"scenes": 5, "dropped_trivial": 3, "dropped_expert_fails": 1, "kept": 1}
    assert record["counts"]["navtest"] == {"scenes": 2, "dropped_trivial": 0, "dropped_expert_fails": 1, "kept": 1}
    assert record["pdms_on_kept"] == {
        "constant_velocity": pytest.approx(39.5),
        "expert": pytest.approx(89.5),
        "pdm_closed": pytest.approx(100 * (pdm[3] + pdm[5]) / 2),
    }
    assert record["threshold"] == 0.8 and "constant velocity" in record["rule"]


def test_a_rule_of_another_threshold():
    scores = SceneScores(("a", "b"), np.array([0.6, 0.4]), np.array([0.9, 0.9]), np.array([1.0, 1.0]))
    splits, record = apply_rule([scores], {"a": "train", "b": "train"}, CurationRule(threshold=0.5))
    assert splits == {"a": "navtrain-context", "b": "navtrain"} and record["threshold"] == 0.5
    with pytest.raises(ValueError, match="threshold"):
        CurationRule(threshold=80.0)


def test_curation_keeps_what_eval_navsim_scores_token_by_token(curated):
    root = curated[0]
    dataset = Dataset(root)
    samples = list(dataset.iter_samples())
    scenes = [
        s for s in samples if s.frame_index >= 3
    ]  # 1.5 s of history and a 4 s future: every NAVSIM scene of the world
    # reference: the constant-velocity model's trajectories and the logged ones, scored with the `eval navsim --data`
    # library call
    cv = {s.token: constant_velocity(torch.from_numpy(ego_status(s))[None])[0].double().numpy() for s in scenes}
    expert = {s.token: s.ego_future.poses for s in scenes}
    score = {
        name: dict(navsim_dataset(root, name, plans, NavsimVersion.V1).per_sample.select("token", "score").iter_rows())
        for name, plans in (("cv", cv), ("expert", expert))
    }
    kept = {s.token for s in scenes if score["cv"][s.token] < 0.8 and score["expert"][s.token] >= 0.8}
    trivial = {s.token for s in scenes if score["cv"][s.token] >= 0.8}
    assert kept and trivial  # both kinds of scene in this world
    for s in samples:
        assert s.split == ("navtest" if s.split.startswith("navtest") else "navtrain") + (
            "" if s.token in kept else "-context"
        ), s.token
    counts = dataset.manifest.curation["counts"]["all"]
    assert counts == {
        "scenes": len(scenes),
        "dropped_trivial": len(trivial),
        "dropped_expert_fails": len(scenes) - len(trivial) - len(kept),
        "kept": len(kept),
    }
    # `eval navsim --data --pred expert` on the curated dataset scores exactly the kept scenes, with the same scores
    evaluated = navsim_dataset(root, "expert", None, NavsimVersion.V1).per_sample
    assert set(evaluated["token"]) == kept
    assert all(
        row["score"] == pytest.approx(score["expert"][row["token"]], abs=1e-12)
        for row in evaluated.iter_rows(named=True)
    )
    assert dataset.manifest.curation["pdms_on_kept"]["expert"] == pytest.approx(
        100.0 * float(evaluated["score"].mean()), abs=1e-3
    )
    assert dataset.manifest.source["version"] == "1.3.0"


def test_a_curated_dataset_is_not_curated_again(curated):
    with pytest.raises(InputError, match="not curated yet"):
        curate_navsim(curated[0])


def test_curated_tables_are_byte_identical_for_any_workers(curated):
    here, workers = curated
    assert _digests(here) == _digests(workers)
    assert Dataset(here).manifest.curation == Dataset(workers).manifest.curation
    assert not list((here / "samples").glob("part-g0-*"))  # the uncurated samples are gone
    assert pl.read_parquet(here / "samples" / "*.parquet")["split"].str.starts_with("nav").all()


def test_cli_curates_and_reports(tmp_path):
    out = tmp_path / "cli"
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "cmmi_bench",
            "convert",
            "synthetic",
            str(out),
            "--scenes",
            "1",
            "--duration",
            "3",
            "--no-sensors",
            "--val-fraction",
            "1",
            "--curate",
            "navsim",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr
    assert "curated 3 NAVSIM scenes" in run.stdout
    assert json.loads((out / "manifest.json").read_text())["curation"]["counts"]["all"]["scenes"] == 3
    # --val-fraction 1: the one scene is in val, so its NAVSIM scenes are navtest's (kept or context)
    assert pl.read_parquet(out / "samples" / "*.parquet")["split"].str.starts_with("navtest").all()
    bad = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", "convert", "synthetic", str(out), "--curate", "navtest"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert bad.returncode == 2 and "navsim" in bad.stderr
