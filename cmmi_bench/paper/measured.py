"""Rows measured here: a paper table's columns filled from ``metrics.json`` files of ``eval`` runs.

``--results`` paths resolve to rows as follows:

* a ``metrics.json`` (or a folder holding one): one row from that report;
* a run folder (``run.json`` inside): one row from every ``metrics.json`` below it;
* any other folder: one row per run folder below it (matched by ``run.json``), plus one row
  from the ``metrics.json`` files below it that belong to no run.

A report belongs to the run folder above it, or else to the run its ``inputs.pred`` names.
Within a row, each evaluator the table uses must appear at most once. A report of an
evaluator the table uses but under other rules (a NAVSIM v2 report for ``navsim-v1``, the
UniAD open-loop convention for ``nuscenes-plan``, AV2 classes for ``nuscenes-seg``) is refused
with an :class:`~cmmi_bench.core.errors.InputError` naming the file when it is named directly;
found in a folder it is left out with a note, and a path that yields no row at all is refused.
With ``allow_other_rules`` (``cmmi-bench table --allow-other-rules``) such a report fills its
evaluator's columns instead (columns its summary lacks stay empty), and its row is labelled
with the rules it was scored under: rows of different protocol versions then share a table
only when the user asked for it, and say so.
Ablation tables match each row to a published row by ``run.json`` (``model`` and ``variant``,
or the backbone for ``abl-backbone``: ``backbone``, ``options.backbone`` or
``options.config.backbone``, the ``paper`` preset meaning Janus-1.5B); runs of other variants found in a folder are left
out with a note.

Each row records what it was measured on (:class:`Provenance`, :class:`RunIdentity`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import polars as pl

from cmmi_bench.core.errors import InputError
from cmmi_bench.core.metric_report import METRICS_FILE, MetricReport, read_report
from cmmi_bench.core.predictions import RUN_FILE, read_run
from cmmi_bench.core.store import MANIFEST_FILE
from cmmi_bench.paper.catalog import Protocol, TableSpec, VariantKey

#: The backbone a run of the ``paper`` preset uses when ``run.json`` names none.
PAPER_PRESET_BACKBONE = "janus-1.5b"
SYNTHETIC_DATASET = "synthetic"


@dataclass(frozen=True, slots=True)
class Provenance:
    """What one report scored: its file, evaluator and rules, the dataset (name, path, split)
    and how much (``size`` in ``size_unit``), next to the paper's split (``benchmark_*``)."""

    path: str
    protocol: Protocol
    dataset: str | None
    data: str | None
    split: str | None
    size: int | None
    #: the rules the report was scored under when they are not the table's (``navsim v2``), else None
    other_rules: str | None = None

    @property
    def synthetic(self) -> bool:
        return self.dataset == SYNTHETIC_DATASET

    @property
    def small(self) -> bool:
        """Fewer items than the paper's split (unknown sizes count as not small)."""
        bench = self.protocol.benchmark_size
        return bench is not None and self.size is not None and self.size < bench

    def describe(self) -> str:
        """One line:
        ``navsim v1.1 on synthetic (data_samples/synthetic, split(s) val), 45 scenes (the paper: ...) [file]``."""
        where = ", ".join(x for x in (self.data, None if self.split is None else f"split(s) {self.split}") if x)
        size = "size unknown" if self.size is None else f"{self.size:,} {self.protocol.size_unit}"
        bench = self.protocol.benchmark_size
        paper = f"the paper: {self.protocol.benchmark_split}" + (
            "" if bench is None else f", {bench:,} {self.protocol.size_unit}"
        )
        rules = (
            f"{self.protocol.name} {self.protocol.version}"
            if self.other_rules is None
            else f"{self.other_rules} (NOT the table's {self.protocol.version})"
        )
        return (
            f"{rules} on {self.dataset or 'an unnamed dataset'}"
            f"{f' ({where})' if where else ''}, {size} ({paper}) [{self.path}]"
        )


@dataclass(frozen=True, slots=True)
class RunIdentity:
    """The run a measured row scores, from its ``run.json`` (all ``None`` when there is none)."""

    path: str | None = None
    model: str | None = None
    variant: str | None = None
    backbone: str | None = None
    preset: str | None = None
    checkpoint: str | None = None
    steps: int | None = None
    dataset: str | None = None
    split: str | None = None  # the split the run predicted (``options.split`` of run.json)

    def describe(self) -> str:
        if self.path is None:
            return "no run.json (model, variant and checkpoint unknown)"
        parts = [f"model {self.model}", f"variant {self.variant}"]
        parts += [
            f"{k} {v}"
            for k, v in (("backbone", self.backbone), ("preset", self.preset), ("steps", self.steps))
            if v is not None
        ]
        parts.append(f"checkpoint {self.checkpoint or 'none recorded'}")
        return f"run {self.path}: " + ", ".join(parts)


