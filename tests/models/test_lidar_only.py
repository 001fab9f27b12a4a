"""The ``lidar-only`` ablation removes exactly the camera and keeps DCMT (on the BEV and text tokens)."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from cmmi_bench.models.cmmi import PERCEPTION, PLANNING, CMMIModel
from cmmi_bench.models.registry import resolve

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_stage_losses import BASE, batch  # noqa: E402, F401 (the small config and its two-sample batch fixture)


def test_lidar_only_drops_the_camera_parameters_and_nothing_else():
    full = {name for name, _ in CMMIModel(resolve("cmmi").config(base=BASE)).named_parameters()}
    lidar_only = {name for name, _ in CMMIModel(resolve("cmmi", "lidar-only").config(base=BASE)).named_parameters()}
    assert lidar_only < full
    # the camera encoder, the camera-LiDAR AGOT and DCMT's visual-text AGOT: the modules that read camera tokens
    assert {
        name.split(".")[0] if not name.startswith("dcmt.") else ".".join(name.split(".")[:2])
        for name in full - lidar_only
    } == {"camera", "agot", "dcmt.visual_text"}
    assert not any(name.startswith("camera") for name in lidar_only)


def test_lidar_only_calls_dcmt_and_trains_its_losses(batch):  # noqa: F811 (the imported fixture)
    torch.manual_seed(0)
    model = CMMIModel(resolve("cmmi", "lidar-only").config(base=BASE)).train()
    assert model.camera is None and model.agot is None and model.prompt_bev is None and model.dcmt.visual_text is None
    calls = []
    model.dcmt.register_forward_hook(lambda *_: calls.append(1))
    for stage in (PERCEPTION, PLANNING):
        model.zero_grad()
        losses = model.losses(batch, stage, generator=torch.Generator().manual_seed(0))
        assert {"unf", "consist", "ot", "reg"} <= set(losses), (stage, set(losses))
        total = model.total_loss(losses)
        assert torch.isfinite(total)
        total.backward()
        for name, module in (("flow", model.dcmt.flow), ("bev_text", model.dcmt.bev_text), ("lidar", model.lidar)):
            grads = [p.grad for p in module.parameters() if p.grad is not None]
            assert grads and sum(float(g.abs().sum()) for g in grads) > 0, (stage, name)
    assert len(calls) == 2
    with torch.no_grad():
        enc = model.eval().encode(batch)
        out = model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert enc.visual is None and enc.bev.shape == (2, BASE.bev_tokens, BASE.dim)
    assert out.trajectory.shape == (2, 8, 3) and torch.isfinite(out.trajectory).all()
