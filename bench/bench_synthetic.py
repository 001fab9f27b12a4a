"""Time ``cmmi-bench convert synthetic``: 100 scenes of 20 s, sensors on, the default config.

The target (issue #3) is under a minute on 2 CPU cores. Run from the repository root::

    .venv/bin/python bench/bench_synthetic.py --scenes 100 --workers 2

It prints one line with the wall time, the per-scene time and the dataset size; the output
folder is a temporary one unless ``--out`` is given.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from cmmi_bench.adapters.synthetic import generate_dataset
from cmmi_bench.synth.world import SynthConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--duration", type=float, default=20.0, help="scene length, seconds")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-sensors", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="keep the dataset here (default: a temporary folder)")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench-synthetic-"))
    config = SynthConfig(duration_s=args.duration, sensors=not args.no_sensors)
    start = time.perf_counter()
    manifest = generate_dataset(out, args.scenes, args.seed, config, workers=args.workers, progress=False)
    elapsed = time.perf_counter() - start
    size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    print(
        f"{args.scenes} scenes x {args.duration:g} s, {args.workers} workers, sensors {'off' if args.no_sensors else 'on'}: "
        f"{elapsed:.1f} s ({elapsed / args.scenes:.2f} s/scene), {manifest.counts['samples']} samples, {size_mb:.0f} MB"
    )
    if args.out is None:
        shutil.rmtree(out)


if __name__ == "__main__":
    main()
