"""Batched POTR refinement: our torch Levenberg-Marquardt over every candidate at once next to
scipy's ``least_squares`` per candidate, on the same objective.

256 samples x 5 candidates of 8 waypoints (32 x 5 with ``--quick``), refined on a 180 x 180
BEV risk map (0.6 m, the public CMMI grid) with 20 predicted boxes per sample and the public
code's weights. Ours: :func:`cmmi_bench.models.refine.refine_candidates` (closed-form
derivatives as ``J^T J`` and ``J^T r``, all candidates in one batch, finished ones dropped from it). Anchor:
``scipy.optimize.least_squares`` (MINPACK ``lm``) on each candidate in a loop, with the same
residual vector written in NumPy (``map_coordinates`` bilinear sampling, the same box distance
and smoothness terms). Both run in float64: the objective is only piecewise smooth (bilinear
risk, box distances), and in float32 the rounding of the finite differences alone can send a
candidate to a neighbouring local minimum, which would measure float32 against float64 rather
than one solver against the other. Both solutions are scored with that NumPy Gamma;
``difference`` is the largest relative cost difference.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.ndimage import map_coordinates
from scipy.optimize import least_squares

from cmmi_bench.bench.harness import Case, CaseResult, best_of
from cmmi_bench.models.refine import BevGridSpec, RefinementConfig, refine_candidates

TARGET_SPEEDUP = 50.0
CANDIDATES, BOXES = 5, 20
#: relative cost agreement (both float64; the solvers stop at their own tolerances)
COST_TOLERANCE = 1e-5


def make_scene(samples: int, candidates: int, boxes: int, seed: int, bev: BevGridSpec):
    """Smooth random class probabilities, boxes ahead of the ego, noisy forward candidates (float64)."""
    rng = np.random.default_rng(seed)
    x, y = bev.pixel_centres()
    phase = rng.uniform(0, 6, (samples, 6, 1, 1))
    freq = rng.uniform(0.1, 0.4, (samples, 6, 1, 1))
    raw = 1.2 + np.sin(freq * x[None, None, :, None] + phase) * np.cos(freq * y[None, None, None, :] + phase)
    seg = raw / raw.sum(1, keepdims=True)
    box = np.zeros((samples, boxes, 7))
    box[..., 0] = rng.uniform(0, 45, (samples, boxes))
    box[..., 1] = rng.uniform(-12, 12, (samples, boxes))
    box[..., 3:6] = (4.5, 1.9, 1.6)
    box[..., 6] = rng.uniform(-np.pi, np.pi, (samples, boxes))
    speed = rng.uniform(2, 12, (samples, candidates, 1, 1))
    t = np.arange(1, 9)[None, None, :, None] * 0.5
    lateral = rng.normal(0, 0.3, (samples, candidates, 1, 1)) * t**2
    cands = np.concatenate([speed * t, lateral], -1) + rng.normal(0, 0.3, (samples, candidates, 8, 2))
    return seg, box, cands


def numpy_residuals(z, prior, risk_map, boxes, bev: BevGridSpec, c: RefinementConfig) -> np.ndarray:
    """The POTR residual vector of one candidate (16,) in NumPy: prior, SRCM, DRCM, smooth."""
    traj = z.reshape(-1, 2)
    r_prior = np.sqrt(c.prior_weight) * (traj - prior).ravel()
    risk = map_coordinates(risk_map, bev.metres_to_pixels(traj).T, order=1, mode="nearest")
    r_srcm = np.sqrt(c.srcm_weight * np.maximum(risk, 0) + c.srcm_epsilon)
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    dx, dy = traj[:, :1] - boxes[:, 0], traj[:, 1:] - boxes[:, 1]
    along = np.abs(cos * dx + sin * dy) - boxes[:, 3] / 2
    across = np.abs(-sin * dx + cos * dy) - boxes[:, 4] / 2
    dist = np.hypot(np.maximum(along, 0), np.maximum(across, 0)) + np.minimum(np.maximum(along, across), 0)
    r_drcm = (np.sqrt(c.drcm_weight) * np.exp(-dist / (2 * c.drcm_decay))).ravel()
    path = np.vstack([np.zeros((1, 2)), traj])
    seg = np.diff(path, axis=0)
    unit = seg / np.sqrt((seg**2).sum(-1, keepdims=True) + c.tangent_epsilon**2)
    kappa = np.diff(unit, axis=0)
    second = path[2:] - 2 * path[1:-1] + path[:-2]
    r_smooth = np.concatenate([np.sqrt(c.curvature_weight) * kappa.ravel(), np.sqrt(c.second_difference_weight) * second.ravel()])
    return np.concatenate([r_prior, r_srcm, r_drcm, r_smooth])


def run(quick: bool) -> CaseResult:
    samples = 32 if quick else 256
    bev, config = BevGridSpec(), RefinementConfig()
    seg, boxes, cands = make_scene(samples, CANDIDATES, BOXES, 0, bev)

    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).to(torch.float64)

    refine_candidates(tensor(cands[:1]), None, tensor(seg[:1]), tensor(boxes[:1]), None, bev, config)  # warm-up
    ours_s, ours = best_of(1, lambda: refine_candidates(tensor(cands), None, tensor(seg), tensor(boxes), None, bev, config))
    refined = ours.refined.double().numpy()

    risk = np.einsum("bchw,c->bhw", seg, np.array(config.class_weights))

    def scipy_all() -> np.ndarray:
        out = np.empty_like(cands)
        for b in range(samples):
            for k in range(CANDIDATES):
                fun = lambda z, b=b, k=k: numpy_residuals(z, cands[b, k], risk[b], boxes[b], bev, config)  # noqa: E731
                out[b, k] = least_squares(fun, cands[b, k].ravel(), method="lm", max_nfev=2000).x.reshape(-1, 2)
        return out

    scipy_s, scipy_x = best_of(1, scipy_all)

    def gamma(traj: np.ndarray) -> np.ndarray:
        out = np.empty(traj.shape[:2])
        for b in range(samples):
            for k in range(CANDIDATES):
                r = numpy_residuals(traj[b, k].ravel(), cands[b, k], risk[b], boxes[b], bev, config)
                out[b, k] = (r**2).sum() - config.srcm_epsilon * traj.shape[2]
        return out

    g_ours, g_scipy, g_start = gamma(refined), gamma(scipy_x), gamma(cands)
    relative = np.abs(g_ours - g_scipy) / np.maximum(g_scipy, 1e-12)
    difference = float(relative.max())
    speedup = scipy_s / ours_s
    return CaseResult(
        name="refine",
        description="batched LM refinement (POTR)",
        size=f"{samples} samples x {CANDIDATES} candidates x 8 waypoints, {BOXES} boxes, 180 x 180 risk map",
        ours_s=ours_s,
        target=f">= {TARGET_SPEEDUP:g}x faster, same costs",
        met=speedup >= TARGET_SPEEDUP and difference <= COST_TOLERANCE,
        anchor="scipy.optimize.least_squares(method='lm') per candidate, float64",
        anchor_s=scipy_s,
        speedup=speedup,
        agree=difference <= COST_TOLERANCE,
        difference=difference,
        details={
            "ours_iterations_mean": round(float(ours.iterations.float().mean()), 2),
            "ours_converged_share": round(float(ours.converged.float().mean()), 4),
            "gamma_mean_start_ours_scipy": [round(float(g.mean()), 5) for g in (g_start, g_ours, g_scipy)],
            "median_relative_cost_difference": float(np.median(relative)),
            "ours_lower_or_equal_share": round(float((g_ours <= g_scipy * (1 + 1e-9)).mean()), 4),
        },
    )


CASE = Case("refine", "batched LM refinement vs scipy least_squares", f">= {TARGET_SPEEDUP:g}x, same costs", run)
