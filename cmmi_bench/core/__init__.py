"""The ground floor: what every other layer stands on, importing nothing of the package above it.

Data: the sample schema (:mod:`~cmmi_bench.core.schema`), its Arrow tables
(:mod:`~cmmi_bench.core.tables`), the dataset store (:mod:`~cmmi_bench.core.store`), the label
taxonomy, geometry, vehicle parameters, BEV rasterisation and scene selection. Run formats:
predictions and runs (:mod:`~cmmi_bench.core.predictions`) and metric reports
(:mod:`~cmmi_bench.core.metric_report`). Conversion: the adapter interface
(:mod:`~cmmi_bench.core.adapter`) and the driver that runs one (:mod:`~cmmi_bench.core.conversion`).
Infrastructure: errors, atomic writes, restricted unpickling, provenance, executors, consoles,
array helpers (:mod:`~cmmi_bench.core.arrays`).
"""
