"""Start-up: the command line declares its commands without loading torch, the models or the metrics.

The speed target lives in the benchmark (``cmmi-bench bench cli-startup``); these tests check the
imports it rests on, which a change can break without any behaviour test noticing: a command
module that imports a heavy module at its top makes every command pay for it. Each check runs
in a fresh interpreter, since this test process has long imported everything: the commands run
as a user runs them (``python -X importtime -m cmmi_bench ...``), and the modules they imported
are read from the interpreter's import log.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest

from cmmi_bench.cli.app import COMMANDS
from cmmi_bench.core.leaderboard import InfractionKind
from cmmi_bench.metrics.av2_detection import BOX_COLUMNS

DATA = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
TOOLS = Path(__file__).resolve().parents[1] / "tools"
#: What no command may load before it runs (the models, the metrics' numerics, the maps).
HEAVY = ("torch", "polars", "numpy", "shapely", "cv2", "scipy")
#: The libraries the start-up benchmark keeps out of the commands that do not use them.
LIBRARIES = ("torch", "polars", "numpy", "shapely", "cv2", "scipy", "pyarrow")
#: The only modules of the models that a command needing no torch may load: the choices its options
#: declare (``--precision``, ``--plan-loss`` ...), which the models package's layer forces to live there.
MODEL_CHOICES = {"cmmi_bench.models", "cmmi_bench.models.choices"}
#: The modules that define the app's commands (a command imports its own alone).
COMMAND_MODULES = tuple(sorted({where.partition(":")[0] for where in COMMANDS.values()}))

_REPORT = "\nimport json, sys\nprint(json.dumps(sorted(m for m in {heavy!r} if m in sys.modules)))\n"


def _loaded(code: str, heavy: tuple[str, ...] = HEAVY) -> list[str]:
    """The modules of ``heavy`` that a fresh interpreter holds after running ``code``."""
    proc = subprocess.run(
        [sys.executable, "-c", code + _REPORT.format(heavy=heavy)], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _imported_by_command(args: list[str]) -> set[str]:
    """Every module that ``cmmi-bench ARGS`` imported, run whole in a fresh interpreter (``-X importtime``)."""
    proc = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "cmmi_bench", *args], capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, (args, proc.stdout[-2000:], proc.stderr[-4000:])
    modules = {line.rsplit("|", 1)[1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    assert "cmmi_bench.cli.app" in modules, proc.stderr[-2000:]  # the log was read: the app is in it
    return modules


def _packages(modules: set[str], names: tuple[str, ...]) -> set[str]:
    """The names of ``names`` of which ``modules`` holds the package or a submodule."""
    return {name for name in names for m in modules if m == name or m.startswith(name + ".")}


def test_importing_the_app_loads_no_heavy_module() -> None:
    assert _loaded("import cmmi_bench.cli.app") == []


def test_importing_the_app_loads_no_command_module() -> None:
    assert len(COMMAND_MODULES) >= 10
    assert _loaded("import cmmi_bench.cli.app", COMMAND_MODULES) == []


def test_the_command_line_leaves_its_objects_out_of_the_collections_at_exit() -> None:
    """``main`` freezes the objects at exit: the interpreter's last garbage collections skip what the libraries made."""
    code = """
import atexit, gc, sys
# registered first, so it runs last: after main's own exit handlers
atexit.register(lambda: print(gc.get_freeze_count(), len(gc.get_objects()), file=sys.stderr))
sys.argv = ["cmmi-bench", "table", "navsim-v1", "--format", "csv"]
from cmmi_bench.cli.app import main
main()
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    frozen, collectable = map(int, proc.stderr.split()[-2:])  # get_objects: the objects left to the collections
    assert frozen > 10_000 and collectable < 0.01 * frozen, (frozen, collectable)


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


def test_the_commands_annotations_are_evaluated_at_import() -> None:
    """String annotations (``from __future__ import annotations``) cost typer a ``compile`` each at every start-up."""
    import typer

    from cmmi_bench.cli.app import app

    def callbacks(command: Any) -> list[Callable[..., Any]]:
        """The functions of ``command`` and its subcommands (typer's wrappers keep their annotations)."""
        found = [command.callback] if command.callback is not None else []
        for sub in getattr(command, "commands", {}).values():
            found += callbacks(sub)
        return found

    declared = callbacks(typer.main.get_command(app))
    assert len(declared) > 20
    quoted = {
        f"{f.__module__}.{f.__qualname__}"
        for f in declared
        if any(isinstance(a, str) for a in f.__annotations__.values())
    }
    assert not quoted


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Small inputs of every evaluator that needs no torch, written by this process."""
    tmp = tmp_path_factory.mktemp("startup-inputs")
    # a NAVSIM v1 score CSV of one token (its columns as run_pdm_score.py writes them)
    (tmp / "scores.csv").write_text(
        ",token,valid,no_at_fault_collisions,drivable_area_compliance,driving_direction_compliance,ego_progress,"
        "time_to_collision_within_bound,comfort,score\n0,t0,True,1.0,1.0,1.0,0.5,1.0,1.0,0.7142857142857143\n"
    )
    sys.path.insert(0, str(TOOLS))
    try:
        from nuscenes_detection_cases import make_case, write_case
    finally:
        sys.path.remove(str(TOOLS))
    write_case(tmp / "nuscenes-det", *make_case(0, 4, 3.0, 4.0))
    route = {  # one completed Bench2Drive route, as the leaderboard's checkpoint records it
        "route_id": "RouteScenario_1_rep0",
        "scenario_name": "Accident_1",
        "weather_id": "3",
        "town_name": "Town12",
        "status": "Completed",
        "num_infractions": 0,
        "infractions": {kind.value: [] for kind in InfractionKind},
        "scores": {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0},
        "meta": {"route_length": 1000.0, "duration_game": 10.0, "duration_system": 20.0},
    }
    (tmp / "checkpoint.json").write_text(json.dumps({"_checkpoint": {"records": [route]}}))
    boxes = {  # two AV2 cuboids of one sweep; the detections are the same boxes, scored
        "log_id": ["log", "log"],
        "timestamp_ns": [1, 1],
        "category": ["REGULAR_VEHICLE", "PEDESTRIAN"],
        "tx_m": [5.0, -3.0],
        "ty_m": [1.0, 2.0],
        "tz_m": [0.5, 0.8],
        "length_m": [4.5, 0.6],
        "width_m": [1.9, 0.6],
        "height_m": [1.6, 1.7],
        "qw": [1.0, 1.0],
        "qx": [0.0, 0.0],
        "qy": [0.0, 0.0],
        "qz": [0.0, 0.0],
    }
    assert set(BOX_COLUMNS) <= set(boxes)
    pl.DataFrame({**boxes, "num_interior_pts": [40, 12]}).write_ipc(tmp / "gts.feather")
    pl.DataFrame({**boxes, "score": [0.9, 0.8]}).write_ipc(tmp / "dts.feather")
    rng = np.random.default_rng(0)
    gt = rng.random((2, 6, 20, 20)) < 0.3
    np.savez(tmp / "seg-gt.npz", gt=gt)
    np.savez(tmp / "seg-pred.npz", pred=np.where(gt, 0.7, 0.2).astype(np.float32))
    np.savez(tmp / "plan.npz", pred=rng.random((3, 6, 2)), gt=rng.random((3, 6, 2)))
    return tmp


#: The commands that need no torch: their arguments ({inputs}: the inputs, {out}: a fresh folder) and the
#: libraries of :data:`LIBRARIES` their work uses, which they alone may load.
TORCH_FREE: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "--help": (["--help"], ()),
    "info": (["info", str(DATA)], ("polars", "numpy")),
    "validate --help": (["validate", "--help"], ()),
    "validate": (["validate", str(DATA)], ("polars", "numpy", "shapely")),
    "table --help": (["table", "--help"], ()),
    "table navsim-v1": (["table", "navsim-v1"], ()),
    "eval --help": (["eval", "--help"], ()),
    "eval navsim-scores": (["eval", "navsim-scores", "{inputs}/scores.csv", "--out", "{out}"], ("polars", "numpy")),
    "eval nuscenes-det": (
        ["eval", "nuscenes-det", "--gt", "{inputs}/nuscenes-det/gt.json", "--pred", "{inputs}/nuscenes-det/pred.json"]
        + ["--out", "{out}"],
        ("polars", "numpy"),
    ),
    "eval bench2drive": (["eval", "bench2drive", "{inputs}/checkpoint.json", "--out", "{out}"], ("polars", "numpy")),
    "eval av2-det": (
        [
            "eval",
            "av2-det",
            "--gt",
            "{inputs}/gts.feather",
            "--pred",
            "{inputs}/dts.feather",
            "--no-roi",
            "--out",
            "{out}",
        ],
        ("polars", "numpy"),
    ),
    "eval bev-seg": (
        ["eval", "bev-seg", "--pred", "{inputs}/seg-pred.npz", "--gt", "{inputs}/seg-gt.npz", "--out", "{out}"],
        ("polars", "numpy"),
    ),
    "eval nuscenes-plan --arrays": (
        ["eval", "nuscenes-plan", "--convention", "omnidrive", "--arrays", "{inputs}/plan.npz", "--out", "{out}"],
        ("polars", "numpy"),
    ),
    # PDM-Closed and the map: scipy and shapely are its work
    "eval navsim --data": (
        ["eval", "navsim", "--pred", "expert", "--data", str(DATA), "--out", "{out}"],
        ("polars", "numpy", "shapely", "scipy"),
    ),
}


#: Modules beside :data:`LIBRARIES` that a command's work does not use on the inputs it is given here: the store and
#: the predictions table for arrays, the dataset schema and the XML parser for Bench2Drive records without routes.
UNUSED_MODULES: dict[str, tuple[str, ...]] = {
    "table navsim-v1": ("cmmi_bench.core.store", "cmmi_bench.core.schema"),
    "eval navsim-scores": ("cmmi_bench.core.store", "cmmi_bench.core.schema"),
    "eval nuscenes-det": ("cmmi_bench.core.store", "cmmi_bench.core.schema"),
    "eval bench2drive": ("cmmi_bench.core.store", "cmmi_bench.core.schema", "xml.etree.ElementTree"),
    "eval av2-det": ("cmmi_bench.core.store", "cmmi_bench.core.schema"),
    "eval bev-seg": ("cmmi_bench.core.store", "cmmi_bench.core.schema"),
    "eval nuscenes-plan --arrays": ("cmmi_bench.core.store", "cmmi_bench.core.schema", "cmmi_bench.core.predictions"),
}


@pytest.mark.parametrize("name", list(TORCH_FREE))
def test_a_command_that_needs_no_torch_loads_neither_torch_nor_what_its_work_does_not_use(
    name: str, inputs: Path, tmp_path: Path
) -> None:
    args, uses = TORCH_FREE[name]
    modules = _imported_by_command([a.format(inputs=inputs, out=tmp_path / "out") for a in args])
    unused = _packages(modules, LIBRARIES) - set(uses)
    models = {m for m in modules if m == "cmmi_bench.models" or m.startswith("cmmi_bench.models.")} - MODEL_CHOICES
    assert not unused, f"cmmi-bench {name} loads {sorted(unused)}, which its work does not use"
    assert not models, f"cmmi-bench {name} loads {sorted(models)}"
    unused_ours = modules & set(UNUSED_MODULES.get(name, ()))
    assert not unused_ours, f"cmmi-bench {name} loads {sorted(unused_ours)}, which its work does not use"
    if args != ["--help"]:  # the app's --help lists every command; a command imports its own module alone
        others = modules & set(COMMAND_MODULES) - {COMMANDS[args[0]].partition(":")[0]}
        assert not others, f"cmmi-bench {name} loads the command modules {sorted(others)}"


def test_the_navsim_chunk_default_is_the_scorers() -> None:
    import inspect

    from cmmi_bench.evaluation.navsim import navsim_dataset
    from cmmi_bench.metrics.protocols import NAVSIM_BATCH_SCENES

    assert inspect.signature(navsim_dataset).parameters["chunk_scenes"].default == NAVSIM_BATCH_SCENES