@dataclass(frozen=True, slots=True)
class MeasuredRow:
    """A row measured here: ``label``, the run, metric ``values`` (column key -> value or ``None``),
    the reports they came from, and (ablation tables) the published row's variant it measures."""

    label: str
    run: RunIdentity
    values: dict[str, float | None]
    sources: tuple[Provenance, ...]
    matches: str | None = None

    @property
    def synthetic(self) -> bool:
        return any(p.synthetic for p in self.sources)

    @property
    def small(self) -> bool:
        return any(p.small for p in self.sources)

    @property
    def other_rules(self) -> tuple[str, ...]:
        """The rules, other than the table's, that some of this row's reports were scored under."""
        return tuple(p.other_rules for p in self.sources if p.other_rules is not None)


@dataclass(frozen=True, slots=True)
class _Candidate:
    """The reports that form one row before checking; ``explicit``: the user named this metrics.json."""

    reports: tuple[tuple[Path, MetricReport], ...]
    run: RunIdentity
    explicit: bool


def _run_identity(run_dir: Path) -> RunIdentity:
    info = read_run(run_dir)
    options = info.get("options") or {}
    stored = options.get("config")
    config = stored if isinstance(stored, dict) else {}
    backbone = info.get("backbone") or options.get("backbone") or config.get("backbone")
    if backbone is None and info.get("preset") == "paper":
        backbone = PAPER_PRESET_BACKBONE
    return RunIdentity(
        str(run_dir),
        info.get("model"),
        info.get("variant"),
        backbone,
        info.get("preset"),
        info.get("checkpoint"),
        info.get("steps"),
        info.get("dataset"),
        options.get("split"),
    )


def _run_of_report(report_path: Path, report: MetricReport, root: Path) -> Path | None:
    """The run folder a report belongs to: an ancestor (up to ``root``) with run.json, else ``inputs.pred``'s run."""
    for folder in (report_path.parent, *report_path.parent.parents):
        if (folder / RUN_FILE).is_file():
            return folder
        if folder == root:
            break
    pred = report.inputs.get("pred")
    if isinstance(pred, str) and pred != "expert":
        for folder in (Path(pred), Path(pred).parent):
            if (folder / RUN_FILE).is_file():
                return folder
    return None


def _candidates(path: Path) -> list[_Candidate]:
    """The rows one ``--results`` path stands for (see the module docstring)."""
    if path.is_file() or (path / METRICS_FILE).is_file():
        report_path = path if path.is_file() else path / METRICS_FILE
        report = read_report(report_path)
        run = _run_of_report(report_path, report, report_path.parent.parent)  # RUN/EVAL/metrics.json belongs to RUN
        return [
            _Candidate(((report_path, report),), RunIdentity() if run is None else _run_identity(run), explicit=True)
        ]
    if not path.is_dir():
        raise InputError(path, None, "a metrics.json, a folder holding one, a run folder or a folder of runs")
    found = sorted(path.rglob(METRICS_FILE))
    if not found:
        raise InputError(
            path, None, "a folder with metrics.json files below it (written by `cmmi-bench eval ... --out`)"
        )
    by_run: dict[Path | None, list[tuple[Path, MetricReport]]] = {}
    for report_path in found:
        report = read_report(report_path)
        by_run.setdefault(_run_of_report(report_path, report, path), []).append((report_path, report))
    return [
        _Candidate(tuple(reports), RunIdentity() if run is None else _run_identity(run), explicit=False)
        for run, reports in sorted(by_run.items(), key=lambda kv: str(kv[0]))
    ]


def _dotted(report: MetricReport, field: str) -> Any:
    section, _, key = field.partition(".")
    return {"inputs": report.inputs, "summary": report.summary, "extra": report.extra}[section].get(key)


