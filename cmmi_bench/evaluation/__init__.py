"""The evaluation protocols as a library: inputs in, a :class:`~cmmi_bench.core.metric_report.MetricReport` out.

Each function runs one protocol end to end (reading its inputs, scoring with the devkit-exact
metric of :mod:`cmmi_bench.metrics`) and returns an :class:`Evaluation`: the report that
becomes ``metrics.json``, its per-sample table and the metric's own result object.
``Evaluation.write(out)`` writes them as ``cmmi-bench eval ...`` does; the CLI only parses its
options, calls these functions and prints.

Examples
--------
>>> from pathlib import Path
>>> import cmmi_bench
>>> data = Path(cmmi_bench.__file__).resolve().parents[1] / "data_samples" / "synthetic"
>>> evaluation = nuscenes_open_loop(Convention.UNIAD, data=data)
>>> evaluation.report.protocol, evaluation.report.inputs["pred"]
('nuscenes-open-loop', 'expert (logged ego future)')
>>> evaluation.report.summary["l2_avg"]
0.0
"""

from cmmi_bench.evaluation.av2 import av2_detection
from cmmi_bench.evaluation.bench2drive import bench2drive
from cmmi_bench.evaluation.bev_segmentation import bev_segmentation
from cmmi_bench.evaluation.navsim import navsim_dataset, navsim_metric_cache, navsim_score_csv
from cmmi_bench.evaluation.nuscenes import nuscenes_detection, nuscenes_open_loop
from cmmi_bench.evaluation.result import Evaluation
from cmmi_bench.metrics.open_loop import Convention

__all__ = [
    "Convention",
    "Evaluation",
    "av2_detection",
    "bench2drive",
    "bev_segmentation",
    "navsim_dataset",
    "navsim_metric_cache",
    "navsim_score_csv",
    "nuscenes_detection",
    "nuscenes_open_loop",
]
