"""The ``cmmi-bench`` command line (:mod:`cmmi_bench.cli.app`), one module per command group.

Every command starts with the whole app declared, so what the command modules import at their
top and the annotations of their commands cost every command's start-up: the modules import
what a command's work needs inside its body, and the ones that declare commands do without
``from __future__ import annotations`` (typer evaluates each string annotation with a
``compile`` of its own; evaluated once at import, they cost a fraction of that).
"""
