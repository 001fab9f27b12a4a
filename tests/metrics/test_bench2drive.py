"""Bench2Drive closed-loop metrics: published parity on real result files, the leaderboard's
own per-route statistics, hand-computed cases, and bad input."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.core.errors import InputError
from cmmi_bench.core.leaderboard import InfractionKind, read_leaderboard_results, route_records_from_dicts
from cmmi_bench.metrics.bench2drive import (
    ABILITY_SCENARIO_TYPES,
    Ability,
    closed_loop_scores,
    evaluate_bench2drive,
    infraction_rates,
    multi_ability_success_rates,
    read_route_definitions,
)

OUTSIDE = "Agent went outside its route lanes for about {m} meters (5.0% of the completed route)"


def record(
    route: int,
    status: str = "Completed",
    *,
    score_route: float = 100.0,
    penalty: float = 1.0,
    length: float = 1000.0,
    **infractions: list[str],
) -> dict:
    lists = {kind.value: [] for kind in InfractionKind}
    lists.update(infractions)
    return {
        "route_id": f"RouteScenario_{route}_rep0",
        "scenario_name": "Accident_1",
        "weather_id": "3",
        "town_name": "Town12",
        "status": status,
        "num_infractions": sum(len(v) for v in lists.values()),
        "infractions": lists,
        "scores": {"score_route": score_route, "score_penalty": penalty, "score_composed": score_route * penalty},
        "meta": {"route_length": length, "duration_game": 10.0, "duration_system": 20.0},
    }


def write_checkpoint(path: Path, records: list[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"_checkpoint": {"records": records}}))
    return path


# --- published numbers and real files ---------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "routes", "driving_score", "success_rate"),
    [("UniAD-Base", 218, 45.81, 16.36), ("VAD", 213, 42.35, 15.00)],
)
def test_merged_results_reproduce_published_ds_and_sr(real_data, name, routes, driving_score, success_rate):
    results = read_leaderboard_results(real_data / "bench2drive" / "merged" / f"{name}.json")
    scores = closed_loop_scores(results.records)
    assert scores.routes == routes
    assert round(scores.driving_score, 2) == driving_score
    assert round(scores.success_rate, 2) == success_rate
    # The numbers merge_route_json.py wrote into the same file.
    assert scores.driving_score == pytest.approx(results.stated["driving score"], abs=1e-9)
    assert scores.success_rate / 100 == pytest.approx(results.stated["success rate"], abs=1e-12)


def test_present_only_averages_over_the_routes_present(real_data):
    records = read_leaderboard_results(real_data / "bench2drive" / "merged" / "UniAD-Base.json").records
    full = closed_loop_scores(records)
    present = closed_loop_scores(records, present_only=True)
    assert present.denominator == 218
    assert present.driving_score == pytest.approx(full.driving_score * 220 / 218, rel=1e-12)


def test_lead_per_route_folder_keeps_every_record(real_data):
    folder = real_data / "bench2drive" / "lead_tfv6" / "per_route"
    results = read_leaderboard_results(folder)
    assert results.files_read == 220
    assert results.records.height == 211
    assert len(results.files_without_records) == 9
    with_records = {int(Path(f).parent.name) for f in results.records["source_file"]}
    without = {int(Path(f).parent.name) for f in results.files_without_records}
    assert with_records | without == {int(p.name) for p in folder.iterdir()}
    assert sorted(results.records["route"].to_list()) == sorted(with_records)
    # Crashed routes keep their record (score 0); 'Started' entries never wrote one.
    assert results.records.filter(pl.col("status") == "Failed - Simulation crashed").height == 9


def test_single_route_statistics_equal_the_leaderboards_global_record(real_data):
    """Each per-route checkpoint holds the leaderboard's compute_global_statistics for that one
    route: the per-km infraction numbers and the score means must come out identical."""
    checked = 0
    for file in sorted((real_data / "bench2drive" / "lead_tfv6").rglob("*.json")):
        data = json.loads(file.read_text())
        glob = data.get("_checkpoint", {}).get("global_record")
        if not glob:
            continue
        records = route_records_from_dicts(data["_checkpoint"]["records"], path=str(file))
        rates = infraction_rates(records)
        assert {k.value: v for k, v in rates.values.items()} == glob["infractions"], file
        scores = closed_loop_scores(records, total_routes=1)
        assert round(scores.driving_score, 6) == glob["scores_mean"]["score_composed"], file
        assert round(scores.route_completion, 6) == glob["scores_mean"]["score_route"], file
        assert round(scores.infraction_score, 6) == glob["scores_mean"]["score_penalty"], file
        checked += 1
    assert checked == 202 + 208  # 'Finished' LEAD entries + finished expert entries


def test_expert_folder_matches_its_summary_csv(real_data):
    expert = real_data / "bench2drive" / "lead_tfv6" / "expert"
    results = read_leaderboard_results(expert / "per_route")
    assert results.records.height == 208 and len(results.files_without_records) == 12
    by_route = {row["route"]: row for row in results.records.iter_rows(named=True)}
    with (expert / "expert_per_route_summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 220
    for row in rows:
        route = int(row["route_id"])
        if row["status"] == "INFRA_FAIL":
            assert route not in by_route
            continue
        assert by_route[route]["status"].replace(" ", "_") == row["status"]
        assert by_route[route]["score_composed"] == float(row["score_composed"])
        assert by_route[route]["town"] == row["town"]


def test_cli_writes_one_coherent_report_for_lead(real_data, tmp_path):
    folder = real_data / "bench2drive" / "lead_tfv6" / "per_route"
    xml = real_data / "bench2drive" / "bench2drive220.xml"
    result = CliRunner().invoke(
        app, ["eval", "bench2drive", str(folder), "--routes-xml", str(xml), "--out", str(tmp_path)]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    per_route = pl.read_parquet(tmp_path / "per_sample.parquet")
    summary = metrics["summary"]
    assert set(summary) == {
        "driving_score",
        "route_completion",
        "infraction_score",
        "success_rate",
        "routes",
        "cp",
        "cv",
        "cl",
        "rl",
        "ss",
        "or",
        "ab",
        "yev",
    }
    assert summary["routes"] == per_route.height == 211
    assert summary["driving_score"] * 220 == pytest.approx(per_route["score_composed"].sum(), rel=1e-12)
    assert summary["success_rate"] * 220 / 100 == pytest.approx(per_route["success"].sum())
    assert metrics["extra"]["infraction_normalisation"].startswith("events per km driven")
    assert sorted(metrics["extra"]["missing_routes"]) == sorted(
        int(Path(f).parent.name) for f in metrics["extra"]["files_without_records"]
    )
    assert set(metrics["per_class"]) == {a.value for a in Ability}
    assert "driving_score" in result.stdout


def test_ability_lists_name_exactly_the_scenario_types_of_the_route_xml(real_data):
    """Bench2Drive issue #112: typos in the lists silently dropped routes from an ability."""
    types = set(read_route_definitions(real_data / "bench2drive" / "bench2drive220.xml")["scenario_type"])
    listed = set().union(*ABILITY_SCENARIO_TYPES.values())
    assert listed == types


