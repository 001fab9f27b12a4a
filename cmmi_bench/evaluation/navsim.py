"""NAVSIM protocols: PDMS (v1.1) and EPDMS (v2) from a converted dataset or official metric caches (score CSVs:
:mod:`.navsim_csv`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from cmmi_bench.core.executors import Executor
from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.core.store import Dataset
from cmmi_bench.evaluation.navsim_csv import navsim_protocol_version
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics.navsim import dataset as navsim_data
from cmmi_bench.metrics.navsim import metric_cache as navsim_cache
from cmmi_bench.metrics.navsim import rules, trajectory_inputs
from cmmi_bench.metrics.navsim.accumulator import NavsimAccumulator
from cmmi_bench.metrics.protocols import NAVSIM_BATCH_SCENES, NavsimVersion


def read_trajectories(path: Path) -> dict[str, np.ndarray]:
    """Trajectories to score, ``{token: (8, 3) poses}`` in the ego rear-axle frame (x, y in metres,
    heading in radians, at 0.5 ... 4.0 s): a run's ``predictions.parquet`` (or its folder), a JSON
    ``{token: poses}`` or a NAVSIM submission pickle."""
    return trajectory_inputs.read_trajectories(path)


def navsim_dataset(
    data: Path,
    pred: str,
    trajectories: dict[str, np.ndarray] | None,
    version: NavsimVersion,
    *,
    reference: Path | None = None,
    executor: Executor | None = None,
    chunk_scenes: int = NAVSIM_BATCH_SCENES,
) -> Evaluation[NavsimAccumulator]:
    """Score ``trajectories`` on the NAVSIM scenes of a converted dataset.

    Parameters
    ----------
    data
        A converted dataset with its map, routes and 2 Hz samples.
    pred
        What ``inputs.pred`` records: the run folder or file the trajectories came from, or
        ``"expert"``.
    trajectories
        ``{token: (8, 3) poses}`` (:func:`read_trajectories`); ``None`` scores the logged expert.
    version
        v1 (NAVSIM v1.1 PDMS) or v2 (EPDMS).
    reference
        Trajectories EP is normalised by (a file :func:`read_trajectories` reads); ``None``
        plans PDM-Closed per scene here.
    executor, chunk_scenes
        Where and in what chunks the scenes are scored; the scores do not depend on them.

    Returns
    -------
    Evaluation
        Report ``navsim`` (version ``v1.1`` or ``v2``), one row per scene; ``result`` is the
        :class:`~cmmi_bench.metrics.navsim.accumulator.NavsimAccumulator`.

    Examples
    --------
    The logged expert of the embedded synthetic dataset, against PDM-Closed planned here:

    >>> from pathlib import Path
    >>> import cmmi_bench
    >>> data = Path(cmmi_bench.__file__).resolve().parents[1] / "data_samples" / "synthetic"
    >>> evaluation = navsim_dataset(data, "expert", None, NavsimVersion.V1)
    >>> evaluation.report.protocol_version, evaluation.per_sample.height == evaluation.report.summary["scenes"]
    ('v1.1', True)
    >>> 0.0 <= evaluation.report.summary["pdms"] <= 100.0
    True
    """
    references = None if reference is None else read_trajectories(reference)
    accumulator = navsim_data.evaluate(
        data, trajectories, references, version, executor=executor, chunk_scenes=chunk_scenes
    )
    per_scene = accumulator.per_scene()
    # the splits of the scenes scored (not of the whole dataset), for the tables' "measured on"
    splits = (
        Dataset(data)
        .scan("samples")
        .filter(pl.col("token").is_in(per_scene["token"].implode()))
        .select("split")
        .unique()
        .collect()["split"]
        .sort()
        .to_list()
    )
    report = MetricReport(
        protocol="navsim",
        protocol_version=navsim_protocol_version(version),
        inputs={
            "data": str(data),
            "pred": pred,
            "reference": "pdm-closed" if reference is None else str(reference),
            "version": version.value,
            "scenes": accumulator.summary()["scenes"],
            "splits": splits,
        },
        summary=accumulator.summary(),
        extra={
            "official_rules": rules.official_rules(
                version, rules.InputPath.DATA, reference="pdm-closed" if reference is None else str(reference)
            )
        },
    )
    return Evaluation(report, per_scene, accumulator)


def navsim_metric_cache(
    root: Path, pred: str, trajectories: dict[str, np.ndarray] | None, version: NavsimVersion
) -> Evaluation[NavsimAccumulator]:
    """Score ``trajectories`` against official NAVSIM metric caches, without navsim or nuplan-devkit.

    Parameters
    ----------
    root
        A metric cache folder (``metadata/*.csv``, ``<log>/<type>/<token>/metric_cache.pkl``):
        v1.1 caches for v1, v2 caches for v2.
    pred
        What ``inputs.pred`` records (the trajectories' source, or ``"expert"``).
    trajectories
        ``{token: (8, 3) poses}``; ``None`` scores the cached human trajectories.
    version
        v1 (NAVSIM v1.1 PDMS) or v2 (EPDMS).

    Returns
    -------
    Evaluation
        Report ``navsim``, one row per scene; EP against each cache's own PDM-Closed trajectory.

    Examples
    --------
    Official v1.1 metric caches and the trajectories scored on them (the parity fixture beside
    a source checkout):

    >>> from pathlib import Path
    >>> import cmmi_bench
    >>> root = Path(cmmi_bench.__file__).resolve().parents[2] / "shared" / "reference" / "navsim_official_fixture"
    >>> plans = read_trajectories(root / "predictions.json")
    >>> evaluation = navsim_metric_cache(root / "metric_cache_v1", "predictions.json", plans, NavsimVersion.V1)
    >>> evaluation.report.inputs["reference"], evaluation.report.summary["scenes"]
    ('metric cache (PDM-Closed)', 200)
    """
    accumulator = navsim_cache.evaluate_metric_cache(root, trajectories, version)
    report = MetricReport(
        protocol="navsim",
        protocol_version=navsim_protocol_version(version),
        inputs={
            "metric_cache": str(root),
            "pred": pred,
            "reference": "metric cache (PDM-Closed)",
            "version": version.value,
            "scenes": accumulator.summary()["scenes"],
        },
        summary=accumulator.summary(),
        extra={"official_rules": rules.official_rules(version, rules.InputPath.METRIC_CACHE)},
    )
    return Evaluation(report, accumulator.per_scene(), accumulator)
