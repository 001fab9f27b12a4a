"""Every command's contract, walked from the command tree so that a new command is covered too.

* ``--help`` exits 0 and prints its usage on stdout, nothing on stderr.
* Called without a required argument or option, a command exits 2 with the usage error on
  stderr, nothing on stdout and no traceback.
* A command pointed at an input that does not exist exits 2 naming it on stderr and writes no
  result (the other input errors of each command, and exit 1 for a check that fails, are tested
  with the command's own tests: ``validate`` in ``tests/cli/test_cli.py``, ``bench`` in
  ``tests/bench``).
* A command that succeeds exits 0 with its results, and only them, on stdout; what it wrote and
  its progress go to stderr.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import typer
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.cli.demo import DEFAULT_DATA

ROOT = typer.main.get_command(app)


def _leaves(command, path: tuple[str, ...] = ()) -> list:
    # typer vendors its own click: groups are recognised by their sub-commands, not by class
    if hasattr(command, "commands"):
        return [leaf for name, sub in sorted(command.commands.items()) for leaf in _leaves(sub, (*path, name))]
    return [(path, command)]


LEAVES = _leaves(ROOT)
IDS = [" ".join(path) for path, _ in LEAVES]


def _invoke(args: list[str]):
    return CliRunner().invoke(app, args, catch_exceptions=False)


def test_the_tree_holds_every_command_group():
    names = {path[0] for path, _ in LEAVES}
    assert {"convert", "eval", "train", "run", "table", "validate", "info", "demo", "bench"} <= names
    assert len([p for p, _ in LEAVES if p[0] == "eval"]) >= 7 and len([p for p, _ in LEAVES if p[0] == "convert"]) >= 6


@pytest.mark.parametrize(("path", "command"), LEAVES, ids=IDS)
def test_help_is_exit_0_on_stdout(path, command):
    result = _invoke([*path, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.stdout and result.stderr == ""
    assert (command.help or "").strip(), f"`{' '.join(path)}` has no help text"


REQUIRED = [(path, command) for path, command in LEAVES if any(p.required for p in command.params)]


@pytest.mark.parametrize(("path", "command"), REQUIRED, ids=[" ".join(p) for p, _ in REQUIRED])
def test_a_missing_required_input_is_exit_2_on_stderr(path, command):
    result = _invoke(list(path))
    assert result.exit_code == 2, result.output
    assert result.stdout == "" and "Traceback" not in result.stderr
    assert "Missing" in result.stderr


#: A command pointed at an input that does not exist, through the console script's error handling.
MISSING_INPUT = [
    ["validate", "{missing}"],
    ["info", "{missing}"],
    ["viz", "{missing}", "--out", "{tmp}/v.png"],
    ["export-mcap", "{missing}", "{tmp}/out.mcap"],
    ["convert", "nuscenes", "{missing}", "{tmp}/out"],
    ["convert", "av2", "{missing}", "{tmp}/out"],
    ["eval", "navsim-scores", "{missing}", "--out", "{tmp}/out"],
    ["eval", "bench2drive", "{missing}", "--out", "{tmp}/out"],
    ["eval", "nuscenes-det", "--gt", "{missing}", "--pred", "{missing}", "--out", "{tmp}/out"],
    ["run", "--model", "constant-velocity", "--data", "{missing}", "--out", "{tmp}/out"],
    ["convert", "nuscenes-infos", "{missing}", "{tmp}/out"],
    ["convert", "navsim", "{missing}", "{tmp}/out", "--maps", "{missing}"],
    ["convert", "bench2drive", "{missing}", "{tmp}/out"],
    ["convert", "mcap", "{missing}", "{tmp}/out"],
    ["eval", "navsim", "--data", "{missing}", "--pred", "expert", "--out", "{tmp}/out"],
    ["eval", "nuscenes-plan", "--data", "{missing}", "--convention", "uniad", "--out", "{tmp}/out"],
    ["eval", "av2-det", "--gt", "{missing}", "--pred", "{missing}", "--no-roi", "--out", "{tmp}/out"],
    ["eval", "bev-seg", "--pred", "{missing}", "--gt", "{missing}", "--out", "{tmp}/out"],
    ["train", "--data", "{missing}", "--out", "{tmp}/out"],
    ["table", "navsim-v1", "--results", "{missing}"],
    ["plot", "speed-tradeoff", "--results", "{missing}", "--out", "{tmp}/p.png"],
    ["demo", "--data", "{missing}", "--out", "{tmp}/out"],
]


def test_every_command_taking_an_input_path_is_in_the_missing_input_cases():
    # every leaf but those without an input path: `convert synthetic` and `results` generate their
    # data, `models` and `bench` take none, and `table` is listed with its --results
    covered = {tuple(a[: 2 if a[0] in ("convert", "eval", "plot") else 1]) for a in MISSING_INPUT}
    exempt = {("convert", "synthetic"), ("results",), ("models",), ("bench",)}
    assert {path for path, _ in LEAVES} - covered == exempt


@pytest.mark.parametrize("args", MISSING_INPUT, ids=[" ".join(a[:2]) for a in MISSING_INPUT])
def test_an_input_that_does_not_exist_is_exit_2_naming_it(args, tmp_path):
    missing = tmp_path / "no-such-input"
    argv = [a.format(missing=missing, tmp=tmp_path) for a in args]
    # a wide terminal, so that the usage-error box does not break the path across lines
    env = dict(os.environ, COLUMNS="1000")
    proc = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", *argv], capture_output=True, text=True, timeout=120, env=env
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == "" and "Traceback" not in proc.stderr
    assert "no-such-input" in proc.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("metrics.json"))


#: Commands that succeed on the embedded dataset: what stdout holds (the results) and stderr holds
#: (what was written, progress; "" for nothing at all).
SUCCEEDS = [
    (["eval", "nuscenes-plan", "--data", "{data}", "--convention", "uniad", "--out", "{tmp}/plan"], "l2_avg", "wrote"),
    (
        ["eval", "navsim", "--data", "{data}", "--pred", "expert", "--version", "v1", "--out", "{tmp}/nav"],
        "pdms",
        "wrote",
    ),
    (["run", "--model", "constant-velocity", "--data", "{data}", "--limit", "2", "--out", "{tmp}/run"], None, "wrote"),
    (["info", "{data}"], "samples", ""),
    (["validate", "{data}"], "passed", ""),
    (["table", "navsim-v1"], "PDMS", ""),
    (["models"], "constant-velocity", ""),
]


@pytest.mark.parametrize(("args", "stdout", "stderr"), SUCCEEDS, ids=[" ".join(a[:2]) for a, _, _ in SUCCEEDS])
def test_results_go_to_stdout_and_progress_to_stderr(args, stdout, stderr, tmp_path):
    argv = [a.format(data=DEFAULT_DATA / "synthetic", tmp=tmp_path) for a in args]
    env = dict(os.environ, COLUMNS="200")
    proc = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", *argv], capture_output=True, text=True, timeout=300, env=env
    )
    assert proc.returncode == 0, proc.stderr
    if stdout is None:  # a run's results are its files: nothing on stdout
        assert proc.stdout == ""
    else:
        assert stdout in proc.stdout and "wrote" not in proc.stdout
    assert stderr in proc.stderr if stderr else proc.stderr == ""
