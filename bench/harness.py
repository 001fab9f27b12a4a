"""What a benchmark case returns, how cases run, and how results are written.

Every case runs in its own Python process, so that its peak memory (``ru_maxrss``) is its own
and one case's caches never speed up another. An anchor (an official devkit, POT, scipy,
shapely) runs in the same case process or in a child process of it, on the same input, and
the case checks that both produced the same numbers before it reports the times.

Every timed scope, ours and each anchor's, runs the same number of times after a warm-up
(:func:`time_call` in the case process, :func:`time_command` for whole commands) and is
reported as a :class:`Timing`: the median of the runs with their min and max. A case with
several anchors (the anchor's fastest equivalent calls) states its speed-up against the
fastest. Every case process and its children run with the thread pools pinned to one stated
count (:func:`pin_threads`), written in the results.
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
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, TypeVar

from cmmi_bench.core.provenance import cpu_model

REPO = Path(__file__).resolve().parents[1]

#: The layout of :func:`write_json`'s file. 2: every time a :class:`Timing` (median, min, max, runs),
#: anchors a list, the thread count per case; 1 (no ``schema`` key): one ``ours_s`` / ``anchor_s`` each.
RESULTS_SCHEMA = 2
#: Timed runs of every scope: the median of :data:`FULL_REPEATS` runs, :data:`QUICK_REPEATS` with ``--quick``.
FULL_REPEATS, QUICK_REPEATS = 5, 3
#: The thread pools a case process and its children are pinned by (OpenMP also sizes torch's intra-op pool;
#: polars runs our evaluators' table work), set before any of those libraries loads.
#: How often a measured command's process tree memory is sampled (s).
MEMORY_SAMPLE_S = 0.1
THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "POLARS_MAX_THREADS")

T = TypeVar("T")


@dataclass(frozen=True, slots=True)
class Timing:
    """Wall seconds of repeated runs of one timed scope (and their CPU seconds, for whole commands).

    Attributes
    ----------
    wall_s : each timed run's wall seconds, in the order they ran.
    cpu_s : each run's CPU seconds (user + system, the process and its children) where the run was a
        whole command (:func:`time_command`); empty for calls timed inside the case process.
    peak_mb : each whole command's peak resident memory, the process and its workers together, MB.

    Examples
    --------
    >>> t = Timing((0.3, 0.1, 0.2, 0.5, 0.4))
    >>> t.median_s, t.min_s, t.max_s, t.runs
    (0.3, 0.1, 0.5, 5)
    """

    wall_s: tuple[float, ...]
    cpu_s: tuple[float, ...] = ()
    peak_mb: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not self.wall_s:
            raise ValueError("a Timing needs at least one run")
        for name, values in (("CPU times", self.cpu_s), ("peak memories", self.peak_mb)):
            if values and len(values) != len(self.wall_s):
                raise ValueError(f"{len(values)} {name} for {len(self.wall_s)} runs")

    @property
    def runs(self) -> int:
        return len(self.wall_s)

    @property
    def median_s(self) -> float:
        return statistics.median(self.wall_s)

    @property
    def min_s(self) -> float:
        return min(self.wall_s)

    @property
    def max_s(self) -> float:
        return max(self.wall_s)

    @property
    def cpu_median_s(self) -> float | None:
        return statistics.median(self.cpu_s) if self.cpu_s else None

    @property
    def peak_max_mb(self) -> float | None:
        return max(self.peak_mb) if self.peak_mb else None

    def minus(self, seconds: float) -> Timing:
        """Every run less ``seconds``: a scope that a measured run holds but the comparison leaves out.

        The CPU seconds stay as measured: how much of them the left-out scope took is not known.
        """
        return Timing(tuple(w - seconds for w in self.wall_s), self.cpu_s, self.peak_mb)

    def summary(self) -> dict[str, float | int]:
        """Median, min and max wall seconds (and the median CPU seconds, where measured), rounded to ms, and the number
        of runs."""
        out: dict[str, float | int] = {
            "median_s": round(self.median_s, 3),
            "min_s": round(self.min_s, 3),
            "max_s": round(self.max_s, 3),
            "runs": self.runs,
        }
        if self.cpu_median_s is not None:
            out["cpu_median_s"] = round(self.cpu_median_s, 3)
        if self.peak_max_mb is not None:
            out["peak_mb"] = round(self.peak_max_mb, 1)
        return out

    def to_json(self) -> dict[str, Any]:
        """Every run unrounded, and the median, min and max of them for a reader of the JSON."""
        return {
            "median_s": self.median_s,
            "min_s": self.min_s,
            "max_s": self.max_s,
            "runs": self.runs,
            "wall_s": list(self.wall_s),
            "cpu_s": list(self.cpu_s),
            "peak_mb": list(self.peak_mb),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Timing:
        return cls(tuple(data["wall_s"]), tuple(data["cpu_s"]), tuple(data.get("peak_mb", ())))


@dataclass(frozen=True, slots=True)
class Anchor:
    """One reference implementation measured on a case's input, in the same run as ours.

    Attributes
    ----------
    name : what ran, in words (library, version, call).
    timing : its runs on the same scope as ours.
    difference : the largest difference between its outputs and ours, in the measure the case's
        docstring names (absolute unless it says relative), where compared.
    peak_mb : peak resident memory of its own child process, MB, if it ran in one.
    """

    name: str
    timing: Timing
    difference: float | None = None
    peak_mb: float | None = None

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "timing": self.timing.to_json(),
            "difference": self.difference,
            "peak_mb": self.peak_mb,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Anchor:
        return cls(data["name"], Timing.from_json(data["timing"]), data["difference"], data["peak_mb"])


def fastest(anchors: Sequence[Anchor]) -> Anchor | None:
    """The anchor of the lowest median: the one a speed-up is stated against."""
    return min(anchors, key=lambda a: a.timing.median_s, default=None)


def speedup(ours: Timing, anchors: Sequence[Anchor]) -> float | None:
    """The fastest anchor's median over ours (below 1 when ours is slower), ``None`` without anchors."""
    best = fastest(anchors)
    return None if best is None else best.timing.median_s / ours.median_s


