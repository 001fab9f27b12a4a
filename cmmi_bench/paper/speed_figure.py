"""The paper's performance-speed figure (Fig. "FIG_abl_speed"): NAVSIM PDMS against samples/s per denoising step count.

Published points come from ``cmmi_bench/paper/published/fig-abl-speed.json``, typed in from the
paper's text: the figure's image is not in the LaTeX source, so the file holds only the points
the text states (CMMI at 1 and 5 steps; WAM-Flow's speed at 5 steps, whose PDMS the text does not
give, drawn as a vertical line). Measured points are runs: the PDMS of a NAVSIM v1.1
``metrics.json`` (found as ``cmmi-bench table navsim-v1 --results`` finds them,
:func:`cmmi_bench.paper.measured.measured_rows`) at the ``timings.samples_per_s`` of the run's
``run.json`` (:func:`cmmi_bench.models.inference.run_model`: the prediction loop, data loading
included, on the run's device), grouped into one series per model, variant and machine and
ordered by steps. Only models with denoising steps are points (those the registry gives a row of
the figure, :func:`cmmi_bench.models.registry.steps_row`: ``cmmi`` and its variants, ``dfm``).

Examples
--------
>>> [(p.method, p.steps, p.samples_per_s, p.pdms) for p in load_published_points()]
[('Ours', 1, 11.5, 90.1), ('Ours', 5, 3.0, 92.23), ('WAM-Flow', 5, 2.0, None)]
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.palette import RGB
from cmmi_bench.core.predictions import RUN_FILE, read_run
from cmmi_bench.models.registry import steps_row
from cmmi_bench.paper.catalog import table_spec
from cmmi_bench.paper.measured import measured_rows
from cmmi_bench.paper.published import read_data_file
from cmmi_bench.render.figures import Chart, Marker, Series, VerticalLine, axis_for

FIGURE = "fig-abl-speed"
PAPER_LABEL = "FIG_abl_speed"
_POINT_KEYS = ("method", "model", "citation", "venue", "steps", "samples_per_s", "pdms", "quote")

#: Series colour per model (the same for its paper and its measured full-variant points); other models and
#: variants cycle through the rest.
MODEL_RGB: dict[str, RGB] = {"cmmi": (31, 119, 180), "dfm": (255, 127, 14)}
_OTHER_RGB: tuple[RGB, ...] = ((44, 160, 44), (148, 103, 189), (214, 39, 40), (140, 86, 75), (23, 190, 207))


@dataclass(frozen=True, slots=True)
class PublishedSpeedPoint:
    """A point the paper states: ``method`` (its name there) and the registry ``model`` it corresponds to,
    ``steps`` K, ``samples_per_s``, ``pdms`` (NAVSIM v1 PDMS, 0..100; ``None`` where not stated), the ``quote``."""

    method: str
    model: str
    citation: str | None
    venue: str | None
    steps: int
    samples_per_s: float
    pdms: float | None
    quote: str


@dataclass(frozen=True, slots=True)
class MeasuredSpeedPoint:
    """A run: its ``model``, ``variant``, ``steps``, ``machine`` (device and architecture from run.json),
    ``samples_per_s``, the ``pdms`` of its NAVSIM v1.1 report, and whether that scored a synthetic split."""

    model: str
    variant: str
    steps: int
    machine: str
    samples_per_s: float
    pdms: float
    run: str
    report: str
    synthetic: bool
    scenes: int | None


def data_path() -> Path:
    """The figure's published-points file inside the installed package."""
    return Path(str(resources.files("cmmi_bench.paper") / "published" / f"{FIGURE}.json"))


def load_published_points(path: str | Path | None = None) -> tuple[PublishedSpeedPoint, ...]:
    """The paper's points of the figure, checked.

    Raises
    ------
    InputError
        Naming the file, the point and the field, when the file is not of this figure's form.
    """
    path = data_path() if path is None else Path(path)
    doc = read_data_file(path, f"the published-points data file of figure {FIGURE}")
    if doc.get("figure") != FIGURE or doc.get("paper_label") != PAPER_LABEL:
        raise InputError(
            path,
            "figure",
            f"figure {FIGURE!r} with paper_label {PAPER_LABEL!r}",
            got=f"{doc.get('figure')!r}, {doc.get('paper_label')!r}",
        )
    points = doc.get("points")
    if not isinstance(points, list) or not points:
        raise InputError(path, "points", "a non-empty list of points")
    return tuple(_check_point(path, i, p) for i, p in enumerate(points))


