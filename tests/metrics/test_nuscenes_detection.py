"""Parity of ``cmmi_bench.metrics.nuscenes_detection`` with the official nuscenes-devkit.

The devkit (1.2.0, numpy<2) runs in its own venv, built on first use by
``tests/tools/devkit_venvs.py``; ``tests/tools/nuscenes_devkit_runner.py`` scores each synthetic
case through the devkit's own loading, filtering and ``DetectionEval.evaluate``. Every number of
``metrics_summary.json`` and every 101-point curve of ``metrics_details.json`` must agree to 1e-12.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.eval import app as eval_app
from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics import nuscenes_detection as nd

TOOLS = Path(__file__).resolve().parents[1] / "tools"
sys.path.insert(0, str(TOOLS))
from devkit_venvs import NUSCENES_DEVKIT, DevkitVenvError, ensure_venv  # noqa: E402
from nuscenes_detection_cases import make_case, write_case  # noqa: E402

TOLERANCE = 1e-12

# name -> make_case arguments
PARITY_CASES: dict[str, dict[str, Any]] = {
    "seed0": dict(seed=0, num_samples=250),
    "seed1": dict(seed=1, num_samples=250),
    "seed2": dict(seed=2, num_samples=250),
    "dense": dict(seed=3, num_samples=30, gt_per_sample=120.0, preds_per_sample=300.0),
    "sparse_all_classes": dict(seed=4, num_samples=300, gt_per_sample=3.0, empty_class=None),
}
REJECTED_CASES = ("missing_sample", "unknown_sample", "over_500_boxes")


@pytest.fixture(scope="module")
def devkit_python() -> Path:
    try:
        return ensure_venv(NUSCENES_DEVKIT)
    except DevkitVenvError as exc:
        pytest.fail(
            f"could not build the nuscenes-devkit venv: {exc}\n(deselect the parity tests with -m 'not parity')",
            pytrace=False,
        )


def _rejected_inputs(root: Path) -> dict[str, Path]:
    gt, results = make_case(seed=9, num_samples=12)
    tokens = list(results["results"])
    cases = {}

    missing = json.loads(json.dumps(results))
    del missing["results"][tokens[3]]
    cases["missing_sample"] = write_case(root / "missing_sample", gt, missing)

    unknown = json.loads(json.dumps(results))
    unknown["results"]["f" * 32] = []
    cases["unknown_sample"] = write_case(root / "unknown_sample", gt, unknown)

    crowded = json.loads(json.dumps(results))
    box = dict(crowded["results"][tokens[5]][0]) if crowded["results"][tokens[5]] else None
    box = box or {**gt["results"][tokens[5]][0], "detection_score": 0.5}
    box.pop("ego_translation", None)
    box.pop("num_pts", None)
    crowded["results"][tokens[5]] = [dict(box, detection_score=float(i) / 501) for i in range(501)]
    cases["over_500_boxes"] = write_case(root / "over_500_boxes", gt, crowded)
    return cases


@pytest.fixture(scope="module")
def case_dirs(tmp_path_factory: pytest.TempPathFactory, devkit_python: Path) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("nuscenes_detection")
    dirs = {name: write_case(root / name, *make_case(**kwargs)) for name, kwargs in PARITY_CASES.items()}
    dirs.update(_rejected_inputs(root))
    subprocess.run(
        [str(devkit_python), str(TOOLS / "nuscenes_devkit_runner.py"), *map(str, dirs.values())],
        check=True,
        timeout=600,
    )
    return dirs


def _devkit(case_dir: Path) -> dict[str, Any]:
    return json.loads((case_dir / "devkit.json").read_text())


def _ours(case_dir: Path) -> nd.DetectionResult:
    return nd.evaluate(nd.load_ground_truth(case_dir / "gt.json"), nd.load_predictions(case_dir / "pred.json"))


def _assert_same(ours: Any, theirs: Any, where: str = "") -> None:
    """Recursive equality: same keys, equal strings, numbers within TOLERANCE, NaN where NaN."""
    if isinstance(theirs, dict):
        assert isinstance(ours, dict) and list(ours) == list(theirs), f"{where}: keys {list(ours)} != {list(theirs)}"
        for key in theirs:
            _assert_same(ours[key], theirs[key], f"{where}/{key}")
    elif isinstance(theirs, list):
        assert isinstance(ours, list) and len(ours) == len(theirs), f"{where}: lengths differ"
        for i, (a, b) in enumerate(zip(ours, theirs)):
            _assert_same(a, b, f"{where}[{i}]")
    elif isinstance(theirs, float) or isinstance(ours, float):
        if math.isnan(theirs):
            assert math.isnan(ours), f"{where}: {ours} != NaN"
        else:
            assert abs(ours - theirs) <= TOLERANCE, f"{where}: {ours!r} != {theirs!r}"
    else:
        assert ours == theirs, f"{where}: {ours!r} != {theirs!r}"


@pytest.mark.parametrize("name", PARITY_CASES)
def test_metrics_summary_matches_devkit(case_dirs: dict[str, Path], name: str) -> None:
    devkit = _devkit(case_dirs[name])
    assert "metrics_summary" in devkit, devkit.get("traceback")
    expected = devkit["metrics_summary"]
    ours = _ours(case_dirs[name]).metrics_summary()
    ours["eval_time"] = expected["eval_time"] = 0.0
    _assert_same(ours, expected)


@pytest.mark.parametrize("name", PARITY_CASES)
def test_metric_curves_match_devkit(case_dirs: dict[str, Path], name: str) -> None:
    _assert_same(_ours(case_dirs[name]).metrics_details(), _devkit(case_dirs[name])["metrics_details"])


@pytest.mark.parametrize("name", REJECTED_CASES)
def test_rejected_inputs_raise_input_error_where_the_devkit_refuses(case_dirs: dict[str, Path], name: str) -> None:
    assert _devkit(case_dirs[name])["error"].startswith("AssertionError")
    with pytest.raises(InputError) as caught:
        _ours(case_dirs[name])
    assert caught.value.path == str(case_dirs[name] / "pred.json")
    assert caught.value.field == "results"
    assert caught.value.record is not None


def test_cases_exercise_every_rule(case_dirs: dict[str, Path]) -> None:
    """The synthetic inputs really contain what the parity claim rests on."""
    case = case_dirs["seed0"]
    gt = nd.load_ground_truth(case / "gt.json")
    pred = nd.load_predictions(case / "pred.json")
    result = nd.evaluate(gt, pred)
    labels = gt.boxes.label
    ego_dist = np.hypot(gt.ego_translation[:, 0], gt.ego_translation[:, 1])
    ranges = np.array([nd.DETECTION_CVPR_2019.class_range[c] for c in nd.DetectionClass])
    in_rack = nd.filter_mask(
        labels,
        np.zeros_like(gt.ego_translation),
        np.ones_like(gt.boxes.num_pts),
        gt.boxes.translation,
        gt.boxes.sample_index,
        gt.bike_racks,
        nd.DETECTION_CVPR_2019,
    )
    assert (~in_rack).sum() > 5, "bike-rack filter removes some ground truth"
    assert (gt.boxes.num_pts == 0).sum() > 50, "zero-point ground truth"
    assert (ego_dist >= ranges[labels]).sum() > 100, "ground truth beyond the class ranges"
    assert np.isnan(gt.boxes.velocity).any() and np.isnan(pred.boxes.velocity).any(), "NaN velocities"
    _, counts = np.unique(pred.boxes.score, return_counts=True)
    assert counts.max() > 100, "tied scores"
    assert len(set(np.unique(labels))) == 9 and len(set(np.unique(pred.boxes.label))) == 10, "a class without GT"
    assert (result.num_pred == 0).sum() > 3, "samples without predictions"
    assert list(pred.boxes.sample_tokens) != list(gt.boxes.sample_tokens), "results order differs from GT order"
    assert result.label_tp_errors[nd.DetectionClass.CONSTRUCTION_VEHICLE][nd.TpMetric.TRANS_ERR] == 1.0


def test_ego_positions_may_be_implied_by_the_ground_truth(case_dirs: dict[str, Path], tmp_path: Path) -> None:
    case = case_dirs["seed1"]
    content = json.loads((case / "gt.json").read_text())
    positions = content.pop("ego_positions")
    # A sample with predictions but no ground truth needs its position.
    bare_tokens = [t for t, boxes in content["results"].items() if not boxes]
    for token in bare_tokens:
        content.setdefault("ego_positions", {})[token] = positions[token]
    (tmp_path / "gt.json").write_text(json.dumps(content))
    gt = nd.load_ground_truth(tmp_path / "gt.json")
    expected = np.array([positions[t] for t in gt.boxes.sample_tokens])
    assert np.abs(gt.ego_position - expected).max() < 1e-9
    ours = nd.evaluate(gt, nd.load_predictions(case / "pred.json")).metrics_summary()
    expected_summary = _devkit(case)["metrics_summary"]
    ours["eval_time"] = expected_summary["eval_time"] = 0.0
    _assert_same(ours, expected_summary)


def test_unknown_ego_position_of_a_sample_with_predictions_is_an_input_error(tmp_path: Path) -> None:
    gt, results = make_case(seed=5, num_samples=6)
    token = next(t for t, boxes in results["results"].items() if boxes)
    del gt["ego_positions"][token]
    gt["results"][token] = []
    write_case(tmp_path, gt, results)
    with pytest.raises(InputError, match="ego_positions") as caught:
        nd.evaluate(nd.load_ground_truth(tmp_path / "gt.json"), nd.load_predictions(tmp_path / "pred.json"))
    assert caught.value.record == token


def test_ranking_order_breaks_ties_like_the_devkit() -> None:
    rng = np.random.default_rng(0)
    scores = np.round(rng.random(2000), 2)
    devkit_order = [i for _, i in sorted((v, i) for i, v in enumerate(scores.tolist()))][::-1]
    assert nd.ranking_order(scores).tolist() == devkit_order


def test_cli_writes_metrics_and_the_devkit_files(case_dirs: dict[str, Path], tmp_path: Path) -> None:
    case = case_dirs["seed0"]
    out = tmp_path / "out"
    run = CliRunner().invoke(
        eval_app, ["nuscenes-det", "--gt", str(case / "gt.json"), "--pred", str(case / "pred.json"), "--out", str(out)]
    )
    assert run.exit_code == 0, run.output
    expected = _devkit(case)["metrics_summary"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["protocol"] == "nuscenes-detection" and metrics["protocol_version"] == "detection_cvpr_2019"
    assert abs(metrics["summary"]["mean_ap"] - expected["mean_ap"]) <= TOLERANCE
    assert abs(metrics["summary"]["nd_score"] - expected["nd_score"]) <= TOLERANCE
    assert abs(metrics["summary"]["maoe"] - expected["tp_errors"]["orient_err"]) <= TOLERANCE
    assert metrics["per_class"]["traffic_cone"]["aoe"] is None  # NaN in the devkit, null in metrics.json
    summary = json.loads((out / "metrics_summary.json").read_text())
    summary["eval_time"] = expected["eval_time"] = 0.0
    _assert_same(summary, expected)
    _assert_same(json.loads((out / "metrics_details.json").read_text()), _devkit(case)["metrics_details"])
    per_sample = pl.read_parquet(out / "per_sample.parquet")
    assert per_sample.height == 250 and "num_tp_2.0m" in per_sample.columns
    assert "mean_ap" in run.stdout


def _tiny_results() -> dict[str, Any]:
    _, results = make_case(seed=6, num_samples=3)
    return results


@pytest.mark.parametrize(
    ("field", "mutate"),
    [
        ("detection_name", lambda box: box.update(detection_name="vehicle.car")),
        ("attribute_name", lambda box: box.update(attribute_name="moving")),
        ("detection_score", lambda box: box.update(detection_score=math.nan)),
        ("detection_score", lambda box: box.pop("detection_score")),
        ("translation", lambda box: box.update(translation=[1.0, 2.0])),
        ("rotation", lambda box: box.update(rotation=[1.0, 0.0, math.nan, 0.0])),
        ("sample_token", lambda box: box.update(sample_token="another-sample")),
    ],
)
def test_malformed_boxes_are_input_errors(field: str, mutate: Any) -> None:
    results = _tiny_results()
    token = next(t for t, boxes in results["results"].items() if boxes)
    mutate(results["results"][token][0])
    with pytest.raises(InputError) as caught:
        nd.Predictions.from_json(results, "pred.json")
    assert caught.value.field == field and caught.value.record == token
