"""Measured rows from real ``eval`` outputs: the evaluators run here, then ``table --results``.

Every expected value is read back from the ``metrics.json`` the evaluator wrote (raw JSON,
not through the package), or is a number the benchmark published (Bench2Drive UniAD-Base).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import typer
from typer.testing import CliRunner

from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.cli.table import table as table_command
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
from cmmi_bench.core.scenes import navtest_tokens
from cmmi_bench.core.store import Dataset

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from av2_detection_cases import perturbed_detections, real_ground_truth  # noqa: E402
from nuscenes_detection_cases import make_case, write_case  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SYNTHETIC = REPO / "data_samples" / "synthetic"
NAVSIM_V1_COLUMNS = {"nc": "nc", "dac": "dac", "ttc": "ttc", "comfort": "comfort", "ep": "ep", "pdms": "pdms"}

table_app = typer.Typer()
table_app.command()(table_command)
runner = CliRunner()


def evaluate(*args: str | Path) -> None:
    result = runner.invoke(eval_app, [str(a) for a in args], catch_exceptions=False)
    assert result.exit_code == 0, result.output


def table_json(*args: str | Path) -> dict:
    result = runner.invoke(table_app, [*map(str, args), "--format", "json"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def summary(path: Path) -> dict:
    return json.loads(path.read_text())["summary"]


def measured(doc: dict) -> list[dict]:
    return [r for r in doc["rows"] if r["source"] == "measured"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """Three runs on four synthetic navtest scenes, each scored by NAVSIM v1.1 (and v2 for the first):
    cmmi/full (the logged expert), cmmi/no-prior (the expert shifted 1.5 m left), dfm/full."""
    root = tmp_path_factory.mktemp("runs")
    samples = Dataset(SYNTHETIC).samples(navtest_tokens(Dataset(SYNTHETIC))[:4])
    expert = [Prediction(s.token, np.asarray(s.ego_future.poses, dtype=np.float64)) for s in samples]
    shifted = [Prediction(p.token, p.trajectory + np.array([0.0, 1.5, 0.0])) for p in expert]
    for name, info, predictions, versions in (
        ("cmmi-full", RunInfo("cmmi", "full", checkpoint="ckpt/full.pt", dataset="synthetic"), expert, ("v1", "v2")),
        ("cmmi-no-prior", RunInfo("cmmi", "no-prior", checkpoint="ckpt/no-prior.pt"), shifted, ("v1",)),
        ("dfm", RunInfo("dfm", "full"), shifted, ("v1",)),
    ):
        write_run(root / name, info, predictions)
        for version in versions:
            evaluate(
                "navsim",
                "--data",
                SYNTHETIC,
                "--pred",
                root / name,
                "--version",
                version,
                "--out",
                root / name / f"navsim-{version}",
            )
    return root


def test_navsim_v1_row_from_a_run_folder(runs):
    doc = table_json("navsim-v1", "--results", runs / "cmmi-full", "--label", "tiny cmmi")
    (row,) = measured(doc)
    expected = summary(runs / "cmmi-full" / "navsim-v1" / "metrics.json")
    assert {col: row[col] for col in NAVSIM_V1_COLUMNS} == {
        col: expected[key] for col, key in NAVSIM_V1_COLUMNS.items()
    }
    assert row["method"] == "tiny cmmi" and row["group"] == "measured"
    assert "navsim v1.1 on synthetic" in row["measured_on"] and "4 scenes" in row["measured_on"]
    assert "model cmmi, variant full" in row["run"] and "checkpoint ckpt/full.pt" in row["run"]
    assert "SYNTHETIC" in doc["caption"] and "SMALL" in doc["caption"] and "12,146" in doc["caption"]
    assert len(doc["rows"]) == 12 + 1  # the published rows stay complete


def test_navsim_v2_metrics_refused_for_navsim_v1(runs):
    report = runs / "cmmi-full" / "navsim-v2" / "metrics.json"
    with pytest.raises(InputError) as info:
        runner.invoke(table_app, ["navsim-v1", "--results", str(report)], catch_exceptions=False)
    assert info.value.path == str(report) and info.value.field == "protocol_version" and "'v2'" in str(info.value)


def test_folder_of_runs_for_navsim_v2_leaves_out_runs_without_v2(runs):
    result = runner.invoke(table_app, ["navsim-v2", "--results", str(runs), "--format", "json"], catch_exceptions=False)
    rows = measured(json.loads(result.stdout))
    assert [r["method"] for r in rows] == ["measured: cmmi/full"]
    expected = summary(runs / "cmmi-full" / "navsim-v2" / "metrics.json")
    assert (rows[0]["epdms"], rows[0]["ddc"], rows[0]["lk"], rows[0]["ec"]) == (
        expected["epdms"],
        expected["ddc"],
        expected["lk"],
        expected["ec"],
    )
    for run in ("dfm", "cmmi-no-prior"):
        assert f"left out {runs / run / 'navsim-v1' / 'metrics.json'}: protocol_version 'v1.1'" in result.stderr


def test_ablation_rows_matched_by_run_json(runs):
    result = runner.invoke(
        table_app, ["abl-refine", "--results", str(runs), "--format", "json"], catch_exceptions=False
    )
    doc = json.loads(result.stdout)
    rows = {r["variant"]: r for r in measured(doc)}
    assert set(rows) == {"full", "no-prior"}  # the dfm run is not a row of this ablation
    assert "not a row of abl-refine" in result.stderr
    assert (rows["no-prior"]["prior"], rows["no-prior"]["drcm"]) == (False, True)  # the published row's check marks
    assert rows["no-prior"]["pdms"] == summary(runs / "cmmi-no-prior" / "navsim-v1" / "metrics.json")["pdms"]
    assert rows["full"]["pdms"] == summary(runs / "cmmi-full" / "navsim-v1" / "metrics.json")["pdms"]


def test_ablation_run_of_another_variant_is_refused_when_named(runs):
    with pytest.raises(InputError, match="variant is one of"):
        runner.invoke(table_app, ["abl-plan-loss", "--results", str(runs / "cmmi-no-prior")], catch_exceptions=False)


def test_abl_manner_joins_perception_and_planning_reports(runs, tmp_path):
    """A run whose folder holds nuScenes detection, BEV segmentation and NAVSIM reports fills one row."""
    run = tmp_path / "full"
    full = runs / "cmmi-full"
    write_run(run, RunInfo("cmmi", "full"), [Prediction("t", np.zeros((8, 3)))])
    for version in ("v1", "v2"):
        (run / f"navsim-{version}").mkdir()
        (run / f"navsim-{version}" / "metrics.json").write_text(
            (full / f"navsim-{version}" / "metrics.json").read_text()
        )
    case = write_case(tmp_path / "det-case", *make_case(seed=3, num_samples=3, gt_per_sample=6.0))
    evaluate("nuscenes-det", "--gt", case / "gt.json", "--pred", case / "pred.json", "--out", run / "nuscenes-det")
    rng = np.random.default_rng(0)
    gt = rng.random((2, 6, 16, 16)) > 0.6
    np.savez(tmp_path / "gt.npz", gt=gt)
    np.savez(tmp_path / "pred.npz", pred=np.clip(gt * 0.7 + rng.random(gt.shape) * 0.4, 0, 1).astype(np.float32))
    evaluate("bev-seg", "--pred", tmp_path / "pred.npz", "--gt", tmp_path / "gt.npz", "--out", run / "bev-seg")
    (row,) = measured(table_json("abl-manner", "--results", run))
    det, seg = summary(run / "nuscenes-det" / "metrics.json"), summary(run / "bev-seg" / "metrics.json")
    assert row["map"] == pytest.approx(100 * det["mean_ap"]) and row["nds"] == pytest.approx(100 * det["nd_score"])
    assert row["miou"] == pytest.approx(100 * seg["miou"])
    assert row["pdms"] == summary(full / "navsim-v1" / "metrics.json")["pdms"]
    assert row["epdms"] == summary(full / "navsim-v2" / "metrics.json")["epdms"]

    (det_row,) = measured(table_json("nuscenes-det", "--results", run / "nuscenes-det"))
    assert det_row["val_map"] == pytest.approx(100 * det["mean_ap"]) and det_row["test_map"] is None
    (seg_row,) = measured(table_json("nuscenes-seg", "--results", run / "bev-seg"))
    assert seg_row["walkway"] == pytest.approx(100 * seg["iou_walkway"]) and seg_row["carpark"] == pytest.approx(
        100 * seg["iou_carpark_area"]
    )

    evaluate(
        "bev-seg",
        "--pred",
        tmp_path / "pred.npz",
        "--gt",
        tmp_path / "gt.npz",
        "--classes",
        "av2",
        "--out",
        tmp_path / "seg-av2",
    )
    with pytest.raises(InputError, match="inputs.classes 'nuscenes'"):
        runner.invoke(table_app, ["nuscenes-seg", "--results", str(tmp_path / "seg-av2")], catch_exceptions=False)
    (av2_row,) = measured(table_json("av2-seg", "--results", tmp_path / "seg-av2"))
    assert av2_row["bollard"] == pytest.approx(100 * summary(tmp_path / "seg-av2" / "metrics.json")["iou_bollard"])


def test_open_loop_convention_must_match(tmp_path):
    rng = np.random.default_rng(1)
    gt = np.cumsum(rng.normal(1.0, 0.2, (5, 6, 2)), axis=1)
    np.savez(tmp_path / "plan.npz", gt=gt, pred=gt + rng.normal(0, 0.3, gt.shape))
    evaluate(
        "nuscenes-plan", "--arrays", tmp_path / "plan.npz", "--convention", "omnidrive", "--out", tmp_path / "omnidrive"
    )
    evaluate("nuscenes-plan", "--arrays", tmp_path / "plan.npz", "--convention", "uniad", "--out", tmp_path / "uniad")
    (row,) = measured(table_json("nuscenes-plan", "--results", tmp_path / "omnidrive"))
    expected = summary(tmp_path / "omnidrive" / "metrics.json")
    assert [row[f"l2_{h}"] for h in ("1s", "2s", "3s", "avg")] == [
        expected[f"l2_{h}"] for h in ("1s", "2s", "3s", "avg")
    ]
    assert row["collision_avg"] is None  # no occupancy given: the column stays empty
    with pytest.raises(InputError, match="'omnidrive'") as info:
        runner.invoke(table_app, ["nuscenes-plan", "--results", str(tmp_path / "uniad")], catch_exceptions=False)
    assert info.value.path == str(tmp_path / "uniad" / "metrics.json")


def test_bench2drive_real_uniad_base_row(real_data, tmp_path):
    """The real UniAD-Base merged result file: the measured row shows the published DS 45.81 and SR 16.36."""
    evaluate("bench2drive", real_data / "bench2drive" / "merged" / "UniAD-Base.json", "--out", tmp_path / "uniad")
    result = runner.invoke(
        table_app,
        ["bench2drive", "--results", str(tmp_path / "uniad"), "--label", "UniAD-Base", "--format", "markdown"],
        catch_exceptions=False,
    )
    row = next(line for line in result.stdout.splitlines() if line.startswith("| UniAD-Base †"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert (cells[2], cells[5]) == ("45.81", "16.36")  # DS and SR columns, as the benchmark publishes them
    (tidy,) = measured(table_json("bench2drive", "--results", tmp_path / "uniad"))
    expected = summary(tmp_path / "uniad" / "metrics.json")
    assert (tidy["ds"], tidy["rc"], tidy["is"], tidy["cv"], tidy["yev"]) == (
        expected["driving_score"],
        expected["route_completion"],
        expected["infraction_score"],
        expected["cv"],
        expected["yev"],
    )
    assert "220 routes (the paper: bench2drive220, 220 routes)" in tidy["measured_on"]


def test_av2_detection_columns_and_roi_rule(real_data, tmp_path):
    """Three sweeps of the real AV2 log, perturbed detections; av2's ROI filter on, as the paper's numbers."""
    gts = real_ground_truth(real_data)
    gts = gts.filter(pl.col("timestamp_ns").is_in(gts["timestamp_ns"].unique().sort()[:3].implode()))
    gts.write_ipc(tmp_path / "gts.feather")
    perturbed_detections(gts, 3).write_ipc(tmp_path / "dts.feather")
    common = ("av2-det", "--gt", tmp_path / "gts.feather", "--pred", tmp_path / "dts.feather")
    evaluate(*common, "--dataset-dir", real_data / "argoverse2" / "sensor" / "val", "--out", tmp_path / "roi")
    evaluate(*common, "--no-roi", "--out", tmp_path / "no-roi")
    (row,) = measured(table_json("av2-det", "--results", tmp_path / "roi"))
    report = json.loads((tmp_path / "roi" / "metrics.json").read_text())
    assert row["map"] == report["summary"]["map"]
    for column, category in (
        ("vehicle", "regular_vehicle"),
        ("bus", "bus"),
        ("pedestrian", "pedestrian"),
        ("truck", "truck"),
        ("bicyclist", "bicyclist"),
    ):
        assert row[column] == report["per_class"][category]["ap"]
    with pytest.raises(InputError, match="roi on"):
        runner.invoke(table_app, ["av2-det", "--results", str(tmp_path / "no-roi")], catch_exceptions=False)


def test_backbone_ablation_matched_by_the_run_config(runs, tmp_path):
    """abl-backbone rows are matched on the backbone in run.json (``options.config.backbone``, as ``cmmi-bench run``
    writes it)."""
    report = (runs / "cmmi-full" / "navsim-v1" / "metrics.json").read_text()
    for name, backbone in (("qwen", "qwen2.5-3b"), ("tiny", "tiny")):
        write_run(
            tmp_path / name,
            RunInfo("cmmi", "full", options={"config": {"backbone": backbone}}),
            [Prediction("t", np.zeros((8, 3)))],
        )
        (tmp_path / name / "navsim-v1").mkdir()
        (tmp_path / name / "navsim-v1" / "metrics.json").write_text(report)
    result = runner.invoke(
        table_app, ["abl-backbone", "--results", str(tmp_path), "--format", "json"], catch_exceptions=False
    )
    (row,) = measured(json.loads(result.stdout))
    assert row["variant"] == "qwen2.5-3b" and row["pdms"] == json.loads(report)["summary"]["pdms"]
    assert "backbone tiny" in result.stderr and "not a row of abl-backbone" in result.stderr