def _check_point(path: Path, index: int, point: Any) -> PublishedSpeedPoint:
    if not isinstance(point, dict) or sorted(point) != sorted(_POINT_KEYS):
        raise InputError(path, None, f"a point object with exactly the keys {', '.join(_POINT_KEYS)}", record=index)
    for key in ("method", "model", "quote"):
        if not isinstance(point[key], str) or not point[key]:
            raise InputError(path, key, "a non-empty string", record=index)
    for key in ("citation", "venue"):
        if point[key] is not None and not isinstance(point[key], str):
            raise InputError(path, key, "a string or null", record=index)
    if isinstance(point["steps"], bool) or not isinstance(point["steps"], int) or point["steps"] < 1:
        raise InputError(path, "steps", "an integer >= 1 (denoising steps)", record=index, got=repr(point["steps"]))
    speed = point["samples_per_s"]
    if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not speed > 0:
        raise InputError(path, "samples_per_s", "a number > 0", record=index, got=repr(speed))
    pdms = point["pdms"]
    if pdms is not None and (isinstance(pdms, bool) or not isinstance(pdms, (int, float)) or not 0 <= pdms <= 100):
        raise InputError(path, "pdms", "a number in 0..100 or null (not stated)", record=index, got=repr(pdms))
    return PublishedSpeedPoint(
        point["method"],
        point["model"],
        point["citation"],
        point["venue"],
        point["steps"],
        float(speed),
        None if pdms is None else float(pdms),
        point["quote"],
    )


def _machine(info: dict[str, Any]) -> str:
    """``"cpu, Intel Xeon Processor, 2 threads"``: the run's device, the CPU model (or, in
    older runs, the architecture of the platform string) and torch's thread count, as run.json has them."""
    environment = info.get("environment") or {}
    platform = str(environment.get("platform") or "")
    arch = next(
        (part for part in platform.split("-") if part in {"x86_64", "aarch64", "arm64", "AMD64", "ppc64le"}), None
    )
    threads = (info.get("timings") or {}).get("torch_threads")
    cpu = re.sub(
        r"\((R|TM)\)", "", str(environment.get("cpu") or "")
    ).strip()  # "Intel(R) Xeon(R)" -> "Intel Xeon": labels stay one parenthesis deep
    parts = (
        str(info.get("device") or "device unknown"),
        cpu or arch,
        None if threads is None else f"{threads} threads",
    )
    return ", ".join(str(x) for x in parts if x)


def measured_points(results: Sequence[str | Path]) -> tuple[tuple[MeasuredSpeedPoint, ...], tuple[str, ...]]:
    """The runs of ``results`` as points, and notes on what was left out.

    Parameters
    ----------
    results : ``--results`` paths, as ``cmmi-bench table navsim-v1 --results`` takes them
        (a NAVSIM v1.1 ``metrics.json``, a folder holding one, a run folder or a folder of runs).

    Raises
    ------
    InputError
        For a report whose run (``run.json``) is unknown or records no steps or samples/s, a
        report of other rules named directly, or a path that yields no point.
    """
    rows, notes = measured_rows(table_spec("navsim-v1"), [Path(p) for p in results], [])
    points: list[MeasuredSpeedPoint] = []
    left_out = list(notes)
    for row in rows:
        report = row.sources[0].path
        if row.run.path is None:
            left_out.append(
                f"left out {report}: no run.json (the logged expert, or a report without its run), so no samples/s"
            )
            continue
        if steps_row(str(row.run.model), 1) is None:
            left_out.append(
                f"left out {row.run.path}: model {row.run.model} has no denoising steps (not a series of the figure)"
            )
            continue
        info = read_run(row.run.path)
        speed = (info.get("timings") or {}).get("samples_per_s")
        run_file = Path(row.run.path) / RUN_FILE
        if isinstance(speed, bool) or not isinstance(speed, (int, float)) or not speed > 0:
            raise InputError(
                run_file, "timings.samples_per_s", "a number > 0 (written by `cmmi-bench run`)", got=repr(speed)
            )
        if not isinstance(row.run.steps, int):
            raise InputError(run_file, "steps", "the number of denoising steps", got=repr(row.run.steps))
        pdms = row.values.get("pdms")
        if pdms is None or not math.isfinite(pdms):
            raise InputError(report, "summary.pdms", "a PDMS value", got=repr(pdms))
        points.append(
            MeasuredSpeedPoint(
                str(row.run.model),
                str(row.run.variant),
                row.run.steps,
                _machine(info),
                float(speed),
                float(pdms),
                row.run.path,
                report,
                row.synthetic,
                row.sources[0].size,
            )
        )
    if results and not points:
        raise InputError(
            Path(results[0]),
            None,
            "at least one run with a NAVSIM v1.1 report and run.json timings",
            got="; ".join(left_out[-3:]) or "none",
        )
    return tuple(points), tuple(left_out)


