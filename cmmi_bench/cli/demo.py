"""``cmmi-bench demo``: the main job, end to end on the embedded ``data_samples/``.

Each stage runs what the toolkit can do today and says which stages are still pending
(with their issue), so the demo never shows a number that was not measured.
"""

from __future__ import annotations

from pathlib import Path

import typer

from cmmi_bench.cli.common import OutputFormat, stderr, stdout
from cmmi_bench.cli.render import render_table
from cmmi_bench.errors import InputError
from cmmi_bench.store import MANIFEST_FILE, Dataset
from cmmi_bench.summary import dataset_summary
from cmmi_bench.validate import validate_dataset

#: ``data_samples/`` beside the package in a source checkout (editable install).
DEFAULT_DATA = Path(__file__).resolve().parents[2] / "data_samples"

#: Stages of the full demo that have not landed yet, with the issue that tracks each.
PENDING_STAGES = (
    ("train tiny CMMI and the baselines", 7),
    ("run them and write predictions", 7),
    ("score NAVSIM PDMS/EPDMS and nuScenes open-loop", 5),
    ("render the paper tables with measured rows", 8),
)


def find_datasets(root: Path) -> list[Path]:
    """Dataset folders (those holding a manifest) at or one level below ``root``."""
    if (root / MANIFEST_FILE).exists():
        return [root]
    return sorted(p.parent for p in root.glob(f"*/{MANIFEST_FILE}"))


def demo(
    data: Path = typer.Option(DEFAULT_DATA, "--data", help="Dataset folder, or a folder of datasets (default: data_samples/)."),
) -> None:
    """Run the main job end to end on the embedded default data (data_samples/)."""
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
    stderr.print("[yellow]not available yet[/] in this demo: " + "; ".join(f"{what} (issue #{n})" for what, n in PENDING_STAGES))