@dataclass(frozen=True, slots=True)
class CaseResult:
    """One case's measurement.

    Attributes
    ----------
    name, description : the case.
    size : the input, in words ("6,019 samples, 240,760 GT boxes").
    ours : our implementation's runs on the timed scope.
    target : the target in words; ``met`` whether this run met it (``None``: nothing to meet).
    anchors : what we compared against, each measured on the same input in the same run; empty
        for throughput-only cases. The speed-up is against the fastest (:attr:`speedup`).
    agree : whether the outputs matched every anchor's (to the case's tolerance), ``None`` without anchors.
    difference : the largest of the anchors' differences.
    peak_mb : peak resident memory of the case process (inputs included), MB; set by ``run_case``.
    threads : the thread count the case process and its children were pinned to; set by ``run_case``.
    details : case-specific numbers (throughputs, per-step times, counts).
    measured_utc : when the case finished (ISO 8601, UTC); set by :func:`run_isolated`. A suite
        resumed with ``bench --resume`` holds cases measured at different times.
    """

    name: str
    description: str
    size: str
    ours: Timing
    target: str
    met: bool | None
    anchors: tuple[Anchor, ...] = ()
    agree: bool | None = None
    difference: float | None = None
    peak_mb: float = 0.0
    threads: int | None = None
    details: dict[str, Any] = field(default_factory=dict)
    measured_utc: str | None = None

    @property
    def fastest_anchor(self) -> Anchor | None:
        return fastest(self.anchors)

    @property
    def speedup(self) -> float | None:
        return speedup(self.ours, self.anchors)

    def to_json(self) -> dict[str, Any]:
        """The fields, with the fastest anchor's name and the speed-up written out for a reader of the JSON."""
        best = self.fastest_anchor
        return {
            "name": self.name,
            "description": self.description,
            "size": self.size,
            "ours": self.ours.to_json(),
            "target": self.target,
            "met": self.met,
            "anchors": [a.to_json() for a in self.anchors],
            "fastest_anchor": None if best is None else best.name,
            "speedup": self.speedup,
            "agree": self.agree,
            "difference": self.difference,
            "peak_mb": self.peak_mb,
            "threads": self.threads,
            "details": self.details,
            "measured_utc": self.measured_utc,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> CaseResult:
        """The inverse of :meth:`to_json` (the derived ``fastest_anchor`` and ``speedup`` are recomputed)."""
        return cls(
            data["name"],
            data["description"],
            data["size"],
            Timing.from_json(data["ours"]),
            data["target"],
            data["met"],
            tuple(Anchor.from_json(a) for a in data["anchors"]),
            data["agree"],
            data["difference"],
            data["peak_mb"],
            data["threads"],
            data["details"],
            data.get("measured_utc"),
        )


@dataclass(frozen=True, slots=True)
class Case:
    """A registered case: ``run(quick)`` measures it (called inside the case's own process)."""

    name: str
    description: str
    target: str
    run: Callable[[bool], CaseResult]


def repeats(quick: bool) -> int:
    """How many timed runs each scope gets: :data:`QUICK_REPEATS` with ``--quick``, else :data:`FULL_REPEATS`."""
    return QUICK_REPEATS if quick else FULL_REPEATS


def peak_mb(children: bool = False) -> float:
    """Peak resident set size of this process (or of its waited-for children), MB (Linux KiB units)."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024.0


def time_call(
    fn: Callable[[], T], repeat: int, warmup: int = 1, before: Callable[[], object] | None = None
) -> tuple[Timing, T]:
    """Time ``repeat`` calls of ``fn`` after ``warmup`` untimed ones; the timing and the last call's result.

    The warm-up call pays what only a first call pays (lazy imports, allocator growth, caches) on
    every side alike, so the timed runs measure the steady state; the median of the runs is what
    a case reports, and their min and max show how much the machine moved meanwhile. ``before``
    runs untimed ahead of every call, warm-ups included (say, to remove the previous call's
    output folder, which a resumable writer would otherwise find complete).
    """
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    wall: list[float] = []
    for i in range(warmup + repeat):
        if before is not None:
            before()
        start = time.perf_counter()
        result = fn()
        if i >= warmup:
            wall.append(time.perf_counter() - start)
    return Timing(tuple(wall)), result


def time_command(cmd: list[str], what: str, repeat: int, warmup: int = 1, cwd: Path | None = None) -> Timing:
    """Time ``repeat`` runs of a whole command, each a fresh process (interpreter start-up and imports included).

    ``warmup`` untimed runs come first, with Python's bytecode caches allowed (``PYTHONDONTWRITEBYTECODE``
    removed), so that every timed run finds them, as the second run of an installed tool does. CPU
    seconds are the run's own (``wait4``): on a loaded machine they show what the wall time would be
    on an idle one. Wall seconds end when the process does. Peak memory is the largest summed
    resident memory of the command's process tree (its worker processes included), sampled every
    :data:`MEMORY_SAMPLE_S`, or the main process's own peak if larger.
    The command inherits this process's environment, thread pins included. A failing run names
    ``what`` and shows its stderr.
    """
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    runs = [measure_command(cmd, what, env=env, cwd=cwd) for _ in range(warmup + repeat)][warmup:]
    return Timing(tuple(r.wall_s for r in runs), tuple(r.cpu_s for r in runs), tuple(r.peak_mb for r in runs))


@dataclass(frozen=True, slots=True)
class CommandRun:
    """One run of a whole command: wall and CPU seconds, its process tree's peak memory (MB), its stdout."""

    wall_s: float
    cpu_s: float
    peak_mb: float
    stdout: str


