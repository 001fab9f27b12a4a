"""The job of ``cmmi-bench results``: measured learning on a curated synthetic benchmark.

Two synthetic worlds are generated and curated the way NAVSIM curates navtrain and navtest
(:mod:`cmmi_bench.synth.curation`): a training world (every kept scene in ``navtrain``) and a
test world of another seed (every kept scene in ``navtest``), so that no scene, road or road user
of the test world was seen in training. On it the job trains the planners of the paper's main
table (``cmmi``, the WAM-Flow-style ``dfm`` and the ``ego-mlp`` baseline) for several seeds and
the ablation variants of the paper's ablation tables for as many seeds as asked, runs every
model (and POTR's run-time ablations on each ``cmmi`` checkpoint) on the curated test scenes,
scores every run with NAVSIM v1.1 PDMS and v2 EPDMS, and writes ``results.md`` and
``results.json``: the mean and spread over seeds, the paper's targets met or not, and each
ablation's change against the full model beside the paper's change, with every sign that
disagrees with the paper shown as it is.

Every stage skips work already on disk (a checkpoint, a run, a metric report), so an
interrupted job resumes; the plan is recorded in ``OUT/plan.json`` and another plan in the
same folder is refused.
"""

from __future__ import annotations

import json
import math
import os
import platform
import statistics
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from cmmi_bench import evaluation
from cmmi_bench.core import atomic
from cmmi_bench.core.console import stderr, stdout
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.predictions import read_predictions
from cmmi_bench.core.provenance import cpu_model
from cmmi_bench.core.store import MANIFEST_FILE, Dataset
from cmmi_bench.metrics.protocols import NavsimVersion
from cmmi_bench.models.choices import LRSchedule
from cmmi_bench.models.jobs import RunJob, TrainJob, run_job, train_job
from cmmi_bench.models.options import TrainOptions
from cmmi_bench.models.registry import ABLATIONS, INFERENCE_ONLY
from cmmi_bench.paper.published import load_published

#: The planners of the main comparison that are trained, in the order they are reported.
LEARNED = ("cmmi", "dfm", "ego-mlp")
#: Ablation tables whose variants are trained (``abl-refine``'s are run-time switches).
TRAINED_ABLATION_TABLES = ("abl-manner", "abl-interaction", "abl-plan-loss")
#: POTR's run-time ablations, run on every ``cmmi`` checkpoint (``no-refine``: the figure's
#: "w/o optimization" point, reported beside the table).
REFINE_TABLE = "abl-refine"
PLAN_FILE = "plan.json"


@dataclass(frozen=True)
class ResultsPlan:
    """What the job measures. The defaults are the sizes ``make results`` runs (about an hour
    of CPU on 2 cores); ``docs/results.md`` says which plan its numbers came from.

    Attributes
    ----------
    train_scenes, train_seed, test_scenes, test_seed : the two synthetic worlds (20 s scenes).
    image_size : the front camera's square size in pixels (the ``tiny`` preset's input size).
    seeds : training (and sampling) seeds of ``cmmi``, ``dfm`` and ``ego-mlp``.
    ablation_seeds : how many of ``seeds`` (the first ones) train each trained ablation.
    epochs : epochs by model and stage: ``cmmi perception`` and ``cmmi planning`` (the two stages
        of ``cmmi`` and its ablations), ``dfm`` and ``ego-mlp`` (one planning stage each).
    lr_schedule : the learning rate over each stage, for every training (``constant`` or ``cosine``).
    ablations : the trained ablations (default: every variant of the trained ablation tables).
    """

    train_scenes: int = 40
    train_seed: int = 1001
    test_scenes: int = 16
    test_seed: int = 2002
    image_size: int = 64
    seeds: tuple[int, ...] = (0, 1, 2)
    ablation_seeds: int = 1
    epochs: dict[str, int] = field(
        default_factory=lambda: {"cmmi perception": 8, "cmmi planning": 16, "dfm": 16, "ego-mlp": 30}
    )
    lr_schedule: str = LRSchedule.cosine.value
    ablations: tuple[str, ...] = tuple(
        name for name, a in ABLATIONS.items() if any(r.table in TRAINED_ABLATION_TABLES for r in a.rows)
    )

    def __post_init__(self) -> None:
        if not self.seeds:
            raise InputError(None, "--seeds", "at least one seed")
        if not 0 <= self.ablation_seeds <= len(self.seeds):
            raise InputError(None, "--ablation-seeds", f"0 ... {len(self.seeds)} (the number of seeds)")
        unknown = [a for a in self.ablations if a not in ABLATIONS or a in INFERENCE_ONLY]
        if unknown:
            raise InputError(None, "--ablation", "trained ablations of cmmi", got=", ".join(unknown))
        if self.lr_schedule not in {s.value for s in LRSchedule}:
            raise InputError(None, "--lr-schedule", "constant or cosine", got=self.lr_schedule)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "seeds": list(self.seeds), "ablations": list(self.ablations)}