def _colour(model: str, others: dict[str, RGB]) -> RGB:
    if model in MODEL_RGB:
        return MODEL_RGB[model]
    return others.setdefault(model, _OTHER_RGB[len(others) % len(_OTHER_RGB)])


def speed_tradeoff_chart(published: Sequence[PublishedSpeedPoint], measured: Sequence[MeasuredSpeedPoint]) -> Chart:
    """The figure as a :class:`~cmmi_bench.render.figures.Chart`: x samples/s (log scale), y PDMS.

    Paper points are squares (one series per method), measured runs circles (one series per
    model, variant and machine; a model's full variant in the colour of its paper points), each
    point labelled ``K=steps``; a paper point without a PDMS is
    a dashed vertical line at its samples/s. Notes say where the paper points come from and, for
    measured points, what they were measured on.

    Examples
    --------
    >>> chart = speed_tradeoff_chart(load_published_points(), [])
    >>> [s.label for s in chart.series], [v.label for v in chart.verticals]
    (['paper: Ours (CMMI)'], ['paper: WAM-Flow, K=5: 2 samples/s (PDMS not stated)'])
    """
    others: dict[str, RGB] = {}
    series: list[Series] = []
    verticals: list[VerticalLine] = []
    by_method: dict[str, list[PublishedSpeedPoint]] = {}
    for p in published:
        if p.pdms is None:
            verticals.append(
                VerticalLine(
                    p.samples_per_s,
                    f"paper: {p.method}, K={p.steps}: {p.samples_per_s:g} samples/s (PDMS not stated)",
                    _colour(p.model, others),
                )
            )
        else:
            by_method.setdefault(p.method, []).append(p)
    for method, pts in by_method.items():
        pts = sorted(pts, key=lambda p: p.steps)
        name = f"{method} (CMMI)" if pts[0].model == "cmmi" and method == "Ours" else method
        series.append(
            Series(
                f"paper: {name}",
                tuple((p.samples_per_s, float(p.pdms)) for p in pts),  # type: ignore[arg-type]
                tuple(f"K={p.steps}" for p in pts),
                _colour(pts[0].model, others),
                Marker.square,
            )
        )
    by_run: dict[tuple[str, str, str], list[MeasuredSpeedPoint]] = {}
    for m in measured:
        by_run.setdefault((m.model, m.variant, m.machine), []).append(m)
    for (model, variant, machine), run_points in by_run.items():
        run_points = sorted(run_points, key=lambda p: p.steps)
        colour = _colour(model if variant == "full" else f"{model}/{variant}", others)  # a variant gets its own colour
        series.append(
            Series(
                f"measured: {model}/{variant}, {machine}",
                tuple((p.samples_per_s, p.pdms) for p in run_points),
                tuple(f"K={p.steps}" for p in run_points),
                colour,
                Marker.circle,
            )
        )
    xs = [x for s in series for x, _ in s.points] + [v.x for v in verticals]
    ys = [y for s in series for _, y in s.points] or [0.0, 100.0]
    notes = [
        "Paper points: typed in from the paper's text (the figure's image is not in its LaTeX source); "
        "only the points the text states are drawn. K = denoising steps."
    ]
    if measured:
        scenes = sorted({m.scenes for m in measured if m.scenes is not None})
        where = "a SYNTHETIC split" if any(m.synthetic for m in measured) else "the split of each report"
        notes.append(
            f"Measured points: NAVSIM v1.1 PDMS on {where} ({', '.join(map(str, scenes)) or 'unknown'} scenes) at the "
            "run's samples/s (prediction loop incl. data loading, on the machine named in the legend): not comparable "
            "with the paper's."
        )
    return Chart(
        "PDMS vs. inference speed (denoising steps K)",
        axis_for("samples/s", xs, log=True),
        axis_for("NAVSIM PDMS", ys),
        tuple(series),
        tuple(verticals),
        tuple(notes),
    )
