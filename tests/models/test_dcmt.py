"""``cmmi_bench.models.dcmt``: the coupling flow (inverse, log-det vs the autograd Jacobian) and DCMT.

The log-determinants are checked against ``torch.linalg.slogdet`` of the Jacobian that
``torch.autograd.functional.jacobian`` builds; the NLL against scipy's Gaussian log-density;
the consistency loss against POT run on the same latents.
"""

from __future__ import annotations

import numpy as np
import ot
import pytest
import torch
from scipy.stats import multivariate_normal

from cmmi_bench.models.dcmt import DCMTOutput, ModalityTransfer, TokenFlow

DIM = 6


def scrambled_flow(dim: int = DIM, layers: int = 3, seed: int = 0) -> TokenFlow:
    """A flow far from its identity initialisation (every parameter randomised)."""
    torch.manual_seed(seed)
    flow = TokenFlow(dim, layers=layers, hidden=16).double()
    with torch.no_grad():
        for parameter in flow.parameters():
            parameter.copy_(0.4 * torch.randn_like(parameter))
    return flow


def test_flow_inverts_over_any_leading_shape():
    flow = scrambled_flow()
    x = torch.randn(2, 3, 5, DIM, dtype=torch.float64)
    z, logdet = flow(x)
    assert z.shape == x.shape and logdet.shape == x.shape[:-1]
    assert not torch.allclose(z, x)
    assert (flow.inverse(z) - x).abs().max() < 1e-5
    single = TokenFlow(5, layers=2).float()  # odd width, float32
    with torch.no_grad():
        for parameter in single.parameters():
            parameter.copy_(0.3 * torch.randn_like(parameter))
    y = torch.randn(4, 7, 5)
    assert (single.inverse(single(y)[0]) - y).abs().max() < 1e-5


def test_logdet_equals_the_autograd_jacobian():
    flow = scrambled_flow()
    g = torch.Generator().manual_seed(1)
    for x in torch.randn(4, DIM, generator=g, dtype=torch.float64):
        jacobian = torch.autograd.functional.jacobian(lambda t: flow(t)[0], x)
        sign, logabsdet = torch.linalg.slogdet(jacobian)
        assert sign != 0
        assert float(flow(x)[1].detach()) == pytest.approx(float(logabsdet), abs=1e-10)


def test_nll_is_the_gaussian_change_of_variables():
    flow = scrambled_flow()
    x = torch.randn(2, 3, DIM, dtype=torch.float64)
    mask = torch.tensor([[True, True, False], [True, False, True]])
    z, _ = flow(x)
    expected = []
    for token, latent in zip(x[mask], z[mask]):
        jacobian = torch.autograd.functional.jacobian(lambda t: flow(t)[0], token)
        expected.append(
            -multivariate_normal(np.zeros(DIM), np.eye(DIM)).logpdf(latent.detach().numpy())
            - float(torch.linalg.slogdet(jacobian)[1])
        )
    assert float(flow.nll(x, mask).detach()) == pytest.approx(np.mean(expected), rel=1e-10)


def inputs(seed: int, batch: int = 2):
    g = torch.Generator().manual_seed(seed)
    visual = torch.randn(batch, 7, DIM * 2, generator=g)
    bev = torch.randn(batch, 5, DIM * 2, generator=g)
    text = torch.randn(batch, 4, DIM * 2, generator=g)
    text_mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    return visual, bev, text, text_mask


def test_dcmt_shapes_finite_differentiable_losses():
    torch.manual_seed(2)
    dcmt = ModalityTransfer(DIM * 2, flow_layers=2, heads=2)
    visual, bev, text, text_mask = inputs(2)
    visual.requires_grad_(True)
    out = dcmt(visual, bev, text, text_mask)
    assert isinstance(out, DCMTOutput)
    assert out.visual.shape == visual.shape and out.bev.shape == bev.shape
    assert out.visual_text.plan.shape == (2, 7, 4) and out.bev_text.plan.shape == (2, 5, 4)
    assert (out.visual_text.plan[1, :, 2:] == 0).all() and (out.bev_text.plan[0, :, 3] == 0).all()
    losses = (out.unf_loss, out.consist_loss, out.ot_loss, out.transport_loss, out.reg_loss)
    assert all(loss.ndim == 0 and torch.isfinite(loss) for loss in losses)
    assert float((out.ot_loss - out.transport_loss - out.reg_loss).detach()) == pytest.approx(0.0, abs=1e-5)
    (out.visual.square().mean() + out.bev.square().mean() + out.unf_loss + out.consist_loss + out.ot_loss).backward()
    assert torch.isfinite(visual.grad).all() and visual.grad.abs().sum() > 0
    for name, parameter in dcmt.named_parameters():
        assert parameter.grad is not None and torch.isfinite(parameter.grad).all(), name
    assert dcmt.flow.blocks[0][1].conditioner[-1].weight.grad.abs().sum() > 0  # the flow learns


