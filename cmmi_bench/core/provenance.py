"""What produced a result: package and dependency versions, source commit, interpreter, machine.

Recorded in every ``run.json`` and ``metrics.json`` so that a number can be traced to the code
and libraries that computed it, and a run repeated.

Examples
--------
>>> env = environment()
>>> {"dependencies", "git_commit", "git_dirty", "cpu"} <= set(env)
True
>>> env["package_version"] == __import__("cmmi_bench").__version__
True
"""

from __future__ import annotations

import functools
import os
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from cmmi_bench import __version__

#: The distributions whose versions can change a number this toolkit computes.
TRACKED_DISTRIBUTIONS = (
    "torch",
    "numpy",
    "polars",
    "shapely",
    "opencv-python-headless",
    "scipy",
    "typer",
    "mcap",
    "transformers",
)
_CHECKOUT = Path(__file__).resolve().parents[2]


def _git(*args: str) -> str | None:
    if not (_CHECKOUT / ".git").exists():
        return None  # an installed wheel: no source checkout to name
    try:
        proc = subprocess.run(["git", *args], cwd=_CHECKOUT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@functools.cache
def _static() -> dict[str, Any]:
    return {
        "package_version": __version__,
        "git_commit": _git("rev-parse", "HEAD"),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "dependencies": {name: _version(name) for name in TRACKED_DISTRIBUTIONS},
    }


def environment() -> dict[str, Any]:
    """The current environment; ``git_dirty`` says whether the checkout had uncommitted changes."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return _static() | {"git_dirty": None if status is None else bool(status)}