@dataclass(frozen=True)
class Job:
    """One trained model: its run folders are named ``<name>-s<seed>``."""

    model: str
    ablation: str | None
    seed: int

    @property
    def name(self) -> str:
        return f"{self.model if self.ablation is None else f'cmmi-{self.ablation}'}-s{self.seed}"


def jobs(plan: ResultsPlan) -> list[Job]:
    """The models to train, main models first (every seed), then the ablations.

    Examples
    --------
    >>> [j.name for j in jobs(ResultsPlan(seeds=(0, 1), ablations=("no-reg",)))]
    ['cmmi-s0', 'cmmi-s1', 'dfm-s0', 'dfm-s1', 'ego-mlp-s0', 'ego-mlp-s1', 'cmmi-no-reg-s0']
    """
    main = [Job(m, None, s) for m in LEARNED for s in plan.seeds]
    return main + [Job("cmmi", a, s) for a in plan.ablations for s in plan.seeds[: plan.ablation_seeds]]


def _world(root: Path, scenes: int, seed: int, image_size: int, val_fraction: float) -> dict[str, Any]:
    """Generate and curate one world (kept if already there); its manifest's curation record and the generator's
    version (``"generator"``)."""
    from cmmi_bench.core.conversion import convert
    from cmmi_bench.synth.adapter import SyntheticAdapter
    from cmmi_bench.synth.curation import curate_navsim, curation_summary
    from cmmi_bench.synth.world import SynthConfig

    if (root / MANIFEST_FILE).exists():
        manifest = Dataset(root).manifest
        if manifest.curation is not None:
            return dict(manifest.curation) | {"generator": manifest.source["version"]}
    config = SynthConfig(image_width=image_size, image_height=image_size, val_fraction=val_fraction)
    convert(SyntheticAdapter(scenes, seed, config), root)
    record = curate_navsim(root, progress=True)
    stderr.print(f"{root}: {curation_summary(record)}", highlight=False)
    return record | {"generator": Dataset(root).manifest.source["version"]}


def _check_plan(out: Path, plan: ResultsPlan) -> None:
    path = out / PLAN_FILE
    if path.exists():
        saved = json.loads(path.read_text(encoding="utf-8"))
        if saved != plan.to_json():
            raise InputError(path, None, "the same plan to resume this job (use another --out)", got=json.dumps(saved))
    else:
        atomic.write_json(path, plan.to_json())


