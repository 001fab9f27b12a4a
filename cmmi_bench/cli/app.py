"""The ``cmmi-bench`` command line: every command of the toolkit, one module per group."""

from __future__ import annotations

import sys

import typer

from cmmi_bench.cli import bench as bench_cli
from cmmi_bench.cli import convert as convert_cli
from cmmi_bench.cli import dataset as dataset_cli
from cmmi_bench.cli import demo as demo_cli
from cmmi_bench.cli import eval as eval_cli
from cmmi_bench.cli import mcap as mcap_cli
from cmmi_bench.cli import model as model_cli
from cmmi_bench.cli import plot as plot_cli
from cmmi_bench.cli import results as results_cli
from cmmi_bench.cli import table as table_cli
from cmmi_bench.cli import viz as viz_cli
from cmmi_bench.core.console import stderr
from cmmi_bench.core.errors import CmmiBenchError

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
app.command("results")(results_cli.results)
app.command("viz")(viz_cli.viz)
app.command("bench")(bench_cli.bench)
app.command("train")(model_cli.train)
app.command("run")(model_cli.run)
app.command("models")(model_cli.models)
app.command("table")(table_cli.table)
app.add_typer(plot_cli.app, name="plot")
app.command("export-mcap")(mcap_cli.export_mcap)


def main() -> None:
    """Console-script entry point: runs the app and turns toolkit errors into exit codes."""
    try:
        app()  # standalone: usage errors exit 2 with the usage text, typer.Exit keeps its code
    except CmmiBenchError as exc:
        stderr.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
