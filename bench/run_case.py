"""``python -m cmmi_bench.bench.run_case NAME [--quick]``: run one case and print its result as one JSON line."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

from cmmi_bench.bench.cases import load_case
from cmmi_bench.bench.harness import peak_mb


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("name")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    result = load_case(args.name).run(args.quick)
    print(json.dumps(replace(result, peak_mb=round(peak_mb(), 1)).to_json()))


if __name__ == "__main__":
    main()
