"""``cmmi-bench table`` never mixes metric protocol versions silently: a report
scored under other rules than the table's is refused (exit 2) unless ``--allow-other-rules``
is passed, and then its row is labelled with its rules and the caption says so."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError

runner = CliRunner()


@pytest.fixture(scope="module")
def reports(tmp_path_factory) -> dict[str, Path]:
    """The same open-loop arrays scored under the OmniDrive convention (the table's) and UniAD's."""
    root = tmp_path_factory.mktemp("conventions")
    rng = np.random.default_rng(5)
    gt = np.cumsum(rng.normal([2.0, 0.0], 0.2, (5, 6, 2)), axis=1)
    np.savez(root / "arrays.npz", pred=gt + rng.normal(0, 0.4, gt.shape), gt=gt)
    out = {}
    for convention in ("omnidrive", "uniad"):
        result = runner.invoke(
            app,
            [
                "eval",
                "nuscenes-plan",
                "--convention",
                convention,
                "--arrays",
                str(root / "arrays.npz"),
                "--out",
                str(root / "runs" / convention),
            ],
        )
        assert result.exit_code == 0, result.output
        out[convention] = root / "runs" / convention / "metrics.json"
    out["folder"] = root / "runs"
    return out


def _measured(result) -> list[dict]:
    return [r for r in json.loads(result.stdout)["rows"] if r["source"] == "measured"]


def test_a_report_under_other_rules_is_refused_with_exit_2(reports):
    result = runner.invoke(
        app, ["table", "nuscenes-plan", "--results", str(reports["omnidrive"]), "--results", str(reports["uniad"])]
    )
    assert isinstance(result.exception, InputError) and result.exception.exit_code == 2  # main() prints it and exits 2
    assert result.exception.path == str(reports["uniad"]) and result.exception.field == "protocol_version"
    assert "'uniad'" in str(result.exception) and "--allow-other-rules" in str(result.exception)


def test_a_folder_mixing_rules_keeps_only_the_tables_rules(reports):
    result = runner.invoke(
        app, ["table", "nuscenes-plan", "--results", str(reports["folder"]), "--format", "json"], catch_exceptions=False
    )
    rows = _measured(result)
    assert len(rows) == 1 and "[other rules" not in rows[0]["method"]
    assert f"left out {reports['uniad']}: protocol_version 'uniad'" in result.stderr


def test_allow_other_rules_shows_and_labels_both_rows(reports):
    args = [
        "table",
        "nuscenes-plan",
        "--results",
        str(reports["omnidrive"]),
        "--results",
        str(reports["uniad"]),
        "--allow-other-rules",
        "--format",
        "json",
    ]
    result = runner.invoke(app, args, catch_exceptions=False)
    rows = _measured(result)
    assert len(rows) == 2
    same, other = rows
    assert "[other rules" not in same["method"] and "[other rules: nuscenes-open-loop uniad]" in other["method"]
    assert "NOT the table's omnidrive" in other["measured_on"]
    caption = json.loads(result.stdout)["caption"]
    assert "other rules than this table's" in caption
    for row, name in ((same, "omnidrive"), (other, "uniad")):  # each row holds its own report's numbers
        summary = json.loads(reports[name].read_text())["summary"]
        assert row["l2_1s"] == summary["l2_1s"] and row["l2_avg"] == summary["l2_avg"]
