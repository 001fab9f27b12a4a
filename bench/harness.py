"""What a benchmark case returns, how cases run, and how results are written.

Every case runs in its own Python process, so that its peak memory (``ru_maxrss``) is its own
and one case's caches never speed up another. An anchor (an official devkit, POT, scipy,
shapely) runs in the same case process or in a child process of it, on the same input, and
the case checks that both produced the same numbers before it reports the times.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cmmi_bench.core.provenance import cpu_model

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True, slots=True)
class CaseResult:
    """One case's measurement.

    Attributes
    ----------
    name, description : the case.
    size : the input, in words ("6,019 samples, 240,760 GT boxes").
    ours_s : wall seconds of our implementation on the timed scope.
    anchor : what we compared against, or ``None`` for throughput-only cases.
    anchor_s : the anchor's wall seconds on the same scope, measured in the same run.
    speedup : ``anchor_s / ours_s``.
    agree : whether the outputs matched (to ``difference``'s tolerance), ``None`` without anchor.
    difference : the largest absolute difference between the outputs compared.
    peak_mb : peak resident memory of the case process (inputs included), MB.
    anchor_peak_mb : peak resident memory of the anchor's child process, MB, if it had one.
    target : the target in words; ``met`` whether this run met it.
    details : case-specific numbers (throughputs, per-step times, counts).
    """

    name: str
    description: str
    size: str
    ours_s: float
    target: str
    met: bool | None
    anchor: str | None = None
    anchor_s: float | None = None
    speedup: float | None = None
    agree: bool | None = None
    difference: float | None = None
    peak_mb: float = 0.0
    anchor_peak_mb: float | None = None
    details: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class Case:
    """A registered case: ``run(quick)`` measures it (called inside the case's own process)."""

    name: str
    description: str
    target: str
    run: Callable[[bool], CaseResult]


def peak_mb(children: bool = False) -> float:
    """Peak resident set size of this process (or of its waited-for children), MB (Linux KiB units)."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024.0


@contextmanager
def timer() -> Iterator[list[float]]:
    """``with timer() as t: ...`` then ``t[0]`` holds the wall seconds."""
    box: list[float] = []
    start = time.perf_counter()
    try:
        yield box
    finally:
        box.append(time.perf_counter() - start)


def best_of(repeat: int, fn: Callable[[], Any]) -> tuple[float, Any]:
    """The fastest of ``repeat`` calls of ``fn`` and its result (the first call warms caches)."""
    best, result = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def run_child(cmd: list[str], what: str) -> subprocess.CompletedProcess[str]:
    """Run an anchor's child process; a failure names the anchor and shows its stderr."""
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{what} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    return proc


@dataclass(frozen=True, slots=True)
class CommandTimes:
    """Wall and CPU seconds (user + system, the command's process and its children) of repeated runs of one command."""

    wall_s: tuple[float, ...]
    cpu_s: tuple[float, ...]

    @property
    def median_s(self) -> float:
        return statistics.median(self.wall_s)

    def summary(self) -> dict[str, float | int]:
        """Median, min and max wall seconds and the median CPU seconds, rounded to ms, and the number of runs."""
        return {"median_s": round(self.median_s, 3), "min_s": round(min(self.wall_s), 3), "max_s": round(max(self.wall_s), 3),
                "cpu_median_s": round(statistics.median(self.cpu_s), 3), "runs": len(self.wall_s)}  # fmt: skip


def time_command(cmd: list[str], what: str, repeat: int = 5, warmup: int = 1, cwd: Path | None = None) -> CommandTimes:
    """Time ``repeat`` runs of a whole command, each a fresh process (interpreter start-up and imports included).

    ``warmup`` untimed runs come first, with Python's bytecode caches allowed (``PYTHONDONTWRITEBYTECODE``
    removed), so that every timed run finds them, as the second run of an installed tool does. CPU
    seconds are the run's own (``wait4``): on a loaded machine they show what the wall time would be
    on an idle one. A failing run names ``what`` and shows its stderr.
    """
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    wall: list[float] = []
    cpu: list[float] = []
    for i in range(warmup + repeat):
        with tempfile.TemporaryFile() as err:
            start = time.perf_counter()
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=cwd)
            _, status, usage = os.wait4(proc.pid, 0)
            elapsed = time.perf_counter() - start
            proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait for it again
            if proc.returncode != 0:
                err.seek(0)
                raise RuntimeError(f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n{err.read().decode(errors='replace')[-4000:]}")
        if i >= warmup:
            wall.append(elapsed)
            cpu.append(usage.ru_utime + usage.ru_stime)
    return CommandTimes(tuple(wall), tuple(cpu))


def cmmi_bench_command() -> list[str]:
    """The ``cmmi-bench`` console script of this interpreter's environment, as a user runs it."""
    script = Path(sys.executable).with_name("cmmi-bench")
    if not script.is_file():
        raise RuntimeError(f"no cmmi-bench console script beside {sys.executable}: install the package (pip install -e .)")
    return [str(script)]


def machine() -> dict[str, Any]:
    """Where the numbers were measured."""
    try:
        import torch

        torch_version, cuda = torch.__version__, (torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)
    except ImportError:  # pragma: no cover - torch is a dependency
        torch_version, cuda = None, None
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "torch": torch_version,
        "gpu": cuda,
        "date_utc": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
    }


def run_isolated(name: str, quick: bool, timeout_s: float | None = None) -> CaseResult:
    """Run one case in a fresh interpreter (``python -m cmmi_bench.bench.run_case NAME``) and read its result."""
    cmd = [sys.executable, "-m", "cmmi_bench.bench.run_case", name] + (["--quick"] if quick else [])
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark case {name!r} failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")
    payload = json.loads(proc.stdout.strip().splitlines()[-1])
    return CaseResult(**payload)


def write_json(path: Path, results: list[CaseResult], quick: bool) -> None:
    """``{"machine": ..., "quick": ..., "cases": [...]}``, written atomically."""
    from cmmi_bench.core import atomic

    atomic.write_text(path, json.dumps({"machine": machine(), "quick": quick, "cases": [r.to_json() for r in results]}, indent=2))


def use_test_tools() -> Path:
    """Make ``tests/tools`` importable: the devkit venvs and case generators of the parity tests."""
    tools = REPO / "tests" / "tools"
    if str(tools) not in sys.path:
        sys.path.insert(0, str(tools))
    return tools
