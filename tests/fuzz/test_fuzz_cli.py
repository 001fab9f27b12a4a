"""Broken inputs through the command line: exit code 2, one clear line on stderr, no traceback,
and no metrics.json left behind. A sample of each evaluator's INVALID mutants runs
through typer's CliRunner the way ``cmmi_bench.cli.app.main`` handles errors; two run as real
``python -m cmmi_bench`` processes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import test_fuzz_evaluators as ev
from fuzzlib import Kind, draw
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import CmmiBenchError


def invoke(args: list[str]) -> tuple[int, str]:
    """Exit code and stderr as ``main()`` gives them; any other exception fails the test with its traceback."""
    result = CliRunner().invoke(app, args)
    if isinstance(result.exception, CmmiBenchError):
        return result.exception.exit_code, f"error: {result.exception}"
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result.exit_code, result.output


def _invalid_mutants(component: str, mutators: list, count: int) -> list:
    found, index = [], 0
    while len(found) < count and index < 200:
        mutant = draw(component, index, mutators)
        if mutant.kind is Kind.INVALID:
            found.append(mutant)
        index += 1
    return found


def _bench2drive_base(real_data: Path, folder: Path) -> None:
    (folder / ev.B2D).write_bytes((real_data / "bench2drive" / "merged" / "UniAD-Base.json").read_bytes())


def _bev_base(real_data: Path, folder: Path) -> None:
    rng = np.random.default_rng(0)
    gt = rng.random((3, len(ev.NAMES), 8, 8)) > 0.5
    np.savez(folder / "pred.npz", pred=rng.random(gt.shape).astype(np.float32))
    np.savez(folder / "gt.npz", gt=gt)


def _plan_base(real_data: Path, folder: Path) -> None:
    gt = np.cumsum(np.full((4, 6, 2), 1.0), axis=1)
    np.savez(folder / "arrays.npz", pred=gt + 0.1, gt=gt)


def _navsim_scores_base(real_data: Path, folder: Path) -> None:
    lines = (real_data / "navsim" / "human_replay_stock_reactive.csv").read_text().splitlines()
    (folder / ev.CSV).write_text("\n".join([*lines[:51], lines[-1]]) + "\n")


def _nuscenes_det_base(real_data: Path, folder: Path) -> None:
    from nuscenes_detection_cases import make_case, write_case

    case = write_case(folder / "case", *make_case(3, num_samples=6, gt_per_sample=4.0))
    for src, name in ((case / "gt.json", ev.GT), (case / "pred.json", ev.RES)):
        (folder / name).write_bytes(src.read_bytes())


def _av2_base(real_data: Path, folder: Path) -> None:
    from av2_detection_cases import perturbed_detections, real_ground_truth

    gts = real_ground_truth(real_data)
    gts = gts.filter(pl.col("timestamp_ns").is_in(gts["timestamp_ns"].unique().sort()[:2].implode()))
    gts.write_ipc(folder / ev.AV2_GT)
    perturbed_detections(gts, 1, tied_scores=False).write_ipc(folder / ev.AV2_DT)


CASES = {
    "nuscenes-det": (
        _nuscenes_det_base,
        ev.NUSCENES_DET_MUTATORS,
        lambda f, out: ["eval", "nuscenes-det", "--gt", str(f / ev.GT), "--pred", str(f / ev.RES), "--out", str(out)],
    ),
    "av2-det": (
        _av2_base,
        ev.AV2_MUTATORS,
        lambda f, out: [
            "eval",
            "av2-det",
            "--gt",
            str(f / ev.AV2_GT),
            "--pred",
            str(f / ev.AV2_DT),
            "--no-roi",
            "--out",
            str(out),
        ],
    ),
    "bench2drive": (
        _bench2drive_base,
        ev.BENCH2DRIVE_MUTATORS,
        lambda f, out: ["eval", "bench2drive", str(f / ev.B2D), "--out", str(out)],
    ),
    "navsim-scores": (
        _navsim_scores_base,
        ev.NAVSIM_SCORES_MUTATORS,
        lambda f, out: ["eval", "navsim-scores", str(f / ev.CSV), "--out", str(out)],
    ),
    "bev-seg": (
        _bev_base,
        ev.BEV_MUTATORS,
        lambda f, out: ["eval", "bev-seg", "--pred", str(f / "pred.npz"), "--gt", str(f / "gt.npz"), "--out", str(out)],
    ),
    "nuscenes-plan": (
        _plan_base,
        ev.PLAN_MUTATORS,
        lambda f, out: [
            "eval",
            "nuscenes-plan",
            "--convention",
            "uniad",
            "--arrays",
            str(f / "arrays.npz"),
            "--out",
            str(out),
        ],
    ),
}


@pytest.mark.parametrize("component", sorted(CASES))
def test_broken_inputs_exit_2_without_traceback(component: str, real_data: Path, tmp_path: Path) -> None:
    build, mutators, command = CASES[component]
    base = tmp_path / "base"
    base.mkdir()
    build(real_data, base)
    code, output = invoke(command(base, tmp_path / "ok"))
    assert code == 0, output
    for i, mutant in enumerate(_invalid_mutants(component, mutators, 3)):
        folder = tmp_path / f"m{i}"
        shutil.copytree(base, folder)
        mutant.apply(folder)
        out = tmp_path / f"out{i}"
        code, output = invoke(command(folder, out))
        assert code == 2, f"{mutant.name}: exit {code}: {output}"
        assert str(folder) in output and "Traceback" not in output, f"{mutant.name}: {output}"
        assert not (out / "metrics.json").exists(), f"{mutant.name}: a refused input left a metrics.json"


def test_a_real_process_exits_2_with_one_line(real_data: Path, tmp_path: Path) -> None:
    broken = tmp_path / "merged.json"
    broken.write_bytes((real_data / "bench2drive" / "merged" / "UniAD-Base.json").read_bytes()[:5000])
    (tmp_path / "tables" / "v1.0-x").mkdir(parents=True)
    (tmp_path / "tables" / "v1.0-x" / "sample.json").write_text('[{"token": "s0", "scene_token": ')
    for args in (
        ["eval", "bench2drive", str(broken), "--out", str(tmp_path / "out")],
        ["convert", "nuscenes", str(tmp_path / "tables"), str(tmp_path / "ds")],
    ):
        proc = subprocess.run([sys.executable, "-m", "cmmi_bench", *args], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        assert "Traceback" not in proc.stderr and proc.stderr.startswith("error:") and proc.stdout == ""
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_a_bad_scene_is_skipped_counted_and_reported(real_data: Path, tmp_path: Path) -> None:
    """``convert`` without --strict: the broken log is skipped, the manifest counts it, stdout says so; --strict exits
    2; with no good log left, the command exits 2 quoting the reason."""
    import test_fuzz_adapters as ad

    src = real_data / "argoverse2" / "sensor" / "val" / ad.AV2_LOG
    log = ad._link_tree(src, tmp_path / "src" / "val" / ad.AV2_LOG)
    (log / "city_SE3_egovehicle.feather").unlink()
    (log / "city_SE3_egovehicle.feather").write_bytes((src / "city_SE3_egovehicle.feather").read_bytes()[:1000])
    code, output = invoke(["convert", "av2", str(tmp_path / "src"), str(tmp_path / "alone")])
    assert code == 2 and "wrote 0 samples" in output and "city_SE3_egovehicle.feather" in output, output
    assert (
        len(json.loads((tmp_path / "alone" / "manifest.json").read_text())["skipped"]) == 1
    )  # the reasons stay on record
    good = ad._link_tree(src, tmp_path / "src" / "val" / "good-log")  # a second, whole log (its first two keyframes)
    (good / "annotations.feather").unlink()
    table = pl.read_ipc(src / "annotations.feather")
    table.filter(pl.col("timestamp_ns").is_in(table["timestamp_ns"].unique().sort()[:2].implode())).write_ipc(
        good / "annotations.feather"
    )
    code, output = invoke(["convert", "av2", str(tmp_path / "src"), str(tmp_path / "ds")])
    assert code == 0 and "1 scenes, 2 samples" in output and "1 scenes skipped" in output, output
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert len(manifest["skipped"]) == 1 and "city_SE3_egovehicle.feather" in json.dumps(manifest["skipped"])
    code, output = invoke(["convert", "av2", str(tmp_path / "src"), str(tmp_path / "strict"), "--strict"])
    assert code == 2 and "city_SE3_egovehicle.feather" in output
