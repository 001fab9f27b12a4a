"""The two consoles every layer writes to: results on stdout, progress and errors on stderr."""

from __future__ import annotations

from rich.console import Console

#: Tables and results go to stdout; progress, warnings and errors to stderr. Messages are
#: not hard-wrapped (soft_wrap), so a long path stays on one line for scripts that grep it.
stdout = Console(soft_wrap=True)
stderr = Console(stderr=True, soft_wrap=True)
