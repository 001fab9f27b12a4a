"""cmmi-bench: run, measure and compare VLA-based end-to-end driving systems.

The core package holds the sample schema (:mod:`cmmi_bench.schema`), the dataset store
(:mod:`cmmi_bench.store`), geometry helpers, the result formats and the CLI. Dataset
adapters live in :mod:`cmmi_bench.adapters` and metrics in :mod:`cmmi_bench.metrics`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("cmmi-bench")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
