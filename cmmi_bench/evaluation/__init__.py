"""The evaluation protocols as a library: inputs in, a :class:`~cmmi_bench.core.metric_report.MetricReport` out.

Each function runs one protocol end to end (reading its inputs, scoring with the devkit-exact
metric of :mod:`cmmi_bench.metrics`) and returns an :class:`Evaluation`: the report that
becomes ``metrics.json``, its per-sample table and the metric's own result object.
``Evaluation.write(out)`` writes them as ``cmmi-bench eval ...`` does; the CLI only parses its
options, calls these functions and prints.

The functions are imported on first use (:pep:`562`): a protocol loads its own metric only,
so that ``cmmi-bench eval navsim-scores`` never loads the NAVSIM scorer, nor
``eval nuscenes-det`` OpenCV. Import them from this package (``from cmmi_bench.evaluation import
bench2drive``); no module of the package is named like a function.

Examples
--------
>>> from pathlib import Path
>>> import cmmi_bench
>>> from cmmi_bench.evaluation import Convention, nuscenes_open_loop
>>> data = Path(cmmi_bench.__file__).resolve().parents[1] / "data_samples" / "synthetic"
>>> evaluation = nuscenes_open_loop(Convention.UNIAD, data=data)
>>> evaluation.report.protocol, evaluation.report.inputs["pred"]
('nuscenes-open-loop', 'expert (logged ego future)')
>>> evaluation.report.summary["l2_avg"]
0.0
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics.protocols import Convention

if TYPE_CHECKING:  # what __getattr__ binds, for type checkers (redundant aliases: re-exports)
    from cmmi_bench.evaluation.av2 import av2_detection as av2_detection
    from cmmi_bench.evaluation.closed_loop import bench2drive as bench2drive
    from cmmi_bench.evaluation.navsim import navsim_dataset as navsim_dataset
    from cmmi_bench.evaluation.navsim import navsim_metric_cache as navsim_metric_cache
    from cmmi_bench.evaluation.navsim_csv import navsim_score_csv as navsim_score_csv
    from cmmi_bench.evaluation.nuscenes import nuscenes_detection as nuscenes_detection
    from cmmi_bench.evaluation.open_loop import nuscenes_open_loop as nuscenes_open_loop
    from cmmi_bench.evaluation.segmentation import bev_segmentation as bev_segmentation

#: function name -> the module (under this package) that defines it.
_LAZY = {
    "av2_detection": "av2",
    "bench2drive": "closed_loop",
    "bev_segmentation": "segmentation",
    "navsim_dataset": "navsim",
    "navsim_metric_cache": "navsim",
    "navsim_score_csv": "navsim_csv",
    "nuscenes_detection": "nuscenes",
    "nuscenes_open_loop": "open_loop",
}

__all__ = ["Convention", "Evaluation", *_LAZY]


def __getattr__(name: str) -> Any:
    """Import the module of protocol function ``name`` and bind the function here (:pep:`562`)."""
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    function = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    globals()[name] = function
    return function


def __dir__() -> list[str]:
    return sorted(__all__)
