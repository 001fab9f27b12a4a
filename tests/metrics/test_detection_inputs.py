"""Detection-evaluator inputs built from a converted dataset and from a run's predictions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import PredictedBox, Prediction, RunInfo, write_run
from cmmi_bench.core.store import Dataset
from cmmi_bench.core.taxonomy import Category, unify
from cmmi_bench.metrics import av2_detection, detection_inputs
from cmmi_bench.metrics import nuscenes_detection as nd

DATA = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
DETECTION_CLASSES = {c.value for c in nd.DetectionClass}


@pytest.fixture(scope="module")
def dataset() -> Dataset:
    return Dataset(DATA)


def _global_box(sample, box) -> tuple[list[float], list[float]]:
    """Independent of the module: the full 4x4 ego pose applied to the box centre and the
    heading added to the ego's (the synthetic ego rotates about +z only)."""
    centre = (sample.ego.pose.matrix @ np.r_[box.center, 1.0])[:3]
    yaw = sample.ego.pose.yaw + box.yaw
    return centre.tolist(), [float(np.cos(yaw / 2)), 0.0, 0.0, float(np.sin(yaw / 2))]


def test_ground_truth_is_the_dataset_boxes_in_the_global_frame(dataset: Dataset) -> None:
    gt = detection_inputs.nuscenes_ground_truth(dataset)
    samples = list(dataset.iter_samples())
    assert set(gt["results"]) == {s.token for s in samples}
    for sample in samples:
        rows = gt["results"][sample.token]
        expected = [b for b in sample.boxes if b.category.value in DETECTION_CLASSES]
        assert len(rows) == len(expected)
        assert gt["ego_positions"][sample.token] == sample.ego.pose.translation.tolist()
        for row, box in zip(rows, expected):
            centre, rotation = _global_box(sample, box)
            np.testing.assert_allclose(row["translation"], centre, atol=1e-9)
            np.testing.assert_allclose(np.abs(np.dot(row["rotation"], rotation)), 1.0, atol=1e-12)
            assert row["size"] == [box.size[1], box.size[0], box.size[2]]  # w, l, h
            np.testing.assert_allclose(
                row["ego_translation"], np.array(centre) - sample.ego.pose.translation, atol=1e-9
            )
            assert row["detection_name"] == box.category.value
    assert nd.GroundTruth.from_json(gt).boxes.translation.shape[0] == sum(len(v) for v in gt["results"].values())


def _run_from_boxes(dataset: Dataset, run_dir: Path, shift: float = 0.0) -> Path:
    predictions = []
    for sample in dataset.iter_samples():
        boxes = tuple(
            PredictedBox(
                tuple(b.center + [shift, 0.0, 0.0]),
                tuple(b.size),
                b.yaw,
                tuple(np.nan_to_num(b.velocity)),
                b.category,
                0.5 + 0.4 * (i % 2),
            )
            for i, b in enumerate(sample.boxes)
        )
        predictions.append(Prediction(sample.token, sample.ego_future.poses, boxes=boxes))
    write_run(run_dir, RunInfo(model="copy-of-gt", dataset=str(DATA)), predictions)
    return run_dir


def _independent_results(dataset: Dataset, shift: float) -> dict:
    results = {}
    for sample in dataset.iter_samples():
        rows = []
        for i, b in enumerate(sample.boxes):
            if b.category.value not in DETECTION_CLASSES:
                continue
            moved = type(b)(
                **{
                    **{
                        f: getattr(b, f)
                        for f in ("token", "track_id", "category", "source_label", "size", "yaw", "velocity")
                    },
                    "center": b.center + [shift, 0.0, 0.0],
                }
            )
            centre, rotation = _global_box(sample, moved)
            yaw = sample.ego.pose.yaw
            v = np.nan_to_num(b.velocity)
            rows.append(
                {
                    "sample_token": sample.token,
                    "translation": centre,
                    "size": [b.size[1], b.size[0], b.size[2]],
                    "rotation": rotation,
                    "velocity": [np.cos(yaw) * v[0] - np.sin(yaw) * v[1], np.sin(yaw) * v[0] + np.cos(yaw) * v[1]],
                    "detection_name": b.category.value,
                    "detection_score": 0.5 + 0.4 * (i % 2),
                    "attribute_name": "",
                }
            )
        results[sample.token] = rows
    return {"meta": {}, "results": results}


