"""NAVSIM score CSVs: an official per-token score CSV re-checked and aggregated.

Apart from :mod:`.navsim` because it needs none of the scorer (the simulation, the maps, SciPy):
``cmmi-bench eval navsim-scores`` starts without loading it.
"""

from __future__ import annotations

from pathlib import Path

from cmmi_bench.core.metric_report import MetricReport
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics import navsim_scores
from cmmi_bench.metrics.protocols import NavsimVersion


def navsim_protocol_version(version: NavsimVersion) -> str:
    """The ``protocol_version`` of a NAVSIM report: ``v1.1`` or ``v2``."""
    return "v1.1" if version is NavsimVersion.V1 else "v2"


def navsim_score_csv(csv: Path, version: NavsimVersion | None = None) -> Evaluation[navsim_scores.ScoreCsvCheck]:
    """Re-check and aggregate an official NAVSIM per-token score CSV (``run_pdm_score*.py`` output).

    Every row's score is recomputed from its sub-scores by the version's formula; ``version``
    ``None`` detects it from the columns. The per-sample table has a ``mismatch`` column for rows
    whose file score disagrees.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> f = pathlib.Path(tempfile.mkdtemp()) / "scores.csv"
    >>> _ = f.write_text(
    ...     "token,valid,no_at_fault_collisions,drivable_area_compliance,ego_progress,"
    ...     "time_to_collision_within_bound,comfort,score\\n"
    ...     "a,True,1.0,1.0,0.5,1.0,1.0,0.7916666666666666\\n")
    >>> evaluation = navsim_score_csv(f)
    >>> evaluation.report.protocol_version, round(evaluation.report.summary["pdms"], 4)
    ('v1.1', 79.1667)
    """
    check = navsim_scores.check_score_csv(csv, version=version)
    report = MetricReport(
        protocol="navsim",
        protocol_version=navsim_protocol_version(check.version),
        inputs={"csv": str(csv), "version": check.version.value},
        summary=check.summary(),
        extra={
            "valid_rows": check.valid_rows,
            "tolerance": check.tolerance,
            "file_score_mean": check.file_score_mean,
            "sub_score_means": dict(check.sub_score_means),
            "summary_rows": {token: dict(row) for token, row in check.summary_rows.items()},
            "summary_row_deviation": check.summary_row_deviation,
        },
    )
    return Evaluation(report, check.per_token, check)
