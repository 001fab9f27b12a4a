"""Provenance: dependency versions as importlib.metadata gives them, the commit and dirty flag as git does."""

from __future__ import annotations

import subprocess
from importlib import metadata
from pathlib import Path

import pytest

from cmmi_bench.core import provenance


def _expected_version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def test_dependency_versions_are_importlib_metadata_s() -> None:
    names = (*provenance.TRACKED_DISTRIBUTIONS, "cmmi-bench", "Rich", "no-such-distribution-here")
    assert provenance._versions(names) == {name: _expected_version(name) for name in names}


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=repo, capture_output=True, text=True, check=True).stdout.strip()


def test_commit_and_dirty_flag_follow_the_checkout(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    repo = tmp_path / "checkout"
    repo.mkdir()
    _git(repo, "init", "-q")
    monkeypatch.setattr(provenance, "_CHECKOUT", repo)
    assert provenance._git_state() == (None, False)  # no commit yet
    (repo / "a.txt").write_text("one\n")
    _git(repo, "add", "a.txt")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@example.com", "commit", "-q", "-m", "one")
    head = _git(repo, "rev-parse", "HEAD")
    assert provenance._git_state() == (head, False)
    (repo / "untracked.txt").write_text("not counted\n")
    assert provenance._git_state() == (head, False)
    (repo / "a.txt").write_text("two\n")
    assert provenance._git_state() == (head, True)
    env = provenance.environment()
    assert (env["git_commit"], env["git_dirty"]) == (head, True)


def test_outside_a_checkout_there_is_no_commit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(provenance, "_CHECKOUT", tmp_path)
    assert provenance._git_state() == (None, None)
