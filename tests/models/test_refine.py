"""POTR: the grid convention, the cost terms against independent formulas, the ablation flags, refinement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import shapely
import torch
from scipy.ndimage import map_coordinates

from cmmi_bench.core.rasterize import BevGrid
from cmmi_bench.models.config import preset
from cmmi_bench.models.lm import batched_jacobian
from cmmi_bench.models.refine import (
    _CHUNK_PAIRS,
    CMMI_SEG_CLASSES,
    BevGridSpec,
    RefinementConfig,
    _band_positions,
    _box_term,
    _BoxFrames,
    _difference_gram_diagonal,
    _grid_constants,
    _normal_equations,
    _potr_blocks,
    _prepare_scene,
    _residual_blocks,
    box_distance,
    box_distance_gradient,
    model_refinement_config,
    potr_cost,
    refine_candidates,
    sample_bev,
    sample_bev_gradient,
)

BEV = BevGridSpec(-10.0, 30.0, -12.0, 12.0, 0.5)  # 80 x 48


def _close(actual: torch.Tensor, expected: torch.Tensor, rtol: float = 1e-6, atol: float = 1e-8) -> None:
    """np.testing.assert_allclose on tensors (torch.testing's first call costs seconds of imports)."""
    np.testing.assert_allclose(actual.detach().cpu().numpy(), expected.detach().cpu().numpy(), rtol=rtol, atol=atol)


def _scene(seed: int = 0, b: int = 2, k: int = 3, t: int = 8, smooth: bool = False):
    gen = torch.Generator().manual_seed(seed)
    if smooth:  # low-frequency class probabilities: an almost smooth risk field
        x, y = (torch.from_numpy(c) for c in BEV.pixel_centres())
        phase = torch.rand(b, 6, 1, 1, generator=gen, dtype=torch.float64) * 6
        raw = 1.2 + torch.sin(x[:, None] / 5 + phase) * torch.cos(y[None, :] / 4 + phase)
    else:
        raw = torch.rand(b, 6, *BEV.shape, generator=gen, dtype=torch.float64)
    seg = raw / raw.sum(1, keepdim=True)
    boxes = torch.zeros(b, 3, 7, dtype=torch.float64)
    boxes[..., 0] = torch.tensor([6.0, 12.0, 20.0])
    boxes[..., 1] = torch.rand(b, 3, generator=gen, dtype=torch.float64) * 4 - 2
    boxes[..., 3:6] = torch.tensor([4.5, 1.9, 1.6], dtype=torch.float64)
    boxes[..., 6] = torch.rand(b, 3, generator=gen, dtype=torch.float64)
    mask = torch.ones(b, 3, dtype=torch.bool)
    mask[-1, 2] = False
    base = torch.stack([torch.linspace(2.5, 20, t), torch.zeros(t)], -1).to(torch.float64)
    cands = base + 0.5 * torch.randn(b, k, t, 2, generator=gen, dtype=torch.float64)
    return seg, boxes, mask, cands


def test_grid_convention_rows_along_x_columns_along_y() -> None:
    assert BEV.shape == (80, 48)
    maps = torch.zeros(1, 1, *BEV.shape, dtype=torch.float64)
    maps[0, 0, 30, 7] = 1.0
    x, y = -10.0 + 30.5 * 0.5, -12.0 + 7.5 * 0.5  # that pixel's centre
    assert float(sample_bev(maps, torch.tensor([[[x, y]]], dtype=torch.float64), BEV)) == pytest.approx(1.0, abs=1e-12)
    assert float(sample_bev(maps, torch.tensor([[[x + 0.25, y]]], dtype=torch.float64), BEV)) == pytest.approx(
        0.5, abs=1e-12
    )  # half-way to row 31
    assert float(sample_bev(maps, torch.tensor([[[x, y + 0.5]]], dtype=torch.float64), BEV)) == pytest.approx(
        0.0, abs=1e-12
    )  # column 8
    rc = np.random.default_rng(0).uniform(0, 40, (5, 2))
    np.testing.assert_allclose(BEV.metres_to_pixels(BEV.pixels_to_metres(rc)), rc)
    xs, ys = BEV.pixel_centres()
    assert xs[30] == x and ys[7] == y
    devkit = BevGridSpec.from_bev_grid(BevGrid())
    assert devkit.shape == BevGrid().shape and devkit.pixel_centres()[0][0] == -50.0


@pytest.mark.parametrize("padding", ["border", "zeros"])
def test_sample_bev_equals_grid_sample_inside_and_outside_the_grid(padding: str) -> None:
    gen = torch.Generator().manual_seed(3)
    maps = torch.rand(3, 2, *BEV.shape, generator=gen, dtype=torch.float64)
    xy = torch.rand(3, 50, 2, generator=gen, dtype=torch.float64) * torch.tensor([60.0, 40.0]) - torch.tensor(
        [20.0, 20.0]
    )
    xy[:, :5] = torch.tensor([-10.0 + 0.25, -12.0 + 0.25], dtype=torch.float64)  # the first pixel centre, exactly
    rc = BEV.metres_to_pixels(xy)
    rows, cols = BEV.shape
    grid = torch.stack([2.0 * rc[..., 1] / (cols - 1) - 1.0, 2.0 * rc[..., 0] / (rows - 1) - 1.0], dim=-1).unsqueeze(2)
    expected = torch.nn.functional.grid_sample(maps, grid, mode="bilinear", padding_mode=padding, align_corners=True)
    _close(sample_bev(maps, xy, BEV, padding), expected.squeeze(-1).transpose(1, 2), rtol=1e-12, atol=1e-12)
    # rows of a problem subset read their own sample's map
    index = torch.tensor([2, 0, 2, 1])
    _close(
        sample_bev(maps, xy[index], BEV, padding, index),
        expected.squeeze(-1).transpose(1, 2)[index],
        rtol=1e-12,
        atol=1e-12,
    )


def test_box_distance_matches_shapely() -> None:
    rng = np.random.default_rng(1)
    boxes = np.array([[3.0, -1.0, 0.0, 4.5, 1.9, 1.5, 0.6], [-2.0, 4.0, 0.0, 2.0, 1.0, 1.0, -2.0]])
    points = rng.uniform(-6, 8, (200, 2))
    signed = box_distance(torch.from_numpy(points)[None], torch.from_numpy(boxes)[None]).numpy()[0]
    unsigned = box_distance(torch.from_numpy(points)[None], torch.from_numpy(boxes)[None], "unsigned").numpy()[0]
    for j, (cx, cy, _, length, width, _, yaw) in enumerate(boxes):
        corners = np.array([[length, width], [length, -width], [-length, -width], [-length, width]]) / 2
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        poly = shapely.Polygon(corners @ rot.T + [cx, cy])
        for i, p in enumerate(points):
            inside = poly.contains(shapely.Point(p))
            d = poly.exterior.distance(shapely.Point(p))
            assert unsigned[i, j] == pytest.approx(0.0 if inside else d, abs=1e-9)
            assert signed[i, j] == pytest.approx(-d if inside else d, abs=1e-9)


def _independent_terms(traj, prior, seg, boxes, mask, config, cov):
    """The paper's four terms with numpy/scipy/shapely, per (B, K)."""
    traj, prior = traj.numpy(), prior.numpy()
    b, k, t, _ = traj.shape
    delta = traj - prior
    precision = np.linalg.inv(cov.numpy())
    prior_term = config.prior_weight * np.einsum("bkti,tij,bktj->bk", delta, precision, delta)
    risk_map = np.einsum("bchw,c->bhw", seg.numpy(), np.array(config.class_weights))
    srcm = np.zeros((b, k))
    drcm = np.zeros((b, k))
    for bi in range(b):
        rc = BEV.metres_to_pixels(traj[bi].reshape(-1, 2))
        srcm[bi] = config.srcm_weight * map_coordinates(risk_map[bi], rc.T, order=1, mode="nearest").reshape(k, t).sum(
            -1
        )
        for j in range(boxes.shape[1]):
            if not mask[bi, j]:
                continue
            cx, cy, _, length, width, _, yaw = boxes[bi, j].numpy()
            corners = np.array([[length, width], [length, -width], [-length, -width], [-length, width]]) / 2
            rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            poly = shapely.Polygon(corners @ rot.T + [cx, cy])
            for ki in range(k):
                for p in traj[bi, ki]:
                    d = poly.exterior.distance(shapely.Point(p)) * (-1 if poly.contains(shapely.Point(p)) else 1)
                    drcm[bi, ki] += config.drcm_weight * np.exp(-d / config.drcm_decay)
    path = np.concatenate([np.zeros((b, k, 1, 2)), traj], axis=2)
    second = path[:, :, 2:] - 2 * path[:, :, 1:-1] + path[:, :, :-2]
    seg_vec = np.diff(path, axis=2)
    unit = seg_vec / np.sqrt((seg_vec**2).sum(-1, keepdims=True) + config.tangent_epsilon**2)
    kappa = np.diff(unit, axis=2)
    smooth = config.curvature_weight * (kappa**2).sum((-1, -2)) + config.second_difference_weight * (second**2).sum(
        (-1, -2)
    )
    return {"prior": prior_term, "srcm": srcm, "drcm": drcm, "smooth": smooth}


def test_each_flag_removes_exactly_its_term() -> None:
    seg, boxes, mask, cands = _scene()
    prior = cands.roll(1, dims=1)  # any other (B, K, T, 2) prior
    t = cands.shape[2]
    a = torch.tensor([[0.5, 0.1], [0.1, 2.0]], dtype=torch.float64)
    cov = (a @ a.T).expand(t, 2, 2) * torch.linspace(1, 3, t, dtype=torch.float64).view(t, 1, 1)
    config = RefinementConfig(prior_weight=0.7, drcm_weight=1.5, drcm_decay=2.0)
    expected = _independent_terms(cands, prior, seg, boxes, mask, config, cov)
    full = potr_cost(cands, prior, seg, boxes, mask, BEV, config, prior_covariance=cov)
    np.testing.assert_allclose(full.total.numpy(), sum(expected.values()), rtol=1e-9)
    for name in ("prior", "srcm", "drcm", "smooth"):
        assert float(expected[name].min()) > 0  # every term is live in this scene
        np.testing.assert_allclose(getattr(full, name).numpy(), expected[name], rtol=1e-5, atol=1e-8)
        off = potr_cost(
            cands, prior, seg, boxes, mask, BEV, dataclasses.replace(config, **{name: False}), prior_covariance=cov
        )
        np.testing.assert_allclose(off.total.numpy(), full.total.numpy() - expected[name], rtol=1e-5, atol=1e-8)
        assert float(getattr(off, name).abs().max()) == 0.0


def test_drcm_pushes_a_crossing_candidate_away_from_the_box() -> None:
    t = 8
    line = torch.stack([torch.linspace(2.0, 16.0, t), torch.zeros(t)], -1).to(torch.float64)
    cands = torch.stack([line, line + torch.tensor([0.0, 0.3], dtype=torch.float64)])[None]  # (1, 2, T, 2)
    box = torch.tensor([[[9.0, 0.4, 0.0, 4.5, 1.9, 1.5, 0.0]]], dtype=torch.float64)  # across both
    config = RefinementConfig(srcm=False, drcm_weight=5.0, drcm_decay=1.0)
    with_drcm = refine_candidates(cands, None, None, box, None, BEV, config)
    without = refine_candidates(cands, None, None, None, None, BEV, dataclasses.replace(config, drcm=False))
    d_before = box_distance(cands.flatten(1, 2), box).min()
    d_with = box_distance(with_drcm.refined.flatten(1, 2), box).min()
    d_without = box_distance(without.refined.flatten(1, 2), box).min()
    assert float(d_before) < 0  # waypoints start inside the box
    assert float(d_with) > float(d_before) + 0.5 and float(d_with) > float(d_without) + 0.5
    before = potr_cost(cands, cands, None, box, None, BEV, config)
    assert bool((with_drcm.terms.drcm < before.drcm).all())
    assert bool((with_drcm.cost < before.total).all())  # refinement lowered Gamma


def test_scores_best_and_batch_independence() -> None:
    seg, boxes, mask, cands = _scene(seed=2, smooth=True)
    config = RefinementConfig(drcm_decay=1.5)
    out = refine_candidates(cands, None, seg, boxes, mask, BEV, config)
    _close(out.score, torch.exp(-out.cost))
    assert torch.equal(out.best_index, out.score.argmax(-1))
    _close(out.best, out.refined[torch.arange(2), out.best_index])
    rescored = potr_cost(out.refined, cands, seg, boxes, mask, BEV, config)
    _close(out.cost, rescored.total)
    alone = refine_candidates(cands[1:, 1:2], None, seg[1:], boxes[1:], mask[1:], BEV, config)
    _close(alone.refined[0, 0], out.refined[1, 1], rtol=1e-7, atol=1e-9)
    assert bool(out.converged.all())


def test_common_prior_scoring_and_jacobian_choices() -> None:
    seg, boxes, mask, cands = _scene(seed=3, b=1, smooth=True)
    final = cands[:, -1]
    public = RefinementConfig(score_prior="given", drcm_decay=1.5)
    out = refine_candidates(cands, final, seg, boxes, mask, BEV, public)
    _close(out.cost, potr_cost(out.refined, final[:, None].expand_as(cands), seg, boxes, mask, BEV, public).total)
    dense = refine_candidates(
        cands, final, seg, boxes, mask, BEV, dataclasses.replace(public, jacobian="finite-difference")
    )
    autograd = refine_candidates(cands, final, seg, boxes, mask, BEV, dataclasses.replace(public, jacobian="autograd"))
    _close(dense.refined, out.refined, rtol=0, atol=1e-9)
    _close(autograd.cost, out.cost, rtol=1e-5, atol=0)
    heat = refine_candidates(
        cands, None, None, None, None, BEV, RefinementConfig(srcm=False, drcm_source="heatmap"), det_heatmap=seg[:, 4:5]
    )
    assert heat.terms.drcm.shape == (1, 3) and float(heat.terms.drcm.min()) > 0
    with pytest.raises(ValueError):
        refine_candidates(cands, None, None, boxes, mask, BEV, RefinementConfig())  # srcm without seg_probs
    with pytest.raises(ValueError):
        refine_candidates(cands, None, seg, boxes, mask, BEV, public)  # a given prior that is missing


@pytest.mark.parametrize("padding", ["border", "zeros"])
def test_sample_bev_gradient_equals_central_differences(padding: str) -> None:
    gen = torch.Generator().manual_seed(4)
    maps = torch.rand(2, 3, *BEV.shape, generator=gen, dtype=torch.float64)
    # inside the grid, and beyond each edge (clamped coordinates with "border")
    xy = torch.rand(2, 40, 2, generator=gen, dtype=torch.float64) * torch.tensor(
        [50.0, 34.0], dtype=torch.float64
    ) - torch.tensor([15.0, 17.0], dtype=torch.float64)
    weights = torch.tensor([0.5, 0.0, 2.0], dtype=torch.float64)
    for w in (None, weights):
        value, gradient = sample_bev_gradient(maps, xy, BEV, padding, weights=w)
        _close(value, sample_bev(maps, xy, BEV, padding, weights=w), rtol=0, atol=0)
        step = 1e-6
        for axis in range(2):
            e = torch.zeros(2, dtype=torch.float64)
            e[axis] = step
            central = (
                sample_bev(maps, xy + e, BEV, padding, weights=w) - sample_bev(maps, xy - e, BEV, padding, weights=w)
            ) / (2 * step)
            _close(gradient[..., axis], central, rtol=1e-6, atol=1e-7)
    _close(
        sample_bev(maps, xy, BEV, padding, weights=weights),
        torch.einsum("anc,c->an", sample_bev(maps, xy, BEV, padding), weights)[..., None],
    )


@pytest.mark.parametrize("kind", ["signed", "unsigned"])
def test_box_distance_gradient_equals_central_differences(kind: str) -> None:
    gen = torch.Generator().manual_seed(5)
    boxes = torch.zeros(1, 4, 7, dtype=torch.float64)
    boxes[0, :, :2] = torch.rand(4, 2, generator=gen, dtype=torch.float64) * 10
    boxes[0, :, 3:6] = torch.tensor([4.5, 1.9, 1.6], dtype=torch.float64)
    boxes[0, :, 6] = torch.rand(4, generator=gen, dtype=torch.float64) * 6 - 3
    points = torch.rand(1, 300, 2, generator=gen, dtype=torch.float64) * 14 - 2  # many inside the boxes
    distance, gradient = box_distance_gradient(points, boxes, kind)
    assert bool((distance < 0).any()) if kind == "signed" else bool((distance == 0).any())
    step = 1e-7
    for axis in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[axis] = step
        central = (box_distance(points + e, boxes, kind) - box_distance(points - e, boxes, kind)) / (2 * step)
        _close(gradient[..., axis], central, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("kind", ["signed", "unsigned"])
def test_drcm_share_equals_its_definition_to_rounding(kind: str) -> None:
    """The DRCM residuals, ``sum_j d d^T`` and ``J^T r`` of :func:`_box_term` (``exp2``, the
    factor folded into the gradient, three distinct block entries, several chunks) against
    ``sqrt(sigma_j) exp(-D / (2 sigma))`` and explicit outer products of ``d = -r / (2 sigma) grad D``."""
    gen = torch.Generator().manual_seed(8)
    t, j = 8, 5
    a = 3 * _CHUNK_PAIRS // (t * j) + 7  # four chunks, the last one short
    boxes = torch.zeros(a, j, 7, dtype=torch.float64)
    boxes[..., :2] = torch.rand(a, j, 2, generator=gen, dtype=torch.float64) * 30 - 10
    boxes[..., 3:6] = torch.tensor([4.5, 1.9, 1.6], dtype=torch.float64)
    boxes[..., 6] = torch.rand(a, j, generator=gen, dtype=torch.float64) * 6 - 3
    traj = torch.rand(a, t, 2, generator=gen, dtype=torch.float64) * 30 - 10
    traj[0, 0] = boxes[0, 0, :2]  # on a centre
    traj[1, 0] = boxes[1, 0, :2] + 2.25 * torch.stack([boxes[1, 0, 6].cos(), boxes[1, 0, 6].sin()])  # on an end
    sigma = torch.rand(a, j, generator=gen, dtype=torch.float64) * 2
    sigma[2, :2] = 0.0  # masked boxes
    config = RefinementConfig(box_distance=kind, drcm_decay=1.7)
    residuals, share = _box_term(traj, _BoxFrames.of(boxes), sigma.sqrt().T.contiguous(), config, jacobian=True)
    assert share is not None
    distance, gradient = box_distance_gradient(traj, boxes, kind)  # (A, T, J), (A, T, J, 2)
    r = sigma.sqrt()[:, None] * torch.exp(-distance / (2 * config.drcm_decay))
    d = (-r / (2 * config.drcm_decay))[..., None] * gradient
    blocks = torch.einsum("atjc,atjd->tcda", d, d)
    jtr = torch.einsum("atjc,atj->tca", d, r)
    # exp2 of a rounded exponent is off by |exponent| ulps (|D| / (2 sigma ln 2) < 30 here), the rest by a few
    rtol = 64 * torch.finfo(torch.float64).eps * float((distance.abs() / (2 * config.drcm_decay * np.log(2))).max())
    _close(residuals, r.flatten(1), rtol=rtol, atol=0)
    _close(share.diagonals[0], blocks, rtol=rtol, atol=rtol * float(blocks.abs().max()))
    _close(share.gradient, jtr, rtol=rtol, atol=rtol * float(jtr.abs().max()))


@pytest.mark.parametrize(
    "variant",
    [
        {},
        {"box_distance": "unsigned"},
        {"drcm_source": "heatmap"},
        {"seg_padding": "zeros"},
        {"covariance": True},
        {"drcm": False, "prior": False},
        {"smooth": False},
    ],
)
def test_analytic_normal_equations_equal_those_of_central_differences(variant: dict) -> None:
    """``J^T J`` and ``J^T r`` of POTR's closed-form derivatives against those of a
    central-difference Jacobian of the residual vector, candidates partly off the grid and inside boxes."""
    variant = dict(variant)
    covariance = variant.pop("covariance", False)
    config = RefinementConfig(drcm_decay=1.5, **variant)
    seg, boxes, mask, cands = _scene(seed=6)
    cands = cands.clone()
    cands[0, 0, -3:, 0] += 20.0  # past the grid's far edge (x_max = 30 m)
    cands[1, 1, 2] = boxes[1, 0, :2]  # on a box centre
    b, k, t, _ = cands.shape
    cov = None
    if covariance:
        a = torch.rand(t, 2, 2, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
        cov = a @ a.transpose(-1, -2) + 0.5 * torch.eye(2, dtype=torch.float64)
    heat = seg[:, 4:5]
    scene = _prepare_scene(seg, boxes, mask, BEV, config, b, cands, cov, heat, None)
    problems = scene.for_problems(torch.arange(b).repeat_interleave(k))
    x, prior = cands.reshape(b * k, t, 2), (cands + 0.3).reshape(b * k, t, 2)

    def residuals(z: torch.Tensor) -> torch.Tensor:
        return torch.cat(list(_residual_blocks(z.view(-1, t, 2), prior, problems, config).values()), -1)

    jac = batched_jacobian(residuals, x.reshape(b * k, -1), "finite-difference", fd_step=1e-6)
    r = residuals(x.reshape(b * k, -1))
    blocks, derivatives = _potr_blocks(x, prior, problems, config, jacobian=True)
    _close(torch.cat(list(blocks.values()), -1), r, rtol=0, atol=0)
    jtj, jtr = _normal_equations(blocks, derivatives, x)
    _close(jtj, jac.transpose(1, 2) @ jac, rtol=1e-6, atol=1e-6)
    _close(jtr, (jac.transpose(1, 2) @ r.unsqueeze(-1)).squeeze(-1), rtol=1e-6, atol=1e-6)


def test_without_the_prior_the_waypoint_range_keeps_candidates_where_a_planner_can_put_them() -> None:
    """No prior: the smoothness terms are flat along constant-velocity lines and the risk stops
    changing off the grid, so a risk that falls towards the far edge draws LM away for ever."""
    x, _ = BEV.pixel_centres()
    seg = torch.zeros(1, 6, *BEV.shape, dtype=torch.float64)
    seg[0, 4] = torch.from_numpy(np.clip(1.0 - x / 30.0, 0.0, 1.0))[
        :, None
    ]  # "vehicle" probability: 1 behind, 0 at the far edge
    seg[0, 5] = 1.0 - seg[0, 4]
    cands = torch.stack([torch.linspace(1.0, 8.0, 8), torch.zeros(8)], -1).to(torch.float64)[None, None]
    config = RefinementConfig(prior=False, drcm=False)
    bounded = refine_candidates(cands, None, seg, None, None, BEV, config)
    free = refine_candidates(cands, None, seg, None, None, BEV, dataclasses.replace(config, waypoint_range=None))
    assert float(free.refined.abs().max()) > 150.0  # unbounded: far beyond the 30 m grid and the tokenizer's 100 m
    assert (
        float(bounded.refined.abs().max()) <= 100.0 and float(bounded.refined[0, 0, -1, 0]) > 30.0
    )  # still off the grid ahead
    with_prior = refine_candidates(cands, None, seg, None, None, BEV, RefinementConfig(drcm=False))
    _close(
        with_prior.refined,
        refine_candidates(cands, None, seg, None, None, BEV, RefinementConfig(drcm=False, waypoint_range=None)).refined,
        rtol=0,
        atol=0,
    )


def test_per_candidate_prior_covariance_refines_with_its_own_and_scores_with_the_given_one() -> None:
    """A (B, K, T, 2, 2) covariance: each candidate's Gamma_prior is its own Mahalanobis distance
    (numpy reference), the normal equations are those of central differences, and with
    ``score_prior="given"`` the scores read the given prior's covariance instead."""
    seg, boxes, mask, cands = _scene(seed=2)
    b, k, t, _ = cands.shape
    gen = torch.Generator().manual_seed(4)
    a = torch.rand(b, k, t, 2, 2, generator=gen, dtype=torch.float64)
    cov = a @ a.transpose(-1, -2) + 0.2 * torch.eye(2, dtype=torch.float64)
    prior = cands + 0.7
    config = RefinementConfig(drcm=False, srcm=False, smooth=False, prior_weight=0.5)
    got = potr_cost(cands, prior, None, None, None, BEV, config, prior_covariance=cov).prior
    delta = (cands - prior).numpy()
    expected = 0.5 * np.einsum("bkti,bktij,bktj->bk", delta, np.linalg.inv(cov.numpy()), delta)
    _close(got, torch.from_numpy(expected), rtol=1e-10)
    assert float(got.std()) > 0.1  # the candidates' covariances differ, and so do their costs
    # LM with a quadratic prior only lands on tau~ whatever Sigma is; with risk it is the balance
    full = RefinementConfig(drcm_decay=1.5)
    given_cov = cov[:, -1] * 3.0
    out = refine_candidates(
        cands,
        cands[:, -1],
        seg,
        boxes,
        mask,
        BEV,
        dataclasses.replace(full, score_prior="given"),
        prior_covariance=cov,
        given_prior_covariance=given_cov,
    )
    scored = potr_cost(
        out.refined, cands[:, -1:].expand_as(cands), seg, boxes, mask, BEV, full, prior_covariance=given_cov
    )
    _close(out.cost, scored.total, rtol=1e-9)
    own = refine_candidates(cands, None, seg, boxes, mask, BEV, full, prior_covariance=cov)
    identity = refine_candidates(cands, None, seg, boxes, mask, BEV, full)
    _close(own.cost, potr_cost(own.refined, cands, seg, boxes, mask, BEV, full, prior_covariance=cov).total, rtol=1e-9)
    assert float((own.refined - identity.refined).abs().max()) > 1e-3  # the covariance changes the optimum
    scene = _prepare_scene(seg, boxes, mask, BEV, full, b, cands, cov, None, None)
    problem = torch.arange(b * k)
    problems = scene.for_problems(problem // k, problem % k)
    x, p = cands.reshape(b * k, t, 2), prior.reshape(b * k, t, 2)

    def residuals(z: torch.Tensor) -> torch.Tensor:
        return torch.cat(list(_residual_blocks(z.view(-1, t, 2), p, problems, full).values()), -1)

    jac = batched_jacobian(residuals, x.reshape(b * k, -1), "finite-difference", fd_step=1e-6)
    blocks, derivatives = _potr_blocks(x, p, problems, full, jacobian=True)
    jtj, _ = _normal_equations(blocks, derivatives, x)
    _close(jtj, jac.transpose(1, 2) @ jac, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="per-candidate"):
        scene.for_problems(problem // k)


def test_srcm_charges_leaving_the_drivable_area() -> None:
    """A road strip |y| < 3 m (P(drivable) = 1, else 0, no other class): SRCM is omega_off per
    waypoint off the road, counted by hand; on a soft-edged road LM pulls a candidate that
    drifts off back towards it, which without the off-road term (drivable weight 0) costs
    nothing to leave."""
    x, y = BEV.pixel_centres()
    road = np.broadcast_to(np.abs(y)[None, :] < 3.0, BEV.shape).astype(np.float64)
    seg = torch.zeros(1, 6, *BEV.shape, dtype=torch.float64)
    seg[0, 0] = torch.from_numpy(road)  # drivable_area
    t = 8
    xs = torch.linspace(2.25, 16.25, t, dtype=torch.float64)  # pixel centres along x
    ys = torch.tensor(
        [0.25, 0.25, 0.75, 1.75, 3.75, 5.25, 6.25, 7.25], dtype=torch.float64
    )  # pixel centres: the last four off the road
    cand = torch.stack([xs, ys], -1)[None, None]
    config = RefinementConfig(prior=False, drcm=False, smooth=False, offroad_weight=2.5)
    cost = potr_cost(cand, cand, seg, None, None, BEV, config)
    off_road = int((np.abs(ys.numpy()) >= 3.0).sum())
    assert off_road == 4 and float(cost.srcm) == pytest.approx(2.5 * off_road, rel=1e-9)
    assert (
        float(potr_cost(cand, cand, seg, None, None, BEV, dataclasses.replace(config, offroad_weight=0.0)).srcm) == 0.0
    )
    # the off-road term with other classes: omega_off (1 - P_drivable) + sum_c omega_c P_c at one point, by hand
    mixed = torch.rand(1, 6, *BEV.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    point = torch.tensor([[[[4.25, 1.75]]]], dtype=torch.float64)
    row, col = (int(v) for v in BEV.metres_to_pixels(point[0, 0, 0].numpy()))
    p = mixed[0, :, row, col].numpy()
    expected = 2.5 * (1 - p[0]) + float(np.dot(config.class_weights, p))
    assert float(potr_cost(point, point, mixed, None, None, BEV, config).srcm) == pytest.approx(expected, rel=1e-9)
    # refinement on a predicted (soft-edged) road: the off-road waypoints come back towards it only with the term
    soft = torch.zeros_like(seg)
    soft[0, 0] = torch.from_numpy(np.broadcast_to(1.0 / (1.0 + np.exp(np.abs(y) - 3.0))[None, :], BEV.shape).copy())
    refine = RefinementConfig(drcm=False, offroad_weight=2.5, srcm_weight=4.0)
    back = refine_candidates(cand, None, soft, None, None, BEV, refine).refined
    stays = refine_candidates(
        cand, None, soft, None, None, BEV, dataclasses.replace(refine, offroad_weight=0.0)
    ).refined
    assert float(back[0, 0, -4:, 1].mean()) < float(stays[0, 0, -4:, 1].mean()) - 0.5
    with pytest.raises(ValueError, match="drivable"):
        RefinementConfig(offroad_weight=1.0, seg_classes=("a", "b"), class_weights=(0.0, 1.0))
    tiny = dataclasses.replace(preset("tiny"), seg_offroad_weight=1.5)
    assert (
        model_refinement_config(tiny).offroad_weight == 1.5 and "drivable_area" in tiny.seg_classes
    )  # the model's POTR has the term


def test_the_model_config_sets_potr_term_weights():
    # the tiny preset's weights (chosen on a validation world) reach POTR; the paper preset keeps the public code's
    tiny = model_refinement_config(preset("tiny"))
    assert (tiny.prior_weight, tiny.second_difference_weight, tiny.curvature_weight) == (0.3, 5.0, 1.0)
    paper = model_refinement_config(preset("paper"))
    public = RefinementConfig()
    assert (paper.prior_weight, paper.second_difference_weight, paper.curvature_weight) == (
        public.prior_weight,
        public.second_difference_weight,
        public.curvature_weight,
    )
    # a stronger second-difference weight leaves a zig-zag candidate smoother after refinement
    t = torch.arange(1, 9, dtype=torch.float64)
    zigzag = torch.stack([3.5 * t, 0.4 * (-1.0) ** t], -1)[None, None]
    road = torch.ones(1, len(CMMI_SEG_CLASSES), *BEV.shape, dtype=torch.float64)
    road[:, 1:] = 0.0

    def roughness(weight: float) -> float:
        config = RefinementConfig(drcm=False, second_difference_weight=weight)
        refined = refine_candidates(zigzag, None, road, None, None, BEV, config).refined
        padded = torch.cat([torch.zeros_like(refined[..., :1, :]), refined], -2)
        return float((padded[..., 2:, :] - 2 * padded[..., 1:-1, :] + padded[..., :-2, :]).norm(dim=-1).sum())

    assert roughness(5.0) < 0.5 * roughness(0.1)


def test_costs_are_differentiable_after_a_refinement() -> None:
    """LM evaluates POTR in inference mode: the constant tensors cached meanwhile must still take
    part in autograd afterwards (an inference tensor cannot be saved for backward)."""
    for cached in (_grid_constants, _difference_gram_diagonal, _band_positions):
        cached.cache_clear()  # made afresh inside the refinement below
    seg, boxes, mask, cands = _scene(seed=3)
    config = RefinementConfig()
    refine_candidates(cands, None, seg, boxes, mask, BEV, config)
    traj = cands.clone().requires_grad_(True)
    potr_cost(traj, cands + 0.2, seg, boxes, mask, BEV, config).total.sum().backward()
    assert traj.grad is not None and bool(torch.isfinite(traj.grad).all()) and float(traj.grad.abs().sum()) > 0
