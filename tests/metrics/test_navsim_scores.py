"""NAVSIM score-CSV re-check: the real navtest CSVs, hand-computed v1.1 and v2 rows, the EC
weight drop, mismatch flagging, and bad input."""

from __future__ import annotations

import csv
import json
import math
import random
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.metrics.navsim_scores import check_score_csv
from cmmi_bench.metrics.protocols import NavsimVersion

REAL_CSVS = ["human_replay_stock_reactive.csv", "pdm_closed_stock_reactive.csv"]
V1_HEADER = (
    ",token,valid,score,no_at_fault_collisions,drivable_area_compliance,driving_direction_compliance,ego_progress,"
    "time_to_collision_within_bound,comfort"
)
V2_COLUMNS = [
    "token",
    "valid",
    "no_at_fault_collisions",
    "drivable_area_compliance",
    "driving_direction_compliance",
    "traffic_light_compliance",
    "ego_progress",
    "time_to_collision_within_bound",
    "lane_keeping",
    "history_comfort",
]


def aggregate_row(path: Path) -> dict[str, str]:
    with path.open() as f:
        (row,) = [r for r in csv.DictReader(f) if r["token"] == "aggregate_summary_row"]
    return row


@pytest.mark.parametrize("name", REAL_CSVS)
def test_real_csv_recomputes_with_zero_mismatches(real_data, name):
    path = real_data / "navsim" / name
    check = check_score_csv(path)
    assert check.version is NavsimVersion.V2
    assert check.rows == check.valid_rows == 12146
    assert check.mismatched_rows == 0
    assert check.per_token["abs_diff"].max() <= 1e-9
    stated = aggregate_row(path)
    assert abs(check.score_mean - float(stated["score"])) < 1e-12
    for column, mean in check.sub_score_means.items():
        assert abs(mean - float(stated[column])) < 1e-12, column
    assert check.summary_row_deviation is not None and check.summary_row_deviation < 1e-12
    # No two_frame_extended_comfort column: EC is reported as absent, not as 0.
    assert check.summary()["ec"] is None


def test_real_rows_follow_the_v2_formula_by_hand(real_data):
    per_token = check_score_csv(real_data / "navsim" / "pdm_closed_stock_reactive.csv").per_token
    first = per_token.filter(pl.col("token") == "82cd122751085a80").row(0, named=True)
    # NC 0.5, DAC DDC TLC 1, EP 1, TTC 0, LK 1, HC 0, no EC: 0.5 * (5 + 0 + 2 + 0) / 14
    assert first["score_recomputed"] == 0.25 == first["score_file"]


