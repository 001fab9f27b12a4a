"""The detection config (``detection_cvpr_2019`` and devkit config JSON files)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any

from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.nuscenes_detection.constants import CLASSES, DetectionClass


@dataclass(frozen=True, slots=True)
class DetectionConfig:
    """The devkit's ``DetectionConfig``: which boxes count and how they are matched and scored.

    Attributes
    ----------
    class_range
        Per class, the ego distance (m, xy) below which boxes are evaluated. Its key order is the
        class order of the output and of the class means.
    dist_ths
        Matching thresholds on the xy centre distance, m.
    dist_th_tp
        The threshold (one of ``dist_ths``) whose matches give the TP errors, m.
    min_recall, min_precision
        The low-recall bins and the precision floor cut from AP (fractions).
    max_boxes_per_sample
        The most predicted boxes a sample may have.
    mean_ap_weight
        The weight of mAP in NDS.

    Examples
    --------
    >>> DETECTION_CVPR_2019.class_range[DetectionClass.BARRIER], DETECTION_CVPR_2019.dist_th_tp
    (30.0, 2.0)
    """

    class_range: Mapping[DetectionClass, float]
    dist_ths: tuple[float, ...]
    dist_th_tp: float
    min_recall: float
    min_precision: float
    max_boxes_per_sample: int
    mean_ap_weight: int
    dist_fcn: str = "center_distance"

    def __post_init__(self) -> None:
        if set(self.class_range) != set(CLASSES):
            raise ValueError("class_range must name each of the ten detection classes once")
        if self.dist_th_tp not in self.dist_ths:
            raise ValueError("dist_th_tp must be one of dist_ths")
        if self.dist_fcn != "center_distance":
            raise ValueError(f"unknown dist_fcn {self.dist_fcn!r}: only center_distance is supported")
        if not (0 <= self.min_precision < 1 and 0 <= self.min_recall <= 1):
            raise ValueError("min_precision must lie in [0, 1) and min_recall in [0, 1]")

    @property
    def classes(self) -> tuple[DetectionClass, ...]:
        """The evaluated classes, in output order."""
        return tuple(self.class_range)

    def serialize(self) -> dict[str, Any]:
        """The devkit's ``cfg`` object of ``metrics_summary.json``."""
        return {
            "class_range": {c.value: r for c, r in self.class_range.items()},
            "dist_fcn": self.dist_fcn,
            "dist_ths": list(self.dist_ths),
            "dist_th_tp": self.dist_th_tp,
            "min_recall": self.min_recall,
            "min_precision": self.min_precision,
            "max_boxes_per_sample": self.max_boxes_per_sample,
            "mean_ap_weight": self.mean_ap_weight,
        }

    @classmethod
    def from_dict(cls, content: Mapping[str, Any]) -> DetectionConfig:
        """Build from a devkit config JSON object (``configs/detection_cvpr_2019.json`` layout)."""
        return cls(
            class_range={DetectionClass(name): float(r) for name, r in content["class_range"].items()},
            dist_ths=tuple(float(t) for t in content["dist_ths"]),
            dist_th_tp=float(content["dist_th_tp"]),
            min_recall=float(content["min_recall"]),
            min_precision=float(content["min_precision"]),
            max_boxes_per_sample=int(content["max_boxes_per_sample"]),
            mean_ap_weight=int(content["mean_ap_weight"]),
            dist_fcn=str(content.get("dist_fcn", "center_distance")),
        )


#: nuscenes-devkit's ``config_factory('detection_cvpr_2019')``.
DETECTION_CVPR_2019 = DetectionConfig(
    class_range={
        DetectionClass.CAR: 50.0,
        DetectionClass.TRUCK: 50.0,
        DetectionClass.BUS: 50.0,
        DetectionClass.TRAILER: 50.0,
        DetectionClass.CONSTRUCTION_VEHICLE: 50.0,
        DetectionClass.PEDESTRIAN: 40.0,
        DetectionClass.MOTORCYCLE: 40.0,
        DetectionClass.BICYCLE: 40.0,
        DetectionClass.TRAFFIC_CONE: 30.0,
        DetectionClass.BARRIER: 30.0,
    },
    dist_ths=(0.5, 1.0, 2.0, 4.0),
    dist_th_tp=2.0,
    min_recall=0.1,
    min_precision=0.1,
    max_boxes_per_sample=500,
    mean_ap_weight=5,
)

_NAMED_CONFIGS = {"detection_cvpr_2019": DETECTION_CVPR_2019}


def load_config(name_or_path: str | PathLike[str]) -> DetectionConfig:
    """A named configuration (``detection_cvpr_2019``) or a devkit config JSON file.

    Examples
    --------
    >>> load_config("detection_cvpr_2019") is DETECTION_CVPR_2019
    True
    """
    if str(name_or_path) in _NAMED_CONFIGS:
        return _NAMED_CONFIGS[str(name_or_path)]
    path = Path(name_or_path)
    try:
        content = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(path, None, f"a config name ({', '.join(_NAMED_CONFIGS)}) or an existing JSON file") from None
    except json.JSONDecodeError as exc:
        raise InputError(path, None, "valid JSON", got=str(exc)) from None
    try:
        return DetectionConfig.from_dict(content)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(path, None, "a nuScenes detection config", got=f"{type(exc).__name__}: {exc}") from None
