"""Adapter throughput: samples/s and peak traced memory of each adapter on the real samples.

Each adapter converts its source from ``../shared/real/`` with the shared conversion driver
(one worker, Parquet writes and checksums included); the MCAP reader reads back an MCAP that
``export-mcap`` writes from ``data_samples/synthetic``. The sources are small (1 to 156
keyframes), so the numbers include each adapter's fixed start-up cost; ``--quick`` runs the
same inputs. NAVSIM has no real sample here and is not measured. There is no anchor: the
official devkits do not convert into this schema.
"""

from __future__ import annotations

import shutil
import tempfile
import tracemalloc
from collections.abc import Callable
from pathlib import Path

from cmmi_bench.adapters.av2 import AV2Adapter
from cmmi_bench.adapters.mcap import McapAdapter
from cmmi_bench.adapters.nuscenes import NuScenesAdapter
from cmmi_bench.adapters.nuscenes_infos import NuScenesInfosAdapter
from cmmi_bench.bench.harness import REPO, Case, CaseResult, Timing, repeats, time_call
from cmmi_bench.core.adapter import Adapter
from cmmi_bench.core.conversion import convert
from cmmi_bench.render.mcap_export import export_mcap

REAL = REPO.parent / "shared" / "real"
AV2_LOG = REAL / "argoverse2" / "sensor" / "val" / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def _sources(work: Path) -> dict[str, Callable[[], Adapter]]:
    synthetic_mcap = work / "synthetic.mcap"
    export_mcap(REPO / "data_samples" / "synthetic", synthetic_mcap, progress=False)
    return {
        "nuscenes (Lyft tables)": lambda: NuScenesAdapter(
            REAL / "lyft_nuscenes_schema", flavour="lyft", check_files=False
        ),
        "nuscenes-infos (v1.1 keyframe)": lambda: NuScenesInfosAdapter(
            REAL / "nuscenes_keyframe" / "n015-2018-07-24-11-22-45+0800.pkl"
        ),
        "av2 (real val log)": lambda: AV2Adapter(AV2_LOG),
        "mcap (export of data_samples)": lambda: McapAdapter(synthetic_mcap),
    }


def run(quick: bool) -> CaseResult:
    work = Path(tempfile.mkdtemp(prefix="bench-adapters-"))
    repeat = repeats(quick)
    rows: dict[str, dict[str, float]] = {}
    timings: list[Timing] = []
    try:
        for name, make in _sources(work).items():
            out = work / f"timed-{len(rows)}"
            timing, manifest = time_call(
                lambda: convert(make(), out, progress=False),
                repeat,
                before=lambda: shutil.rmtree(out, ignore_errors=True),
            )
            # memory in a second, traced run: tracemalloc slows Python code several-fold
            tracemalloc.start()
            convert(make(), work / f"traced-{len(rows)}", progress=False)
            peak = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()
            timings.append(timing)
            samples = manifest.counts["samples"]
            rows[name] = {
                "samples": samples,
                **timing.summary(),
                "samples_per_s": round(samples / timing.median_s, 1),
                "peak_traced_mb": round(peak, 1),
            }
    finally:
        shutil.rmtree(work, ignore_errors=True)
    # run i of the whole is every adapter's run i: one conversion of each source
    total = Timing(tuple(sum(runs) for runs in zip(*(t.wall_s for t in timings))))
    return CaseResult(
        name="adapters",
        description="convert throughput per adapter (conversion driver, 1 worker)",
        size=", ".join(f"{name}: {r['samples']:.0f} samples" for name, r in rows.items()),
        ours=total,
        target="samples/s and peak MB reported",
        met=None,
        details=rows,
    )


CASE = Case("adapters", "adapter throughput on the real samples", "samples/s and peak MB reported", run)
