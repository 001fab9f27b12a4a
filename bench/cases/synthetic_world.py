"""``convert synthetic`` throughput: 100 scenes of 20 s with sensors, 2 workers (the synthetic world's target).

Reports samples/s and the dataset's size; the target is the whole 100-scene world in under
a minute on 2 cores (10 scenes of 6 s with ``--quick``, where the target is scaled by the
number of keyframes).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from cmmi_bench.bench.harness import Case, CaseResult, repeats, time_call
from cmmi_bench.synth.adapter import generate_dataset
from cmmi_bench.synth.world import SynthConfig

TARGET_S_FULL = 60.0
FULL_SCENES, FULL_DURATION_S = 100, 20.0


def run(quick: bool) -> CaseResult:
    scenes, duration = (10, 6.0) if quick else (FULL_SCENES, FULL_DURATION_S)
    target_s = TARGET_S_FULL * (scenes * duration) / (FULL_SCENES * FULL_DURATION_S)
    out = Path(tempfile.mkdtemp(prefix="bench-synthetic-")) / "dataset"
    try:
        timing, manifest = time_call(
            lambda: generate_dataset(out, scenes, 0, SynthConfig(duration_s=duration), workers=2, progress=False),
            repeats(quick),
            before=lambda: shutil.rmtree(out, ignore_errors=True),
        )
        size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)
    samples = manifest.counts["samples"]
    return CaseResult(
        name="synthetic-world",
        description="convert synthetic (roads, traffic, expert, camera + LiDAR), 2 workers",
        size=f"{scenes} scenes x {duration:g} s = {samples} samples",
        ours=timing,
        target=f"<= {target_s:.1f} s ({TARGET_S_FULL:g} s for {FULL_SCENES} x {FULL_DURATION_S:g} s)",
        met=timing.median_s <= target_s,
        details={
            "samples_per_s": round(samples / timing.median_s, 2),
            "dataset_mb": round(size_mb, 1),
            "boxes": manifest.counts["boxes"],
        },
    )


CASE = Case("synthetic-world", "synthetic world generation throughput", "100 x 20 s in 60 s", run)
