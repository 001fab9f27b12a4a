"""Argoverse 2 detection cases: real ground truth and deterministic perturbed detections.

Used by ``tests/metrics/test_av2_detection.py`` and the ``av2-det`` benchmark (``bench/cases/av2_detection.py``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from cmmi_bench.metrics import av2_detection as av2

LOG_ID = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def real_ground_truth(real_data: Path) -> pl.DataFrame:
    table = pl.read_ipc(real_data / "argoverse2" / "sensor" / "val" / LOG_ID / "annotations.feather")
    return table.with_columns(pl.lit(LOG_ID).alias("log_id"))


def perturbed_detections(gts: pl.DataFrame, seed: int, tied_scores: bool = True) -> pl.DataFrame:
    """Detections made from the ground truth: noisy, incomplete, duplicated, with false positives.

    With ``tied_scores`` the scores are quantised to 0.05, so that many of them tie.
    """
    rng = np.random.default_rng(seed)
    n = gts.height
    keep = rng.random(n) > 0.12
    base = gts.filter(pl.Series(keep))
    m = base.height
    sigma = rng.choice([0.05, 0.3, 0.7, 1.5, 3.0], size=m)
    moved = base.with_columns(
        pl.Series("tx_m", base["tx_m"].to_numpy() + rng.normal(0, sigma)),
        pl.Series("ty_m", base["ty_m"].to_numpy() + rng.normal(0, sigma)),
        pl.Series("tz_m", base["tz_m"].to_numpy() + rng.normal(0, 0.2 * sigma)),
        pl.Series("length_m", base["length_m"].to_numpy() * rng.uniform(0.7, 1.3, m)),
        pl.Series("width_m", base["width_m"].to_numpy() * rng.uniform(0.7, 1.3, m)),
        pl.Series("height_m", base["height_m"].to_numpy() * rng.uniform(0.8, 1.2, m)),
    )
    # Heading noise, sometimes flipped by ~pi; a little roll/pitch on a few boxes.
    yaw = av2.yaw_from_quaternion(moved.select("qw", "qx", "qy", "qz").to_numpy())
    yaw = yaw + rng.normal(0, 0.2, m) + np.pi * (rng.random(m) < 0.08)
    tilt = rng.normal(0, 0.02, m) * (rng.random(m) < 0.1)
    moved = moved.with_columns(
        pl.Series("qw", np.cos(yaw / 2) * np.cos(tilt / 2)),
        pl.Series("qx", np.cos(yaw / 2) * np.sin(tilt / 2)),
        pl.Series("qy", np.sin(yaw / 2) * np.sin(tilt / 2)),
        pl.Series("qz", np.sin(yaw / 2) * np.cos(tilt / 2)),
    )
    # Some categories confused with a neighbour.
    confusion = {
        "BICYCLE": "MOTORCYCLE",
        "PEDESTRIAN": "STROLLER",
        "BOX_TRUCK": "TRUCK",
        "BOLLARD": "CONSTRUCTION_CONE",
    }
    confused = rng.random(m) < 0.05
    moved = moved.with_columns(
        pl.when(pl.Series(confused))
        .then(pl.col("category").replace(confusion))
        .otherwise(pl.col("category"))
        .alias("category")
    )
    # Duplicates near a true box: they must become false positives (no fallback to another box).
    duplicates = moved.filter(pl.Series(rng.random(m) < 0.1))
    duplicates = duplicates.with_columns(pl.col("tx_m") + rng.normal(0, 0.2, duplicates.height))
    # False positives anywhere up to ~170 m (some beyond the 150 m range), a few of a
    # category without ground truth, and a few of a category av2 does not score.
    num_fp = n // 6
    timestamps = gts["timestamp_ns"].unique().sort().to_numpy()
    fp_category = rng.choice(["REGULAR_VEHICLE", "PEDESTRIAN", "BUS", "SIGN", "BOLLARD", "ANIMAL"], size=num_fp)
    radius, angle = rng.uniform(0, 170, num_fp), rng.uniform(-np.pi, np.pi, num_fp)
    fps = pl.DataFrame(
        {
            "timestamp_ns": rng.choice(timestamps, size=num_fp),
            "category": fp_category,
            "length_m": rng.uniform(0.3, 6, num_fp),
            "width_m": rng.uniform(0.3, 2.5, num_fp),
            "height_m": rng.uniform(0.5, 3, num_fp),
            "qw": np.cos(angle / 2),
            "qx": np.zeros(num_fp),
            "qy": np.zeros(num_fp),
            "qz": np.sin(angle / 2),
            "tx_m": radius * np.cos(angle),
            "ty_m": radius * np.sin(angle),
            "tz_m": rng.normal(0, 1, num_fp),
        }
    )
    columns = [c for c in av2.DTS_COLUMNS if c != "score"]
    dts = pl.concat(
        [
            moved.select(columns),
            duplicates.select(columns),
            fps.with_columns(pl.lit(LOG_ID).alias("log_id")).select(columns),
        ]
    )
    # Scores: better for smaller noise.
    noise = np.concatenate([sigma, np.full(duplicates.height, 1.0), np.full(num_fp, 2.0)])
    score = np.clip(rng.normal(0.9 - 0.2 * noise, 0.15), 0.01, 1.0)
    dts = dts.with_columns(pl.Series("score", np.round(score * 20) / 20 if tied_scores else score))
    # One sweep with 130 in-range cones of distinct scores: exercises the 100-per-category cap.
    sweep = int(timestamps[len(timestamps) // 2])
    k = 130
    cones = pl.DataFrame(
        {
            "log_id": [LOG_ID] * k,
            "timestamp_ns": [sweep] * k,
            "category": ["CONSTRUCTION_CONE"] * k,
            "tx_m": rng.uniform(-60, 60, k),
            "ty_m": rng.uniform(-60, 60, k),
            "tz_m": np.zeros(k),
            "length_m": np.full(k, 0.4),
            "width_m": np.full(k, 0.4),
            "height_m": np.full(k, 0.8),
            "qw": np.ones(k),
            "qx": np.zeros(k),
            "qy": np.zeros(k),
            "qz": np.zeros(k),
            "score": rng.permutation(np.linspace(0.2, 0.99, k)),
        }
    )
    return pl.concat([dts.select(av2.DTS_COLUMNS), cones.select(av2.DTS_COLUMNS)]).sample(
        fraction=1.0, shuffle=True, seed=seed
    )
