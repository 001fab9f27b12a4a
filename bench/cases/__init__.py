"""The registered benchmark cases, one module per case, loaded lazily by name."""

from __future__ import annotations

import importlib

from cmmi_bench.bench.harness import Case

#: case name -> module under ``cmmi_bench.bench.cases`` that defines ``CASE`` (``module:NAME``: the module's
#: ``NAME``, for a module of several cases), in the report's order.
CASE_MODULES: dict[str, str] = {
    "nuscenes-det": "nuscenes_detection",
    "av2-det": "av2_detection",
    "navsim": "navsim_scorer",
    "navsim-cache-v1": "navsim_metric_cache:CASE_V1",
    "navsim-cache-v2": "navsim_metric_cache:CASE_V2",
    "box-collision": "box_collision",
    "sinkhorn": "sinkhorn",
    "refine": "refine",
    "bev-seg-memory": "bev_segmentation",
    "synthetic-world": "synthetic_world",
    "adapters": "adapters",
    "model-run": "model_run",
    "large-dataset": "large_dataset",
    "train-loader": "train_loader",
    "gpu-train": "gpu_train",
    "cli-startup": "cli_startup",
}


def load_case(name: str) -> Case:
    """The :class:`Case` called ``name``; an unknown name lists the known ones."""
    if name not in CASE_MODULES:
        raise KeyError(f"unknown benchmark case {name!r}; known: {', '.join(CASE_MODULES)}")
    module, _, attribute = CASE_MODULES[name].partition(":")
    case: Case = getattr(importlib.import_module(f"cmmi_bench.bench.cases.{module}"), attribute or "CASE")
    return case
