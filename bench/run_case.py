"""``python -m cmmi_bench.bench.run_case NAME --threads N [--quick]``: run one case and print its result as one JSON
line."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace

from cmmi_bench.bench.harness import peak_mb, pin_threads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("name")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, required=True)
    args = parser.parse_args()
    pin_threads(args.threads)  # before the case module loads numpy or torch
    from cmmi_bench.bench.cases import load_case

    case = load_case(args.name)
    pin_threads(args.threads)  # again for torch, if the case module loaded it
    result = case.run(args.quick)
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != args.threads:  # the count stated must be the count that ran
        raise RuntimeError(
            f"case {args.name!r} ran torch with {torch.get_num_threads()} threads, not the {args.threads} pinned"
        )
    print(json.dumps(replace(result, peak_mb=round(peak_mb(), 1), threads=args.threads).to_json()))


if __name__ == "__main__":
    main()