# --- hand-computed cases ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("status", "infractions", "success"),
    [
        ("Perfect", {}, True),
        ("Completed", {"min_speed_infractions": ["Average speed is 50.0% of the surrounding traffic's one"]}, True),
        ("Completed", {"outside_route_lanes": [OUTSIDE.format(m=3.0)]}, False),
        ("Completed", {"route_timeout": ["Route timeout."]}, False),
        ("Completed", {"collisions_layout": ["Agent collided against object with type=static.prop"]}, False),
        ("Failed - Agent got blocked", {}, False),
        ("Failed - TickRuntime", {}, False),
    ],
)
def test_success_rule(status, infractions, success):
    table = route_records_from_dicts([record(1, status, **infractions)])
    assert table["success"].to_list() == [success]


def test_missing_routes_count_zero():
    table = route_records_from_dicts(
        [
            record(1, "Perfect", score_route=100.0, penalty=1.0),
            record(2, "Completed", score_route=100.0, penalty=0.6, collisions_vehicle=["c"]),
            record(3, "Failed - Agent got blocked", score_route=40.0, penalty=0.5, vehicle_blocked=["b"]),
        ]
    )
    scores = closed_loop_scores(table, total_routes=5)
    assert scores.driving_score == pytest.approx((100 + 60 + 20) / 5)
    assert scores.route_completion == pytest.approx((100 + 100 + 40) / 5)
    assert scores.infraction_score == pytest.approx((1 + 0.6 + 0.5) / 5)
    assert scores.success_rate == pytest.approx(100 * 1 / 5)
    present = closed_loop_scores(table, total_routes=5, present_only=True)
    assert present.driving_score == pytest.approx(180 / 3)
    assert present.success_rate == pytest.approx(100 / 3)


