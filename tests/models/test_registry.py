"""The registry: every model and ablation, its paper row, and that each ablation changes exactly
what its name says (the config differs only in those fields; the loss term is absent; the module
is not built or not called)."""

from __future__ import annotations

from dataclasses import fields, replace
from pathlib import Path

import pytest
import torch

from cmmi_bench.models import cmmi as cmmi_module
from cmmi_bench.models.cmmi import PERCEPTION, PLANNING, CMMIModel
from cmmi_bench.models.config import ModelConfig, preset
from cmmi_bench.models.data import DrivingDataset, collate
from cmmi_bench.models.registry import ABLATIONS, INFERENCE_ONLY, MODELS, all_specs, resolve

SAMPLES = Path(__file__).resolve().parents[2] / "data_samples" / "synthetic"
#: Small enough that a forward pass of every variant takes well under a second.
BASE = replace(
    preset("tiny"),
    dim=16,
    bev_channels=8,
    heads=2,
    layers=1,
    max_points=512,
    steps=2,
    refine_iterations=2,
    flow_layers=1,
)

#: What each ablation's name says it changes, written out here independently of the registry.
EXPECTED_FIELDS = {
    "bevfusion": {"fusion"},
    "lidar-only": {"use_camera", "fusion"},
    "no-dcmt": {"prompts"},
    "no-prompts": {"prompts"},
    "no-reg": {"reg_weight"},
    "no-ot-loss": {"ot_weight"},
    "no-unf": {"unf_weight"},
    "no-consist": {"consist_weight"},
    "match-only": {"diversity_weight", "consistency_weight"},
    "match-diversity": {"consistency_weight"},
    "no-prior": {"refine_prior"},
    "no-drcm": {"refine_drcm"},
    "no-srcm": {"refine_srcm"},
    "no-smooth": {"refine_smooth"},
    "no-refine": {"refine"},
}
#: The loss term an ablation removes (absent from the computed losses).
REMOVED_LOSS = {"no-reg": "reg", "no-ot-loss": "ot", "no-unf": "unf", "no-consist": "consist"}


def _diff(a: ModelConfig, b: ModelConfig) -> set[str]:
    return {f.name for f in fields(ModelConfig) if getattr(a, f.name) != getattr(b, f.name)}


@pytest.fixture(scope="module")
def batch():
    ds = DrivingDataset(SAMPLES, BASE, limit=2)
    return collate([ds[0], ds[1]])


def test_every_issue_ablation_and_model_is_registered_with_a_paper_row():
    assert set(ABLATIONS) == set(EXPECTED_FIELDS)
    assert set(MODELS) == {"cmmi", "dfm", "ego-mlp", "constant-velocity"}
    assert (
        resolve("cmmi", "no-dcmt").rows[0].table == "abl-manner"
        and resolve("cmmi", "no-dcmt").rows[0].row == "w/o DCMT"
    )
    for spec in all_specs():
        if spec.model in ("cmmi", "dfm"):
            assert spec.rows, spec
    assert set(INFERENCE_ONLY) == {"no-prior", "no-drcm", "no-srcm", "no-smooth", "no-refine"}
    with pytest.raises(ValueError):
        resolve("dfm", "no-dcmt")
    with pytest.raises(ValueError):
        resolve("cmmi", "no-such-thing")


@pytest.mark.parametrize("name", sorted(EXPECTED_FIELDS))
def test_ablation_config_differs_only_in_its_fields(name):
    full = resolve("cmmi").config(base=BASE)
    ablated = resolve("cmmi", name).config(base=BASE)
    assert _diff(full, ablated) == EXPECTED_FIELDS[name]


@pytest.mark.parametrize("name", sorted(REMOVED_LOSS))
def test_loss_ablation_removes_exactly_its_term(name, batch):
    torch.manual_seed(0)
    full = CMMIModel(resolve("cmmi").config(base=BASE)).eval()
    ablated = CMMIModel(resolve("cmmi", name).config(base=BASE)).eval()
    for stage in (PERCEPTION, PLANNING):
        with torch.no_grad():
            a = set(full.losses(batch, stage, generator=torch.Generator().manual_seed(0)))
            b = set(ablated.losses(batch, stage, generator=torch.Generator().manual_seed(0)))
        assert a - b == {REMOVED_LOSS[name]}, (stage, a, b)


