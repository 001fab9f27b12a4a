"""Virtual environments that hold the official devkits, for the parity tests.

The official tools pin dependencies that clash with the toolkit's own (nuscenes-devkit needs
numpy<2), so each lives in its own venv at ``<repo>/.venv-<name>/`` (ignored by git). A venv is
built on first use and reused while its requirements are unchanged; a lock file under
``<repo>/.venv-locks/`` keeps parallel test runs from building the same venv at once.

Tools that are on no package registry (navsim, nuplan-devkit) install from a local git copy of
their official repository (:class:`GitSource`: a bare mirror or a clone, found through an
environment variable or the default path), exported at a pinned commit into ``<venv>/src/`` and
installed there editable, as their READMEs install them (navsim's Hydra configs are found in its
source tree). Run ``python tests/tools/devkit_venvs.py NAME ...`` to build venvs by name.

Examples
--------
>>> python = ensure_venv(NUSCENES_DEVKIT)  # doctest: +SKIP
>>> python.name  # doctest: +SKIP
'python'
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import tarfile
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
_READY_MARKER = "cmmi-bench-venv.json"


class DevkitVenvError(RuntimeError):
    """A devkit venv could not be created, installed or imported."""


@dataclass(frozen=True, slots=True)
class GitSource:
    """A package installed from a local git copy of its official repository.

    Attributes
    ----------
    name : the folder under ``<venv>/src/`` it is exported to.
    git_dir_variable : environment variable naming the git directory (bare mirror or ``.git``).
    default_git_dir : used when the variable is unset.
    commit : the exported commit (40 hex digits).
    paths : the repository paths exported (what ``pip install -e`` needs).
    """

    name: str
    git_dir_variable: str
    default_git_dir: Path
    commit: str
    paths: tuple[str, ...]

    def git_dir(self) -> Path:
        return Path(os.environ.get(self.git_dir_variable, str(self.default_git_dir)))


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
    sources
        Packages exported from local git copies and installed editable without dependencies.
    import_check
        Python code that must run in the finished venv.
    """

    name: str
    packages: tuple[str, ...]
    no_deps_packages: tuple[str, ...] = ()
    sources: tuple[GitSource, ...] = ()
    import_check: str = ""

    @property
    def path(self) -> Path:
        return REPO / f".venv-{self.name}"

    def source_dir(self, source: GitSource) -> Path:
        return self.path / "src" / source.name

    def fingerprint(self) -> str:
        sources = [[s.name, s.commit, s.paths] for s in self.sources]
        text = json.dumps([self.packages, self.no_deps_packages, sources, self.import_check, sys.version])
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


_MIRRORS = REPO.parent / ".mirror"
NAVSIM_GIT = ("NAVSIM_GIT_DIR", _MIRRORS / "autonomousvision+navsim" / "repo")
NUPLAN_DEVKIT_GIT = ("NUPLAN_DEVKIT_GIT_DIR", _MIRRORS / "motional+nuplan-devkit" / "repo")
#: nuplan-devkit at its tag ``nuplan-devkit-v1.2``, the version navsim's requirements name.
NUPLAN_DEVKIT_V1_2 = GitSource(
    "nuplan-devkit", *NUPLAN_DEVKIT_GIT, "ce3c323af01c0d7ec5672f7832ef53f9c679aab0", ("nuplan", "setup.py")
)
_NAVSIM_PATHS = ("navsim", "setup.py", "requirements.txt")
#: What nuplan-devkit and navsim import on the scoring path (caches, PDM simulator and scorer,
#: the scripts' Hydra start-up and logging): their own pins (numpy 1.23, hydra-core 1.2) have no
#: wheels for this Python, and the fixture's caches were pickled with numpy 2.
_NAVSIM_SCORING = (
    "numpy==2.2.6",
    "pandas==2.2.3",
    "shapely==2.0.6",
    "scipy==1.13.1",
    "hydra-core==1.3.2",
    "omegaconf==2.3.0",
    "tqdm==4.67.1",
    "psutil==6.1.1",
    "pyquaternion==0.9.9",
    "matplotlib==3.8.4",
    "opencv-python-headless==4.10.0.84",
    "Pillow==10.4.0",
    "geopandas==0.14.4",
    "pyproj==3.6.1",
    "pyogrio==0.10.0",
    "rasterio==1.3.11",
    "aioboto3==15.5.0",
    "retry==0.9.2",
    "requests==2.32.3",
    "pytest==8.3.4",
)