def _dataset_of(report: MetricReport, run: RunIdentity) -> tuple[str | None, str | None, str | None]:
    """(dataset name, data path, split) of what a report scored, as far as its inputs tell."""
    data = next(
        (report.inputs[k] for k in ("data", "gt", "arrays", "csv", "path") if isinstance(report.inputs.get(k), str)),
        None,
    )
    name, split = run.dataset, run.split
    if report.protocol == "bench2drive":
        name, split = "bench2drive", "present routes only" if report.inputs.get("present_only") else "bench2drive220"
    elif data is not None and (Path(data) / MANIFEST_FILE).is_file():
        manifest = json.loads((Path(data) / MANIFEST_FILE).read_text())
        name = (manifest.get("source") or {}).get("dataset", name)
        if split is None and isinstance(report.inputs.get("splits"), list):  # the splits the evaluation scored
            split = "+".join(str(s) for s in report.inputs["splits"])
        parts = sorted(Path(data).glob("samples/*.parquet"))
        if parts and split is None:
            splits = pl.scan_parquet(parts).select("split").unique().collect()["split"].sort().to_list()
            split = "+".join(str(s) for s in splits)
    return name, data, split


def _rules_of(report: MetricReport, protocol: Protocol) -> str | None:
    """``protocol version [inputs]`` of a report scored under other rules than ``protocol``'s, else None."""
    if protocol.accepts(report.protocol, report.protocol_version, report.inputs):
        return None
    inputs = "".join(f", {k} {report.inputs.get(k)!r}" for k, _ in protocol.inputs)
    return f"{report.protocol} {report.protocol_version}{inputs}"


def _provenance(report_path: Path, report: MetricReport, protocol: Protocol, run: RunIdentity) -> Provenance:
    size = next((_dotted(report, f) for f in protocol.size_fields if isinstance(_dotted(report, f), int)), None)
    name, data, split = _dataset_of(report, run)
    return Provenance(str(report_path), protocol, name, data, split, size, _rules_of(report, protocol))


def _assign(
    spec: TableSpec, candidate: _Candidate, allow_other_rules: bool = False
) -> tuple[dict[Protocol, tuple[Path, MetricReport]], list[str]]:
    """Which report fills which of the table's evaluators, and notes on reports left out.

    With ``allow_other_rules`` a report of a table's evaluator under other rules fills that
    evaluator's slot when no report under the table's rules does.

    Raises
    ------
    InputError
        Naming the file, for a report named directly that is not of this table's evaluators
        or rules, and for two reports of one evaluator in one row.
    """
    used: dict[Protocol, tuple[Path, MetricReport]] = {}
    mismatched: list[tuple[Path, MetricReport]] = []
    names = {p.name for p in spec.protocols}
    for report_path, report in candidate.reports:
        fits = [p for p in spec.protocols if p.accepts(report.protocol, report.protocol_version, report.inputs)]
        for protocol in fits:
            if protocol in used:
                raise InputError(
                    report_path,
                    "protocol",
                    f"one {protocol.title} report per row of table {spec.name}",
                    got=f"another one in {used[protocol][0]}",
                )
            used[protocol] = (report_path, report)
        if not fits and report.protocol in names:
            mismatched.append((report_path, report))
        elif not fits and candidate.explicit:
            raise InputError(
                report_path,
                "protocol",
                f"a report of {' / '.join(p.title for p in spec.protocols)} for table {spec.name}",
                got=f"{report.protocol} {report.protocol_version}",
            )
    notes = []
    for report_path, report in mismatched:
        same_name = [p for p in spec.protocols if p.name == report.protocol]
        rules = " or ".join(
            f"protocol_version {p.version!r}" + "".join(f", inputs.{k} {v!r}" for k, v in p.inputs) for p in same_name
        )
        got = f"protocol_version {report.protocol_version!r}" + "".join(
            f", inputs.{k} {report.inputs.get(k)!r}" for p in same_name for k, _ in p.inputs
        )
        if any(
            p in used for p in same_name
        ):  # e.g. the run's NAVSIM v2 report beside the v1.1 report a v1.1 table uses
            notes.append(
                f"left out {report_path}: {got}, the row has its "
                f"{' / '.join(p.title for p in same_name if p in used)} report already"
            )
            continue
        if allow_other_rules:
            used[same_name[0]] = (report_path, report)
            continue
        if candidate.explicit:
            raise InputError(
                report_path,
                "protocol_version",
                f"{report.protocol} metrics under the rules of table {spec.name}: {rules} "
                "(--allow-other-rules shows it anyway, labelled)",
                got=got,
            )
        notes.append(f"left out {report_path}: {got}, table {spec.name} needs {rules}")
    return used, notes