def test_cli_scores_a_run_against_the_dataset_like_an_independent_results_file(
    dataset: Dataset, tmp_path: Path
) -> None:
    run = _run_from_boxes(dataset, tmp_path / "run", shift=0.7)
    results = tmp_path / "results.json"
    results.write_text(json.dumps(_independent_results(dataset, shift=0.7)))
    summaries, per_class = [], []
    for pred in (run, results):
        out = tmp_path / f"out-{pred.name}"
        invoked = CliRunner().invoke(
            eval_app, ["nuscenes-det", "--gt", str(DATA), "--pred", str(pred), "--out", str(out)]
        )
        assert invoked.exit_code == 0, invoked.output
        metrics = json.loads((out / "metrics.json").read_text())
        summaries.append(metrics["summary"])
        per_class.append(metrics["per_class"])
    assert summaries[0].keys() == summaries[1].keys()
    for key, value in summaries[0].items():
        assert value == pytest.approx(summaries[1][key], abs=1e-9), key
    # 0.7 m off along the ego x axis: ATE is the offset for classes whose boxes stand further
    # than 2 m apart (close pedestrians may swap matches).
    for name in ("car", "truck", "bus", "barrier", "traffic_cone"):
        assert per_class[0][name]["ate"] == pytest.approx(0.7, abs=1e-9), name


def test_perfect_predictions_score_every_present_class_fully(dataset: Dataset, tmp_path: Path) -> None:
    run = _run_from_boxes(dataset, tmp_path / "run")
    truth = nd.GroundTruth.from_json(detection_inputs.nuscenes_ground_truth(dataset))
    pred = nd.Predictions.from_json(
        detection_inputs.nuscenes_results(dataset, pl.read_parquet(run / "predictions.parquet"))
    )
    result = nd.evaluate(truth, pred)
    present = {
        c for c in dataset.scan("boxes").select("category").collect()["category"].to_list() if c in DETECTION_CLASSES
    }
    assert result.summary()["mean_ap"] == pytest.approx(len(present) / len(DETECTION_CLASSES), abs=1e-12)
    # the devkit counts an error of 1 for each class without ground truth
    assert result.summary()["mate"] == pytest.approx(1 - len(present) / len(DETECTION_CLASSES), abs=1e-9)


def test_predictions_for_unknown_samples_are_refused(dataset: Dataset) -> None:
    frame = pl.DataFrame({"token": ["not-a-sample"], "boxes": [[]]})
    with pytest.raises(InputError, match="not-a-sample"):
        detection_inputs.nuscenes_results(dataset, frame)


def test_av2_ground_truth_table_feeds_the_av2_evaluator(dataset: Dataset) -> None:
    gts = detection_inputs.av2_ground_truth(dataset)
    assert gts.height == dataset.scan("boxes").select(pl.len()).collect().item()
    assert set(av2_detection.GTS_COLUMNS) <= set(gts.columns)
    # synthetic labels are unified names; call the cars what a converted AV2 log would
    gts = gts.with_columns(
        category=pl.when(pl.col("category") == "car").then(pl.lit("REGULAR_VEHICLE")).otherwise("category")
    )
    # av2 does not evaluate boxes without interior points: copies of those would be false positives
    dts = gts.filter(pl.col("num_interior_pts") > 0).drop("num_interior_pts").with_columns(score=pl.lit(0.9))
    vehicle = av2_detection.evaluate(dts, gts, rois=None).per_class()["regular_vehicle"]
    assert vehicle["ap"] == pytest.approx(100.0) and vehicle["ate"] == pytest.approx(0.0, abs=1e-9)


def test_converted_lyft_tables_give_back_the_raw_global_annotations(real_data: Path, tmp_path: Path) -> None:
    """Tables -> adapter (ego frame) -> ground truth (global frame) recovers the annotation JSON
    exactly: centres through the full ego pose, headings through the ego yaw."""
    from cmmi_bench.adapters.nuscenes import NuScenesAdapter
    from cmmi_bench.core.conversion import convert

    root = real_data / "lyft_nuscenes_schema"
    convert(NuScenesAdapter(root, flavour="lyft", check_files=False), tmp_path / "ds", progress=False)
    gt = detection_inputs.nuscenes_ground_truth(Dataset(tmp_path / "ds"))
    annotations = json.loads((root / "v1.01-train" / "v1.01-train" / "sample_annotation.json").read_text())
    rows = [row for rows in gt["results"].values() for row in rows]
    assert rows and len(rows) <= len(annotations)
    for row in rows:
        raw = min(annotations, key=lambda a: np.linalg.norm(np.subtract(a["translation"], row["translation"])))
        np.testing.assert_allclose(row["translation"], raw["translation"], atol=1e-9)
        assert row["size"] == pytest.approx(raw["size"], abs=1e-12)  # w, l, h as the table stores it
        assert abs(np.dot(row["rotation"], raw["rotation"])) == pytest.approx(1.0, abs=1e-12)


