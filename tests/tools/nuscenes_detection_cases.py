"""Deterministic synthetic nuScenes detection inputs (ground truth + results JSON objects).

The cases exercise every rule of the detection protocol: all ten classes with realistic sizes
and score distributions, tied scores within and across samples, duplicate ground-truth boxes
(equal distances), predictions near each matching threshold, boxes beyond the class ranges,
ground truth with zero points, NaN velocities, bicycles and motorcycles parked in bike racks,
barriers flipped by pi, samples without predictions, and a class without any ground truth.

Run as a script to write a case to disk::

    python tests/tools/nuscenes_detection_cases.py OUT_DIR --samples 6019 --seed 0
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

CLASSES = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
# Relative frequencies of the classes in nuScenes val, roughly.
CLASS_WEIGHTS = np.array([40, 8, 1.5, 2, 1.2, 18, 1, 1, 9, 13])
# Typical (w, l, h) in metres.
CLASS_SIZES = {
    "car": (1.9, 4.6, 1.7),
    "truck": (2.5, 7.0, 2.9),
    "bus": (2.9, 11.0, 3.5),
    "trailer": (2.9, 12.0, 3.9),
    "construction_vehicle": (2.8, 6.4, 3.2),
    "pedestrian": (0.7, 0.7, 1.8),
    "motorcycle": (0.8, 2.1, 1.5),
    "bicycle": (0.6, 1.7, 1.3),
    "traffic_cone": (0.4, 0.4, 1.1),
    "barrier": (2.5, 0.5, 1.0),
}
CLASS_ATTRIBUTES = {
    "car": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
    "truck": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
    "bus": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
    "trailer": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
    "construction_vehicle": ("vehicle.moving", "vehicle.parked", "vehicle.stopped"),
    "pedestrian": ("pedestrian.moving", "pedestrian.sitting_lying_down", "pedestrian.standing"),
    "motorcycle": ("cycle.with_rider", "cycle.without_rider"),
    "bicycle": ("cycle.with_rider", "cycle.without_rider"),
    "traffic_cone": (),
    "barrier": (),
}
THRESHOLDS = (0.5, 1.0, 2.0, 4.0)


def _quaternion(rng: np.random.Generator, yaw: float) -> list[float]:
    """A heading quaternion (w, x, y, z); some tilted a little, some not unit length."""
    q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    if rng.random() < 0.2:
        q[1:3] = rng.normal(0, 0.02, 2)
    if rng.random() < 0.1:
        q *= rng.uniform(0.9, 1.1)
    return q.tolist()


def _yaw(q: list[float]) -> float:
    w, x, y, z = q
    return math.atan2(2 * (x * y + w * z), w * w + x * x - y * y - z * z)


def make_case(
    seed: int,
    num_samples: int = 250,
    gt_per_sample: float = 25.0,
    preds_per_sample: float | None = None,
    empty_class: str | None = "construction_vehicle",
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Ground-truth and results JSON objects for one synthetic split.

    Parameters
    ----------
    seed
        RNG seed; the same seed gives the same case.
    num_samples
        Samples in the split.
    gt_per_sample
        Mean annotations per sample (all classes).
    preds_per_sample
        Mean predictions per sample; by default about 1.4 per annotation.
    empty_class
        A class that gets predictions but no ground truth (``None`` for none).

    Returns
    -------
    ``(gt, results)``: the ground-truth object (``results``, ``ego_positions``, ``bike_racks``) and
    the official results object (``meta``, ``results``).
    """
    rng = np.random.default_rng(seed)
    tokens = [f"{seed:02d}{i:06d}{int(rng.integers(0, 2**63)):024x}" for i in range(num_samples)]
    target_preds = preds_per_sample if preds_per_sample is not None else 1.4 * gt_per_sample
    weights = CLASS_WEIGHTS.copy()
    if empty_class is not None:
        weights[CLASSES.index(empty_class)] = 0
    weights = weights / weights.sum()
    duplicate_score_pool = np.round(rng.uniform(0.05, 0.95, 12), 2)

    gt_results: dict[str, list[dict[str, Any]]] = {}
    pred_results: dict[str, list[dict[str, Any]]] = {}
    ego_positions: dict[str, list[float]] = {}
    bike_racks: dict[str, list[dict[str, Any]]] = {}

    for token in tokens:
        ego = [float(rng.uniform(300, 2000)), float(rng.uniform(300, 2000)), 0.0]
        ego_positions[token] = ego
        gts: list[dict[str, Any]] = []
        preds: list[dict[str, Any]] = []

        def add_gt(
            name: str,
            centre: list[float],
            size: list[float],
            rotation: list[float],
            velocity: list[float],
            attribute: str,
            num_pts: int,
        ) -> None:
            gts.append(
                {
                    "sample_token": token,
                    "translation": centre,
                    "size": size,
                    "rotation": rotation,
                    "velocity": velocity,
                    "ego_translation": [centre[0] - ego[0], centre[1] - ego[1], centre[2] - ego[2]],
                    "num_pts": num_pts,
                    "detection_name": name,
                    "detection_score": -1.0,
                    "attribute_name": attribute,
                }
            )

        def add_pred(
            name: str,
            centre: list[float],
            size: list[float],
            rotation: list[float],
            velocity: list[float],
            attribute: str,
            score: float,
            **extra: Any,
        ) -> None:
            preds.append(
                {
                    "sample_token": token,
                    "translation": centre,
                    "size": size,
                    "rotation": rotation,
                    "velocity": velocity,
                    "detection_name": name,
                    "detection_score": score,
                    "attribute_name": attribute,
                    **extra,
                }
            )

        def score_for(quality: float) -> float:
            if rng.random() < 0.25:
                return float(rng.choice(duplicate_score_pool))  # ties within and across samples
            if rng.random() < 0.01:
                return 0.0
            return float(np.clip(rng.beta(1 + 4 * quality, 2 + 2 * (1 - quality)), 0.0, 1.0))

        # Bike racks with parked cycles in about one sample in six.
        racks = []
        if rng.random() < 0.17:
            for _ in range(int(rng.integers(1, 3))):
                rel = rng.uniform(-30, 30, 2)
                yaw = float(rng.uniform(-math.pi, math.pi))
                rack = {
                    "translation": [ego[0] + float(rel[0]), ego[1] + float(rel[1]), 0.5],
                    "size": [float(rng.uniform(1.5, 3)), float(rng.uniform(4, 10)), 1.2],
                    "rotation": _quaternion(rng, yaw),
                }
                racks.append(rack)
                for _ in range(int(rng.integers(1, 4))):
                    local = np.array(
                        [rng.uniform(-0.45, 0.45) * rack["size"][1], rng.uniform(-0.45, 0.45) * rack["size"][0]]
                    )
                    c, s = math.cos(yaw), math.sin(yaw)
                    centre = [
                        rack["translation"][0] + c * local[0] - s * local[1],
                        rack["translation"][1] + s * local[0] + c * local[1],
                        0.6,
                    ]
                    name = "bicycle" if rng.random() < 0.7 else "motorcycle"
                    size = [float(v) for v in np.array(CLASS_SIZES[name]) * rng.uniform(0.9, 1.1, 3)]
                    rotation = _quaternion(rng, yaw + math.pi / 2)
                    add_gt(name, centre, size, rotation, [0.0, 0.0], "cycle.without_rider", int(rng.integers(1, 50)))
                    if rng.random() < 0.8:
                        jitter = rng.normal(0, 0.2, 2)
                        add_pred(
                            name,
                            [centre[0] + float(jitter[0]), centre[1] + float(jitter[1]), 0.6],
                            size,
                            rotation,
                            [0.0, 0.0],
                            "cycle.without_rider",
                            score_for(0.6),
                        )
            bike_racks[token] = racks

        num_gt = int(rng.poisson(gt_per_sample))
        for _ in range(num_gt):
            name = CLASSES[int(rng.choice(len(CLASSES), p=weights))]
            dist = float(rng.uniform(0, 60)) if rng.random() < 0.9 else float(rng.uniform(28, 52))
            bearing = float(rng.uniform(-math.pi, math.pi))
            centre = [ego[0] + dist * math.cos(bearing), ego[1] + dist * math.sin(bearing), float(rng.normal(1, 0.5))]
            size = [float(v) for v in np.array(CLASS_SIZES[name]) * rng.uniform(0.8, 1.2, 3)]
            yaw = float(rng.uniform(-math.pi, math.pi))
            rotation = _quaternion(rng, yaw)
            moving = name not in ("traffic_cone", "barrier") and rng.random() < 0.5
            velocity = [float(v) for v in (rng.normal(0, 5, 2) if moving else rng.normal(0, 0.1, 2))]
            if rng.random() < 0.1:
                velocity = [math.nan, math.nan]
            choices = CLASS_ATTRIBUTES[name]
            attribute = str(rng.choice(choices)) if choices and rng.random() < 0.97 else ""
            num_pts = 0 if rng.random() < 0.06 else int(rng.integers(1, 400))
            add_gt(name, centre, size, rotation, velocity, attribute, num_pts)
            if rng.random() < 0.02:
                # An exact duplicate: both boxes lie at equal distance from any prediction.
                add_gt(name, list(centre), list(size), list(rotation), list(velocity), attribute, num_pts)

            quality = float(rng.uniform(0, 1))
            detections = int(rng.choice([0, 1, 1, 1, 2], p=[0.2, 0.25, 0.25, 0.2, 0.1]))
            for _ in range(detections):
                if rng.random() < 0.15:
                    # Offsets right around a matching threshold.
                    radius = float(rng.choice(THRESHOLDS)) + float(rng.choice([-1e-9, 0.0, 1e-9, -1e-3, 1e-3]))
                else:
                    radius = abs(float(rng.normal(0, 0.3 + 1.5 * (1 - quality))))
                angle = float(rng.uniform(-math.pi, math.pi))
                p_centre = [
                    centre[0] + radius * math.cos(angle),
                    centre[1] + radius * math.sin(angle),
                    centre[2] + float(rng.normal(0, 0.2)),
                ]
                p_size = [float(v) for v in np.array(size) * np.exp(rng.normal(0, 0.15, 3))]
                p_yaw = _yaw(rotation) + float(rng.normal(0, 0.3))
                if name == "barrier" and rng.random() < 0.3:
                    p_yaw += math.pi
                elif rng.random() < 0.05:
                    p_yaw += math.pi
                p_velocity = [
                    float(v)
                    for v in np.array(velocity if not math.isnan(velocity[0]) else [0.0, 0.0]) + rng.normal(0, 1, 2)
                ]
                if rng.random() < 0.03:
                    p_velocity = [math.nan, math.nan]
                p_name = name if rng.random() < 0.93 else CLASSES[int(rng.integers(0, len(CLASSES)))]
                p_choices = CLASS_ATTRIBUTES[p_name]
                p_attribute = str(rng.choice(p_choices)) if p_choices else ""
                if p_name == name and attribute and rng.random() < 0.7:
                    p_attribute = attribute
                add_pred(p_name, p_centre, p_size, _quaternion(rng, p_yaw), p_velocity, p_attribute, score_for(quality))

        # False positives, including the class without ground truth and boxes beyond the ranges.
        missing = max(0, int(rng.poisson(target_preds)) - len(preds))
        for _ in range(missing):
            name = CLASSES[int(rng.choice(len(CLASSES), p=CLASS_WEIGHTS / CLASS_WEIGHTS.sum()))]
            dist = float(rng.uniform(0, 60))
            bearing = float(rng.uniform(-math.pi, math.pi))
            centre = [ego[0] + dist * math.cos(bearing), ego[1] + dist * math.sin(bearing), float(rng.normal(1, 0.5))]
            size = [float(v) for v in np.array(CLASS_SIZES[name]) * rng.uniform(0.8, 1.2, 3)]
            choices = CLASS_ATTRIBUTES[name]
            extra = {"num_pts": 0} if rng.random() < 0.01 else {}
            add_pred(
                name,
                centre,
                size,
                _quaternion(rng, float(rng.uniform(-math.pi, math.pi))),
                [float(v) for v in rng.normal(0, 2, 2)],
                str(rng.choice(choices)) if choices else "",
                float(rng.beta(1.2, 5)),
                **extra,
            )

        order = rng.permutation(len(preds))
        gt_results[token] = gts
        pred_results[token] = [] if rng.random() < 0.04 else [preds[i] for i in order]

    # The results file lists the samples in its own order.
    pred_order = [tokens[i] for i in rng.permutation(num_samples)]
    results = {
        "meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False},
        "results": {t: pred_results[t] for t in pred_order},
    }
    gt = {"results": gt_results, "ego_positions": ego_positions, "bike_racks": bike_racks}
    return gt, results


def write_case(out_dir: str | Path, gt: dict[str, Any], results: dict[str, Any]) -> Path:
    """Write ``gt.json`` and ``pred.json`` (NaN velocities as JSON ``NaN``, as the devkit writes them)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gt.json").write_text(json.dumps(gt))
    (out / "pred.json").write_text(json.dumps(results))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--samples", type=int, default=250)
    parser.add_argument("--gt-per-sample", type=float, default=25.0)
    parser.add_argument("--preds-per-sample", type=float, default=None)
    args = parser.parse_args()
    gt, results = make_case(args.seed, args.samples, args.gt_per_sample, args.preds_per_sample)
    print(write_case(args.out_dir, gt, results))


if __name__ == "__main__":
    main()