#: Where each removable term is computed (module, attribute): the ablation must not call it.
_LOSS_COMPUTATION = {
    "unf": ("cmmi_bench.models.dcmt", "gaussian_nll"),
    "consist": ("cmmi_bench.models.dcmt", "sinkhorn_distance"),
    "ot": ("cmmi_bench.models.agot", "AffinityGuidedOT.transport_loss"),
    "reg": ("cmmi_bench.models.agot", "AffinityGuidedOT.regularization_loss"),
}


def _count_calls(monkeypatch) -> dict[str, list[int]]:
    import importlib

    calls: dict[str, list[int]] = {}
    for term, (module_name, attr) in _LOSS_COMPUTATION.items():
        owner = importlib.import_module(module_name)
        *parents, leaf = attr.split(".")
        for parent in parents:
            owner = getattr(owner, parent)
        original = getattr(owner, leaf)
        calls[term] = []
        monkeypatch.setattr(owner, leaf, lambda *a, _o=original, _c=calls[term], **k: _c.append(1) or _o(*a, **k))
    return calls


@pytest.mark.parametrize("name", sorted(REMOVED_LOSS))
def test_loss_ablation_skips_its_computation_and_changes_nothing_else(name, batch, monkeypatch):
    """Same weights: the ablated model never computes its term, and every token, map and other
    loss term is identical to the full model's (the weight-0 term changed nothing else)."""
    calls = _count_calls(monkeypatch)
    torch.manual_seed(0)
    full = CMMIModel(resolve("cmmi").config(base=BASE)).eval()
    ablated = CMMIModel(resolve("cmmi", name).config(base=BASE)).eval()
    ablated.load_state_dict(full.state_dict())
    removed = REMOVED_LOSS[name]
    with torch.no_grad():
        for c in calls.values():
            c.clear()
        a, enc_a = full.losses(batch, PLANNING, generator=torch.Generator().manual_seed(0)), full.encode(batch)
        counts_full = {k: len(v) for k, v in calls.items()}
        for c in calls.values():
            c.clear()
        b, enc_b = ablated.losses(batch, PLANNING, generator=torch.Generator().manual_seed(0)), ablated.encode(batch)
        counts_ablated = {k: len(v) for k, v in calls.items()}
    assert counts_full[removed] > 0 and counts_ablated[removed] == 0, (counts_full, counts_ablated)
    assert {k: v for k, v in counts_full.items() if k != removed} == {
        k: v for k, v in counts_ablated.items() if k != removed
    }
    assert set(a) - set(b) == {removed}
    for key in b:
        assert torch.equal(a[key], b[key]), key
    for field in ("visual", "bev", "text", "ego", "bev_map"):
        assert torch.equal(getattr(enc_a, field), getattr(enc_b, field)), field


def _called(model: CMMIModel, batch) -> set[str]:
    """Names of the top-level submodules any part of which runs during training losses and prediction."""
    seen: set[str] = set()
    hooks = [m.register_forward_hook(lambda *_, n=n.split(".")[0]: seen.add(n)) for n, m in model.named_modules() if n]
    with torch.no_grad():
        model.eval()
        model.losses(batch, PERCEPTION)
        model.losses(batch, PLANNING, generator=torch.Generator().manual_seed(0))
        model.predict(batch, generator=torch.Generator().manual_seed(0))
    for h in hooks:
        h.remove()
    return seen


def test_interaction_ablations_build_and_call_the_modules_their_names_say(batch):
    full = _called(CMMIModel(resolve("cmmi").config(base=BASE)), batch)
    assert {"camera", "lidar", "agot", "dcmt", "detection", "segmentation"} <= full
    expectations = {
        "bevfusion": ({"camera_bev", "fuser"}, {"agot"}),
        "lidar-only": (set(), {"camera", "agot"}),
        "no-dcmt": ({"prompt_visual", "prompt_bev"}, {"dcmt"}),
        "no-prompts": (set(), {"dcmt"}),
    }
    for name, (added, removed) in expectations.items():
        got = _called(CMMIModel(resolve("cmmi", name).config(base=BASE)), batch)
        assert got == (full | added) - removed, (name, got ^ full)


