"""``cmmi-bench demo``: the main job, end to end on the embedded ``data_samples/``.

Each stage runs what the toolkit can do today and says which stages are still pending
(with their issue), so the demo never shows a number that was not measured.
"""

from __future__ import annotations

from pathlib import Path

import typer

from cmmi_bench.cli.common import OutputFormat, stderr, stdout
from cmmi_bench.cli.eval import navsim_report
from cmmi_bench.cli.render import render_table
from cmmi_bench.errors import InputError
from cmmi_bench.metric_report import write_report
from cmmi_bench.metrics.navsim_scores import NavsimVersion
from cmmi_bench.store import MANIFEST_FILE, Dataset
from cmmi_bench.summary import dataset_summary
from cmmi_bench.validate import validate_dataset

#: ``data_samples/`` beside the package in a source checkout (editable install).
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "data_samples"

#: Stages of the full demo that have not landed yet, with the issue that tracks each.
PENDING_STAGES = (
    ("train tiny CMMI and the baselines", 7),
    ("run them and score their predictions", 7),
    ("render the paper tables with measured rows", 8),
)


def find_datasets(root: Path) -> list[Path]:
    """Dataset folders (those holding a manifest) at or one level below ``root``."""
    if (root / MANIFEST_FILE).exists():
        return [root]
    return sorted(p.parent for p in root.glob(f"*/{MANIFEST_FILE}"))


def demo(
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="Dataset folder, or a folder of datasets (default: data_samples/)."),
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Folder for the metric reports of each stage."),
) -> None:
    """Run the main job end to end on the embedded default data (data_samples/).

    Today: validate each dataset, summarise it, and score its logged expert trajectory with
    NAVSIM v1.1 PDMS and v2 EPDMS (EP normalised by PDM-Closed planned on the same data);
    reports go to OUT/<dataset>/navsim-<version>/. Stages that have not landed are named.
    """
    datasets = find_datasets(data) if data.is_dir() else []
    if not datasets:
        raise InputError(data, None, "a folder holding converted datasets (data_samples/ of a source checkout, or pass --data)")
    for root in datasets:
        report = validate_dataset(root)
        if not report.ok:
            for problem in report.problems:
                stderr.print(f"  {problem}")
            raise InputError(root, None, "a dataset that passes `cmmi-bench validate`", got=f"{len(report.problems)} problem(s)")
        summary = dataset_summary(Dataset(root))
        stdout.print(f"[green]valid[/]: {root} ({report.checks_run} checks)")
        rows = [(k, summary[k]) for k in ("source", "schema_version", "scenes", "samples", "boxes", "sensors", "map_elements")]
        render_table(f"Dataset {root.name}", ["field", "value"], rows, OutputFormat.rich)
        scores = []
        for version in NavsimVersion:
            report, per_scene = navsim_report(root, "expert", None, None, version)
            write_report(out / root.name / f"navsim-{version.value}", report, per_scene)
            scores.append((report.protocol_version, report.summary))
        # one row per metric, one column per version: both versions fit a terminal
        keys = sorted({k for _, summary in scores for k in summary}, key=lambda k: (k != "scenes", k not in ("pdms", "epdms"), k))
        rows = [(k, *(summary.get(k) for _, summary in scores)) for k in keys]
        title = f"Logged expert on {root.name}: NAVSIM scores measured here (percent; EP against PDM-Closed)"
        render_table(title, ["metric", *(f"NAVSIM {v}" for v, _ in scores)], rows, OutputFormat.rich)
        stderr.print(f"reports in {out / root.name}", highlight=False)
    stderr.print("[yellow]not available yet[/] in this demo: " + "; ".join(f"{what} (issue #{n})" for what, n in PENDING_STAGES))