def _train(job: Job, plan: ResultsPlan, data: Path, out: Path, cache: Path) -> Path:
    """Train ``job`` on every sample of ``data`` unless its ``train.json`` is there; its last checkpoint."""
    from cmmi_bench.cli.model import show_training

    folder = out / "train" / job.name
    if job.model == "cmmi":
        epochs, planning_epochs = plan.epochs["cmmi perception"], plan.epochs["cmmi planning"]
        what = f"{epochs} perception and {planning_epochs} planning epoch(s)"
    else:
        epochs = planning_epochs = plan.epochs[job.model]
        what = f"{epochs} epoch(s)"
    if not (folder / "train.json").exists():
        stderr.print(f"[bold]train[/] {job.name}: {what}", highlight=False)
        options = TrainOptions(cache_dir=str(cache), lr_schedule=LRSchedule(plan.lr_schedule))
        trained = train_job(
            TrainJob(
                data,
                folder,
                model=job.model,
                ablation=job.ablation,
                epochs=epochs,
                planning_epochs=planning_epochs,
                seed=job.seed,
                split=None,
                options=options,
            )
        )
        show_training(trained)
    return folder / "checkpoints" / "last.pt"


def _run(
    name: str, model: str, ablation: str | None, seed: int, checkpoint: Path | None, data: Path, out: Path, cache: Path
) -> Path:
    """Predict the curated test scenes (``navtest``) unless the run's ``run.json`` is there; the run folder."""
    folder = out / "runs" / name
    if not (folder / "run.json").exists():
        job = RunJob(
            data,
            folder,
            model=model,
            ablation=ablation,
            checkpoint=checkpoint,
            seed=seed,
            split="navtest",
            navtest=True,
            cache_dir=cache,
        )
        run_job(job)
    return folder


def _score(name: str, pred: str, plans: Any, data: Path, out: Path) -> dict[str, float]:
    """PDMS (v1.1) and EPDMS (v2) of one run, in percent (from its reports, written once)."""
    scores: dict[str, float] = {}
    for version in NavsimVersion:
        folder = out / "eval" / f"{name}-navsim-{version.value}"
        if not (folder / "metrics.json").exists():
            evaluation.navsim_dataset(data, pred, plans, version).write(folder)
        report = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
        key = "pdms" if version is NavsimVersion.V1 else "epdms"
        scores[key] = float(report["summary"][key])
    return scores


def _plans(run: Path) -> dict[str, Any]:
    frame = read_predictions(run)
    poses = frame["trajectory"].to_numpy().reshape(len(frame), -1, 3)
    return dict(zip(frame["token"].to_list(), poses))


def _compute_seconds(out: Path) -> dict[str, float]:
    """Wall seconds of every training and run of the job, from their ``train.json`` / ``run.json``
    (so a resumed job still reports the work of earlier invocations)."""
    train = sum(json.loads(p.read_text(encoding="utf-8"))["seconds"] for p in out.glob("train/*/train.json"))
    runs = sum(json.loads(p.read_text(encoding="utf-8"))["timings"]["seconds"] for p in out.glob("runs/*/run.json"))
    return {"train_s": train, "run_s": runs}


def _spread(values: Sequence[float]) -> dict[str, Any]:
    """Mean, sample standard deviation (None for one value), min and max, in the values' units.

    Examples
    --------
    >>> _spread([1.0, 2.0, 3.0])
    {'n': 3, 'mean': 2.0, 'sd': 1.0, 'min': 1.0, 'max': 3.0, 'values': [1.0, 2.0, 3.0]}
    """
    return {
        "n": len(values),
        "mean": statistics.fmean(values),
        "sd": statistics.stdev(values) if len(values) > 1 else None,
        "min": min(values),
        "max": max(values),
        "values": list(values),
    }


