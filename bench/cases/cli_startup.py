"""Start-up of the command line: the commands that need no torch, each timed whole as a user runs it.

Each command runs as a fresh ``cmmi-bench`` process (:func:`~cmmi_bench.bench.harness.time_command`:
bytecode caches warm, the median of :func:`~cmmi_bench.bench.harness.repeats` runs): ``--help``, ``info`` and
``validate`` of the embedded synthetic dataset, ``table navsim-v1`` (published rows) and ``eval
navsim-scores`` of the real NAVSIM score CSV in ``../shared/real/navsim/``. There is no anchor:
the target is absolute (<= 0.5 s each). Measured in the same run and reported beside them: the
interpreter's own start-up (``python -c pass``) and the floor of the commands that read data,
importing the libraries they cannot start without (numpy, polars, typer, which imports pydantic).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from cmmi_bench.bench.harness import REPO, Case, CaseResult, cmmi_bench_command, repeats, time_command

TARGET_S = 0.5
DATA = REPO / "data_samples" / "synthetic"
SCORE_CSV = REPO.parent / "shared" / "real" / "navsim" / "pdm_closed_stock_reactive.csv"
#: What every command that reads data imports before any code of ours runs.
LIBRARIES = "import numpy, polars, typer, typer._adapters"


def run(quick: bool) -> CaseResult:
    repeat = repeats(quick)
    out = Path(tempfile.mkdtemp(prefix="bench-cli-startup-"))
    commands = {
        "--help": ["--help"],
        "info": ["info", str(DATA)],
        "validate": ["validate", str(DATA)],
        "table navsim-v1": ["table", "navsim-v1"],
        "eval navsim-scores": ["eval", "navsim-scores", str(SCORE_CSV), "--out", str(out / "navsim-scores")],
    }
    interpreter = time_command([sys.executable, "-c", "pass"], "python -c pass", repeat)
    libraries = time_command([sys.executable, "-c", LIBRARIES], f"python -c {LIBRARIES!r}", repeat)
    times = {
        name: time_command([*cmmi_bench_command(), *args], f"cmmi-bench {' '.join(args)}", repeat)
        for name, args in commands.items()
    }
    slowest = max(times.values(), key=lambda t: t.median_s)
    return CaseResult(
        name="cli-startup",
        description="cmmi-bench --help, info, validate, table, eval navsim-scores: whole commands, fresh processes",
        size=f"{len(commands)} commands (the slowest timed); {DATA.name} dataset, {SCORE_CSV.name}",
        ours=slowest,
        target=f"<= {TARGET_S:g} s each (median)",
        met=slowest.median_s <= TARGET_S,
        details={
            "python -c pass": interpreter.summary(),
            f"python -c '{LIBRARIES}'": libraries.summary(),
            **{f"cmmi-bench {name}": t.summary() for name, t in times.items()},
        },
    )


CASE = Case("cli-startup", "CLI start-up of the commands that need no torch", f"<= {TARGET_S:g} s each", run)
