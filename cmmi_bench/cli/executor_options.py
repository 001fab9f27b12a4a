"""The ``--executor`` and ``--address`` options shared by ``convert`` and ``eval navsim``."""

from typing import Annotated

import typer

from cmmi_bench.core.executors import ExecutorKind, LocalExecutor, RayExecutor, executor_for

ExecutorOption = Annotated[
    ExecutorKind,
    typer.Option(
        "--executor",
        help="local (this machine: --workers processes) or ray (one task per scene / chunk on a Ray cluster; "
        "needs the ray extra of cmmi-bench).",
    ),
]
WorkersOption = Annotated[int, typer.Option("--workers", min=1, help="Worker processes (with --executor local).")]
AddressOption = Annotated[
    str | None,
    typer.Option(
        "--address",
        help="With --executor ray: the cluster to join (auto, ray://HOST:10001, HOST:6379; a HOST:PORT where "
        "nothing listens fails at once, exit 2); default: RAY_ADDRESS, else a local Ray instance for this command.",
    ),
]


def executor_option(kind: ExecutorKind, address: str | None, workers: int = 1) -> LocalExecutor | RayExecutor:
    """The executor the options ask for; a clash of options is a usage error."""
    try:
        return executor_for(kind, workers=workers, address=address)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--executor") from None