def run_results(
    plan: ResultsPlan, out: Path, doc: Path | None = None, export_checkpoints: Path | None = None
) -> dict[str, Any]:
    """Train, run and score everything ``plan`` names under ``out``; write ``results.md`` and
    ``results.json`` there (and ``results.md`` to ``doc``); copy the first seed's last checkpoint
    of ``cmmi``, ``dfm`` and ``ego-mlp`` to ``export_checkpoints/<model>.pt`` (the checkpoints
    ``data_samples/`` ships). Returns the results document."""
    started = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    _check_plan(out, plan)
    train_data, test_data, cache = out / "data" / "train", out / "data" / "test", out / "cache"
    worlds = {
        "train": _world(train_data, plan.train_scenes, plan.train_seed, plan.image_size, val_fraction=0.0),
        "test": _world(test_data, plan.test_scenes, plan.test_seed, plan.image_size, val_fraction=1.0),
    }
    scores: dict[str, dict[str, float]] = {}  # run name -> {"pdms", "epdms"}
    baseline = _run("constant-velocity", "constant-velocity", None, 0, None, test_data, out, cache)
    scores["constant-velocity"] = _score("constant-velocity", str(baseline), _plans(baseline), test_data, out)
    tokens = list(_plans(baseline))
    expert = Dataset(test_data)
    scores["expert"] = _score(
        "expert", "expert", {t: expert.sample(t).ego_future.poses for t in tokens}, test_data, out
    )
    for job in jobs(plan):
        checkpoint = _train(job, plan, train_data, out, cache)
        run = _run(job.name, job.model, job.ablation, job.seed, checkpoint, test_data, out, cache)
        scores[job.name] = _score(job.name, str(run), _plans(run), test_data, out)
        if job.model == "cmmi" and job.ablation is None:
            for ablation in INFERENCE_ONLY:
                name = f"cmmi-{ablation}-s{job.seed}"
                run = _run(name, "cmmi", ablation, job.seed, checkpoint, test_data, out, cache)
                scores[name] = _score(name, str(run), _plans(run), test_data, out)
    results = _summarise(plan, worlds, scores, len(tokens), time.perf_counter() - started)
    results["compute"] = _compute_seconds(out)
    atomic.write_json(out / "results.json", results)
    text = results_markdown(results)
    atomic.write_text(out / "results.md", text)
    if doc is not None:
        atomic.write_text(doc, text)
    if export_checkpoints is not None:
        for path in export_first_seed(plan, out, export_checkpoints):
            stderr.print(f"wrote {path}", highlight=False)
    stdout.print(text, highlight=False, markup=False, soft_wrap=True)
    return results


def export_first_seed(plan: ResultsPlan, out: Path, target: Path) -> list[Path]:
    """Copy the last checkpoint of the first seed of ``cmmi``, ``dfm`` and ``ego-mlp`` under
    ``out`` to ``target/<model>.pt`` (atomically); the files written."""
    written = []
    for model in LEARNED:
        source = out / "train" / Job(model, None, plan.seeds[0]).name / "checkpoints" / "last.pt"
        atomic.write_bytes(target / f"{model}.pt", source.read_bytes())
        written.append(target / f"{model}.pt")
    return written