def test_infraction_rates_per_km_driven():
    table = route_records_from_dicts(
        [
            # 1 km at 100 % and 3 km at 50 %: 2.5 km driven.
            record(
                1,
                score_route=100.0,
                length=1000.0,
                collisions_vehicle=["c1", "c2"],
                outside_route_lanes=[OUTSIDE.format(m=120.0), OUTSIDE.format(m=999.0)],
            ),
            record(
                2,
                score_route=50.0,
                length=3000.0,
                red_light=["r"],
                vehicle_blocked=["b"],
                outside_route_lanes=[OUTSIDE.format(m=30.0)],
            ),
        ]
    )
    rates = infraction_rates(table)
    assert rates.km_driven == pytest.approx(2.5)
    cols = rates.paper_columns()
    assert cols["cv"] == 0.8 and cols["rl"] == 0.4 and cols["ab"] == 0.4 and cols["cp"] == 0.0
    assert cols["or"] == 0.15  # km outside lanes, only each route's first message: (120 + 30) m
    unrounded = infraction_rates(table, decimals=None)
    assert unrounded.values[InfractionKind.COLLISIONS_VEHICLE] == pytest.approx(2 / 2.5)


def test_km_driven_has_the_leaderboard_floor():
    table = route_records_from_dicts([record(1, "Failed - Agent got blocked", score_route=0.0, vehicle_blocked=["b"])])
    rates = infraction_rates(table)
    assert rates.km_driven == 0.001
    assert rates.paper_columns()["ab"] == 1000.0


def routes_xml(path: Path, routes: dict[int, str]) -> Path:
    body = "".join(
        f'<route id="{rid}" town="Town01"><scenarios><scenario name="{t}_1" type="{t}"/></scenarios></route>'
        for rid, t in routes.items()
    )
    path.write_text(f"<routes>{body}</routes>")
    return path


def test_multi_ability_counts_and_junction_credit(tmp_path):
    xml = routes_xml(
        tmp_path / "r.xml",
        {
            1: "Accident",  # Overtaking
            2: "Accident",
            3: "BlockedIntersection",  # Emergency_Brake and Traffic_Signs
            4: "SignalizedJunctionLeftTurn",  # Merging and Traffic_Signs
            5: "InvadingTurn",  # Give_Way, no record
        },
    )
    table = route_records_from_dicts(
        [
            record(1, "Perfect"),
            record(2, "Completed", outside_route_lanes=[OUTSIDE.format(m=2.0)]),
            record(3, "Completed"),
            record(4, "Failed - Agent got blocked", score_route=60.0, vehicle_blocked=["b"]),
        ]
    )
    definitions = read_route_definitions(xml)
    without = multi_ability_success_rates(table, definitions)
    assert without.missing_routes == (5,)
    assert without.abilities[Ability.OVERTAKING].success_rate == 50.0
    assert without.abilities[Ability.EMERGENCY_BRAKE].success_rate == 100.0
    assert without.abilities[Ability.MERGING].success_rate == 0.0
    assert without.abilities[Ability.GIVE_WAY].routes == 0 and without.abilities[Ability.GIVE_WAY].success_rate is None
    assert without.abilities[Ability.TRAFFIC_SIGNS].success_rate is None
    assert without.abilities[Ability.TRAFFIC_SIGNS].success_rate_bounds == (50.0, 100.0)
    assert without.mean is None

    passed = multi_ability_success_rates(table, definitions, junction_completion={4: 0.5})
    assert passed.abilities[Ability.TRAFFIC_SIGNS].junction_credits == 1
    assert passed.abilities[Ability.TRAFFIC_SIGNS].success_rate == 100.0
    short = multi_ability_success_rates(table, definitions, junction_completion={4: 0.7})
    assert short.abilities[Ability.TRAFFIC_SIGNS].success_rate == 50.0
    with pytest.raises(ValueError, match="junction_completion"):
        multi_ability_success_rates(table, definitions, junction_completion={})


def test_red_light_blocks_junction_credit(tmp_path):
    definitions = read_route_definitions(routes_xml(tmp_path / "r.xml", {7: "T_Junction"}))
    table = route_records_from_dicts([record(7, "Failed - TickRuntime", score_route=90.0, red_light=["r"])])
    result = multi_ability_success_rates(table, definitions, junction_completion={7: 0.1})
    assert result.abilities[Ability.TRAFFIC_SIGNS].success_rate == 0.0


