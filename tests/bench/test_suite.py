"""The benchmark suite's plumbing: registry, results files, the Markdown report, exit status
(the measurements themselves run with `cmmi-bench bench`)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cmmi_bench.cli.app import app
from cmmi_bench.cli.bench import _markdown, _suite

_, harness = _suite()


def result(
    name: str = "box-collision",
    agree: bool | None = True,
    anchors: tuple[tuple[str, tuple[float, ...]], ...] = (("ref", (5.0,)),),
):
    """A CaseResult whose ours runs 0.4, 0.5, 0.6 s, with the given anchors (name, runs)."""
    return harness.CaseResult(
        name,
        "pairs",
        "10 pairs",
        harness.Timing((0.6, 0.4, 0.5)),
        "fast",
        agree,
        anchors=tuple(harness.Anchor(n, harness.Timing(runs), 0.0) for n, runs in anchors),
        agree=agree,
        threads=1,
        details={"overlapping_pairs": 3},
    )


def test_every_case_loads_and_lists_its_target() -> None:
    cases, _ = _suite()
    listed = CliRunner().invoke(app, ["bench", "--list", "--format", "csv"])
    assert listed.exit_code == 0, listed.output
    for name in cases.CASE_MODULES:
        case = cases.load_case(name)
        assert case.name == name and case.target and name in listed.stdout


def test_unknown_case_is_a_usage_error() -> None:
    run = CliRunner().invoke(app, ["bench", "no-such-case"])
    assert run.exit_code == 2 and "no-such-case" in run.output


def test_the_speedup_is_against_the_fastest_anchor() -> None:
    r = result(anchors=(("slow", (9.0, 8.0, 10.0)), ("fast", (1.2, 0.9, 1.0)), ("middle", (3.0,))))
    assert r.fastest_anchor is not None and r.fastest_anchor.name == "fast"
    assert r.speedup == pytest.approx(1.0 / 0.5)
    slower = result(anchors=(("fast", (0.25,)),))
    assert slower.speedup == pytest.approx(0.5)  # ours slower: below 1, as stated
    assert result(anchors=()).speedup is None and result(anchors=()).fastest_anchor is None


def test_results_json_records_the_machine_the_schema_and_every_run(tmp_path: Path) -> None:
    r = result(anchors=(("slow", (9.0, 8.0, 10.0)), ("fast", (1.0, 2.0, 3.0))))
    harness.write_json(tmp_path / "bench.json", [r], quick=True)
    content = json.loads((tmp_path / "bench.json").read_text())
    assert content["schema"] == harness.RESULTS_SCHEMA and content["quick"] is True
    assert {"cpu", "cores", "python", "torch", "date_utc"} <= set(content["machine"])
    case = content["cases"][0]
    assert case["speedup"] == pytest.approx(4.0) and case["fastest_anchor"] == "fast" and case["threads"] == 1
    assert case["ours"] | {"wall_s": None} == {
        "median_s": 0.5,
        "min_s": 0.4,
        "max_s": 0.6,
        "runs": 3,
        "wall_s": None,
        "cpu_s": [],
        "peak_mb": [],
    }
    assert case["ours"]["wall_s"] == [0.6, 0.4, 0.5]
    assert harness.CaseResult.from_json(case) == r  # run_isolated reads a case's result back this way


def test_a_failing_case_names_itself() -> None:
    with pytest.raises(RuntimeError, match="no-such-case"):
        harness.run_isolated("no-such-case", quick=True, threads=1)


def test_markdown_document_holds_the_table_the_runs_the_threads_and_every_anchor() -> None:
    r = result(anchors=(("shapely", (5.0, 4.0, 6.0)), ("slower", (7.0,))))
    text = _markdown([r], harness.machine(), quick=True, thread_variables=harness.THREAD_VARIABLES)
    assert "| box-collision | 10 pairs | 1 | 0.500 [0.400, 0.600] x3 | 5.000 [4.000, 6.000] x3 | 10.00 |" in text
    assert "--quick" in text and "overlapping_pairs: 3" in text and "OMP_NUM_THREADS" in text
    assert (
        "- anchor (fastest): shapely: 5.000 [4.000, 6.000] x3 s" in text
        and "- anchor: slower: 7.000 [7.000, 7.000] x1 s" in text
    )
    single = _markdown([result()], harness.machine(), quick=False, thread_variables=harness.THREAD_VARIABLES)
    assert (
        "- anchor: ref: 5.000 [5.000, 5.000] x1 s" in single and "--quick" not in single
    )  # one anchor: nothing to rank


def test_the_peak_column_is_the_commands_peak_when_a_case_times_whole_commands() -> None:
    in_process = dataclasses.replace(result(), peak_mb=300.0)
    commands = dataclasses.replace(
        result(name="navsim"), peak_mb=230.0, ours=harness.Timing((1.0, 1.2), (2.0, 2.4), (900.0, 1017.4))
    )
    text = _markdown([in_process, commands], harness.machine(), quick=False, thread_variables=harness.THREAD_VARIABLES)
    cells = [line.split(" | ") for line in text.splitlines() if line.startswith("| ")]
    rows = {row[0].strip("| "): row[7] for row in cells}  # case -> peak MB
    assert rows["box-collision"] == "300" and rows["navsim"] == "1017"


def test_a_case_whose_outputs_disagree_fails_the_run(monkeypatch: pytest.MonkeyPatch) -> None:
    seen_threads = []

    def fake_run(name: str, quick: bool, threads: int):  # noqa: ANN202 - CaseResult
        seen_threads.append(threads)
        return result(name, agree=name != "refine")

    monkeypatch.setattr(harness, "run_isolated", fake_run)
    run = CliRunner().invoke(app, ["bench", "sinkhorn", "refine", "--quick", "--format", "csv"])
    assert run.exit_code == 1 and "disagree" in run.output and "refine" in run.output
    run = CliRunner().invoke(app, ["bench", "sinkhorn", "--quick", "--threads", "2", "--format", "csv"])
    assert run.exit_code == 0, run.output
    assert seen_threads == [1, 1, 2]  # the default is one thread, --threads passes on


def test_a_failing_case_is_reported_and_the_others_still_run_and_are_written(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # a full suite once lost 80 minutes of results when its last case failed: every finished case
    # is on disk before the next one starts, and a failure is one more entry, not the end
    out, doc = tmp_path / "bench.json", tmp_path / "bench.md"
    written_before: list[list[str]] = []

    def fake_run(name: str, quick: bool, threads: int):  # noqa: ANN202 - CaseResult
        written_before.append([c["name"] for c in json.loads(out.read_text())["cases"]] if out.exists() else [])
        if name == "refine":
            raise harness.CaseFailed(name, 1, "ValueError: 12 batches of 8 need more than 60 samples")
        return harness.CaseResult.from_json(result(name).to_json() | {"measured_utc": "2026-12-24T23:00:00+00:00"})

    monkeypatch.setattr(harness, "run_isolated", fake_run)
    args = [
        "bench",
        "sinkhorn",
        "refine",
        "box-collision",
        "--out",
        str(out),
        "--markdown",
        str(doc),
        "--format",
        "csv",
    ]
    run = CliRunner().invoke(app, args)
    assert run.exit_code == 1 and "refine" in run.output and "12 batches" in run.output
    assert written_before == [[], ["sinkhorn"], ["sinkhorn"]]
    content = json.loads(out.read_text())
    assert [c["name"] for c in content["cases"]] == ["sinkhorn", "box-collision"]
    assert content["failed"] == [
        {"name": "refine", "exit": 1, "stderr": "ValueError: 12 batches of 8 need more than 60 samples"}
    ]
    text = doc.read_text()
    assert "## Failed" in text and "12 batches of 8" in text and "- measured: 2026-12-24T23:00:00+00:00" in text


def test_resume_keeps_the_finished_cases_and_runs_the_others(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    out = tmp_path / "bench.json"
    ran: list[str] = []

    def fake_run(name: str, quick: bool, threads: int):  # noqa: ANN202 - CaseResult
        ran.append(name)
        return result(name)

    monkeypatch.setattr(harness, "run_isolated", fake_run)
    harness.write_json(out, [result("sinkhorn")], quick=True)
    run = CliRunner().invoke(app, ["bench", "sinkhorn", "refine", "--quick", "--out", str(out), "--resume"])
    assert run.exit_code == 0, run.output
    assert ran == ["refine"] and "kept 1 case(s)" in run.output
    assert [c["name"] for c in json.loads(out.read_text())["cases"]] == ["sinkhorn", "refine"]
    # nothing left to run: said, exit 2
    run = CliRunner().invoke(app, ["bench", "sinkhorn", "refine", "--quick", "--out", str(out), "--resume"])
    assert run.exit_code == 2 and "nothing to run" in run.output and ran == ["refine"]
    # a file of the other --quick setting, another machine or another schema is refused by name
    run = CliRunner().invoke(app, ["bench", "refine", "--out", str(out), "--resume"])
    assert isinstance(run.exception, ValueError) and "field 'quick'" in str(run.exception) and ran == ["refine"]
    other = json.loads(out.read_text())
    other["machine"]["cpu"] = "another CPU"
    out.write_text(json.dumps(other))
    with pytest.raises(ValueError, match="machine.cpu"):
        harness.read_json(out, quick=True)
    other["machine"]["cpu"], other["cases"] = harness.machine()["cpu"], [{"name": "refine"}]
    out.write_text(json.dumps(other))
    with pytest.raises(ValueError, match="field 'cases'.*KeyError"):
        harness.read_json(out, quick=True)
    out.write_text(json.dumps({"schema": 1}))
    with pytest.raises(ValueError, match="schema"):
        harness.read_json(out, quick=True)
    assert CliRunner().invoke(app, ["bench", "refine", "--resume"]).exit_code == 2  # --resume needs --out