def _summarise(
    plan: ResultsPlan, worlds: dict[str, Any], scores: dict[str, dict[str, float]], scenes: int, seconds: float
) -> dict[str, Any]:
    def over_seeds(variant: str, seeds: Sequence[int]) -> dict[str, Any]:
        return {metric: _spread([scores[f"{variant}-s{s}"][metric] for s in seeds]) for metric in ("pdms", "epdms")}

    models = {m: over_seeds(m, plan.seeds) for m in LEARNED}
    ablation_seeds = plan.seeds[: plan.ablation_seeds]
    pdm_closed = worlds["test"]["pdms_on_kept"]["pdm_closed"]
    main: dict[str, dict[str, Any]] = {
        "constant-velocity": {k: _spread([v]) for k, v in scores["constant-velocity"].items()},
        "pdm-closed": {"pdms": _spread([pdm_closed]), "epdms": None},
        "expert": {k: _spread([v]) for k, v in scores["expert"].items()},
        **models,
    }
    cmmi = models["cmmi"]["pdms"]["mean"]
    targets = [
        _target("cmmi >= ego-mlp + 5 PDMS", cmmi - models["ego-mlp"]["pdms"]["mean"], 5.0),
        _target("cmmi >= constant velocity + 5 PDMS", cmmi - main["constant-velocity"]["pdms"]["mean"], 5.0),
        _target("cmmi > dfm", cmmi - models["dfm"]["pdms"]["mean"], 0.0, strict=True),
    ]
    ablations = []
    for table in (*TRAINED_ABLATION_TABLES, REFINE_TABLE):
        published = load_published(table)
        full = next(r for r in published if r.variant == "full")
        seeds = plan.seeds if table == REFINE_TABLE else ablation_seeds
        for row in published:
            if row.variant in (None, "full") or (table != REFINE_TABLE and row.variant not in plan.ablations):
                continue
            if not seeds:
                continue
            ours, base = over_seeds(f"cmmi-{row.variant}", seeds), over_seeds("cmmi", seeds)
            for metric in ("pdms", "epdms"):
                paper, paper_full = row.values.get(metric), full.values.get(metric)
                if paper is None or paper_full is None:
                    continue
                delta = ours[metric]["mean"] - base[metric]["mean"]
                paper_delta = float(paper) - float(paper_full)
                # the full model's range over every seed: a variant's mean inside it differs from the
                # full model by no more than the full model differs from itself across seeds
                full_range = models["cmmi"][metric]
                ablations.append(
                    {
                        "table": table,
                        "variant": row.variant,
                        "row": row.method,
                        "metric": metric,
                        "seeds": list(seeds),
                        "ours": ours[metric]["mean"],
                        "ours_full": base[metric]["mean"],
                        "delta": delta,
                        "paper": float(paper),
                        "paper_delta": paper_delta,
                        "sign_agrees": math.copysign(1.0, delta) == math.copysign(1.0, paper_delta)
                        if delta != 0 and paper_delta != 0
                        else delta == paper_delta,
                        "full_seed_range": [full_range["min"], full_range["max"]],
                        "beyond_full_seed_range": not full_range["min"] <= ours[metric]["mean"] <= full_range["max"],
                    }
                )
    no_refine = [scores[f"cmmi-no-refine-s{s}"]["pdms"] for s in plan.seeds]
    return {
        "plan": plan.to_json(),
        "machine": {"platform": platform.platform(), "processor": cpu_model(), "cores": os.cpu_count()},
        "seconds": seconds,
        "worlds": {
            k: {"counts": v["counts"]["all"], "pdms_on_kept": v["pdms_on_kept"], "generator": v["generator"]}
            for k, v in worlds.items()
        },
        "test_scenes": scenes,
        "main": main,
        "targets": targets,
        "ablations": ablations,
        "no_refine": _spread(no_refine),
        "runs": scores,
    }


def _target(name: str, margin: float, needed: float, *, strict: bool = False) -> dict[str, Any]:
    return {"target": name, "margin": margin, "met": margin > needed if strict else margin >= needed}


def _fmt(s: dict[str, Any] | None) -> str:
    if s is None:
        return "–"
    if s["n"] == 1:
        return f"{s['mean']:.2f}"
    return f"{s['mean']:.2f} ± {s['sd']:.2f} ({s['min']:.2f} … {s['max']:.2f})"


