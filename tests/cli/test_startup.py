"""Start-up: the command line declares its commands without loading torch, the models or the metrics.

The speed target lives in the benchmark (``cmmi-bench bench cli-startup``); these tests check the
imports it rests on, which a change can break without any behaviour test noticing: a command
module that imports a heavy module at its top makes every command pay for it. Each check runs
in a fresh interpreter, since this test process has long imported everything.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
TOOLS = Path(__file__).resolve().parents[1] / "tools"
#: What no command may load before it runs (the models, the metrics' numerics, the maps).
HEAVY = ("torch", "polars", "numpy", "shapely", "cv2", "scipy")

_REPORT = "\nimport json, sys\nprint(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))\n"


def _loaded(code: str, heavy: tuple[str, ...] = HEAVY) -> list[str]:
    """The modules of ``heavy`` that a fresh interpreter holds after running ``code``."""
    proc = subprocess.run(
        [sys.executable, "-c", code + _REPORT.format(heavy=heavy)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_importing_the_app_loads_no_heavy_module() -> None:
    assert _loaded("import cmmi_bench.cli.app") == []


def test_the_help_of_every_command_loads_no_heavy_module() -> None:
    code = """
import typer
from typer.testing import CliRunner
from cmmi_bench.cli.app import app

def leaves(command, path=()):
    if hasattr(command, "commands"):
        return [leaf for name, sub in command.commands.items() for leaf in leaves(sub, (*path, name))]
    return [path]

paths = leaves(typer.main.get_command(app))
assert len(paths) > 20, paths
for args in [["--help"], *([*p, "--help"] for p in paths)]:
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, (args, result.output)
"""
    assert _loaded(code) == []


def test_the_commands_that_need_no_torch_run_without_it(tmp_path: Path) -> None:
    csv = tmp_path / "scores.csv"  # a NAVSIM v1 score CSV of one token (its columns as run_pdm_score.py writes them)
    csv.write_text(
        ",token,valid,no_at_fault_collisions,drivable_area_compliance,driving_direction_compliance,ego_progress,"
        "time_to_collision_within_bound,comfort,score\n0,t0,True,1.0,1.0,1.0,0.5,1.0,1.0,0.7142857142857143\n"
    )
    code = f"""
import sys
sys.path.insert(0, {str(TOOLS)!r})
from pathlib import Path
from typer.testing import CliRunner
from nuscenes_detection_cases import make_case, write_case
from cmmi_bench.cli.app import app

tmp = Path({str(tmp_path)!r})
case = write_case(tmp / "det", *make_case(0, 4, 3.0, 4.0))
for args in (["info", {str(DATA)!r}], ["validate", {str(DATA)!r}], ["table", "navsim-v1"],
             ["eval", "navsim-scores", str(tmp / "scores.csv"), "--out", str(tmp / "navsim")],
             ["eval", "nuscenes-det", "--gt", str(case / "gt.json"), "--pred", str(case / "pred.json"),
              "--out", str(tmp / "nd")]):
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, (args, result.output)
"""
    assert _loaded(code, heavy=("torch", "cmmi_bench.models.cmmi", "scipy.signal")) == []


def test_the_navsim_chunk_default_is_the_scorers() -> None:
    import inspect

    from cmmi_bench.evaluation.navsim import navsim_dataset
    from cmmi_bench.metrics.protocols import NAVSIM_BATCH_SCENES

    assert inspect.signature(navsim_dataset).parameters["chunk_scenes"].default == NAVSIM_BATCH_SCENES
