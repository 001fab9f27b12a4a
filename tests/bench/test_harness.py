"""The harness's timing primitive and thread pinning (no speed is asserted anywhere: targets live in the suite)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cmmi_bench.bench import harness
from cmmi_bench.bench.harness import Timing, pin_threads, repeats, thread_environment, time_call, time_command


def test_timing_of_a_known_sequence() -> None:
    t = Timing((0.5, 0.1, 0.4, 0.2, 0.3, 0.9))
    assert (t.median_s, t.min_s, t.max_s, t.runs) == (pytest.approx(0.35), 0.1, 0.9, 6)
    assert t.summary() == {"median_s": 0.35, "min_s": 0.1, "max_s": 0.9, "runs": 6}
    assert t.cpu_median_s is None
    timed = Timing((1.0, 3.0, 2.0), cpu_s=(0.5, 0.7, 0.6))
    assert timed.cpu_median_s == 0.6 and timed.summary()["cpu_median_s"] == 0.6
    assert timed.minus(0.5).wall_s == (0.5, 2.5, 1.5) and timed.minus(0.5).cpu_s == timed.cpu_s
    assert Timing.from_json(json.loads(json.dumps(timed.to_json()))) == timed
    with pytest.raises(ValueError, match="at least one run"):
        Timing(())
    with pytest.raises(ValueError, match="CPU times"):
        Timing((1.0, 2.0), cpu_s=(1.0,))


def test_time_call_times_every_repeat_after_the_warmup_and_returns_the_last_result() -> None:
    calls, before = [], []
    timing, last = time_call(
        lambda: calls.append(len(calls)) or len(calls), repeat=4, warmup=2, before=lambda: before.append(1)
    )
    assert timing.runs == 4 and len(calls) == 6 and len(before) == 6  # before runs ahead of warm-ups too
    assert last == 6 and all(w >= 0 for w in timing.wall_s) and timing.cpu_s == ()
    with pytest.raises(ValueError, match="repeat"):
        time_call(lambda: None, repeat=0)


def test_the_full_run_has_at_least_five_repeats_and_quick_fewer() -> None:
    assert repeats(quick=False) >= 5 and 1 <= repeats(quick=True) < repeats(quick=False)


def test_time_command_times_whole_processes_with_their_cpu_seconds() -> None:
    timing = time_command([sys.executable, "-c", "pass"], "python -c pass", repeat=2, warmup=0)
    assert timing.runs == 2 and len(timing.cpu_s) == 2 and timing.min_s > 0
    with pytest.raises(RuntimeError, match="exit 3"):
        time_command([sys.executable, "-c", "raise SystemExit(3)"], "failing", repeat=1, warmup=0)


#: A child that writes what it sees of the thread pins (and torch's pool) to the file argv[1].
REPORT_THREADS = (
    "import json, os, sys, torch; open(sys.argv[1], 'w').write(json.dumps("
    "{**{k: os.environ.get(k) for k in %r}, 'torch': torch.get_num_threads()}))"
)


def test_pinned_threads_reach_the_case_process_its_torch_and_its_children(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    torch = pytest.importorskip("torch")
    for name in harness.THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    assert thread_environment(3) == dict.fromkeys(harness.THREAD_VARIABLES, "3")
    with pytest.raises(ValueError, match="threads"):
        thread_environment(0)
    before = torch.get_num_threads()
    try:
        pin_threads(2)  # what run_case does in the case process
        assert torch.get_num_threads() == 2
        report = tmp_path / "threads.json"
        time_command(
            [sys.executable, "-c", REPORT_THREADS % (harness.THREAD_VARIABLES,), str(report)],
            "child",
            repeat=1,
            warmup=0,
        )
        assert json.loads(report.read_text()) == {**dict.fromkeys(harness.THREAD_VARIABLES, "2"), "torch": 2}
    finally:
        torch.set_num_threads(before)


def test_run_isolated_starts_the_case_interpreter_pinned(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = {}
    payload = harness.CaseResult("c", "d", "1 item", Timing((1.0,)), "t", None, threads=4).to_json()

    def fake_run(cmd, **kw):  # noqa: ANN001, ANN003, ANN202 - subprocess.run's signature
        seen.update(cmd=cmd, env=kw["env"])
        return subprocess.CompletedProcess(cmd, 0, stdout=json.dumps(payload) + "\n", stderr="")

    monkeypatch.setattr(harness.subprocess, "run", fake_run)
    assert harness.run_isolated("c", quick=True, threads=4).threads == 4
    assert seen["cmd"][-4:] == ["c", "--threads", "4", "--quick"]
    assert {k: seen["env"][k] for k in harness.THREAD_VARIABLES} == dict.fromkeys(harness.THREAD_VARIABLES, "4")


TREE = """
import subprocess, sys
child = "import time; block = bytearray(200 * 2**20); block[::4096] = b'x' * len(block[::4096]); time.sleep(1.0)"
subprocess.run([sys.executable, "-c", child], check=True)
"""


def test_time_command_peak_memory_counts_the_process_tree() -> None:
    """A 200 MB allocation in a grandchild shows in the run's peak, though the main process stays small."""
    timing = time_command([sys.executable, "-c", TREE], "process tree", repeat=1, warmup=0)
    assert timing.peak_mb and timing.peak_mb[0] >= 180.0
