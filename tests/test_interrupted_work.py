"""SIGKILL at random points, then rerun: the result equals an uninterrupted run."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

DATA = Path(__file__).resolve().parents[1] / "data_samples" / "synthetic"
TRAIN = ["train", "--model", "cmmi", "--data", str(DATA), "--epochs", "3", "--max-steps", "2", "--seed", "0"]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cmmi_bench", *args]


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return torch.load(run / "checkpoints" / "last.pt", weights_only=False)["weights"]


def test_training_killed_at_random_points_resumes_to_the_same_weights(tmp_path: Path) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    reference = tmp_path / "reference"
    subprocess.run(_cli(*TRAIN, "--out", str(reference)), check=True, capture_output=True, env=env, timeout=600)
    rng = random.Random(20261213)
    killed = tmp_path / "killed"
    kills = 0
    for _ in range(3):
        proc = subprocess.Popen(
            _cli(*TRAIN, "--out", str(killed)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env
        )
        time.sleep(rng.uniform(3.0, 9.0))  # imports take ~3 s; the whole run ~10 s on the reference machine
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=60)
        # whatever was on disk at the kill is complete: the checkpoint, if any, loads
        if (killed / "checkpoints" / "last.pt").exists():
            _weights(killed)
    subprocess.run(_cli(*TRAIN, "--out", str(killed)), check=True, capture_output=True, env=env, timeout=600)
    assert kills >= 1, "the run finished before any kill: the sleeps are too long for this machine"
    ours, theirs = _weights(killed), _weights(reference)
    assert ours.keys() == theirs.keys()
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    history = json.loads((killed / "train.json").read_text())["history"]
    assert history == json.loads((reference / "train.json").read_text())["history"]
    # a kill during a write may leave a hidden .NAME.tmp-* sibling; every file a reader sees is whole
    for checkpoint in (killed / "checkpoints").glob("[!.]*.pt"):
        torch.load(checkpoint, weights_only=False)
