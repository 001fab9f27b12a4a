"""``run`` throughput: samples/s of ``cmmi`` and ``dfm`` at 1..5 denoising steps in one process,
and the cost of POTR per sample.

Both models are the ``tiny`` preset with seeded random weights (throughput does not depend on
training), in eval mode, on the 60 keyframes of ``data_samples/synthetic`` (16 with
``--quick``) in batches of 8; data loading is excluded. POTR's cost is the time of ``cmmi``
at K = 5 minus that of the same weights with refinement off. There is no anchor: the paper's
own figure reports 11.5 samples/s at 1 step and 3.0 at 5 steps for CMMI on its GPU setup.
"""

from __future__ import annotations

import time
from dataclasses import replace

import torch

from cmmi_bench.bench.harness import REPO, Case, CaseResult
from cmmi_bench.models.cmmi import CMMIModel
from cmmi_bench.models.data import DrivingDataset, collate
from cmmi_bench.models.registry import resolve

BATCH = 8


def _throughput(model: CMMIModel, batches: list[dict], steps: int) -> float:
    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    n = 0
    with torch.no_grad():
        for batch in batches:
            model.predict(batch, steps=steps, generator=generator)
            n += len(batch["token"])
    return n / (time.perf_counter() - start)


def run(quick: bool) -> CaseResult:
    torch.manual_seed(0)
    models = {name: CMMIModel(resolve(name).config(preset_name="tiny")).eval() for name in ("cmmi", "dfm")}
    dataset = DrivingDataset(REPO / "data_samples" / "synthetic", models["cmmi"].config, limit=16 if quick else None)
    items = [dataset[i] for i in range(len(dataset))]
    batches = [collate(items[i : i + BATCH]) for i in range(0, len(items), BATCH)]
    _throughput(models["cmmi"], batches[:1], 1)  # warm-up
    rates = {f"{name}_steps{k}": round(_throughput(model, batches, k), 2) for k in range(1, 6) for name, model in models.items()}
    cmmi = models["cmmi"]
    plain = CMMIModel(replace(cmmi.config, refine=False)).eval()
    plain.load_state_dict(cmmi.state_dict())
    with_potr, without = 1.0 / _throughput(cmmi, batches, 5), 1.0 / _throughput(plain, batches, 5)
    return CaseResult(
        name="model-run",
        description="model inference throughput (tiny preset, random weights)",
        size=f"{len(items)} samples, batches of {BATCH}, {torch.get_num_threads()} torch threads",
        ours_s=len(items) / rates["cmmi_steps5"],
        target="samples/s reported; CMMI overhead over dfm",
        met=None,
        details={**rates, "potr_s_per_sample_k5": round(with_potr - without, 4),
                 "cmmi_over_dfm_k5": round(rates["dfm_steps5"] / rates["cmmi_steps5"], 2)},
    )


CASE = Case("model-run", "cmmi and dfm inference throughput, steps 1..5", "samples/s reported", run)
