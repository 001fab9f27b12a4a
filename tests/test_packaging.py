"""Packaging: adapters/, metrics/ and bench/ install inside the cmmi_bench namespace, never bare."""

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import cmmi_bench.adapters
import cmmi_bench.bench
import cmmi_bench.metrics

REPO = Path(__file__).resolve().parents[1]


def _declared_packages() -> dict[str, Path]:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    roots = config["package-dir"]
    out = {}
    for pkg in config["packages"]:
        # the longest mapped prefix decides where a package lives
        prefix = max((p for p in roots if pkg == p or pkg.startswith(p + ".")), key=len)
        out[pkg] = (
            REPO / roots[prefix] / Path(*pkg[len(prefix) :].lstrip(".").split("."))
            if pkg != prefix
            else REPO / roots[prefix]
        )
    return out


def test_every_package_folder_is_declared():
    declared = {path.resolve() for path in _declared_packages().values()}
    on_disk = {
        init.parent.resolve()
        for top in ("cmmi_bench", "adapters", "metrics", "bench")
        for init in (REPO / top).rglob("__init__.py")
        if "__pycache__" not in init.parts
    }
    assert on_disk == declared, f"undeclared: {on_disk - declared}, missing: {declared - on_disk}"


def test_editable_install_maps_the_namespaces():
    assert Path(cmmi_bench.metrics.__file__).resolve() == REPO / "metrics" / "__init__.py"
    assert Path(cmmi_bench.adapters.__file__).resolve() == REPO / "adapters" / "__init__.py"
    assert Path(cmmi_bench.bench.__file__).resolve() == REPO / "bench" / "__init__.py"


def test_wheel_has_no_top_level_adapters_or_metrics(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"), str(REPO)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = (tmp_path / "dist").glob("cmmi_bench-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert not tops & {"adapters", "metrics", "bench"}
    assert "cmmi_bench/metrics/__init__.py" in names and "cmmi_bench/adapters/__init__.py" in names

    # a normal (non-editable) install of that wheel imports from where it was installed
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        timeout=300,
    )
    assert not any((target / top).exists() for top in ("adapters", "metrics", "bench"))
    probe = (
        "import sys; sys.path.insert(0, sys.argv[1]); import cmmi_bench.metrics, cmmi_bench.adapters; "
        "print(cmmi_bench.metrics.__file__)"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe, str(target)], check=True, capture_output=True, text=True, cwd=tmp_path
    ).stdout
    assert Path(out.strip()).resolve() == (target / "cmmi_bench" / "metrics" / "__init__.py").resolve()
