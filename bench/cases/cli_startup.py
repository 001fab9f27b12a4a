"""Start-up of the command line: the commands that need no torch, each timed whole as a user runs it.

Each command runs as a fresh ``cmmi-bench`` process (:func:`~cmmi_bench.bench.harness.time_command`:
bytecode caches warm, the median of :func:`~cmmi_bench.bench.harness.repeats` runs, wall and CPU
seconds): ``--help``, ``info`` and ``validate`` of the embedded synthetic dataset, ``table navsim-v1``
(published rows) and every ``eval`` command that needs no torch, each on an input small enough that
its work is a few milliseconds and its time is start-up: ``navsim-scores`` of the real NAVSIM score
CSV in ``../shared/real/navsim/``, ``nuscenes-det`` of a generated 4-sample case
(``tests/tools/nuscenes_detection_cases.py``), ``av2-det`` of the real AV2 log's first two sweeps
and detections made from them (``tests/tools/av2_detection_cases.py``, no ROI), ``bench2drive`` of
a real merged result file, ``bev-seg`` and ``nuscenes-plan`` of generated arrays. ``eval navsim
--data`` is not timed here: its work (PDM-Closed, the scorer) is not start-up, and the ``navsim``
case times it. There is no anchor: the target is absolute (<= 0.5 s each, the median), and the case
states whether the slowest command met it and which did not. Measured in the same run and reported
beside them: the interpreter's own start-up (``python -c pass``) and the floor of the commands that
read data, importing the libraries they cannot start without (numpy, polars, typer) and ending as
``cmmi-bench`` does (its objects frozen at exit, out of the interpreter's last garbage collections).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

from cmmi_bench.bench.harness import (
    REPO,
    Case,
    CaseResult,
    Timing,
    cmmi_bench_command,
    repeats,
    time_command,
    use_test_tools,
)

TARGET_S = 0.5
DATA = REPO / "data_samples" / "synthetic"
REAL = REPO.parent / "shared" / "real"
SCORE_CSV = REAL / "navsim" / "pdm_closed_stock_reactive.csv"
BENCH2DRIVE_RESULTS = REAL / "bench2drive" / "merged" / "VAD.json"
#: What every command that reads data imports before any code of ours runs, and its exit (cmmi_bench.cli.app.main).
LIBRARIES = "import atexit, gc, numpy, polars, typer; atexit.register(gc.freeze)"


def write_inputs(folder: Path) -> None:
    """The generated inputs of the ``eval`` commands (and the real AV2 sweeps), under ``folder``.

    :func:`run` calls it in a child process: a command's peak memory is the kernel's maximum resident
    set of its process, which counts the memory of the process that started it, so the case process
    stays as small as the interpreter (numpy and polars are imported here, not at module level).
    """
    import numpy as np
    import polars as pl

    use_test_tools()
    from av2_detection_cases import perturbed_detections, real_ground_truth
    from nuscenes_detection_cases import make_case, write_case

    write_case(folder / "nuscenes-det", *make_case(0, 4, 3.0, 4.0))
    gts = real_ground_truth(REAL)
    gts = gts.filter(pl.col("timestamp_ns").is_in(gts["timestamp_ns"].unique().sort().head(2).implode()))
    gts.write_ipc(folder / "gts.feather")
    perturbed_detections(gts, seed=0).write_ipc(folder / "dts.feather")
    rng = np.random.default_rng(0)
    seg_gt = rng.random((2, 6, 50, 50)) < 0.3
    np.savez(folder / "seg-gt.npz", gt=seg_gt)
    np.savez(folder / "seg-pred.npz", pred=np.where(seg_gt, 0.7, 0.2).astype(np.float32))
    np.savez(folder / "plan.npz", pred=rng.normal(size=(8, 6, 2)), gt=rng.normal(size=(8, 6, 2)))


def run(quick: bool) -> CaseResult:
    repeat = repeats(quick)
    folder = Path(tempfile.mkdtemp(prefix="bench-cli-startup-"))
    code = f"from pathlib import Path\nfrom {__name__} import write_inputs\nwrite_inputs(Path({str(folder)!r}))"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)
    out = folder / "out"
    commands = {
        "--help": ["--help"],
        "info": ["info", str(DATA)],
        "validate": ["validate", str(DATA)],
        "table navsim-v1": ["table", "navsim-v1"],
        "eval navsim-scores": ["eval", "navsim-scores", str(SCORE_CSV), "--out", str(out / "navsim-scores")],
        "eval nuscenes-det": [
            *("eval", "nuscenes-det", "--gt", str(folder / "nuscenes-det" / "gt.json")),
            *("--pred", str(folder / "nuscenes-det" / "pred.json"), "--out", str(out / "nuscenes-det")),
        ],
        "eval av2-det": [
            *("eval", "av2-det", "--gt", str(folder / "gts.feather"), "--pred", str(folder / "dts.feather")),
            *("--no-roi", "--out", str(out / "av2-det")),
        ],
        "eval bench2drive": ["eval", "bench2drive", str(BENCH2DRIVE_RESULTS), "--out", str(out / "bench2drive")],
        "eval bev-seg": [
            *("eval", "bev-seg", "--pred", str(folder / "seg-pred.npz"), "--gt", str(folder / "seg-gt.npz")),
            *("--out", str(out / "bev-seg")),
        ],
        "eval nuscenes-plan": [
            *("eval", "nuscenes-plan", "--convention", "uniad", "--arrays", str(folder / "plan.npz")),
            *("--out", str(out / "nuscenes-plan")),
        ],
    }
    interpreter = time_command([sys.executable, "-c", "pass"], "python -c pass", repeat)
    libraries = time_command([sys.executable, "-c", LIBRARIES], f"python -c {LIBRARIES!r}", repeat)
    times: dict[str, Timing] = {
        name: time_command([*cmmi_bench_command(), *args], f"cmmi-bench {' '.join(args)}", repeat)
        for name, args in commands.items()
    }
    slowest = max(times.values(), key=lambda t: t.median_s)
    over = [name for name, t in times.items() if t.median_s > TARGET_S]
    return CaseResult(
        name="cli-startup",
        description="cmmi-bench --help, info, validate, table and the eval commands that need no torch: whole "
        "commands, fresh processes",
        size=f"{len(commands)} commands (the slowest timed); {DATA.name} dataset, small eval inputs",
        ours=slowest,
        target=f"<= {TARGET_S:g} s each (median)",
        met=not over,
        details={
            "over the target": ", ".join(over) or "none",
            "python -c pass": interpreter.summary(),
            f"python -c '{LIBRARIES}'": libraries.summary(),
            **{f"cmmi-bench {name}": t.summary() for name, t in times.items()},
        },
    )


CASE = Case("cli-startup", "CLI start-up of the commands that need no torch", f"<= {TARGET_S:g} s each", run)
