"""SIGKILL ``cmmi-bench eval`` at random points: whatever is on disk after a kill is
either nothing a reader would take for a result, or a complete one (metrics.json names every
file beside it with its sha256, and they match); rerunning gives byte-identical outputs to an
uninterrupted run."""

from __future__ import annotations

import hashlib
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "tools"))
from nuscenes_detection_cases import make_case, write_case  # noqa: E402

OUTPUTS = ("metrics.json", "per_sample.parquet", "metrics_summary.json", "metrics_details.json")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "cmmi_bench", *args]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_consistent(out: Path) -> None:
    """No visible half-written file; a metrics.json vouches, by sha256, for every file it names."""
    metrics = out / "metrics.json"
    if not metrics.exists():
        # nothing a reader takes for a result (a per_sample.parquet alone is not one: metrics.json is the commit point)
        return
    report = json.loads(metrics.read_text())  # parses: it was renamed into place whole
    assert set(report["files"]) >= {"per_sample.parquet"}
    for name, digest in report["files"].items():
        assert _sha(out / name) == digest, f"{name} beside metrics.json is not the file it describes"


def _outputs(out: Path) -> dict[str, bytes]:
    return {name: (out / name).read_bytes() for name in OUTPUTS if (out / name).exists()}


def test_eval_killed_at_random_points_leaves_complete_or_no_results(tmp_path: Path) -> None:
    gt, results = make_case(11, num_samples=120, gt_per_sample=12.0)
    case = write_case(tmp_path / "case", gt, results)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = ["eval", "nuscenes-det", "--gt", str(case / "gt.json"), "--pred", str(case / "pred.json")]
    reference = tmp_path / "reference"
    started = time.perf_counter()
    subprocess.run(_cli(*args, "--out", str(reference)), check=True, capture_output=True, env=env, timeout=300)
    duration = (
        time.perf_counter() - started
    )  # imports included: kill points are fractions of it, whatever the machine's speed
    killed = tmp_path / "killed"
    # an older, different evaluation already sits in the folder: a kill must not pair its files with the new ones
    older = write_case(tmp_path / "older", *make_case(12, num_samples=10, gt_per_sample=4.0))
    subprocess.run(
        _cli(
            "eval",
            "nuscenes-det",
            "--gt",
            str(older / "gt.json"),
            "--pred",
            str(older / "pred.json"),
            "--out",
            str(killed),
        ),
        check=True,
        capture_output=True,
        env=env,
        timeout=300,
    )
    rng = random.Random(20261214)
    kills = 0
    for _ in range(8):  # until 3 runs were killed: on a loaded machine a run may still finish before its kill
        proc = subprocess.Popen(
            _cli(*args, "--out", str(killed)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env
        )
        time.sleep(rng.uniform(0.3, 0.95) * duration)
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait(timeout=60)
        _assert_consistent(killed)
        if kills == 3:
            break
    assert kills >= 1, "every run finished before its kill"
    subprocess.run(_cli(*args, "--out", str(killed)), check=True, capture_output=True, env=env, timeout=300)
    _assert_consistent(killed)
    ours, theirs = _outputs(killed), _outputs(reference)
    assert ours.keys() == theirs.keys() == set(OUTPUTS) and ours["per_sample.parquet"] == theirs["per_sample.parquet"]
    assert ours["metrics_details.json"] == theirs["metrics_details.json"]
    # metrics_summary.json keeps the devkit's eval_time (a timing), so it and its sha256 in metrics.json differ; nothing
    # else does
    summary_ours, summary_theirs = (
        json.loads(ours.pop("metrics_summary.json")),
        json.loads(theirs.pop("metrics_summary.json")),
    )
    summary_ours.pop("eval_time"), summary_theirs.pop("eval_time")
    assert summary_ours == summary_theirs
    metrics_ours, metrics_theirs = json.loads(ours.pop("metrics.json")), json.loads(theirs.pop("metrics.json"))
    metrics_ours["files"].pop("metrics_summary.json"), metrics_theirs["files"].pop("metrics_summary.json")
    assert metrics_ours == metrics_theirs
    assert ours == theirs


def test_a_failure_while_rewriting_leaves_no_metrics_json(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The window a random kill rarely hits: the new table is in place, metrics.json not yet."""
    import polars as pl

    from cmmi_bench.core import metric_report
    from cmmi_bench.core.metric_report import MetricReport, write_report

    write_report(
        tmp_path, MetricReport("demo", "1", {}, {"score": 1.0}), pl.DataFrame({"token": ["a"], "score": [1.0]})
    )
    _assert_consistent(tmp_path)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # stands for the kill: nothing after this point runs

    monkeypatch.setattr(metric_report.atomic, "write_json", killed)
    with pytest.raises(KeyboardInterrupt):
        write_report(
            tmp_path,
            MetricReport("demo", "1", {}, {"score": 2.0}),
            pl.DataFrame({"token": ["a", "b"], "score": [2.0, 0.0]}),
        )
    assert not (tmp_path / "metrics.json").exists() and pl.read_parquet(tmp_path / "per_sample.parquet").height == 2
