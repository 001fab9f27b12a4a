"""Virtual environments that hold the official devkits, for the parity tests.

The official tools pin dependencies that clash with the toolkit's own (nuscenes-devkit needs
numpy<2), so each lives in its own venv at ``<repo>/.venv-<name>/`` (ignored by git). A venv is
built on first use and reused while its requirements are unchanged; a lock file under
``<repo>/.venv-locks/`` keeps parallel test runs from building the same venv at once.

Examples
--------
>>> python = ensure_venv(NUSCENES_DEVKIT)  # doctest: +SKIP
>>> python.name  # doctest: +SKIP
'python'
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
_READY_MARKER = "cmmi-bench-venv.json"


class DevkitVenvError(RuntimeError):
    """A devkit venv could not be created, installed or imported."""


@dataclass(frozen=True, slots=True)
class VenvSpec:
    """What goes into one devkit venv.

    Attributes
    ----------
    name
        The venv is ``<repo>/.venv-<name>/``.
    packages
        Pinned requirements installed with their dependencies.
    no_deps_packages
        Pinned requirements installed without dependencies (their own pins are too old).
    import_check
        Python code that must run in the finished venv.
    """

    name: str
    packages: tuple[str, ...]
    no_deps_packages: tuple[str, ...] = ()
    import_check: str = ""

    @property
    def path(self) -> Path:
        return REPO / f".venv-{self.name}"

    def fingerprint(self) -> str:
        text = json.dumps([self.packages, self.no_deps_packages, self.import_check, sys.version])
        return hashlib.sha256(text.encode()).hexdigest()[:16]


#: nuscenes-devkit with only the modules its detection evaluation imports (its matplotlib,
#: pycocotools, ... pins have no wheels for current Pythons and are not needed).
NUSCENES_DEVKIT = VenvSpec(
    name="nuscenes-devkit",
    packages=(
        "numpy==1.26.4",
        "pyquaternion==0.9.9",
        "shapely==2.0.6",
        "tqdm==4.67.1",
        "cachetools==5.5.0",
        "matplotlib==3.8.4",
        "opencv-python-headless==4.10.0.84",
        "Pillow==10.4.0",
        "scipy==1.13.1",
        "scikit-learn==1.5.2",
    ),
    no_deps_packages=("nuscenes-devkit==1.2.0",),
    import_check=(
        "import numpy, nuscenes.eval.detection.evaluate, nuscenes.eval.common.loaders; "
        "assert numpy.__version__.startswith('1.')"
    ),
)


#: av2-api with only what ``av2.evaluation.detection.eval`` imports: installed without its
#: dependencies, which would pull torch (a CUDA build), kornia and av for unrelated modules.
AV2_API = VenvSpec(
    name="av2",
    packages=(
        "numpy==1.26.4",
        "pandas==2.2.3",
        "polars==1.20.0",
        "pyarrow==18.1.0",
        "scipy==1.13.1",
        "joblib==1.4.2",
        "tqdm==4.67.1",
        "universal-pathlib==0.2.6",
        "opencv-python-headless==4.10.0.84",
        "matplotlib==3.8.4",
        "Pillow==10.4.0",
        "rich==13.9.4",
        "numba==0.60.0",
    ),
    no_deps_packages=("av2==0.3.6",),
    import_check="import av2.evaluation.detection.eval, av2.evaluation.detection.utils",
)


def venv_python(spec: VenvSpec) -> Path:
    """The interpreter of the venv (which may not exist yet)."""
    return spec.path / "bin" / "python"


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr)[-4000:]
        raise DevkitVenvError(f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n{tail}")


def _is_ready(spec: VenvSpec) -> bool:
    marker = spec.path / _READY_MARKER
    try:
        return json.loads(marker.read_text()).get("fingerprint") == spec.fingerprint() and venv_python(spec).exists()
    except (OSError, ValueError):
        return False


def ensure_venv(spec: VenvSpec) -> Path:
    """Build the venv unless an up-to-date one exists; return its ``python``.

    Raises
    ------
    DevkitVenvError
        When creating the venv, installing a package or the import check fails; the message
        carries the tail of the failing command's output.
    """
    if _is_ready(spec):
        return venv_python(spec)
    lock_dir = REPO / ".venv-locks"
    lock_dir.mkdir(exist_ok=True)
    with open(lock_dir / f"{spec.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a parallel run may have finished it meanwhile
        if _is_ready(spec):
            return venv_python(spec)
        shutil.rmtree(spec.path, ignore_errors=True)
        _run([sys.executable, "-m", "venv", str(spec.path)], f"creating {spec.path}")
        pip = [str(venv_python(spec)), "-m", "pip", "install", "--disable-pip-version-check", "--quiet"]
        if spec.no_deps_packages:
            _run(pip + ["--no-deps", *spec.no_deps_packages], f"installing {', '.join(spec.no_deps_packages)}")
        _run(pip + list(spec.packages), f"installing the {spec.name} dependencies")
        if spec.import_check:
            _run([str(venv_python(spec)), "-c", spec.import_check], f"importing {spec.name}")
        (spec.path / _READY_MARKER).write_text(json.dumps({"fingerprint": spec.fingerprint()}))
    return venv_python(spec)


if __name__ == "__main__":
    print(ensure_venv(NUSCENES_DEVKIT))