def test_a_run_of_some_samples_is_scored_against_those_samples(dataset: Dataset, tmp_path: Path) -> None:
    run = _run_from_boxes(dataset, tmp_path / "run")
    frame = pl.read_parquet(run / "predictions.parquet")
    subset = frame.head(10)
    write_run(tmp_path / "part", RunInfo(model="copy-of-gt"), subset)
    invoked = CliRunner().invoke(
        eval_app, ["nuscenes-det", "--gt", str(DATA), "--pred", str(tmp_path / "part"), "--out", str(tmp_path / "o")]
    )
    assert invoked.exit_code == 0, invoked.output
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["inputs"]["samples"] == 10
    gt_boxes = sum(
        len(b) for b in detection_inputs.nuscenes_ground_truth(dataset, subset["token"].to_list())["results"].values()
    )
    assert metrics["inputs"]["gt_boxes_evaluated"] <= gt_boxes


def test_each_unified_category_is_scored_as_one_of_its_own_av2_categories() -> None:
    """Every unified category that some AV2 competition category unifies to is scored as one of
    those, and no other is scored (the taxonomy's AV2 label map decides membership)."""
    members: dict[Category, set[str]] = {}
    for category in av2_detection.AV2Category:
        members.setdefault(unify("av2", category.value), set()).add(category.value)
    assert set(detection_inputs.AV2_SCORED_AS) == set(members)
    for unified, scored_as in detection_inputs.AV2_SCORED_AS.items():
        assert scored_as.value in members[unified], unified


def test_a_run_becomes_an_av2_detection_table_of_its_samples(dataset: Dataset, tmp_path: Path) -> None:
    run = _run_from_boxes(dataset, tmp_path / "run", shift=0.5)
    frame = pl.read_parquet(run / "predictions.parquet").head(5)
    dts = detection_inputs.av2_detections(dataset, frame)
    assert dts.columns == list(av2_detection.DTS_COLUMNS)
    samples = [dataset.sample(t) for t in frame["token"].to_list()]
    boxes = [(s, b) for s in samples for b in s.boxes if b.category in detection_inputs.AV2_SCORED_AS]
    assert dts.height == len(boxes) > 0
    for row, (sample, box) in zip(dts.iter_rows(named=True), boxes):
        assert (row["log_id"], row["timestamp_ns"]) == (sample.log_name, sample.timestamp_us * 1000)
        assert row["category"] == detection_inputs.AV2_SCORED_AS[box.category].value
        assert [row["tx_m"], row["ty_m"], row["tz_m"]] == pytest.approx(box.center + [0.5, 0.0, 0.0], abs=1e-12)
        assert [row["length_m"], row["width_m"], row["height_m"]] == pytest.approx(box.size, abs=1e-12)
        assert 2 * np.arctan2(row["qz"], row["qw"]) == pytest.approx(box.yaw, abs=1e-12)
    # the ground truth of the same samples only
    gts = detection_inputs.av2_ground_truth(dataset, frame["token"].to_list())
    assert gts.height == sum(len(s.boxes) for s in samples)
    empty = detection_inputs.av2_detections(dataset, frame.head(0))
    assert empty.height == 0 and empty.schema == dts.schema


def test_cli_scores_a_run_against_a_dataset_and_writes_the_tables_scored(dataset: Dataset, tmp_path: Path) -> None:
    run = _run_from_boxes(dataset, tmp_path / "run")
    out = tmp_path / "out"
    invoked = CliRunner().invoke(
        eval_app, ["av2-det", "--gt", str(DATA), "--pred", str(run), "--no-roi", "--out", str(out)]
    )
    assert invoked.exit_code == 0, invoked.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert {"gts.feather", "dts.feather"} <= set(metrics["files"])
    dts = av2_detection.read_boxes(out / "dts.feather", detections=True)
    gts = av2_detection.read_boxes(out / "gts.feather", detections=False)
    assert metrics["inputs"]["sweeps"] == gts.select("log_id", "timestamp_ns").unique().height
    # the files are the tables scored: scoring them again gives the report's table
    assert av2_detection.evaluate(dts, gts).table() == metrics["extra"]["av2_table"]
    assert dts.height == sum(
        b.category in detection_inputs.AV2_SCORED_AS for s in dataset.iter_samples() for b in s.boxes
    )
    # a run needs the dataset its samples come from
    gts.write_ipc(tmp_path / "gts.feather")
    refused = CliRunner().invoke(
        eval_app, ["av2-det", "--gt", str(tmp_path / "gts.feather"), "--pred", str(run), "--no-roi", "--out", str(out)]
    )
    assert refused.exit_code == 2 and "--gt DATASET" in refused.output
