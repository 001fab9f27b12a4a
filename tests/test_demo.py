"""`cmmi-bench demo`, the README's main job, on the embedded data_samples/."""

import json
import subprocess
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[1] / "data_samples"


def test_demo_validates_and_scores_the_embedded_dataset(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", "demo", "--data", str(DATA), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "valid" in proc.stdout and "not available yet" in proc.stderr
    for version, headline in (("v1", "pdms"), ("v2", "epdms")):
        report = json.loads((tmp_path / "synthetic" / f"navsim-{version}" / "metrics.json").read_text())
        assert report["inputs"]["pred"] == "expert" and report["inputs"]["reference"] == "pdm-closed"
        assert report["summary"]["scenes"] > 0 and 0.0 <= report["summary"][headline] <= 100.0


def test_demo_without_data_is_a_clear_error(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "cmmi_bench", "demo", "--data", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--data" in proc.stderr
