"""The ``cmmi-bench`` command line (:mod:`cmmi_bench.cli.app`), one module per command group.

A command imports its own module alone (the app names where each command is defined,
:mod:`cmmi_bench.cli.lazy`; ``--help`` imports them all to list them), so what a command
module imports at its top and the annotations of its commands cost every command it declares:
the modules import what a command's work needs inside its body, and the ones that declare
commands do without ``from __future__ import annotations`` (typer evaluates each string
annotation with a ``compile`` of its own; evaluated once at import, they cost a fraction of that).
"""
