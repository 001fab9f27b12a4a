"""``cmmi-bench bench``: the benchmark suite, ours next to the official tools, case by case."""

import contextlib
import io
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType
from typing import Annotated, Any

import typer

from cmmi_bench.cli.common import OutputFormat
from cmmi_bench.cli.render import render_table
from cmmi_bench.core.console import stderr
from cmmi_bench.core.errors import CmmiBenchError


class BenchSuiteMissing(CmmiBenchError):
    """The command runs from a source checkout only."""

    exit_code = 2


def _suite() -> tuple[ModuleType, ModuleType]:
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


def _timing(timing) -> str:  # type: ignore[no-untyped-def]  # a harness.Timing (the harness loads lazily)
    """``median [min, max] xN`` seconds of a Timing, ``-`` for none."""
    if timing is None:
        return "-"
    return f"{timing.median_s:.3f} [{timing.min_s:.3f}, {timing.max_s:.3f}] x{timing.runs}"


def bench(
    names: Annotated[list[str] | None, typer.Argument(help="Cases to run (default: all); see --list.")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Small inputs: minutes instead of tens of minutes.")] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="Write every result and the machine description to this JSON file.")
    ] = None,
    markdown: Annotated[
        Path | None,
        typer.Option("--markdown", help="Also write the results as a Markdown document (e.g. docs/benchmarks.md)."),
    ] = None,
    threads: Annotated[
        int,
        typer.Option(
            "--threads",
            min=1,
            help="Threads of every case process and its anchors' children (OpenMP, MKL, OpenBLAS, "
            "polars, torch), stated in the results.",
        ),
    ] = 1,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Keep the cases already in --out (a suite that stopped, on this machine) and run the others.",
        ),
    ] = False,
    list_cases: Annotated[bool, typer.Option("--list", help="List the cases and their targets, run nothing.")] = False,
    fmt: Annotated[OutputFormat, typer.Option("--format", help="Table format on stdout.")] = OutputFormat.rich,
) -> None:
    """Benchmark the toolkit against the official implementations on the same inputs; exit 1 if any outputs disagree.

    Each case runs ours and its anchors on the same input in the same run, checks that their
    outputs agree, and reports the median, min and max of repeated runs of each, the speed-up
    against the fastest anchor and peak memory, with the thread pools pinned to --threads.
    --out and --markdown are rewritten after every case, so a suite that stops keeps what it
    finished; a case that fails is reported and the others still run (exit 1). CI runs
    `bench --quick`.
    """
    cases, harness = _suite()
    if list_cases:
        rows = [
            (name, case.description, case.target) for name in cases.CASE_MODULES for case in [cases.load_case(name)]
        ]
        render_table("benchmark cases", ["case", "what", "target"], rows, fmt)
        return
    selected = names or list(cases.CASE_MODULES)
    unknown = [n for n in selected if n not in cases.CASE_MODULES]
    if unknown:
        raise typer.BadParameter(f"unknown case {unknown[0]!r}; known: {', '.join(cases.CASE_MODULES)}")
    if resume and out is None:
        raise typer.BadParameter("--resume needs --out, the results file to resume")
    kept = {r.name: r for r in harness.read_json(out, quick)} if resume and out is not None and out.exists() else {}
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn  # not at start-up: only a run shows it

    results, failed = [], []
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=stderr, transient=True) as progress:
        task = progress.add_task("benchmarks", total=len(selected))
        for name in selected:
            progress.update(task, description=f"bench {name}")
            if name in kept:
                results.append(kept[name])
            else:
                try:
                    results.append(harness.run_isolated(name, quick, threads))
                except harness.CaseFailed as error:  # the other cases still run; the command exits 1
                    failed.append(error)
                    stderr.print(f"[bold red]error:[/] {error}", highlight=False, markup=False)
                _write(out, markdown, results, failed, quick, harness)
            progress.advance(task)
    if len(kept) == len(results) and not failed:  # every case was kept: the loop wrote nothing (--markdown may be new)
        _write(out, markdown, results, failed, quick, harness)
    if kept:
        stderr.print(f"kept {len(kept)} case(s) from {out}: {', '.join(kept)}", highlight=False)
    machine = harness.machine()
    title = (
        f"benchmarks ({'quick' if quick else 'full'}) on {machine['cpu']}, {machine['affinity']} cores, {threads} "
        "thread(s) per case"
    )
    render_table(title, _COLUMNS, _rows(results), fmt)
    for path in (out, markdown):
        if path is not None:
            stderr.print(f"wrote {path}", highlight=False)
    if failed:
        stderr.print(f"[bold red]error:[/] failed: {', '.join(f.name for f in failed)}", highlight=False)
    disagreeing = [r.name for r in results if r.agree is False]
    if disagreeing:  # a speed-up means nothing when the outputs differ: fail, as CI's `bench --quick` relies on
        stderr.print(
            f"[bold red]error:[/] outputs disagree with the anchor in: {', '.join(disagreeing)}", highlight=False
        )
    if failed or disagreeing:
        raise typer.Exit(1)
    if kept and all(name in kept for name in selected):
        stderr.print(f"nothing to run: every selected case is already in {out}", highlight=False)
        raise typer.Exit(2)