def measure_command(
    cmd: list[str], what: str, env: dict[str, str] | None = None, cwd: Path | None = None
) -> CommandRun:
    """Run ``cmd`` once to its end, measured as :func:`time_command` describes; a failure names ``what`` and shows its
    stderr."""
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        ended: dict[str, Any] = {}
        finished = threading.Event()
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, env=env, cwd=cwd)

        def reap() -> None:  # the end is taken when the process ends, not at the next memory sample
            ended["wait"] = os.wait4(proc.pid, 0)
            ended["at"] = time.perf_counter()
            finished.set()

        threading.Thread(target=reap, daemon=True).start()
        tree_peak = 0.0
        while not finished.is_set():
            tree_peak = max(tree_peak, tree_rss_mb(proc.pid))
            finished.wait(MEMORY_SAMPLE_S)
        _, status, usage = ended["wait"]
        elapsed = ended["at"] - start
        proc.returncode = os.waitstatus_to_exitcode(status)  # reaped here: Popen must not wait for it again
        if proc.returncode != 0:
            err.seek(0)
            raise RuntimeError(
                f"{what} failed (exit {proc.returncode}): "
                f"{' '.join(cmd)}\n{err.read().decode(errors='replace')[-4000:]}"
            )
        out.seek(0)
        return CommandRun(
            elapsed,
            usage.ru_utime + usage.ru_stime,
            max(tree_peak, usage.ru_maxrss / 1024.0),
            out.read().decode(errors="replace"),
        )


def tree_rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and all its descendants now (Linux ``/proc``), MB; 0 once gone."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue  # the process ended between two reads, or this is not Linux
    return total / 1024.0


