"""``cmmi-bench bench``: the benchmark suite, ours next to the official tools, case by case."""

from __future__ import annotations

import contextlib
import io
from pathlib import Path
from typing import Annotated

import typer

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.render import render_table
from cmmi_bench.core import atomic
from cmmi_bench.core.console import stderr
from cmmi_bench.core.errors import CmmiBenchError


class BenchSuiteMissing(CmmiBenchError):
    """The command runs from a source checkout only."""

    exit_code = 2


def _suite():  # type: ignore[no-untyped-def]
    # The suite generates inputs with the parity tests' tooling (tests/tools) and builds the
    # official devkits' venvs, which only a source checkout has, not an installed wheel.
    from cmmi_bench.bench import cases, harness

    if not (harness.REPO / "tests" / "tools").is_dir():
        raise BenchSuiteMissing(
            f"the benchmark suite runs from a source checkout (no tests/tools at {harness.REPO}): "
            "clone the repository and install it with `pip install -e .`"
        )
    return cases, harness


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def bench(
    names: Annotated[list[str] | None, typer.Argument(help="Cases to run (default: all); see --list.")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Small inputs: minutes instead of tens of minutes.")] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Write every result and the machine description to this JSON file.")] = None,
    markdown: Annotated[
        Path | None, typer.Option("--markdown", help="Also write the results as a Markdown document (e.g. docs/benchmarks.md).")
    ] = None,
    list_cases: Annotated[bool, typer.Option("--list", help="List the cases and their targets, run nothing.")] = False,
    fmt: Annotated[OutputFormat, typer.Option("--format", help="Table format on stdout.")] = OutputFormat.rich,
) -> None:
    """Benchmark the toolkit against the official implementations on the same inputs; exit 1 if any outputs disagree.

    Each case runs ours and its anchor on the same input in the same run, checks that their
    outputs agree, and reports both times, the speed-up and peak memory. CI runs `bench --quick`.
    """
    cases, harness = _suite()
    if list_cases:
        rows = [(name, case.description, case.target) for name in cases.CASE_MODULES for case in [cases.load_case(name)]]
        render_table("benchmark cases", ["case", "what", "target"], rows, fmt)
        return
    selected = names or list(cases.CASE_MODULES)
    unknown = [n for n in selected if n not in cases.CASE_MODULES]
    if unknown:
        raise typer.BadParameter(f"unknown case {unknown[0]!r}; known: {', '.join(cases.CASE_MODULES)}")
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn  # not at start-up: only a run shows it

    results = []
    columns = (TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn())
    with Progress(*columns, console=stderr, transient=True) as progress:
        task = progress.add_task("benchmarks", total=len(selected))
        for name in selected:
            progress.update(task, description=f"bench {name}")
            results.append(harness.run_isolated(name, quick))
            progress.advance(task)
    machine = harness.machine()
    title = f"benchmarks ({'quick' if quick else 'full'}) on {machine['cpu']}, {machine['affinity']} cores"
    render_table(title, _COLUMNS, _rows(results), fmt)
    if out is not None:
        harness.write_json(out, results, quick)
        stderr.print(f"wrote {out}", highlight=False)
    if markdown is not None:
        atomic.write_text(markdown, _markdown(results, machine, quick))
        stderr.print(f"wrote {markdown}", highlight=False)
    disagreeing = [r.name for r in results if r.agree is False]
    if disagreeing:  # a speed-up means nothing when the outputs differ: fail, as CI's `bench --quick` relies on
        stderr.print(f"[bold red]error:[/] outputs disagree with the anchor in: {', '.join(disagreeing)}", highlight=False)
        raise typer.Exit(1)


_COLUMNS = ["case", "input", "ours s", "anchor s", "speed-up", "agree", "peak MB", "target", "met"]


def _rows(results: list) -> list[tuple[str, ...]]:  # type: ignore[type-arg]
    return [
        (r.name, r.size, _fmt(r.ours_s), _fmt(r.anchor_s), _fmt(r.speedup, 1), "-" if r.agree is None else str(r.agree),
         f"{r.peak_mb:.0f}", r.target, "-" if r.met is None else ("yes" if r.met else "NO"))
        for r in results
    ]


def _markdown(results: list, machine: dict, quick: bool) -> str:  # type: ignore[type-arg]
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):  # render_table prints to sys.stdout
        render_table("results", _COLUMNS, _rows(results), OutputFormat.markdown)
    lines = [
        "# Benchmarks",
        "",
        f"Measured with `cmmi-bench bench{' --quick' if quick else ''}` on {machine['date_utc']}: {machine['cpu']}, "
        f"{machine['affinity']} of {machine['cores']} cores usable, Python {machine['python']}, torch {machine['torch']}"
        f"{', GPU ' + machine['gpu'] if machine['gpu'] else ', no GPU'}; {machine['platform']}.",
        "Each case ran in its own process; ours and the anchor ran on the same input in that run, and `agree` says whether",
        "their outputs matched. Times are wall seconds of the timed scope each case's docstring names (`bench/cases/`).",
        "",
        captured.getvalue().strip(),
        "",
        "## Details",
        "",
    ]
    for r in results:
        lines += [f"### {r.name}", "", r.description + (f"; anchor: {r.anchor}" if r.anchor else "; no anchor (throughput)"), ""]
        lines += [f"- {key}: {value}" for key, value in r.details.items()]
        lines.append("")
    return "\n".join(lines)
