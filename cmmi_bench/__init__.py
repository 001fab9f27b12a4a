"""cmmi-bench: run, measure and compare VLA-based end-to-end driving systems.

The package is layered; each subpackage imports only the ones below it (the import-linter
contracts in ``pyproject.toml`` enforce it):

- :mod:`cmmi_bench.cli`: the ``cmmi-bench`` command, on top of everything.
- :mod:`cmmi_bench.bench`: the benchmark suite (from the repository's ``bench/``).
- :mod:`cmmi_bench.evaluation`: one function per evaluation protocol, inputs in, a metric report out.
- :mod:`cmmi_bench.paper`: the paper's tables and figures, published next to measured.
- :mod:`cmmi_bench.render`: scene pictures, charts and MCAP export.
- :mod:`cmmi_bench.models`: CMMI, its ablations and the baselines; training and inference.
- :mod:`cmmi_bench.synth`: the synthetic driving world and its adapter.
- :mod:`cmmi_bench.adapters` (the repository's ``adapters/``) and :mod:`cmmi_bench.metrics`
  (``metrics/``): dataset adapters and the devkit-exact metrics, independent of each other.
- :mod:`cmmi_bench.sensors`: image and point-cloud codecs.
- :mod:`cmmi_bench.core`: the sample schema, the dataset store, geometry, run formats and the
  infrastructure everything else stands on.
"""

from typing import Any

__all__ = ["__version__"]


def __getattr__(name: str) -> Any:
    """``__version__``, read from the installed metadata on first use (:pep:`562`): importlib.metadata
    costs every command's start-up, and only the files that record provenance need it."""
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("cmmi-bench")
    except PackageNotFoundError:  # running from a source tree that was never installed
        value = "0.0.0+unknown"
    globals()["__version__"] = value
    return value
