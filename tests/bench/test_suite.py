"""The benchmark suite's plumbing: registry, results files, the Markdown report, exit status
(the measurements themselves run with `cmmi-bench bench`)."""

from __future__ import annotations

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
