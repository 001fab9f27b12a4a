"""``cmmi-bench validate`` and ``cmmi-bench info``: inspect a converted dataset."""

import json
from pathlib import Path

import typer

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.render import render_table
from cmmi_bench.core.console import stderr, stdout

DatasetArg = typer.Argument(..., help="A converted dataset folder (holds manifest.json).", exists=True, file_okay=False)
FormatOpt = typer.Option(OutputFormat.rich, "--format", "-f", help="Output format.")


def validate(dataset: Path = DatasetArg, fmt: OutputFormat = FormatOpt) -> None:
    """Check a dataset's schema, sha256 checksums and invariants; exit 1 if anything is wrong.

    Checks: every part file exists, matches its manifest checksum, row count and the sample
    schema; tokens are unique and prev/next links valid and reciprocal; poses, boxes and
    trajectories are finite (where valid); quaternions have unit norm; boxes are within
    sane size and range; enums hold known values; map geometry is valid WKB of the right
    kind; every box, sensor and map reference points to something that exists.
    """
    from cmmi_bench.core.validate import validate_dataset  # the store, polars and shapely: not at start-up

    report = validate_dataset(dataset)
    if fmt is OutputFormat.json:
        stdout.print_json(json.dumps(report.to_json()))
    elif report.ok:
        stdout.print(f"[green]ok[/]: {dataset} passed {report.checks_run} checks")
    else:
        rows = [(p.file or p.table, p.check, p.count, ", ".join(p.examples)) for p in report.problems]
        render_table(
            f"{len(report.problems)} problem(s) in {dataset}", ["where", "check", "records", "examples"], rows, fmt
        )
    if not report.ok:
        stderr.print(f"[bold red]invalid:[/] {len(report.problems)} problem(s) found in {dataset}")
        raise typer.Exit(1)


def info(dataset: Path = DatasetArg, fmt: OutputFormat = FormatOpt) -> None:
    """Summarise a dataset: source, schema version, counts, splits, categories, sensors, map layers."""
    from cmmi_bench.core.store import Dataset
    from cmmi_bench.core.summary import dataset_summary

    summary = dataset_summary(Dataset(dataset))
    if fmt is OutputFormat.json:
        stdout.print_json(json.dumps(summary))
        return
    rows = []
    for key, value in summary.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}: {v}" for k, v in value.items()) or "–"
        rows.append((key, value))
    render_table(f"Dataset {dataset}", ["field", "value"], rows, fmt)