def results_markdown(results: dict[str, Any]) -> str:
    """``results.md``: the setup, the main comparison, the targets and the ablations against the paper."""
    plan, worlds = results["plan"], results["worlds"]
    train, test = worlds["train"], worlds["test"]
    lines = [
        "# Measured learning on the curated synthetic benchmark",
        "",
        f"Written by `cmmi-bench results` on {results['machine']['processor']} ({results['machine']['cores']} cores, "
        f"{results['machine']['platform']}): its trainings took {results['compute']['train_s'] / 60:.0f} min and "
        f"its runs {results['compute']['run_s'] / 60:.0f} min of wall time in all (their train.json / run.json), "
        f"the last invocation {results['seconds'] / 60:.0f} min. Every number below was measured by the job.",
        "",
        "## Setup",
        "",
        f"- Training world: `convert synthetic --scenes {plan['train_scenes']} --seed {plan['train_seed']}` "
        f"(generator {train['generator']}, {plan['image_size']} px camera), curated as NAVSIM curates navtrain: "
        f"{train['counts']['kept']} of {train['counts']['scenes']} NAVSIM scenes kept; the models train on every "
        "sample of it (the kept scenes and their context frames).",
        f"- Test world: `--scenes {plan['test_scenes']} --seed {plan['test_seed']}`, never seen in training: "
        f"{test['counts']['kept']} of {test['counts']['scenes']} NAVSIM scenes kept "
        f"({test['counts']['dropped_trivial']} trivial for constant velocity, "
        f"{test['counts']['dropped_expert_fails']} where the logged expert scores "
        f"below 0.8); {results['test_scenes']} scored.",
        f"- Epochs: {', '.join(f'{m} {e}' for m, e in plan['epochs'].items())}, {plan['lr_schedule']} learning "
        "rate over each stage (`tiny` preset, CPU); "
        f"seeds {', '.join(map(str, plan['seeds']))} for the main models, "
        + (
            f"the first {plan['ablation_seeds']} for each trained ablation"
            if plan["ablation_seeds"]
            else "no trained ablation"
        )
        + "; POTR's ablations run on every `cmmi` checkpoint.",
        "- NAVSIM v1.1 PDMS and v2 EPDMS from this toolkit's scorer (equal to navsim's own, token by token, on its "
        "official metric caches); mean ± sample standard deviation over seeds (min … max).",
        "",
        "## Main comparison",
        "",
        "| planner | seeds | PDMS (v1.1) | EPDMS (v2) |",
        "|---|---|---|---|",
    ]
    names = {
        "constant-velocity": "constant velocity",
        "pdm-closed": "PDM-Closed (privileged)",
        "expert": "logged expert",
        "ego-mlp": "ego-mlp",
        "dfm": "dfm (WAM-Flow-style)",
        "cmmi": "cmmi",
    }
    for key, label in names.items():
        row = results["main"][key]
        lines.append(f"| {label} | {row['pdms']['n']} | {_fmt(row['pdms'])} | {_fmt(row['epdms'])} |")
    lines += ["", "Targets:", ""]
    for t in results["targets"]:
        lines.append(f"- {t['target']}: margin {t['margin']:+.2f} PDMS, **{'met' if t['met'] else 'not met'}**")
    lines += [
        "",
        f"`cmmi` without POTR (`no-refine`, the last denoising state): {_fmt(results['no_refine'])} PDMS.",
        "",
        "## Ablations against the paper",
        "",
        "Our change is the variant's mean minus the full `cmmi`'s mean over the same seeds; the paper's is its "
        "row minus its full model's row. A sign that disagrees with the paper is marked **disagrees**. "
        "`beyond seeds` says whether the variant's mean lies outside the full `cmmi`'s range over all its seeds "
        "(min … max, the last column): inside it, the variant differs from the full model by no more than the full "
        "model differs from itself from one seed to another, whatever the sign.",
        "",
        "| table | variant | metric | seeds | ours | ours − full | paper | paper − full | sign | beyond seeds "
        "| full's seed range |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in results["ablations"]:
        low, high = a["full_seed_range"]
        lines.append(
            f"| {a['table']} | {a['variant']} | {a['metric'].upper()} | {len(a['seeds'])} | {a['ours']:.2f} | "
            f"{a['delta']:+.2f} | {a['paper']:.1f} | {a['paper_delta']:+.1f} | "
            f"{'agrees' if a['sign_agrees'] else '**disagrees**'} | "
            f"{'yes' if a['beyond_full_seed_range'] else 'no'} | {low:.2f} … {high:.2f} |"
        )
    return "\n".join(lines) + "\n"
