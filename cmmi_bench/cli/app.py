"""The ``cmmi-bench`` command line: every command of the toolkit, one module per group.

The app names its commands and where each is defined; a command's module is imported when the
command runs or when ``--help`` lists it (:mod:`cmmi_bench.cli.lazy`), so that a command starts
without the modules, and typer without the parameters, of all the others.
"""

import atexit
import gc
import sys

import typer

from cmmi_bench.cli.lazy import lazy_group
from cmmi_bench.core.console import stderr
from cmmi_bench.core.errors import CmmiBenchError

#: Every command, in the order ``--help`` lists them: ``module:attribute``, a command function or a Typer group.
COMMANDS = {
    "validate": "cmmi_bench.cli.dataset:validate",
    "info": "cmmi_bench.cli.dataset:info",
    "demo": "cmmi_bench.cli.demo:demo",
    "results": "cmmi_bench.cli.results:results",
    "viz": "cmmi_bench.cli.viz:viz",
    "bench": "cmmi_bench.cli.bench:bench",
    "train": "cmmi_bench.cli.model:train",
    "run": "cmmi_bench.cli.model:run",
    "models": "cmmi_bench.cli.model:models",
    "table": "cmmi_bench.cli.table:table",
    "export-mcap": "cmmi_bench.cli.mcap:export_mcap",
    "convert": "cmmi_bench.cli.convert:app",
    "eval": "cmmi_bench.cli.eval:app",
    "plot": "cmmi_bench.cli.plot:app",
}

app = typer.Typer(
    name="",
    cls=lazy_group(COMMANDS),
    help="Run, measure and compare VLA-based end-to-end driving systems (the CMMI paper, reproduced).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _group() -> None:
    # nothing to do before a command: typer makes a group of an app with a callback (this one registers no command)
    pass


def main() -> None:
    """Console-script entry point: runs the app and turns toolkit errors into exit codes."""
    # The interpreter's garbage collections at exit walk every object the libraries made (a tenth of a second with
    # numpy, polars and the pydantic of typer >= 0.29 loaded) to free memory the operating system takes back anyway:
    # frozen, they skip them.
    atexit.register(gc.freeze)
    try:
        app()  # standalone: usage errors exit 2 with the usage text, typer.Exit keeps its code
    except CmmiBenchError as exc:
        stderr.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
        sys.exit(exc.exit_code)