def _value(
    spec_key: str,
    report_path: Path,
    report: MetricReport,
    key: str,
    per_class: str | None,
    scale: float,
    other_rules: bool = False,
) -> float | None:
    table = report.summary if per_class is None else report.per_class.get(per_class)
    field = f"summary.{key}" if per_class is None else f"per_class.{per_class}.{key}"
    if table is None or key not in table:
        if other_rules:  # a report under other rules may not have the column at all (v2 has no pdms)
            return None
        raise InputError(report_path, field, f"the value of column {spec_key!r}")
    value = table[key]
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(report_path, field, "a number or null", got=repr(value))
    return float(value) * scale


def _match(spec: TableSpec, run: RunIdentity, variants: set[str]) -> str | None:
    """The published variant a run measures in an ablation table, or ``None``."""
    if spec.variant_key is None:
        return None
    if run.model != spec.model:
        return None
    if spec.variant_key is VariantKey.backbone:
        return run.backbone if run.variant == "full" and run.backbone in variants else None
    return run.variant if run.variant in variants else None


def measured_rows(
    spec: TableSpec,
    results: list[Path],
    labels: list[str],
    variants: set[str] | None = None,
    *,
    allow_other_rules: bool = False,
) -> tuple[tuple[MeasuredRow, ...], tuple[str, ...]]:
    """The measured rows of ``results`` for table ``spec``, and notes on what was left out.

    Parameters
    ----------
    results : ``--results`` paths (see the module docstring).
    labels : ``--label`` values: none (rows are named after their run), one (used for every
        row, with the run's model and variant added when there are several), or one per path.
    variants : the published rows' variants (ablation tables).
    allow_other_rules : take reports of the table's evaluators under other rules too, and
        label their rows with those rules (see the module docstring).

    Raises
    ------
    InputError
        For a report under other rules than the table's, an ablation run without ``run.json``
        or of another variant when named directly, or a path that yields no row.
    """
    if labels and len(labels) not in (1, len(results)):
        raise InputError(
            None, "--label", f"no --label, one, or one per --results ({len(results)})", got=f"{len(labels)} labels"
        )
    rows: list[MeasuredRow] = []
    notes: list[str] = []
    for index, path in enumerate(results):
        candidates = _candidates(Path(path))
        produced = 0
        for candidate in candidates:
            used, refused = _assign(spec, candidate, allow_other_rules)
            notes += refused
            if not used:
                notes.append(
                    f"left out {candidate.run.path or candidate.reports[0][0]}: no "
                    f"{' / '.join(p.title for p in spec.protocols)} report"
                )
                continue
            matches = None
            if spec.variant_key is not None:
                matches = _match(spec, candidate.run, variants or set())
                if matches is None:
                    what = (
                        candidate.run.describe() if candidate.run.path else f"{candidate.reports[0][0]} (no run.json)"
                    )
                    if candidate.explicit or len(candidates) == 1:
                        raise InputError(
                            candidate.run.path or used[next(iter(used))][0],
                            RUN_FILE,
                            f"a run of model {spec.model} whose {spec.variant_key.value} is one of "
                            f"{sorted(variants or ())}",
                            got=what,
                        )
                    notes.append(f"left out {what}: not a row of {spec.name}")
                    continue
            values: dict[str, float | None] = {}
            for metric in spec.metrics:
                source = metric.source
                if source is None or source.protocol not in used:
                    values[metric.key] = None
                    continue
                report_path, report = used[source.protocol]
                values[metric.key] = _value(
                    metric.key,
                    report_path,
                    report,
                    source.key,
                    source.per_class,
                    source.scale,
                    other_rules=_rules_of(report, source.protocol) is not None,
                )
            run = candidate.run
            name = f"{run.model}/{run.variant}" if run.path else Path(used[next(iter(used))][0]).parent.name
            label = labels[0 if len(labels) == 1 else index] if labels else f"measured: {name}"
            if labels and (len(candidates) > 1 or (len(labels) == 1 and len(results) > 1)):
                label = f"{label} ({name})"
            sources = tuple(_provenance(p, r, protocol, run) for protocol, (p, r) in used.items())
            other = [p.other_rules for p in sources if p.other_rules is not None]
            if other:
                label = f"{label} [other rules: {'; '.join(other)}]"
            rows.append(MeasuredRow(label, run, values, sources, matches))
            produced += 1
        if not produced:
            raise InputError(
                path, None, f"at least one run or report for table {spec.name}", got="; ".join(notes[-3:]) or "none"
            )
    return tuple(rows), tuple(notes)
