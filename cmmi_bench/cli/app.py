"""The ``cmmi-bench`` command line: every command of the toolkit, one module per group."""

from __future__ import annotations

import sys

import typer

from cmmi_bench.cli import convert as convert_cli
from cmmi_bench.cli import dataset as dataset_cli
from cmmi_bench.cli import demo as demo_cli
from cmmi_bench.cli import eval as eval_cli
from cmmi_bench.cli import viz as viz_cli
from cmmi_bench.cli.common import register_pending, stderr
from cmmi_bench.errors import CmmiBenchError

app = typer.Typer(
    name="",
    help="Run, measure and compare VLA-based end-to-end driving systems (the CMMI paper, reproduced).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
app.add_typer(convert_cli.app, name="convert")
app.command("validate")(dataset_cli.validate)
app.command("info")(dataset_cli.info)
app.add_typer(eval_cli.app, name="eval")
app.command("demo")(demo_cli.demo)
app.command("viz")(viz_cli.viz)

_PENDING = {
    "train": ("Train CMMI, an ablation variant or a baseline (perception pretraining, planning fine-tuning)", 7),
    "run": ("Run a trained model on a dataset and write RUN/predictions.parquet", 7),
    "models": ("List every model and ablation variant with the paper table row it produces", 7),
    "table": ("Render a paper table: published rows next to rows measured here", 8),
    "plot": ("Plot the paper's figures from measured runs", 8),
    "export-mcap": ("Write a dataset or a run's predictions as an MCAP file for Foxglove", 4),
    "bench": ("Benchmark the toolkit against the official implementations, side by side", 9),
}
for _name, (_summary, _issue) in _PENDING.items():
    register_pending(app, _name, _summary, _issue)


def main() -> None:
    """Console-script entry point: runs the app and turns toolkit errors into exit codes."""
    try:
        app()  # standalone: usage errors exit 2 with the usage text, typer.Exit keeps its code
    except CmmiBenchError as exc:
        stderr.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
