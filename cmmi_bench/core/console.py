"""The two consoles every layer writes to: results on stdout, progress and errors on stderr."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console

#: Tables and results go to stdout; progress, warnings and errors to stderr. Messages are
#: not hard-wrapped (soft_wrap), so a long path stays on one line for scripts that grep it,
#: and ``:name:`` is not an emoji code (a path or a token may hold one).
stdout = Console(soft_wrap=True, emoji=False)
stderr = Console(stderr=True, soft_wrap=True, emoji=False)


@contextmanager
def progress_bar(description: str, total: int, *, enabled: bool = True) -> Iterator[Callable[[int], None]]:
    """A progress bar on stderr for ``total`` units of work; yields ``advance(units)``.

    Shown only on a terminal: on a pipe or a log file a transient bar cannot be erased and
    would leave a blank line before the result or the error.

    Examples
    --------
    >>> with progress_bar("score scenes", 3) as advance:
    ...     for _ in range(3):
    ...         advance(1)
    """
    # here, not at module level: every command prints through this module, few show a bar
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (TextColumn(description), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), TimeRemainingColumn())
    with Progress(*columns, console=stderr, disable=not enabled or not stderr.is_terminal, transient=True) as bar:
        task = bar.add_task(description, total=total)
        yield lambda units: bar.advance(task, units)
