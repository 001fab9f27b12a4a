"""A test whose reference is missing fails, whatever the environment, unless deselected with ``-m 'not parity'``.

Run on a copy of ``tests/conftest.py`` placed where ``../shared/real`` does not exist.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent

NEEDS_REAL_DATA = """
def test_reads_the_real_samples(real_data):
    assert real_data.is_dir()


def test_needs_nothing():
    assert True
"""


def _pytest(folder: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "CI"}  # the rule may not depend on CI being set
    return subprocess.run(
        [sys.executable, "-m", "pytest", str(folder), "-q", "-p", "no:cacheprovider", "-rA", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=folder,
    )


def test_missing_real_data_fails_and_is_deselected_only_explicitly(tmp_path: Path) -> None:
    project = tmp_path / "project" / "tests"
    project.mkdir(parents=True)
    shutil.copy(TESTS / "conftest.py", project / "conftest.py")
    (project / "test_uses_real_data.py").write_text(NEEDS_REAL_DATA)
    assert not (tmp_path / "shared" / "real").exists()
    plain = _pytest(project)
    assert plain.returncode == 1, plain.stdout
    # the fixture fails: an error at setup, which fails the run like a failed test
    assert (
        "ERROR" in plain.stdout
        and "real third-party samples not found" in plain.stdout
        and "-m 'not parity'" in plain.stdout
    )
    assert "1 passed" in plain.stdout and "1 error" in plain.stdout and "skipped" not in plain.stdout
    deselected = _pytest(project, "-m", "not parity")
    assert deselected.returncode == 0 and "1 passed, 1 deselected" in deselected.stdout, deselected.stdout