def thread_environment(threads: int) -> dict[str, str]:
    """The variables of :data:`THREAD_VARIABLES`, each set to ``threads``."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    return dict.fromkeys(THREAD_VARIABLES, str(threads))


def pin_threads(threads: int) -> None:
    """Pin this process and every child it starts to ``threads`` threads.

    Sets :data:`THREAD_VARIABLES` in ``os.environ`` (read by each library when it loads, here and
    in the children, which inherit the environment) and torch's intra-op pool if torch is already
    loaded. ``run_case`` calls it before the case imports numpy or torch.
    """
    os.environ.update(thread_environment(threads))
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(threads)


def cmmi_bench_command() -> list[str]:
    """The ``cmmi-bench`` console script of this interpreter's environment, as a user runs it."""
    script = Path(sys.executable).with_name("cmmi-bench")
    if not script.is_file():
        raise RuntimeError(
            f"no cmmi-bench console script beside {sys.executable}: install the package (pip install -e .)"
        )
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
        "date_utc": _utc_now(),
    }


class CaseFailed(RuntimeError):
    """A case process that exited with an error (or printed no result): its name and the tail of its stderr."""

    def __init__(self, name: str, returncode: int, stderr: str) -> None:
        super().__init__(f"benchmark case {name!r} failed (exit {returncode}):\n{stderr}")
        self.name, self.returncode, self.stderr = name, returncode, stderr


def _utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat()


def run_isolated(name: str, quick: bool, threads: int, timeout_s: float | None = None) -> CaseResult:
    """Run one case in a fresh interpreter (``python -m cmmi_bench.bench.run_case NAME``) and read its result.

    ``threads`` pins the case process and its children (:func:`pin_threads`). The interpreter starts with the thread
    variables already set, so even libraries loaded before ``run_case`` pins them see the count.
    """
    cmd = [sys.executable, "-m", "cmmi_bench.bench.run_case", name, "--threads", str(threads)] + (
        ["--quick"] if quick else []
    )
    env = os.environ | thread_environment(threads)
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=timeout_s, env=env)
    lines = proc.stdout.strip().splitlines()
    if proc.returncode != 0 or not lines:
        raise CaseFailed(name, proc.returncode, proc.stderr[-4000:])
    return replace(CaseResult.from_json(json.loads(lines[-1])), measured_utc=_utc_now())


def write_json(path: Path, results: Sequence[CaseResult], quick: bool, failed: Sequence[CaseFailed] = ()) -> None:
    """``{"schema": RESULTS_SCHEMA, "machine": ..., "quick": ..., "cases": [...], "failed": [...]}``, written
    atomically (``bench`` rewrites it after every case, so a suite that stops keeps the cases it finished)."""
    from cmmi_bench.core import atomic

    document = {
        "schema": RESULTS_SCHEMA,
        "machine": machine(),
        "quick": quick,
        "cases": [r.to_json() for r in results],
        "failed": [{"name": f.name, "exit": f.returncode, "stderr": f.stderr} for f in failed],
    }
    atomic.write_text(path, json.dumps(document, indent=2))


def read_json(path: Path, quick: bool) -> list[CaseResult]:
    """The finished cases of a :func:`write_json` file, to resume a suite on the machine that wrote it.

    Raises :class:`~cmmi_bench.core.errors.InputError` naming the file and the field when the file is
    not a results file of this schema, was written with the other ``quick`` setting, or on another
    machine (CPU model and usable cores): a suite's cases are compared with each other only when
    they ran on one machine.
    """
    from cmmi_bench.core.errors import InputError

    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as error:
        raise InputError(path, None, "a benchmark results file (bench --out)", got=str(error)) from None
    if not isinstance(document, dict) or document.get("schema") != RESULTS_SCHEMA:
        got = document.get("schema") if isinstance(document, dict) else type(document).__name__
        raise InputError(path, "schema", f"results schema {RESULTS_SCHEMA}", got=repr(got))
    if document.get("quick") is not quick:
        raise InputError(path, "quick", f"{quick} (the run being resumed)", got=repr(document.get("quick")))
    here, there = machine(), document.get("machine") or {}
    for key in ("cpu", "affinity"):
        if there.get(key) != here[key]:
            raise InputError(path, f"machine.{key}", f"{here[key]!r} (this machine)", got=repr(there.get(key)))
    try:
        return [CaseResult.from_json(case) for case in document["cases"]]  # not a list of dicts: TypeError
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(
            path, "cases", "a list of bench case results", got=f"{type(error).__name__}: {error}"
        ) from None


def use_test_tools() -> Path:
    """Make ``tests/tools`` importable: the devkit venvs and case generators of the parity tests."""
    tools = REPO / "tests" / "tools"
    if str(tools) not in sys.path:
        sys.path.insert(0, str(tools))
    return tools
