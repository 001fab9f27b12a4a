"""Every docstring example of the package runs and prints what it shows."""

import doctest
import importlib
import pkgutil

import pytest

#: ``__main__`` runs the CLI on import.
SKIP = {"cmmi_bench.__main__"}


def _modules() -> list[str]:
    names = []
    for package in ("cmmi_bench", "cmmi_bench.adapters", "cmmi_bench.metrics", "cmmi_bench.bench"):
        path = importlib.import_module(package).__path__
        names += [package] + [m.name for m in pkgutil.walk_packages(path, package + ".") if m.name not in SKIP]
    return sorted(set(names))


def test_every_package_is_walked():
    modules = _modules()
    assert {
        "cmmi_bench.core.store",
        "cmmi_bench.adapters.av2",
        "cmmi_bench.metrics.navsim.scorer",
        "cmmi_bench.bench.harness",
    } <= set(modules)


@pytest.mark.parametrize("name", _modules())
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE, report=True)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed (printed above)"