def test_padded_text_tokens_do_not_change_any_output():
    torch.manual_seed(3)
    dcmt = ModalityTransfer(DIM * 2, flow_layers=2, heads=2)
    visual, bev, text, text_mask = inputs(3)
    with torch.no_grad():
        out = dcmt(visual, bev, text, text_mask)
        padded = dcmt(visual, bev, torch.where(text_mask[:, :, None], text, 1e3 * torch.randn_like(text)), text_mask)
        valid_changed = dcmt(visual, bev, torch.where(text_mask[:, :, None], text + 0.5, text), text_mask)
    for field in ("visual", "bev", "unf_loss", "consist_loss", "ot_loss"):
        np.testing.assert_allclose(getattr(padded, field).numpy(), getattr(out, field).numpy(), rtol=1e-6, atol=1e-6)
    assert not torch.allclose(valid_changed.visual, out.visual)  # real text tokens do matter
    assert not torch.allclose(valid_changed.consist_loss, out.consist_loss)


def test_consistency_loss_is_the_sum_of_pot_sinkhorn_distances_between_latents():
    torch.manual_seed(4)
    dcmt = ModalityTransfer(DIM * 2, flow_layers=2, heads=2, epsilon=0.2, iterations=15).double()
    visual, bev, text, text_mask = (t.double() if t.is_floating_point() else t for t in inputs(4))
    with torch.no_grad():
        out = dcmt(visual, bev, text, text_mask)
        latents = [dcmt.flow(t)[0].numpy() for t in (visual, bev, text)]
    expected = 0.0
    for i in range(2):
        z_visual, z_bev, z_text = latents[0][i], latents[1][i], latents[2][i][text_mask[i].numpy()]
        for x, y in ((z_text, z_visual), (z_text, z_bev), (z_bev, z_visual)):
            cost = ot.dist(x, y) / x.shape[1]
            plan = ot.bregman.sinkhorn_log(
                np.full(len(x), 1 / len(x)),
                np.full(len(y), 1 / len(y)),
                cost,
                0.2,
                numItermax=15,
                stopThr=0.0,
                warn=False,
            )
            expected += (plan * cost).sum() / 2
    assert float(out.consist_loss) == pytest.approx(expected, rel=1e-10)


