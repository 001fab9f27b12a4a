"""The bookkeeping of ``cmmi-bench results``: which models it trains, how it sums up seeds,
the targets and the ablation deltas against the paper (the training itself is the train/run
commands' own tests; a whole job takes CPU-hours)."""

from __future__ import annotations

import json

import pytest

from cmmi_bench.cli.results_job import (
    ResultsPlan,
    _check_plan,
    _summarise,
    export_first_seed,
    jobs,
    results_markdown,
)
from cmmi_bench.core.errors import InputError
from cmmi_bench.models.registry import INFERENCE_ONLY

WORLD = {
    "counts": {"all": {"scenes": 10, "dropped_trivial": 5, "dropped_expert_fails": 1, "kept": 4}},
    "pdms_on_kept": {"constant_velocity": 20.0, "expert": 97.0, "pdm_closed": 90.0},
    "generator": "9.9.9",
}


def _scores(plan: ResultsPlan, pdms: dict[str, list[float]]) -> dict[str, dict[str, float]]:
    """Every run the job makes, PDMS from ``pdms`` by variant (per seed), EPDMS = PDMS - 1."""
    out = {}
    for variant, values in pdms.items():
        for seed, value in zip(plan.seeds, values):
            out[f"{variant}-s{seed}"] = {"pdms": value, "epdms": value - 1.0}
    return out


def test_default_plan_trains_every_variant_of_the_trained_ablation_tables() -> None:
    plan = ResultsPlan()
    assert set(plan.ablations) == {
        "bevfusion",
        "lidar-only",
        "no-dcmt",
        "no-prompts",
        "no-reg",
        "no-ot-loss",
        "no-unf",
        "no-consist",
        "match-only",
        "match-diversity",
    }
    names = [j.name for j in jobs(plan)]
    assert names[:3] == ["cmmi-s0", "cmmi-s1", "cmmi-s2"] and len(names) == 9 + 10


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"seeds": ()}, "--seeds"),
        ({"ablation_seeds": 4}, "--ablation-seeds"),
        ({"ablations": ("no-prior",)}, "--ablation"),
        ({"lr_schedule": "linear"}, "--lr-schedule"),
    ],
)
def test_bad_plans_are_refused(kwargs: dict, field: str) -> None:
    with pytest.raises(InputError, match=field):
        ResultsPlan(**kwargs)


def test_another_plan_in_the_same_folder_is_refused(tmp_path) -> None:
    _check_plan(tmp_path, ResultsPlan(seeds=(0,)))
    _check_plan(tmp_path, ResultsPlan(seeds=(0,)))  # the same plan resumes
    with pytest.raises(InputError, match="another --out"):
        _check_plan(tmp_path, ResultsPlan(seeds=(0, 1)))


def test_summary_means_targets_and_ablation_signs() -> None:
    plan = ResultsPlan(seeds=(0, 1), ablation_seeds=1, ablations=("no-reg",))
    pdms = {
        "cmmi": [60.0, 70.0],  # mean 65
        "dfm": [50.0, 54.0],  # mean 52
        "ego-mlp": [62.0, 62.0],  # mean 62: cmmi only 3 above
        "cmmi-no-reg": [58.0],  # seed 0 only: 58 - 60 = -2 (the paper: 91.1 - 92.2 = -1.1, agrees)
        **{f"cmmi-{a}": [61.0, 72.0] for a in INFERENCE_ONLY},  # +1.5 over the full model: every refine sign disagrees
    }
    scores = {**_scores(plan, pdms), "constant-velocity": {"pdms": 20.0, "epdms": 19.0}}
    scores["expert"] = {"pdms": 97.0, "epdms": 95.0}
    worlds = {
        "train": WORLD,
        "test": WORLD,
    }
    results = {**_summarise(plan, worlds, scores, 4, 1.0), "compute": {"train_s": 600.0, "run_s": 60.0}}
    cmmi = results["main"]["cmmi"]["pdms"]
    assert cmmi["mean"] == 65.0 and cmmi["sd"] == pytest.approx(50.0**0.5) and (cmmi["min"], cmmi["max"]) == (60, 70)
    assert [(t["margin"], t["met"]) for t in results["targets"]] == [(3.0, False), (45.0, True), (13.0, True)]
    by_variant = {(a["variant"], a["metric"]): a for a in results["ablations"]}
    reg = by_variant[("no-reg", "pdms")]
    assert (reg["delta"], reg["ours_full"], reg["sign_agrees"]) == (-2.0, 60.0, True)
    assert reg["paper_delta"] == pytest.approx(91.1 - 92.2)
    assert by_variant[("no-reg", "epdms")]["paper_delta"] == pytest.approx(86.0 - 87.0)
    refine = [a for a in results["ablations"] if a["table"] == "abl-refine"]
    assert {a["variant"] for a in refine} == {"no-prior", "no-drcm", "no-srcm", "no-smooth"}
    assert all(a["delta"] == 1.5 and not a["sign_agrees"] for a in refine)
    # no-reg's 58 lies below every full seed (60, 70); the refine variants' 66.5 inside them
    assert reg["beyond_full_seed_range"] and reg["full_seed_range"] == [60.0, 70.0]
    assert not any(a["beyond_full_seed_range"] for a in refine if a["metric"] == "pdms")
    text = results_markdown(json.loads(json.dumps(results)))
    assert "its trainings took 10 min and its runs 1 min of wall time in all" in text
    assert "(generator 9.9.9, " in text
    assert "cmmi >= ego-mlp + 5 PDMS: margin +3.00 PDMS, **not met**" in text
    assert text.count("| **disagrees** |") == 4
    assert (
        "| abl-interaction | no-reg | PDMS | 1 | 58.00 | -2.00 | 91.1 | -1.1 | agrees | yes | 60.00 … 70.00 |" in text
    )
    assert "| cmmi | 2 | 65.00 ± 7.07 (60.00 … 70.00) |" in text


def test_compute_seconds_add_up_every_training_and_run_on_disk(tmp_path) -> None:
    from cmmi_bench.cli.results_job import _compute_seconds

    for name, seconds in (("cmmi-s0", 100.0), ("dfm-s0", 20.5)):
        (tmp_path / "train" / name).mkdir(parents=True)
        (tmp_path / "train" / name / "train.json").write_text(json.dumps({"seconds": seconds}))
    (tmp_path / "runs" / "cmmi-s0").mkdir(parents=True)
    (tmp_path / "runs" / "cmmi-s0" / "run.json").write_text(json.dumps({"timings": {"seconds": 3.0}}))
    assert _compute_seconds(tmp_path) == {"train_s": 120.5, "run_s": 3.0}


def test_the_first_seeds_checkpoints_are_exported_by_model(tmp_path) -> None:
    plan = ResultsPlan(seeds=(3, 4))
    for name in ("cmmi-s3", "cmmi-s4", "dfm-s3", "ego-mlp-s3"):
        (tmp_path / "train" / name / "checkpoints").mkdir(parents=True)
        (tmp_path / "train" / name / "checkpoints" / "last.pt").write_bytes(name.encode())
    written = export_first_seed(plan, tmp_path, tmp_path / "shipped")
    assert [p.name for p in written] == ["cmmi.pt", "dfm.pt", "ego-mlp.pt"]
    assert [p.read_bytes() for p in written] == [b"cmmi-s3", b"dfm-s3", b"ego-mlp-s3"]