#: navsim v1.1 (tag ``v1.1``, the version that pickled the fixture's v1 caches) for its PDM score:
#: ``run_pdm_score_from_submission.py`` runs in it as released.
NAVSIM_V1_ORACLE = VenvSpec(
    name="navsim-v1-oracle",
    packages=_NAVSIM_SCORING,
    sources=(
        NUPLAN_DEVKIT_V1_2,
        GitSource("navsim", *NAVSIM_GIT, "0811876c274e8b058ab2be9b3dcd4d37bd23f177", _NAVSIM_PATHS),
    ),
    import_check="import navsim.planning.script.run_pdm_score_from_submission",
)

#: navsim v2 at its 2025 head (the human-penalty-filter fix included) for EPDMS:
#: ``run_pdm_score_one_stage.py`` imports the agent interface, which imports torch and lightning
#: (the CPU wheel of the toolkit's own torch).
NAVSIM_V2_ORACLE = VenvSpec(
    name="navsim-v2-oracle",
    packages=(*_NAVSIM_SCORING, "torch==2.13.0", "pytorch-lightning==2.6.6"),
    sources=(
        NUPLAN_DEVKIT_V1_2,
        GitSource("navsim", *NAVSIM_GIT, "0a380a9063d7162ec93d0f51e9990ebac585f720", _NAVSIM_PATHS),
    ),
    import_check="import navsim.planning.script.run_pdm_score_one_stage",
)

SPECS = {spec.name: spec for spec in (NUSCENES_DEVKIT, AV2_API, NAVSIM_V1_ORACLE, NAVSIM_V2_ORACLE)}


def venv_python(spec: VenvSpec) -> Path:
    """The interpreter of the venv (which may not exist yet)."""
    return spec.path / "bin" / "python"


def _run(cmd: list[str], what: str) -> None:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stdout + proc.stderr)[-4000:]
        raise DevkitVenvError(f"{what} failed (exit {proc.returncode}): {' '.join(cmd)}\n{tail}")


def _export(spec: VenvSpec, source: GitSource) -> Path:
    """``git archive`` the source's paths at its commit into ``<venv>/src/<name>``."""
    git_dir, target = source.git_dir(), spec.source_dir(source)
    if not git_dir.exists():
        raise DevkitVenvError(
            f"no git copy of {source.name} at {git_dir} (set {source.git_dir_variable} to the git directory "
            f"of a clone of its official repository holding commit {source.commit})"
        )
    target.mkdir(parents=True)
    archive = subprocess.run(
        ["git", f"--git-dir={git_dir}", "archive", "--format=tar", source.commit, *source.paths], capture_output=True
    )
    if archive.returncode != 0:
        raise DevkitVenvError(f"exporting {source.name} @ {source.commit} from {git_dir} failed: {archive.stderr!r}")
    with tarfile.open(fileobj=io.BytesIO(archive.stdout)) as tar:
        tar.extractall(target, filter="data")
    return target


def venv_ready(spec: VenvSpec) -> bool:
    """Whether an up-to-date venv of ``spec`` is built (this builds nothing)."""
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
    if venv_ready(spec):
        return venv_python(spec)
    lock_dir = REPO / ".venv-locks"
    lock_dir.mkdir(exist_ok=True)
    with open(lock_dir / f"{spec.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # a parallel run may have finished it meanwhile
        if venv_ready(spec):
            return venv_python(spec)
        shutil.rmtree(spec.path, ignore_errors=True)
        _run([sys.executable, "-m", "venv", str(spec.path)], f"creating {spec.path}")
        pip = [str(venv_python(spec)), "-m", "pip", "install", "--disable-pip-version-check", "--quiet"]
        if spec.no_deps_packages:
            _run(pip + ["--no-deps", *spec.no_deps_packages], f"installing {', '.join(spec.no_deps_packages)}")
        for source in spec.sources:
            exported = _export(spec, source)
            _run(pip + ["--no-deps", "-e", str(exported)], f"installing {source.name}")
            # editable installs are not byte-compiled by pip: compile now, so that no first run pays for it
            _run([str(venv_python(spec)), "-m", "compileall", "-q", str(exported)], f"compiling {source.name}")
        _run(pip + list(spec.packages), f"installing the {spec.name} dependencies")
        if spec.import_check:
            _run([str(venv_python(spec)), "-c", spec.import_check], f"importing {spec.name}")
        (spec.path / _READY_MARKER).write_text(json.dumps({"fingerprint": spec.fingerprint()}))
    return venv_python(spec)


if __name__ == "__main__":
    for name in sys.argv[1:] or [NUSCENES_DEVKIT.name]:
        if name not in SPECS:
            sys.exit(f"unknown venv {name!r}; known: {', '.join(SPECS)}")
        print(ensure_venv(SPECS[name]))