def _write(
    out: Path | None,
    markdown: Path | None,
    results: Sequence[Any],
    failed: Sequence[Any],
    quick: bool,
    harness: ModuleType,
) -> None:
    """The results so far to --out and --markdown, each atomically."""
    if out is not None:
        harness.write_json(out, results, quick, failed)
    if markdown is not None:
        from cmmi_bench.core import atomic  # hashlib and secrets: not at start-up

        atomic.write_text(markdown, _markdown(results, harness.machine(), quick, harness.THREAD_VARIABLES, failed))


_COLUMNS = ["case", "input", "threads", "ours s", "fastest anchor s", "speed-up", "agree", "peak MB", "target", "met"]


def _rows(results: Sequence[Any]) -> list[tuple[str, ...]]:
    return [
        (
            r.name,
            r.size,
            str(r.threads),
            _timing(r.ours),
            _timing(None if r.fastest_anchor is None else r.fastest_anchor.timing),
            _fmt(r.speedup, 2),
            "-" if r.agree is None else str(r.agree),
            f"{_peak_mb(r):.0f}",
            r.target,
            "-" if r.met is None else ("yes" if r.met else "NO"),
        )
        for r in results
    ]


def _peak_mb(r) -> float:  # type: ignore[no-untyped-def]  # a harness.CaseResult
    """The case process's peak memory, or that of ours' whole-command runs (process trees) if larger: a case that
    times commands holds little itself."""
    return max(r.peak_mb, r.ours.peak_max_mb or 0.0)


def _timing_line(timing) -> str:  # type: ignore[no-untyped-def]  # a harness.Timing
    """:func:`_timing` in seconds, with the median CPU seconds of whole-command runs."""
    cpu = "" if timing.cpu_median_s is None else f", CPU median {timing.cpu_median_s:.3f} s"
    return f"{_timing(timing)} s{cpu}"


def _timing_lines(r) -> list[str]:  # type: ignore[no-untyped-def]  # a harness.CaseResult
    """Ours and one line per anchor: timing, difference from ours, peak memory; the fastest of several named."""
    best = r.fastest_anchor if len(r.anchors) > 1 else None
    return [f"- ours: {_timing_line(r.ours)}"] + [
        f"- anchor{' (fastest)' if a is best else ''}: {a.name}: {_timing_line(a.timing)}"
        + ("" if a.difference is None else f", difference {a.difference:.3g}")
        + ("" if a.peak_mb is None else f", peak {a.peak_mb:.0f} MB")
        for a in r.anchors
    ]


def _measured(results: Sequence[Any], machine: dict[str, Any]) -> str:
    """When the cases ran: one time, or the first and the last (a resumed suite)."""
    times = sorted(r.measured_utc for r in results if r.measured_utc is not None) or [machine["date_utc"]]
    return times[0] if times[0] == times[-1] else f"{times[0]} ... {times[-1]} (each case's time under Details)"


def _markdown(
    results: Sequence[Any],
    machine: dict[str, Any],
    quick: bool,
    thread_variables: tuple[str, ...],
    failed: Sequence[Any] = (),
) -> str:
    """docs/benchmarks.md: the machine, the table, each case's details, then the failed cases (harness.CaseResult and
    harness.CaseFailed; the harness loads lazily)."""
    captured = io.StringIO()
    with contextlib.redirect_stdout(captured):  # render_table prints to sys.stdout
        render_table("results", _COLUMNS, _rows(results), OutputFormat.markdown)
    lines = [
        "# Benchmarks",
        "",
        f"Measured with `cmmi-bench bench{' --quick' if quick else ''}` on {_measured(results, machine)}: "
        f"{machine['cpu']}, "
        f"{machine['affinity']} of {machine['cores']} cores usable, Python {machine['python']}, torch "
        f"{machine['torch']}{', GPU ' + machine['gpu'] if machine['gpu'] else ', no GPU'}; {machine['platform']}.",
        "Each case ran in its own process; ours and its anchors ran on the same input in that run, and `agree` says "
        "whether",
        "their outputs matched. Times are wall seconds of the timed scope each case's docstring names "
        "(`bench/cases/`):",
        "`median [min, max] xN` of N timed runs. The speed-up is the fastest anchor's median over ours",
        f"(below 1: ours is slower). `threads` is what {', '.join(thread_variables)} and `torch.set_num_threads` were",
        "set to in the case process and its children. `peak MB` is the case process's peak resident memory, or the",
        "largest of ours' whole-command runs (each command's process tree) where that is larger.",
        "",
        captured.getvalue().strip(),
        "",
        "## Details",
        "",
    ]
    for r in results:
        lines += [f"### {r.name}", "", r.description + ("" if r.anchors else "; no anchor (throughput)"), ""]
        lines += [] if r.measured_utc is None else [f"- measured: {r.measured_utc}"]
        lines += _timing_lines(r)
        lines += [f"- {key}: {value}" for key, value in r.details.items()]
        lines.append("")
    if failed:
        lines += ["## Failed", ""]
        for f in failed:
            lines += [
                f"### {f.name}",
                "",
                f"exit {f.returncode}; the end of its stderr:",
                "",
                "```",
                f.stderr.strip(),
                "```",
                "",
            ]
    return "\n".join(lines)