def test_cli_on_real_csv(real_data, tmp_path):
    path = real_data / "navsim" / "human_replay_stock_reactive.csv"
    result = CliRunner().invoke(app, ["eval", "navsim-scores", str(path), "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["protocol_version"] == "v2"
    summary = metrics["summary"]
    assert set(summary) == {
        "epdms",
        "nc",
        "dac",
        "ddc",
        "tlc",
        "ep",
        "ttc",
        "lk",
        "hc",
        "ec",
        "rows",
        "mismatched_rows",
    }
    assert summary["epdms"] == pytest.approx(100 * float(aggregate_row(path)["score"]), abs=1e-10)
    assert summary["rows"] == 12146 and summary["mismatched_rows"] == 0
    assert pl.read_parquet(tmp_path / "per_sample.parquet").height == 12146


def write_v1(path: Path, rows: list[str], summary: str | None) -> Path:
    lines = [V1_HEADER, *[f"{i},{row}" for i, row in enumerate(rows)]]
    if summary is not None:
        lines.append(f"{len(rows)},{summary}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_v1_hand_computed(tmp_path):
    # token,valid,score,NC,DAC,DDC,EP,TTC,C
    path = write_v1(
        tmp_path / "v1.csv",
        [
            "a,True,0.7916666666666666,1.0,1.0,1.0,0.5,1.0,1.0",  # (2.5 + 5 + 2) / 12
            "b,True,0.5,0.5,1.0,0.0,1.0,1.0,1.0",  # 0.5 * 12 / 12; DDC has weight 0 in v1.1
            "c,False,,,,,,,",  # a failed token: excluded
        ],
        "average,False,0.6458333333333333,0.75,1.0,0.5,0.75,1.0,1.0",
    )
    check = check_score_csv(path)
    assert check.version is NavsimVersion.V1
    assert (check.rows, check.valid_rows, check.mismatched_rows) == (3, 2, 0)
    assert check.per_token["score_recomputed"].to_list()[:2] == [0.7916666666666666, 0.5]
    summary = check.summary()
    assert summary["pdms"] == pytest.approx(100 * (0.7916666666666666 + 0.5) / 2)
    assert summary["nc"] == pytest.approx(75.0) and summary["ep"] == pytest.approx(75.0)
    assert set(summary) == {"pdms", "nc", "dac", "ttc", "comfort", "ep", "rows", "mismatched_rows"}
    assert check.summary_row_deviation == pytest.approx(0.0, abs=1e-15)


def write_v2(path: Path, rows: list[list[object]], extended_comfort: list[object] | None) -> Path:
    columns = [*V2_COLUMNS, *(["two_frame_extended_comfort"] if extended_comfort is not None else []), "score"]
    lines = [",".join(columns)]
    for i, row in enumerate(rows):
        values = [*row[:-1], *([extended_comfort[i]] if extended_comfort is not None else []), row[-1]]
        lines.append(",".join("" if v is None else str(v) for v in values))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_v2_extended_comfort_weight_is_dropped_where_nan(tmp_path):
    ones = [1.0] * 8
    path = write_v2(
        tmp_path / "v2.csv",
        [
            [f"t{i}", "True", *ones[:6], 1.0, 0.0, score]
            # HC 0, EC NaN / 0 / 1: (5 + 5 + 2) / 14, (5 + 5 + 2 + 0) / 16, (5 + 5 + 2 + 2) / 16
            for i, score in enumerate([12 / 14, 12 / 16, 14 / 16])
        ],
        extended_comfort=[None, 0.0, 1.0],
    )
    check = check_score_csv(path)
    assert check.version is NavsimVersion.V2
    assert check.per_token["score_recomputed"].to_list() == [12 / 14, 0.75, 0.875]
    assert check.mismatched_rows == 0
    assert check.summary()["ec"] == pytest.approx(50.0)  # NaN skipped


def test_v2_without_ec_column_divides_by_14(tmp_path):
    path = write_v2(tmp_path / "v2.csv", [["t0", "True", 1.0, 1.0, 1.0, 0.5, 0.8, 1.0, 1.0, 1.0, 0.5 * 0.9]], None)
    # TLC 0.5 multiplies (5*0.8 + 5 + 2 + 2) / 14 = 13/14
    assert check_score_csv(path).per_token["score_recomputed"][0] == pytest.approx(0.5 * 13 / 14)


def test_disagreeing_rows_are_flagged(tmp_path):
    rows = [
        "a,True,0.7916676666666666,1.0,1.0,1.0,0.5,1.0,1.0",  # off by 1e-6
        "b,True,0.5000000000001,0.5,1.0,1.0,1.0,1.0,1.0",  # off by 1e-13: float noise
        "c,True,1.0,0.0,1.0,1.0,1.0,1.0,1.0",  # NC 0 but score 1: the pre-fix human-filter symptom
    ]
    check = check_score_csv(write_v1(tmp_path / "v1.csv", rows, None))
    assert check.mismatched_rows == 2
    assert check.per_token.filter("mismatch")["token"].to_list() == ["a", "c"]
    assert check.summary_row_deviation is None


def test_aggregate_is_independent_of_row_order(real_data, tmp_path):
    source = real_data / "navsim" / "pdm_closed_stock_reactive.csv"
    lines = source.read_text().splitlines()
    header, body = lines[0], lines[1:]
    random.Random(0).shuffle(body)
    shuffled = tmp_path / "shuffled.csv"
    shuffled.write_text("\n".join([header, *body]) + "\n")
    assert check_score_csv(shuffled).score_mean == check_score_csv(source).score_mean


def test_explicit_version_must_fit_the_columns(real_data):
    with pytest.raises(InputError) as err:
        check_score_csv(real_data / "navsim" / "pdm_closed_stock_reactive.csv", version="v1")
    assert err.value.field == "comfort"


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("token,valid,score\na,True,1.0\n", None),  # neither version's sub-scores
        ("valid,score\nTrue,1.0\n", "token"),
        (V1_HEADER + "\n0,a,True,0.5,x,1.0,1.0,1.0,1.0,1.0\n", "no_at_fault_collisions"),
        (V1_HEADER + "\n0,a,yes,0.5,1.0,1.0,1.0,1.0,1.0,1.0\n", "valid"),
        (V1_HEADER + "\n0,a,True,1.0,1.0,1.0,1.0,1.0,1.0,1.0\n1,a,True,1.0,1.0,1.0,1.0,1.0,1.0,1.0\n", "token"),
        (V1_HEADER + "\n0,a,True,1.0,1.0,1.0,1.0,1.0,1.0,1.0\n1,b,True,1.0,1.0,1", "ego_progress"),  # cut off
    ],
)
def test_bad_csv(tmp_path, text, field):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        check_score_csv(path)
    assert err.value.path == str(path)
    assert err.value.field == field


def test_missing_csv():
    with pytest.raises(InputError, match="existing"):
        check_score_csv("/nonexistent/scores.csv")


def test_all_invalid_rows_give_nan_aggregate(tmp_path):
    check = check_score_csv(write_v1(tmp_path / "v1.csv", ["a,False,,,,,,,"], None))
    assert check.valid_rows == 0 and math.isnan(check.score_mean)
    assert check.summary()["nc"] is None
    assert np.isnan(check.per_token["score_recomputed"][0])
