"""Run a static checker (import-linter or mypy) on the package as it installs.

The repository keeps ``adapters/``, ``metrics/`` and ``bench/`` beside ``cmmi_bench/`` and maps
them into its namespace at install time, but import-linter and mypy read a package from the
folder that holds it. This builds that installed layout as a tree of symbolic links in a
temporary folder and runs the checker there, so it sees every module where it installs.

Usage::

    python tests/tools/installed_tree.py lint-imports   # the contracts of pyproject.toml
    python tests/tools/installed_tree.py mypy           # mypy --strict on STRICT_PACKAGES

The exit status is the checker's.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
#: The packages held to ``mypy --strict``: every layer of the package.
STRICT_PACKAGES = (
    "cmmi_bench.core",
    "cmmi_bench.sensors",
    "cmmi_bench.adapters",
    "cmmi_bench.metrics",
    "cmmi_bench.synth",
    "cmmi_bench.models",
    "cmmi_bench.render",
    "cmmi_bench.paper",
    "cmmi_bench.evaluation",
    "cmmi_bench.bench",
    "cmmi_bench.cli",
)


def installed_layout(root: Path) -> Path:
    """Link the package folders under ``root`` as ``pyproject.toml``'s package-dir installs them."""
    mapping = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    package = root / "cmmi_bench"
    package.mkdir(parents=True)
    for entry in (REPO / mapping["cmmi_bench"]).iterdir():
        if entry.name != "__pycache__":
            (package / entry.name).symlink_to(entry)
    for name, folder in mapping.items():
        if name != "cmmi_bench":
            (root / Path(*name.split("."))).symlink_to(REPO / folder)
    return root


def command(tool: str) -> list[str]:
    """The checker's command line, run from the installed layout's root."""
    binary = str(Path(sys.executable).with_name(tool))
    config = str(REPO / "pyproject.toml")
    if tool == "lint-imports":
        return [binary, config]
    if tool == "mypy":
        return [
            binary,
            "--config-file",
            config,
            "--strict",
            "--cache-dir",
            os.devnull,
            *(a for p in STRICT_PACKAGES for a in ("-p", p)),
        ]
    raise SystemExit(f"unknown checker {tool!r}: lint-imports or mypy")


def main(argv: list[str]) -> int:
    if len(argv) != 2:
        raise SystemExit(__doc__)
    cmd = command(argv[1])
    with tempfile.TemporaryDirectory() as tmp:
        root = installed_layout(Path(tmp))
        return subprocess.run(cmd, cwd=root, env=dict(os.environ, PYTHONPATH=str(root))).returncode


if __name__ == "__main__":
    sys.exit(main(sys.argv))