def test_lidar_only_dcmt_runs_the_same_steps_on_bev_and_text():
    """Without a camera: L_unf over BEV and text (scipy's Gaussian log-density), L_consist the one
    text-BEV Sinkhorn distance (POT on the same latents), and B^ identical to the three-modality
    DCMT's with the same weights (the BEV path never reads the camera tokens)."""
    torch.manual_seed(5)
    full = ModalityTransfer(DIM * 2, flow_layers=2, heads=2, epsilon=0.2, iterations=15).double()
    with torch.no_grad():
        for parameter in full.flow.parameters():
            parameter.copy_(0.3 * torch.randn_like(parameter))  # away from the identity start
    lidar_only = ModalityTransfer(
        DIM * 2, with_visual=False, flow_layers=2, heads=2, epsilon=0.2, iterations=15
    ).double()
    assert lidar_only.visual_text is None
    missing, unexpected = lidar_only.load_state_dict(full.state_dict(), strict=False)
    assert not missing and unexpected and all(k.startswith("visual_text.") for k in unexpected)
    visual, bev, text, text_mask = (t.double() if t.is_floating_point() else t for t in inputs(5))
    with torch.no_grad():
        out = lidar_only(None, bev, text, text_mask)
        reference = full(visual, bev, text, text_mask)
        (z_bev, logdet_bev), (z_text, logdet_text) = (
            full.flow(bev),
            full.flow(torch.where(text_mask[:, :, None], text, 0.0)),
        )
    assert out.visual is None and out.visual_text is None
    assert torch.equal(out.bev, reference.bev) and torch.equal(out.bev_text.plan, reference.bev_text.plan)
    gauss = multivariate_normal(np.zeros(DIM * 2), np.eye(DIM * 2))
    nll_bev = np.mean(-gauss.logpdf(z_bev.reshape(-1, DIM * 2).numpy()) - logdet_bev.reshape(-1).numpy())
    nll_text = np.mean(-gauss.logpdf(z_text[text_mask].numpy()) - logdet_text[text_mask].numpy())
    assert float(out.unf_loss) == pytest.approx(nll_bev + nll_text, rel=1e-10)
    expected = 0.0
    for i in range(2):
        x, y = z_text[i][text_mask[i]].numpy(), z_bev[i].numpy()
        cost = ot.dist(x, y) / x.shape[1]
        plan = ot.bregman.sinkhorn_log(
            np.full(len(x), 1 / len(x)), np.full(len(y), 1 / len(y)), cost, 0.2, numItermax=15, stopThr=0.0, warn=False
        )
        expected += (plan * cost).sum() / 2
    assert float(out.consist_loss) == pytest.approx(expected, rel=1e-10)
    assert float(out.transport_loss) == pytest.approx(
        float(full.bev_text.transport_loss(reference.bev_text)), rel=1e-12
    )
    assert float(out.reg_loss) == pytest.approx(float(full.bev_text.regularization_loss().detach()), rel=1e-12)
    with pytest.raises(ValueError, match="without visual"):
        lidar_only(visual, bev, text, text_mask)
    with pytest.raises(ValueError, match="with visual"):
        full(None, bev, text, text_mask)


def test_unf_is_bounded_below_and_cannot_shrink_the_tokens():
    """L_unf reads the tokens detached (no gradient reaches them, so an encoder cannot collapse
    them) and every log-scale is clamped: minimising L_unf over the flow on tokens shrunk a
    million-fold stays above M (D/2 log 2 pi - layers 3 (D + ceil(D/2))), the bound by hand."""
    dim, layers = 8, 2
    torch.manual_seed(5)
    dcmt = ModalityTransfer(dim, flow_layers=layers, heads=2)
    g = torch.Generator().manual_seed(6)
    tokens = [torch.nn.Parameter(1e-6 * torch.randn(2, n, dim, generator=g)) for n in (7, 5, 4)]
    bound = 3 * (0.5 * dim * np.log(2 * np.pi) - layers * 3.0 * (dim + int(np.ceil(dim / 2))))
    assert dcmt.flow.nll_lower_bound() * 3 == pytest.approx(bound)
    unf = dcmt(*tokens, losses=("unf",)).unf_loss
    unf.backward()
    assert all(t.grad is None for t in tokens)  # the tokens get nothing from L_unf
    start = float(sum(dcmt.flow.nll(t.detach()) for t in tokens).detach())
    assert float(unf.detach()) == pytest.approx(start, rel=1e-6)  # what L_unf is
    optimizer = torch.optim.Adam(dcmt.flow.parameters(), lr=0.2)
    lowest = np.inf
    for _ in range(60):  # the flow alone, as L_unf trains it
        unf = sum(dcmt.flow.nll(t.detach()) for t in tokens)
        optimizer.zero_grad()
        unf.backward()
        optimizer.step()
        lowest = min(lowest, float(unf.detach()))
    assert bound < lowest < start - 100.0  # driven far down by the shrunk tokens' density, never through the bound
    for block in dcmt.flow.blocks:  # the clamp: ActNorm's effective log-scale is below 3 whatever its parameter
        x = torch.randn(3, dim, dtype=torch.float64)
        actnorm = block[0].double()
        jacobian = torch.autograd.functional.jacobian(lambda t: actnorm(t)[0], x[0])
        logdet = float(actnorm(x)[1][0].detach())
        assert logdet == pytest.approx(float(torch.linalg.slogdet(jacobian)[1]), abs=1e-10)
        assert logdet <= 3.0 * dim
