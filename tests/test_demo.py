"""`cmmi-bench demo`, the README's main job, on the embedded data_samples/."""

import json
import os
import subprocess
import sys
from pathlib import Path

from cmmi_bench.sensors.image import decode_image

DATA = Path(__file__).resolve().parents[1] / "data_samples"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def test_demo_trains_runs_scores_tabulates_and_plots_on_the_embedded_dataset(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", "demo", "--data", str(DATA), "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "COLUMNS": "250"},  # wide enough that no row label wraps
    )
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "synthetic"
    assert "valid" in proc.stdout
    for model in ("cmmi", "dfm"):
        assert (out / "train" / model / "checkpoints" / "last.pt").is_file()
    runs = {p.name: json.loads((p / "run.json").read_text()) for p in (out / "runs").iterdir()}
    # K = 1..5 of cmmi and dfm, each timed
    for model in ("cmmi", "dfm"):
        steps = {runs[name]["steps"]: runs[name] for name in runs if name == model or name.startswith(f"{model}-k")}
        assert sorted(steps) == [1, 2, 3, 4, 5]
        assert all(
            r["model"] == model and r["variant"] == "full" and r["timings"]["samples_per_s"] > 0 for r in steps.values()
        )
    # the refinement ablations run on the full model's checkpoint
    for variant in ("no-prior", "no-drcm", "no-srcm", "no-smooth"):
        run = runs[f"cmmi-{variant}"]
        assert run["variant"] == variant and run["checkpoint"] == runs["cmmi"]["checkpoint"]
    scenes = set()
    for name in runs:
        report = json.loads((out / "eval" / f"{name}-navsim-v1" / "metrics.json").read_text())
        assert 0.0 <= report["summary"]["pdms"] <= 100.0 and report["inputs"]["pred"] == str(out / "runs" / name)
        scenes.add(report["summary"]["scenes"])
    for name in ("expert", "cmmi", "dfm", "constant-velocity"):
        report = json.loads((out / "eval" / f"{name}-navsim-v2" / "metrics.json").read_text())
        assert 0.0 <= report["summary"]["epdms"] <= 100.0
        scenes.add(report["summary"]["scenes"])
    assert len(scenes) == 1 and scenes.pop() > 0  # every row scores the same scenes
    for name in ("cmmi", "dfm", "constant-velocity"):
        report = json.loads((out / "eval" / f"{name}-nuscenes-plan" / "metrics.json").read_text())
        assert report["protocol"] == "nuscenes-open-loop" and report["protocol_version"] == "omnidrive"
    # the three tables print the published rows and the measured rows, labelled
    for text in (
        "(navsim-v1)",
        "(navsim-v2)",
        "(abl-refine)",
        "WAM-Flow",
        "w/o SRCM",
        "logged expert †",
        "constant velocity †",
        "no-smooth = w/o Smooth †",
        "Measured on a SYNTHETIC split",
    ):
        assert text in proc.stdout, text
    # the figures: valid PNGs, named in the summary
    for png in (out / "figures" / "speed-tradeoff.png", out / "figures" / "viz-cmmi.png"):
        data = png.read_bytes()
        assert data.startswith(PNG_SIGNATURE) and decode_image(data).ndim == 3
        assert str(png) in proc.stdout
    assert "not available yet" not in proc.stderr
    # the shipped trained checkpoints, scored on the curated scenes they never saw
    trained = tmp_path / "trained"
    pdms = {}
    for name in ("expert", "cmmi", "dfm", "ego-mlp", "constant-velocity"):
        for version, key in (("v1", "pdms"), ("v2", "epdms")):
            report = json.loads((trained / "eval" / f"{name}-navsim-{version}" / "metrics.json").read_text())
            assert report["inputs"]["data"] == str(DATA / "trained" / "navtest-mini")
            pdms[(name, key)] = report["summary"][key]
    for model in ("cmmi", "dfm", "ego-mlp"):
        run = json.loads((trained / "runs" / model / "run.json").read_text())
        assert run["checkpoint"] == str(DATA / "trained" / "checkpoints" / f"{model}.pt")
    assert "CMMI tiny (trained, shipped) †" in proc.stdout
    picture = trained / "figures" / "viz-cmmi.png"
    assert decode_image(picture.read_bytes()).ndim == 3 and str(picture) in proc.stdout
    assert pdms[("cmmi", "pdms")] > pdms[("constant-velocity", "pdms")] + 5.0  # a trained CMMI, not a pipeline check


def test_the_shipped_checkpoints_fit_the_budget():
    sizes = {p.name: p.stat().st_size for p in (DATA / "trained" / "checkpoints").iterdir()}
    assert sorted(sizes) == ["cmmi.pt", "dfm.pt", "ego-mlp.pt"] and sum(sizes.values()) <= 20 * 2**20


def test_demo_without_data_is_a_clear_error(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "cmmi_bench", "demo", "--data", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "--data" in proc.stderr
