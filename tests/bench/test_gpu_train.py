"""The gpu-train case's code path on the CPU: the tiny preset with a tiny random-weight Janus
backbone trains, and every stage's timed steps give a positive rate and a finite loss. (The bf16
autocast a GPU runs is left out: on a CPU it takes minutes; ``tests/models/test_precision.py``
covers the precisions on the training loop.)"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")

from cmmi_bench.bench.cases import gpu_train  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from tiny_hf_backbones import save_tiny  # noqa: E402


@pytest.fixture(scope="module")
def janus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("janus")
    torch.manual_seed(0)
    save_tiny(gpu_train.BACKBONE, folder)
    return folder


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch thread, as the suite pins every case (``bench --threads``, default 1)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_the_cpu_runs_the_tiny_preset_in_fp32() -> None:
    assert gpu_train.default_setup("cpu") == ("tiny", "fp32")


def test_each_stage_is_timed_with_the_hugging_face_backbone(janus: Path, one_thread: None) -> None:
    stages = gpu_train.measure_training("cpu", "tiny", "fp32", janus, steps=2, warmup=1)
    assert [s.stage for s in stages] == list(gpu_train.STAGES)
    for s in stages:
        assert s.steps == 2 and s.batch_size == 8 and s.seconds > 0
        assert math.isfinite(s.last_loss) and s.samples_per_s == pytest.approx(16 / s.seconds)
        assert s.peak_memory_mb > 0 and "resident" in s.memory


def test_a_full_run_goes_round_the_samples_again() -> None:
    # the full suite's 2 + 10 batches of 8 need 96 of data_samples' 60 samples; they were refused,
    # and `bench` lost the whole suite's results at its last case
    full = gpu_train.batch_indices(60, 8, sum(gpu_train.WARMUP[:1] + gpu_train.STEPS[:1]))
    assert len(full) == 12 and all(len(b) == 8 for b in full)
    assert full[7] == [56, 57, 58, 59, 0, 1, 2, 3] and full[-1] == list(range(28, 36))
    with pytest.raises(ValueError, match="samples"):
        gpu_train.batch_indices(6, 8, 1)
