"""Bench2Drive closed-loop metrics (DS, RC, IS, SR, per-km infractions, multi-ability rates)."""

from __future__ import annotations

from pathlib import Path

from cmmi_bench.core.leaderboard import read_leaderboard_results
from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics.bench2drive import Bench2DriveEvaluation, evaluate_bench2drive

#: The Bench2Drive release whose scripts these metrics reproduce.
BENCH2DRIVE_VERSION = "v0.0.3"


def bench2drive(
    path: Path, *, routes_xml: Path | None = None, present_only: bool = False
) -> Evaluation[Bench2DriveEvaluation]:
    """Score CARLA leaderboard-2.0 results as Bench2Drive's tools do.

    Parameters
    ----------
    path
        A merged result JSON, one leaderboard checkpoint JSON, or a folder of per-route checkpoints.
    routes_xml
        The route definitions (``bench2drive220.xml``): enables the multi-ability success rates.
    present_only
        Average over the routes present instead of all 220.

    Returns
    -------
    Evaluation
        Report ``bench2drive``, one row per route record; ``result`` is the
        :class:`~cmmi_bench.metrics.bench2drive.Bench2DriveEvaluation`.

    Examples
    --------
    One perfect route in a leaderboard checkpoint file:

    >>> import json, tempfile, pathlib
    >>> from cmmi_bench.core.leaderboard import InfractionKind
    >>> record = {"route_id": "RouteScenario_1711_rep0", "status": "Perfect",
    ...           "infractions": {k.value: [] for k in InfractionKind},
    ...           "scores": {"score_route": 100.0, "score_penalty": 1.0, "score_composed": 100.0},
    ...           "meta": {"route_length": 250.0, "duration_game": 30.0, "duration_system": 60.0}}
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "checkpoint.json"
    >>> _ = path.write_text(json.dumps({"_checkpoint": {"records": [record]}}))
    >>> evaluation = bench2drive(path, present_only=True)
    >>> evaluation.report.summary["driving_score"], evaluation.report.summary["success_rate"]
    (100.0, 100.0)
    """
    results = read_leaderboard_results(path)
    evaluation = evaluate_bench2drive(results, routes_xml=routes_xml, present_only=present_only)
    report = MetricReport(
        protocol="bench2drive",
        protocol_version=BENCH2DRIVE_VERSION,
        inputs={
            "path": str(path),
            "layout": results.layout.value,
            "routes_xml": evaluation.routes_xml,
            "present_only": present_only,
        },
        summary=evaluation.summary(),
        per_class=evaluation.per_ability(),
        extra=evaluation.extra(),
    )
    return Evaluation(report, results.records, evaluation)
