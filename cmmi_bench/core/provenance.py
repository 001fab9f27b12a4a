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
import re
import subprocess
import sys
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


def _git_state() -> tuple[str | None, bool | None]:
    """The checkout's commit and whether its tracked files have uncommitted changes (``None`` outside a checkout).

    One ``git status`` gives both (porcelain v2 with the branch header): every command that writes
    a report asks, and a second ``git`` process would cost it as much again.
    """
    status = _git("status", "--porcelain=v2", "--branch", "--no-ahead-behind", "--untracked-files=no")
    if status is None:
        return None, None
    commit, dirty = None, False
    for line in status.splitlines():
        if line.startswith("# branch.oid "):
            oid = line.removeprefix("# branch.oid ")
            commit = None if oid == "(initial)" else oid
        elif not line.startswith("#"):
            dirty = True
    return commit, dirty


def _normalised(name: str) -> str:
    """A distribution name as the ``.dist-info`` folders spell it (PEP 503 normalisation, ``_`` for runs of ``-_.``)."""
    return re.sub(r"[-_.]+", "_", name).lower()


def _versions(names: tuple[str, ...]) -> dict[str, str | None]:
    """The installed version of each distribution in ``names`` (``None`` if absent).

    Read from the ``NAME-VERSION.dist-info`` folder names of the path entries, in ``sys.path``
    order as :mod:`importlib.metadata` searches them: one listing of each entry for all the
    names, where ``importlib.metadata.version`` lists every entry again for each name. A name
    with no such folder (an ``.egg-info`` install, say) is asked of ``importlib.metadata``.
    """
    wanted = {_normalised(name): name for name in names}
    found: dict[str, str] = {}
    for entry in sys.path:
        try:
            listing = os.scandir(entry or ".")
        except OSError:
            continue
        with listing:
            for item in listing:
                if not item.name.endswith(".dist-info"):
                    continue  # most entries of a site-packages folder: no name to normalise
                name, dash, version = item.name.removesuffix(".dist-info").rpartition("-")
                key = _normalised(name)
                if dash and key in wanted and wanted[key] not in found:
                    found[wanted[key]] = version
    for name in names:
        if name not in found:
            try:
                found[name] = metadata.version(name)
            except metadata.PackageNotFoundError:
                pass
    return {name: found.get(name) for name in names}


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
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "dependencies": _versions(TRACKED_DISTRIBUTIONS),
    }


def environment() -> dict[str, Any]:
    """The current environment; ``git_dirty`` says whether the checkout had uncommitted changes."""
    commit, dirty = _git_state()
    return _static() | {"git_commit": commit, "git_dirty": dirty}
