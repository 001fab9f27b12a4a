"""``run`` throughput: samples/s of ``cmmi`` and ``dfm`` at 1..5 denoising steps in one process,
and the cost of POTR per sample.

Both models are the ``tiny`` preset with seeded random weights (throughput does not depend on
training), in eval mode, on the 60 keyframes of ``data_samples/synthetic`` (16 with
``--quick``) in batches of 8; data loading is excluded. Each setting is timed over all the
batches (:func:`~cmmi_bench.bench.harness.time_call`) and its throughput is from the median.
POTR's cost is the time of ``cmmi`` at K = 5 minus that of the same weights with refinement
off. There is no anchor: the paper's own figure reports 11.5 samples/s at 1 step and 3.0 at 5
steps for CMMI on its GPU setup.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch

from cmmi_bench.bench.harness import REPO, Case, CaseResult, repeats, time_call
from cmmi_bench.models.cmmi import CMMIModel
from cmmi_bench.models.data import DrivingDataset, collate
from cmmi_bench.models.registry import resolve

BATCH = 8


def _predict_all(model: CMMIModel, batches: list[dict[str, Any]], steps: int) -> None:
    """Predict every batch at ``steps`` denoising steps (the same seeded generator each call)."""
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for batch in batches:
            model.predict(batch, steps=steps, generator=generator)


def run(quick: bool) -> CaseResult:
    torch.manual_seed(0)
    repeat = repeats(quick)
    models = {name: CMMIModel(resolve(name).config(preset_name="tiny")).eval() for name in ("cmmi", "dfm")}
    dataset = DrivingDataset(REPO / "data_samples" / "synthetic", models["cmmi"].config, limit=16 if quick else None)
    items = [dataset[i] for i in range(len(dataset))]
    batches = [collate(items[i : i + BATCH]) for i in range(0, len(items), BATCH)]
    cmmi = models["cmmi"]
    plain = CMMIModel(replace(cmmi.config, refine=False)).eval()
    plain.load_state_dict(cmmi.state_dict())
    timings = {
        f"{name}_steps{k}": time_call(lambda: _predict_all(model, batches, k), repeat)[
            0
        ]  # called at once: no late binding
        for k in range(1, 6)
        for name, model in models.items()
    }
    timings["cmmi_no_refine_steps5"] = time_call(lambda: _predict_all(plain, batches, 5), repeat)[0]
    rates = {key: round(len(items) / t.median_s, 2) for key, t in timings.items() if key != "cmmi_no_refine_steps5"}
    potr_s = (timings["cmmi_steps5"].median_s - timings["cmmi_no_refine_steps5"].median_s) / len(items)
    return CaseResult(
        name="model-run",
        description="model inference throughput (tiny preset, random weights)",
        size=f"{len(items)} samples, batches of {BATCH}",
        ours=timings["cmmi_steps5"],
        target="samples/s reported; CMMI overhead over dfm",
        met=None,
        details={
            **{f"{key} samples/s": rate for key, rate in rates.items()},
            "potr_s_per_sample_k5": round(potr_s, 4),
            "cmmi_over_dfm_k5": round(timings["cmmi_steps5"].median_s / timings["dfm_steps5"].median_s, 2),
            "torch_threads": torch.get_num_threads(),
        },
    )


CASE = Case("model-run", "cmmi and dfm inference throughput, steps 1..5", "samples/s reported", run)
