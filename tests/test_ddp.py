"""`cmmi-bench train` under torchrun: two CPU processes (gloo) train DistributedDataParallel
replicas and end with the same weights, the ones rank 0's checkpoint holds, the same again
for a second run with the same seed."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
DATA = HERE.parent / "data_samples" / "synthetic"
WORKER = HERE / "tools" / "ddp_train.py"


def _worker_module():
    spec = importlib.util.spec_from_file_location("ddp_train", WORKER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_two_gloo_ranks_end_with_the_same_weights_as_the_checkpoint(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(WORKER),
        str(DATA),
        str(tmp_path / "out"),
        str(tmp_path / "hashes"),
        "7",
    ]
    # a session of its own, so that a hang can be ended with the ranks torchrun started
    proc = subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True
    )
    try:
        _, stderr = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise
    assert proc.returncode == 0, stderr[-3000:]
    ranks = [json.loads((tmp_path / "hashes" / f"rank-{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["a"] == ranks[1]["a"]  # the replicas agree
    assert (
        ranks[0]["b"] == ranks[0]["a"] and ranks[1]["b"] == ranks[1]["a"]
    )  # and a rerun with the seed gives them again
    hash_weights = _worker_module().weights_sha256
    for run in ("a", "b"):
        folder = tmp_path / "out" / run
        checkpoint = torch.load(folder / "checkpoints" / "last.pt", map_location="cpu", weights_only=False)
        assert hash_weights(checkpoint["weights"]) == ranks[0][run]
        assert sorted(p.name for p in (folder / "checkpoints").iterdir()) == ["last.pt", "perception.pt", "planning.pt"]
        log = json.loads((folder / "train.json").read_text())
        assert log["world_size"] == 2 and [h["stage"] for h in log["history"]] == ["perception", "planning"]
        assert all(h["steps"] == 2 for h in log["history"])  # 8 samples, 4 per rank, batches of 2
