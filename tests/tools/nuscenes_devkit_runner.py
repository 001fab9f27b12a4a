"""Score a case with the official nuscenes-devkit; runs inside ``.venv-nuscenes-devkit``.

Usage::

    .venv-nuscenes-devkit/bin/python tests/tools/nuscenes_devkit_runner.py CASE_DIR [CASE_DIR ...]

Each CASE_DIR holds ``gt.json`` (the toolkit's ground-truth layout: ``results``, ``ego_positions``,
``bike_racks``) and ``pred.json`` (an official results file). The runner goes through the devkit's
own code path of ``DetectionEval``: ``load_prediction`` (with its box-count check), the
sample-set check, ``add_center_dist``, ``filter_eval_boxes`` and ``evaluate`` (``accumulate``,
``calc_ap``, ``calc_tp``, ``DetectionMetrics``). Only the database lookups are stubbed: a small
table object serves the ego poses and bike-rack annotations from ``gt.json``.

It writes ``CASE_DIR/devkit.json``: ``{"metrics_summary": ..., "metrics_details": ...}``, or
``{"error": "..."}`` when the devkit refuses the input.
"""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path
from typing import Any

from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import add_center_dist, filter_eval_boxes, load_prediction
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.detection.evaluate import DetectionEval


class TableStub:
    """The few ``NuScenes.get`` lookups that ``add_center_dist`` and ``filter_eval_boxes`` make."""

    def __init__(self, gt: dict[str, Any]) -> None:
        self.ego_positions = gt["ego_positions"]
        self.annotations: dict[str, dict[str, Any]] = {}
        self.annotations_of_sample: dict[str, list[str]] = {}
        for token, racks in gt.get("bike_racks", {}).items():
            for i, rack in enumerate(racks):
                ann = f"{token}-rack{i}"
                self.annotations[ann] = {"token": ann, "category_name": "static_object.bicycle_rack", **rack}
                self.annotations_of_sample.setdefault(token, []).append(ann)

    def get(self, table: str, token: str) -> dict[str, Any]:
        if table == "sample":
            return {"token": token, "data": {"LIDAR_TOP": token}, "anns": self.annotations_of_sample.get(token, [])}
        if table == "sample_data":
            return {"token": token, "ego_pose_token": token}
        if table == "ego_pose":
            return {"token": token, "translation": self.ego_positions[token]}
        if table == "sample_annotation":
            return self.annotations[token]
        raise KeyError(table)


def run_case(case_dir: Path) -> dict[str, Any]:
    cfg = config_factory("detection_cvpr_2019")
    gt = json.loads((case_dir / "gt.json").read_text())
    pred_boxes, meta = load_prediction(str(case_dir / "pred.json"), cfg.max_boxes_per_sample, DetectionBox)
    gt_boxes = EvalBoxes.deserialize(gt["results"], DetectionBox)
    assert set(pred_boxes.sample_tokens) == set(gt_boxes.sample_tokens), (
        "Samples in split doesn't match samples in predictions."
    )
    nusc = TableStub(gt)
    pred_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, pred_boxes), cfg.class_range)
    gt_boxes = filter_eval_boxes(nusc, add_center_dist(nusc, gt_boxes), cfg.class_range)

    evaluation = DetectionEval.__new__(DetectionEval)  # __init__ would load the database
    evaluation.cfg, evaluation.verbose = cfg, False
    evaluation.gt_boxes, evaluation.pred_boxes = gt_boxes, pred_boxes
    metrics, metric_data = evaluation.evaluate()
    summary = metrics.serialize()
    summary["meta"] = meta.copy()
    return {"metrics_summary": summary, "metrics_details": metric_data.serialize()}


def main(case_dirs: list[str]) -> None:
    for case in map(Path, case_dirs):
        try:
            out = run_case(case)
        except AssertionError as exc:
            out = {"error": f"AssertionError: {exc}", "traceback": traceback.format_exc()}
        (case / "devkit.json").write_text(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1:])
