"""Every model and ablation variant: its configuration and the paper table row it produces.

A variant is a function of a base configuration (``tiny`` or ``paper`` preset) that changes
exactly the fields its name says; :data:`ABLATIONS` lists those fields, and the tests check
that each variant's config differs from the full model in those fields and no others.

Paper tables are named by their LaTeX label without ``table_`` (``navsim-v1``,
``abl-manner``, ...) as ``cmmi-bench table`` names them, figures by their LaTeX label (``fig-abl-opt``,
``fig-abl-speed``); rows by the label the paper prints. The VLA-backbone table (``abl-backbone``) is claimed by no
variant: its rows are runs of the full ``cmmi`` trained with ``--backbone janus-1.5b`` / ``qwen2.5-3b`` / ``llava-7b``,
matched on the backbone ``run.json`` records (``options.config.backbone``). Baselines the paper does not list
(constant velocity, the ego-status MLP) produce no paper row; their measured rows are
extra rows of the NAVSIM tables.

Examples
--------
>>> spec = resolve("cmmi", "no-dcmt")
>>> spec.rows
(TableRow(table='abl-manner', row='w/o DCMT'),)
>>> spec.config(preset_name="tiny").prompts.value
'direct'
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

from cmmi_bench.models.config import CameraLidarFusion, ModelConfig, Planner, PromptInteraction, preset


@dataclass(frozen=True)
class TableRow:
    """A row of a paper table: ``table`` (LaTeX label without ``table_``) and ``row`` label."""

    table: str
    row: str


@dataclass(frozen=True)
class Ablation:
    """An ablation: the fields it changes (name -> value) and the paper rows it produces."""

    name: str
    changes: dict[str, Any]
    rows: tuple[TableRow, ...]
    summary: str


#: Every ``--ablation`` of ``cmmi``; ``changes`` is exactly what the variant sets.
ABLATIONS: dict[str, Ablation] = {
    a.name: a
    for a in (
        Ablation(
            "bevfusion",
            {"fusion": CameraLidarFusion.bevfusion},
            (TableRow("abl-manner", "BEVFusion"),),
            "BEVFusion's fusion instead of AGOT: LSS camera-to-BEV lift splatted on the LiDAR BEV grid, then its "
            "ConvFuser",
        ),
        Ablation(
            "lidar-only",
            {"use_camera": False, "fusion": CameraLidarFusion.none},
            (TableRow("abl-manner", "LiDAR-only counterpart"),),
            "no camera (so no camera-LiDAR AGOT); DCMT on the BEV and text tokens",
        ),
        Ablation(
            "no-dcmt",
            {"prompts": PromptInteraction.direct},
            (TableRow("abl-manner", "w/o DCMT"),),
            "prompt AGOT on the untransformed tokens (no shared flow, no L_unf, no L_consist)",
        ),
        Ablation(
            "no-prompts",
            {"prompts": PromptInteraction.none},
            (TableRow("abl-manner", "w/o prompts interaction"),),
            "no prompt interaction (text tokens reach only the planner)",
        ),
        Ablation("no-reg", {"reg_weight": 0.0}, (TableRow("abl-interaction", "w/o L_reg"),), "AGOT without L_reg"),
        Ablation("no-ot-loss", {"ot_weight": 0.0}, (TableRow("abl-interaction", "w/o L_ot"),), "AGOT without L_ot"),
        Ablation("no-unf", {"unf_weight": 0.0}, (TableRow("abl-interaction", "w/o L_unf"),), "DCMT without L_unf"),
        Ablation(
            "no-consist",
            {"consist_weight": 0.0},
            (TableRow("abl-interaction", "w/o L_consist"),),
            "DCMT without L_consist",
        ),
        Ablation(
            "match-only",
            {"diversity_weight": 0.0, "consistency_weight": 0.0},
            (TableRow("abl-plan-loss", "L_match"),),
            "L_plan = match only",
        ),
        Ablation(
            "match-diversity",
            {"consistency_weight": 0.0},
            (TableRow("abl-plan-loss", "L_match + L_diversity"),),
            "L_plan = match - diversity",
        ),
        Ablation(
            "no-prior", {"refine_prior": False}, (TableRow("abl-refine", "w/o Prior"),), "POTR without Gamma_prior"
        ),
        Ablation(
            "no-drcm",
            {"refine_drcm": False},
            (TableRow("abl-refine", "w/o DRCM"),),
            "POTR without the detection risk cost map",
        ),
        Ablation(
            "no-srcm",
            {"refine_srcm": False},
            (TableRow("abl-refine", "w/o SRCM"),),
            "POTR without the semantic risk cost map",
        ),
        Ablation(
            "no-smooth", {"refine_smooth": False}, (TableRow("abl-refine", "w/o Smooth"),), "POTR without Gamma_smooth"
        ),
        Ablation(
            "no-refine",
            {"refine": False},
            (TableRow("fig-abl-opt", "w/o optimization"),),
            "no POTR: the last denoising state is the plan",
        ),
    )
}


#: Ablations that change inference only (POTR switches): they may run a full model's checkpoint.
INFERENCE_ONLY = tuple(name for name, a in ABLATIONS.items() if all(k.startswith("refine") for k in a.changes))


#: Models: name -> (changes to the preset, paper rows, summary).
MODELS: dict[str, tuple[dict[str, Any], tuple[TableRow, ...], str]] = {
    "cmmi": (
        {},
        (
            TableRow("navsim-v1", "Ours"),
            TableRow("navsim-v2", "Ours"),
            TableRow("abl-manner", "Ours"),
            TableRow("abl-interaction", "Ours"),
            TableRow("abl-plan-loss", "Ours (L_match + L_diversity + L_cons.)"),
            TableRow("abl-refine", "Ours"),
        ),
        "CMMI: AGOT + DCMT + perception heads + DFM multi-trajectory planner + POTR",
    ),
    "dfm": (
        {"use_lidar": False, "fusion": CameraLidarFusion.none, "prompts": PromptInteraction.none, "refine": False},
        (TableRow("navsim-v1", "WAM-Flow"), TableRow("fig-abl-speed", "WAM-Flow")),
        "WAM-Flow-style single-camera DFM planner (no LiDAR, AGOT, DCMT, POTR)",
    ),
    "ego-mlp": (
        {
            "use_camera": False,
            "use_lidar": False,
            "fusion": CameraLidarFusion.none,
            "prompts": PromptInteraction.none,
            "planner": Planner.ego_mlp,
            "refine": False,
        },
        (),
        "MLP from the ego status (velocity, acceleration, command); not in the paper",
    ),
    "constant-velocity": (
        {
            "use_camera": False,
            "use_lidar": False,
            "fusion": CameraLidarFusion.none,
            "prompts": PromptInteraction.none,
            "planner": Planner.constant_velocity,
            "refine": False,
        },
        (),
        "keeps the current velocity; no training; not in the paper",
    ),
}


@dataclass(frozen=True)
class ModelSpec:
    """A resolved ``--model`` / ``--ablation`` pair."""

    model: str
    ablation: str | None
    rows: tuple[TableRow, ...]
    summary: str
    changes: dict[str, Any]

    @property
    def variant(self) -> str:
        return self.ablation or "full"

    def config(self, preset_name: str = "tiny", base: ModelConfig | None = None, **overrides: Any) -> ModelConfig:
        """The configuration: ``base`` (or the preset) with the model's and ablation's changes, then
        ``overrides`` (``None`` values ignored). ``steps`` here changes K and the speed-figure row only."""
        cfg = replace(preset(preset_name) if base is None else base, **self.changes)
        return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def resolve(model: str, ablation: str | None = None) -> ModelSpec:
    """The spec of ``model`` with an optional ``ablation`` (only ``cmmi`` has ablations)."""
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r} ({', '.join(MODELS)})")
    changes, rows, summary = MODELS[model]
    if ablation is None or ablation == "full":
        return ModelSpec(model, None, rows, summary, dict(changes))
    if model != "cmmi":
        raise ValueError(f"--ablation applies to cmmi only, not {model!r}")
    if ablation not in ABLATIONS:
        raise ValueError(f"unknown ablation {ablation!r} ({', '.join(ABLATIONS)})")
    a = ABLATIONS[ablation]
    return ModelSpec(model, ablation, a.rows, a.summary, {**changes, **a.changes})


def steps_row(model: str, steps: int) -> TableRow | None:
    """The performance-speed figure's row for ``--steps K`` (cmmi and dfm)."""
    if model == "cmmi":
        return TableRow("fig-abl-speed", f"Ours ({steps} steps)")
    if model == "dfm":
        return TableRow("fig-abl-speed", f"WAM-Flow ({steps} steps)")
    return None


def all_specs() -> list[ModelSpec]:
    """Every model, then every ablation of ``cmmi``."""
    return [resolve(m) for m in MODELS] + [resolve("cmmi", a) for a in ABLATIONS]