def test_mean_of_five_abilities(tmp_path):
    xml = routes_xml(tmp_path / "r.xml", {1: "Accident", 2: "EnterActorFlow", 3: "ControlLoss", 4: "InvadingTurn"})
    table = route_records_from_dicts(
        [record(1, "Perfect"), record(2, "Perfect"), record(3, "Failed - TickRuntime"), record(4, "Perfect")]
    )
    # EnterActorFlow is Merging and Traffic_Signs: both 100 %.
    result = multi_ability_success_rates(table, read_route_definitions(xml))
    assert result.mean == pytest.approx((100 + 100 + 0 + 100 + 100) / 5)


# --- bad input -------------------------------------------------------------------------------


def test_truncated_json_names_the_file(tmp_path):
    file = tmp_path / "merged.run.json"
    text = json.dumps({"_checkpoint": {"records": [record(1)]}})
    file.write_text(text[: len(text) // 2])
    with pytest.raises(InputError, match="valid JSON") as err:
        read_leaderboard_results(file)
    assert err.value.path == str(file)


def test_missing_score_field_names_file_record_and_field(tmp_path):
    bad = record(4)
    del bad["scores"]["score_route"]
    file = write_checkpoint(tmp_path / "run" / "4" / "checkpoint_endpoint.json", [bad])
    write_checkpoint(tmp_path / "run" / "1" / "checkpoint_endpoint.json", [record(1)])
    with pytest.raises(InputError) as err:
        read_leaderboard_results(tmp_path / "run")
    assert err.value.path == str(file)
    assert err.value.field == "scores.score_route"
    assert err.value.record == "RouteScenario_4_rep0"


def test_missing_infraction_list_is_an_error(tmp_path):
    bad = record(2)
    del bad["infractions"]["route_timeout"]
    file = write_checkpoint(tmp_path / "a.json", [bad])
    with pytest.raises(InputError) as err:
        read_leaderboard_results(file)
    assert err.value.field == "infractions.route_timeout"


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda r: r.update(route_id="Route_5"), "route_id"),
        (lambda r: r["scores"].update(score_composed="12"), "scores.score_composed"),
        (lambda r: r["infractions"].update(new_kind=[]), "infractions.new_kind"),
        (lambda r: r["infractions"].update(outside_route_lanes=["off lanes"]), "infractions.outside_route_lanes"),
        (lambda r: r.pop("meta"), "meta"),
    ],
)
def test_malformed_records(tmp_path, mutate, field):
    bad = record(5)
    mutate(bad)
    with pytest.raises(InputError) as err:
        read_leaderboard_results(write_checkpoint(tmp_path / "a.json", [bad]))
    assert err.value.field == field


def test_file_without_checkpoint_records(tmp_path):
    file = tmp_path / "a.json"
    file.write_text(json.dumps({"records": []}))
    with pytest.raises(InputError) as err:
        read_leaderboard_results(file)
    assert err.value.field == "_checkpoint.records"


def test_duplicate_route_across_files(tmp_path):
    write_checkpoint(tmp_path / "a" / "x.json", [record(9)])
    second = write_checkpoint(tmp_path / "b" / "x.json", [record(9)])
    with pytest.raises(InputError) as err:
        read_leaderboard_results(tmp_path)
    assert err.value.path == str(second) and err.value.field == "route_id"


def test_folder_skips_merged_json(tmp_path):
    write_checkpoint(tmp_path / "1.json", [record(1)])
    write_checkpoint(tmp_path / "merged.json", [record(1), record(2)])
    assert read_leaderboard_results(tmp_path).records["route"].to_list() == [1]


def test_xml_without_a_route_of_the_results(tmp_path):
    xml = routes_xml(tmp_path / "r.xml", {1: "Accident"})
    results = read_leaderboard_results(write_checkpoint(tmp_path / "a.json", [record(1), record(2)]))
    with pytest.raises(InputError) as err:
        evaluate_bench2drive(results, routes_xml=xml)
    assert err.value.path == str(xml)


def test_missing_path():
    with pytest.raises(InputError, match="no such path"):
        read_leaderboard_results("/nonexistent/results.json")


def test_cli_reports_bad_input_with_exit_code_2(tmp_path, monkeypatch, capsys):
    from cmmi_bench.cli.app import main

    file = tmp_path / "broken.json"
    file.write_text('{"_checkpoint": {"records": [')
    monkeypatch.setattr("sys.argv", ["cmmi-bench", "eval", "bench2drive", str(file), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    assert str(file) in capsys.readouterr().err.replace("\n", "")
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_empty_results_give_nan_not_an_error():
    scores = closed_loop_scores(route_records_from_dicts([]), present_only=True)
    assert scores.routes == 0 and math.isnan(scores.driving_score)
