"""The official NAVSIM parity fixture in ``../shared/reference/`` (read in place, never copied)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

FIXTURE = Path(__file__).resolve().parents[3].parent / "shared" / "reference" / "navsim_official_fixture"


@pytest.fixture
def navsim_fixture() -> Path:
    """The fixture folder: a failure under CI (env ``CI`` set) when it is missing, a skip elsewhere,
    as ``tests/conftest.py`` does for ``../shared/real``."""
    if FIXTURE.is_dir():
        return FIXTURE
    message = f"official NAVSIM fixture not found at {FIXTURE}"
    if os.environ.get("CI"):
        pytest.fail(message + " (required under CI)")
    pytest.skip(message)
