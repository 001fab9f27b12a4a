"""Check the package's import contracts (``[tool.importlinter]`` in pyproject.toml) with import-linter.

import-linter reads a package from the folder that holds it, but the repository keeps
``adapters/``, ``metrics/`` and ``bench/`` beside ``cmmi_bench/`` and maps them into its namespace
at install time. This builds that installed layout as a tree of symbolic links in a temporary
folder and runs ``lint-imports`` on it, so the contracts see every module where it installs.

Usage: ``python tests/tools/import_layers.py`` (exit status and report of ``lint-imports``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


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


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        root = installed_layout(Path(tmp))
        lint = Path(sys.executable).with_name("lint-imports")
        env = dict(os.environ, PYTHONPATH=str(root))
        return subprocess.run([str(lint), str(REPO / "pyproject.toml")], cwd=root, env=env).returncode


if __name__ == "__main__":
    sys.exit(main())