def test_potr_ablations_switch_one_term_and_no_refine_does_not_call_potr(batch, monkeypatch):
    full = CMMIModel(resolve("cmmi").config(base=BASE)).refinement_config()
    for name, term in (("no-prior", "prior"), ("no-drcm", "drcm"), ("no-srcm", "srcm"), ("no-smooth", "smooth")):
        got = CMMIModel(resolve("cmmi", name).config(base=BASE)).refinement_config()
        assert {f.name for f in fields(got) if getattr(got, f.name) != getattr(full, f.name)} == {term}
    calls = []
    import cmmi_bench.models.refine as refine

    original = refine.refine_candidates
    monkeypatch.setattr(refine, "refine_candidates", lambda *a, **k: calls.append(1) or original(*a, **k))
    torch.manual_seed(0)
    model = CMMIModel(resolve("cmmi", "no-refine").config(base=BASE)).eval()
    out = model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert not calls
    assert torch.equal(out.candidates[..., :2], out.raw_candidates) and out.scores[:, -1].eq(1).all()
    CMMIModel(resolve("cmmi").config(base=BASE)).eval().predict(batch, generator=torch.Generator().manual_seed(0))
    assert calls


def test_potr_prior_covariance_is_the_planners_posterior_spread(batch, monkeypatch):
    """predict hands POTR each candidate's DFM posterior covariance and the final state's for the
    common scoring prior; ``refine_prior_covariance="identity"`` hands it none."""
    import cmmi_bench.models.refine as refine

    seen: list[dict] = []
    original = refine.refine_candidates
    monkeypatch.setattr(refine, "refine_candidates", lambda *a, **k: seen.append(k) or original(*a, **k))
    for covariance in ("posterior", "identity"):
        torch.manual_seed(0)
        model = CMMIModel(replace(resolve("cmmi").config(base=BASE), refine_prior_covariance=covariance)).eval()
        samples = model.planner.sample_with_covariance(
            *model.context(model.encode(batch)), BASE.steps, generator=torch.Generator().manual_seed(0)
        )
        model.predict(batch, generator=torch.Generator().manual_seed(0))
        if covariance == "posterior":
            assert torch.equal(seen[-1]["prior_covariance"], samples.covariance)
            assert torch.equal(seen[-1]["given_prior_covariance"], samples.covariance[:, -1])
        else:
            assert seen[-1]["prior_covariance"] is None and seen[-1]["given_prior_covariance"] is None


def test_plan_loss_ablations_drop_their_terms(batch):
    torch.manual_seed(0)
    for name, expect in (("match-only", ("match",)), ("match-diversity", ("match", "diversity"))):
        cfg = resolve("cmmi", name).config(base=BASE)
        model = CMMIModel(cfg).eval()
        enc = model.encode(batch)
        ctx, mask = model.context(enc)
        with torch.no_grad():
            out = model.planner.losses(
                ctx, mask, batch["target"][..., :2], batch["target_valid"], generator=torch.Generator().manual_seed(0)
            )
        total = out.match + (cfg.diversity_weight * out.diversity if "diversity" in expect else 0.0)
        assert float(out.plan) == pytest.approx(float(total), rel=1e-6)


def test_baselines_configs():
    dfm = resolve("dfm").config(base=BASE)
    assert (dfm.use_camera, dfm.use_lidar, dfm.refine, dfm.fusion.value, dfm.prompts.value) == (
        True,
        False,
        False,
        "none",
        "none",
    )
    model = CMMIModel(dfm)
    assert model.agot is None and model.dcmt is None and model.lidar is None and model.detection is None
    assert CMMIModel(resolve("ego-mlp").config(base=BASE)).planner is None
    assert cmmi_module.LOSS_WEIGHTS["plan"] == "match_weight"


def test_every_claimed_paper_row_exists_in_the_published_tables() -> None:
    """The registry's rows name tables as `cmmi-bench table` does, and labels the paper prints."""
    from cmmi_bench.models.registry import all_specs
    from cmmi_bench.paper.catalog import TABLES
    from cmmi_bench.paper.published import load_published

    claimed = {(row.table, row.row) for spec in all_specs() for row in spec.rows if not row.table.startswith("fig-")}
    assert claimed
    for table, label in claimed:
        assert table in TABLES, table
        assert label in {r.method for r in load_published(table)}, (table, label)
