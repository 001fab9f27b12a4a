"""The speed-tradeoff figure: its published points against the paper's text, the chart's axis
mapping against pixels found in the image, and `cmmi-bench plot speed-tradeoff` on runs.

The expected pixel of a point is computed here from the documented mapping and from the plot
frame found by scanning the image for the frame colour, not from the drawing code's geometry.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.metric_report import MetricReport, write_report
from cmmi_bench.core.predictions import Prediction, RunInfo, write_run
from cmmi_bench.paper.speed_figure import MODEL_RGB, data_path, load_published_points
from cmmi_bench.render.figures import FRAME_RGB, Axis, Chart, Marker, Series, draw_chart
from cmmi_bench.sensors.image import decode_image

PAPER = Path(__file__).resolve().parents[2] / "shared" / "paper" / "cmmi_paper.tex"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
runner = CliRunner()


@pytest.fixture(scope="module")
def paper_text() -> str:
    if not PAPER.is_file():
        pytest.fail(
            f"the paper is missing at {PAPER}; deselect the tests that need it with -m 'not parity'", pytrace=False
        )
    return re.sub(r"\s+", " ", PAPER.read_text(encoding="utf-8"))


def test_published_points_are_the_numbers_the_paper_text_states(paper_text: str) -> None:
    # the figure's image is not in the source, so its points can only come from the text
    figure = paper_text[
        paper_text.index(r"\begin{figure}", paper_text.index("FIG_abl_speed") - 400) : paper_text.index("FIG_abl_speed")
    ]
    assert re.search(r"\\includegraphics\[[^]]*\]\{\s*\}", figure)
    one = re.search(r"With (\d+)-step denoising, our method achieves ([\d.]+) PDMS at ([\d.]+) samples/s", paper_text)
    five = re.search(
        r"reaching ([\d.]+) PDMS at (\d+) steps, while still maintaining a higher inference speed \(([\d.]+) v\.s\. "
        r"([\d.]+) samples/s\)",
        paper_text,
    )
    assert one and five
    stated = {
        ("Ours", int(one[1])): (float(one[3]), float(one[2])),
        ("Ours", int(five[2])): (float(five[3]), float(five[1])),
        ("WAM-Flow", int(five[2])): (float(five[4]), None),  # the comparison at 5 steps gives WAM-Flow's speed only
    }
    points = load_published_points()
    assert {(p.method, p.steps): (p.samples_per_s, p.pdms) for p in points} == stated
    for p in points:
        assert re.sub(r"\s+", " ", p.quote) in paper_text, p.quote


def test_a_broken_points_file_names_the_point_and_field(tmp_path: Path) -> None:
    doc = json.loads(data_path().read_text())
    doc["points"][1]["samples_per_s"] = -3.0
    bad = tmp_path / "fig.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(InputError) as info:
        load_published_points(bad)
    assert info.value.field == "samples_per_s" and info.value.record == 1


def _frame(img: np.ndarray) -> tuple[int, int, int, int]:
    """(left, top, right, bottom) of the plot frame: the columns / rows with long runs of the frame colour."""
    is_frame = (img == np.array(FRAME_RGB, dtype=np.uint8)).all(-1)
    cols = np.flatnonzero(is_frame.sum(0) > 0.5 * img.shape[0] * 0.5)
    rows = np.flatnonzero(is_frame.sum(1) > 0.5 * img.shape[1] * 0.3)
    return int(cols.min()), int(rows.min()), int(cols.max()), int(rows.max())


def test_a_point_lands_where_the_axis_mapping_puts_it() -> None:
    blue, orange = (31, 119, 180), (255, 127, 14)
    chart = Chart(
        "t",
        Axis("samples/s", 1.0, 100.0, log=True),
        Axis("PDMS", 50.0, 100.0),
        (
            Series("log point", ((20.0, 90.0), (3.0, 60.0)), ("K=1", "K=5"), blue, Marker.square),
            Series("other", ((50.0, 70.0), (50.0, 130.0)), (), orange, Marker.circle, connect=False),
        ),
        notes=("a note",),
    )
    img, _ = draw_chart(chart, width=900, height=600)
    left, top, right, bottom = _frame(img)
    assert 0 < left < right < 900 and 0 < top < bottom < 600
    for x, y, rgb in ((20.0, 90.0, blue), (3.0, 60.0, blue), (50.0, 70.0, orange)):
        u = left + (math.log10(x) - 0.0) / (2.0 - 0.0) * (right - left)
        v = bottom - (y - 50.0) / 50.0 * (bottom - top)
        assert tuple(img[round(v), round(u)]) == rgb, (x, y)
    # a point beyond the y range (130 > 100) is clipped by the frame, not drawn above it
    assert not (img[:top] == np.array(orange, np.uint8)).all(-1).any()


def _run_with_report(root: Path, name: str, model: str, steps: int, samples_per_s: float, pdms: float) -> Path:
    run = root / name
    write_run(
        run,
        RunInfo(model, "full", steps=steps, device="cpu", timings={"samples_per_s": samples_per_s}),
        [Prediction("t0", np.zeros((8, 3)))],
    )
    summary = {"nc": 90.0, "dac": 80.0, "ttc": 85.0, "comfort": 100.0, "ep": 70.0, "pdms": pdms, "scenes": 3}
    write_report(run / "navsim-v1", MetricReport("navsim", "v1.1", {"pred": str(run), "scenes": 3}, summary))
    return run


def test_cli_speed_tradeoff_draws_measured_runs_beside_the_paper(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    for k, (speed, pdms) in {1: (40.0, 55.0), 5: (12.0, 62.0)}.items():
        _run_with_report(runs, f"cmmi-k{k}", "cmmi", k, speed, pdms)
    _run_with_report(runs, "dfm-k5", "dfm", 5, 30.0, 50.0)
    _run_with_report(runs, "cv", "constant-velocity", 5, 200.0, 40.0)  # no denoising steps: not a point
    out = tmp_path / "fig" / "speed.png"
    result = runner.invoke(app, ["plot", "speed-tradeoff", "--results", str(runs), "--out", str(out)])
    assert result.exit_code == 0, result.output
    data = out.read_bytes()
    assert data.startswith(PNG_SIGNATURE)
    img = decode_image(data)
    assert img.shape == (640, 1100, 3)
    assert re.search(r"cmmi/full K=1 \(cpu\b[^)]*\): 40.00 samples/s, PDMS 55.00", result.stdout)
    assert (
        re.search(r"dfm/full K=5 \(cpu\b[^)]*\): 30.00 samples/s, PDMS 50.00", result.stdout)
        and "constant-velocity" not in result.stdout
    )
    assert "3 measured point(s)" in result.stdout
    for rgb in (MODEL_RGB["cmmi"], MODEL_RGB["dfm"]):
        assert (img == np.array(rgb, np.uint8)).all(-1).sum() > 50
    assert not list(out.parent.glob(".*tmp*"))  # written through a temporary name


def test_cli_speed_tradeoff_refuses_a_run_without_timings(tmp_path: Path) -> None:
    run = _run_with_report(tmp_path, "cmmi", "cmmi", 5, 1.0, 50.0)
    info = json.loads((run / "run.json").read_text())
    info["timings"] = {}
    (run / "run.json").write_text(json.dumps(info))
    result = runner.invoke(app, ["plot", "speed-tradeoff", "--results", str(run), "--out", str(tmp_path / "x.png")])
    assert isinstance(result.exception, InputError) and result.exception.field == "timings.samples_per_s"
    assert not (tmp_path / "x.png").exists()
