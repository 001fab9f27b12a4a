"""The package's layers hold: the import-linter contracts of pyproject.toml are kept."""

import subprocess
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parent / "tools"


def test_import_contracts_are_kept():
    proc = subprocess.run(
        [sys.executable, str(TOOLS / "installed_tree.py"), "lint-imports"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "Contracts: 4 kept, 0 broken." in proc.stdout


def test_a_broken_contract_fails(tmp_path, monkeypatch):
    # the check itself can fail: a metrics module importing a model breaks "metrics import only core"
    sys.path.insert(0, str(TOOLS))
    try:
        import installed_tree
    finally:
        sys.path.remove(str(TOOLS))
    root = installed_tree.installed_layout(tmp_path / "tree")
    (root / "cmmi_bench" / "metrics").unlink()
    metrics = root / "cmmi_bench" / "metrics"
    metrics.mkdir()
    (metrics / "__init__.py").write_text("")
    (metrics / "leak.py").write_text("from cmmi_bench.models import registry\n")
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run(
        [str(lint), str(installed_tree.REPO / "pyproject.toml")],
        cwd=root,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(root), "PATH": ""},
        timeout=300,
    )
    assert proc.returncode != 0
    assert "metrics import only core BROKEN" in proc.stdout
