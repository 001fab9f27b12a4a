"""NAVSIM PDMS (v1.1) and EPDMS (v2) from official metric caches: ``cmmi-bench eval navsim --metric-cache`` beside
navsim's own scoring scripts, both whole commands.

Input: the official v1.1 and v2 metric caches of the parity fixture
(``../shared/reference/navsim_official_fixture``, 200 scenes each, pickled by navsim) and its
predictions, replicated 5 times into 1,000 scenes (once, 200 scenes, with ``--quick``) by
``tests/tools/navsim_official_cases.py``: every copy's scenes under new tokens and, in v2, new
logs of three frames, so that EC pairs each copy's frames as in the fixture. Replication is not timed.

Ours: ``cmmi-bench eval navsim --metric-cache DIR --pred predictions.json --version v1|v2 --out OUT``.
The anchor, navsim's own scoring in its own process (start-up, Hydra, imports included), from the
venvs that ``python tests/tools/devkit_venvs.py navsim-v1-oracle navsim-v2-oracle`` builds out of
local git copies of navsim and nuplan-devkit (navsim is on no package registry, so CI builds
neither; without the venv the anchor is skipped with a message and only ours is timed):

* v1.1: navsim v1.1's ``run_pdm_score_from_submission.py`` as released, ``train_test_split=navtest
  metric_cache_path=DIR submission_file_path=SUB output_dir=OUT``; the submission pickle
  (``{"predictions": [{token: Trajectory}]}``) is written from the predictions beforehand, not timed;
* v2: navsim v2's one-stage pipeline, ``run_pdm_score_one_stage.main`` with its Hydra config
  (``worker=sequential``), its scene loader and agent stood in for by the metric cache folder and
  the predictions file (``tests/tools/navsim_official_runner.py one-stage``).

Both sides run single-threaded (the harness's thread pins) in one process. The per-token scores of
every column both write are compared (``difference``: the largest absolute difference, NaN equal to
NaN); they must agree to the parity tests' 1e-6. The speed-up is on median wall seconds (the CPU
seconds' ratio is in the details: the machine may be shared).
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import polars as pl

from cmmi_bench.bench.harness import (
    REPO,
    Anchor,
    Case,
    CaseResult,
    cmmi_bench_command,
    peak_mb,
    repeats,
    speedup,
    time_command,
    use_test_tools,
)
from cmmi_bench.core.console import stderr

TARGET_SPEEDUP = 10.0
#: The parity tests' bound on every per-token value (tests/metrics/navsim/test_official_fixture.py).
TOLERANCE = 1e-6
FULL_COPIES, QUICK_COPIES = 5, 1
FIXTURE = REPO.parent / "shared" / "reference" / "navsim_official_fixture"


def _max_difference(ours: dict[str, dict[str, float]], official: dict[str, dict[str, float]]) -> float:
    """Largest |ours - official| over the tokens and the columns both have (NaN = NaN; a missing token: inf)."""
    worst = 0.0
    for token, row in official.items():
        mine = ours.get(token)
        if mine is None:
            return math.inf
        for column, value in row.items():
            if column not in mine:
                continue
            if math.isnan(value) or math.isnan(mine[column]):
                worst = max(worst, 0.0 if math.isnan(value) and math.isnan(mine[column]) else math.inf)
            else:
                worst = max(worst, abs(mine[column] - value))
    return worst if len(ours) == len(official) else math.inf


def _official(
    version: str, work: Path, cache: Path, predictions: Path, quick: bool
) -> tuple[Anchor, str, dict[str, dict[str, float]]] | str:
    """The anchor measured, its command in words and its per-token scores; or why it was not run."""
    from devkit_venvs import NAVSIM_V1_ORACLE, NAVSIM_V2_ORACLE, venv_python, venv_ready
    from navsim_official_cases import newest_csv, official_scores

    spec = NAVSIM_V1_ORACLE if version == "v1" else NAVSIM_V2_ORACLE
    if not venv_ready(spec):
        return (
            f"not run: {spec.path.name}/ is not built (`python tests/tools/devkit_venvs.py {spec.name}` builds it "
            "from local git copies of navsim and nuplan-devkit)"
        )
    python, runner, out = str(venv_python(spec)), str(REPO / "tests" / "tools" / "navsim_official_runner.py"), work
    for variable in ("NAVSIM_EXP_ROOT", "OPENSCENE_DATA_ROOT", "NUPLAN_MAPS_ROOT"):  # read by navsim's configs
        os.environ.setdefault(variable, str(work / "navsim-env"))
    if version == "v1":
        submission = work / "submission.pkl"
        subprocess.run([python, runner, "submission", str(predictions), str(submission)], check=True)
        navsim = spec.source_dir(spec.sources[-1])
        cmd = [
            python,
            str(navsim / "navsim" / "planning" / "script" / "run_pdm_score_from_submission.py"),
            "train_test_split=navtest",
            f"metric_cache_path={cache}",
            f"submission_file_path={submission}",
            f"output_dir={out / 'official'}",
        ]
        name = "navsim v1.1 run_pdm_score_from_submission.py (as released), own process"
    else:
        cmd = [python, runner, "one-stage", str(cache), str(predictions), str(out / "official")]
        name = (
            "navsim v2 run_pdm_score_one_stage main (worker=sequential; scene loader and agent from the metric cache "
            "and predictions), own process"
        )
    # the oracle's packages and sources were byte-compiled when its venv was built: no warm-up run
    timing = time_command(cmd, name, repeats(quick), warmup=0)
    anchor = Anchor(name, timing, peak_mb=round(peak_mb(children=True), 1))  # before ours, children here too
    command = " ".join(str(Path(c).relative_to(REPO)) if c.startswith(str(REPO)) else c for c in cmd)
    return anchor, command, official_scores(newest_csv(out / "official"))


def run(quick: bool, version: str) -> CaseResult:
    use_test_tools()
    from navsim_official_cases import replicate_metric_cache

    if not FIXTURE.is_dir():
        raise RuntimeError(f"the NAVSIM official fixture is missing at {FIXTURE}: no metric caches to score")
    copies = QUICK_COPIES if quick else FULL_COPIES
    work = Path(tempfile.mkdtemp(prefix=f"bench-navsim-cache-{version}-"))
    try:
        tokens = replicate_metric_cache(
            FIXTURE / f"metric_cache_{version}", FIXTURE / "predictions.json", work / "input", copies
        )
        cache, predictions = work / "input" / "metric_cache", work / "input" / "predictions.json"
        measured = _official(version, work, cache, predictions, quick)
        ours_cmd = [
            *cmmi_bench_command(),
            "eval",
            "navsim",
            "--metric-cache",
            str(cache),
            "--pred",
            str(predictions),
            "--version",
            version,
            "--out",
            str(work / "ours"),
        ]
        ours_times = time_command(
            ours_cmd, f"cmmi-bench eval navsim --metric-cache --version {version}", repeats(quick)
        )
        ours = {row.pop("token"): row for row in pl.read_parquet(work / "ours" / "per_sample.parquet").to_dicts()}
        anchors: tuple[Anchor, ...] = ()
        details: dict[str, object] = {"scenes": len(tokens), "copies_of_the_fixture": copies}
        if isinstance(measured, str):
            stderr.print(f"navsim-cache-{version}: official scorer {measured}", highlight=False)
            details["official_scorer"] = measured
            agree, difference = None, None
        else:
            anchor, command, official = measured
            difference = _max_difference(ours, official)
            anchors = (Anchor(anchor.name, anchor.timing, difference, anchor.peak_mb),)
            agree = difference <= TOLERANCE
            cpu_official, cpu_ours = anchor.timing.cpu_median_s, ours_times.cpu_median_s
            assert cpu_official is not None and cpu_ours is not None  # time_command measures CPU too
            details |= {"official_command": command, "cpu_speedup": round(cpu_official / cpu_ours, 2)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    ratio = speedup(ours_times, anchors)
    return CaseResult(
        name=f"navsim-cache-{version}",
        description=f"cmmi-bench eval navsim --metric-cache --version {version} (whole command) vs navsim's own "
        "scoring script (whole process)",
        size=f"{len(tokens):,} official {version} metric caches ({copies} x the fixture's 200 scenes)",
        ours=ours_times,
        target=f">= {TARGET_SPEEDUP:g}x the official scorer, equal per-token scores",
        met=None if ratio is None else ratio >= TARGET_SPEEDUP and bool(agree),
        anchors=anchors,
        agree=agree,
        difference=difference,
        details=details,
    )


def _case(version: str) -> Case:
    return Case(
        f"navsim-cache-{version}",
        f"NAVSIM {version} eval --metric-cache vs navsim's scorer",
        f">= {TARGET_SPEEDUP:g}x, equal per-token scores",
        lambda quick: run(quick, version),
    )


CASE_V1, CASE_V2 = _case("v1"), _case("v2")
