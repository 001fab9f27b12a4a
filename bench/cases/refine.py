"""Batched POTR refinement: our torch Levenberg-Marquardt over every candidate at once next to
scipy's ``least_squares`` per candidate, on the same objective.

256 samples x 5 candidates of 8 waypoints (32 x 5 with ``--quick``), refined on a 180 x 180
BEV risk map (0.6 m, the public CMMI grid) with 20 predicted boxes per sample and the public
code's weights. Ours: :func:`cmmi_bench.models.refine.refine_candidates` (closed-form
derivatives as ``J^T J`` and ``J^T r``, all candidates in one batch, finished ones dropped from
it). Anchors: ``scipy.optimize.least_squares`` (MINPACK ``lm``) on each candidate in a loop,
with the same residual vector written in NumPy (``map_coordinates`` bilinear sampling, the same
box distance and smoothness terms), once given the same closed-form Jacobian in NumPy
(:func:`numpy_jacobian`, ``jac=``: MINPACK's ``lmder``) and once with its default
forward-difference Jacobian (``lmdif``); the speed-up is against the faster. All run in
float64: the objective is only piecewise smooth (bilinear risk, box distances), and in float32
the rounding of the finite differences alone can send a candidate to a neighbouring local
minimum, which would measure float32 against float64 rather than one solver against the other.
Every solution is scored with that NumPy Gamma; each anchor's ``difference`` is its largest
cost difference from ours, relative to its cost.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.ndimage import map_coordinates
from scipy.optimize import least_squares

from cmmi_bench.bench.harness import Anchor, Case, CaseResult, repeats, speedup, time_call
from cmmi_bench.models.refine import BevGridSpec, RefinementConfig, refine_candidates

TARGET_SPEEDUP = 50.0
CANDIDATES, BOXES = 5, 20
#: relative cost agreement (both float64; the solvers stop at their own tolerances)
COST_TOLERANCE = 1e-5


def make_scene(
    samples: int, candidates: int, boxes: int, seed: int, bev: BevGridSpec
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def numpy_residuals(
    z: np.ndarray, prior: np.ndarray, risk_map: np.ndarray, boxes: np.ndarray, bev: BevGridSpec, c: RefinementConfig
) -> np.ndarray:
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
    r_smooth = np.concatenate(
        [np.sqrt(c.curvature_weight) * kappa.ravel(), np.sqrt(c.second_difference_weight) * second.ravel()]
    )
    return np.concatenate([r_prior, r_srcm, r_drcm, r_smooth])


def numpy_jacobian(
    z: np.ndarray, prior: np.ndarray, risk_map: np.ndarray, boxes: np.ndarray, bev: BevGridSpec, c: RefinementConfig
) -> np.ndarray:
    """The closed-form Jacobian (m, 2T) of :func:`numpy_residuals` at ``z``: the derivatives POTR's
    LM uses (``refine._potr_blocks``), in NumPy.

    The bilinear risk's gradient is that of the pixel cell the point lies in (0 along a
    coordinate that ``mode="nearest"`` clamps); the box distance's is the unit vector from the
    nearest footprint point outside and that of the nearer pair of sides inside; the curvature
    rows move with three consecutive waypoints, the second differences are a constant band.
    """
    traj = z.reshape(-1, 2)
    t, j = len(traj), len(boxes)
    eye = np.eye(t)
    # SRCM: r = sqrt(w max(risk, 0) + eps), bilinear risk from the four pixels around each point
    rows, cols = risk_map.shape
    rc = bev.metres_to_pixels(traj)
    upper = np.array([rows - 1, cols - 1])
    free = ((rc >= 0) & (rc <= upper)).astype(float)
    clamped = np.clip(rc, 0, upper)
    base = np.minimum(np.floor(clamped), upper - 1).astype(int)
    fr, fc = (clamped - base).T
    r0, c0 = base.T
    v00, v01, v10, v11 = risk_map[r0, c0], risk_map[r0, c0 + 1], risk_map[r0 + 1, c0], risk_map[r0 + 1, c0 + 1]
    risk = (1 - fr) * ((1 - fc) * v00 + fc * v01) + fr * ((1 - fc) * v10 + fc * v11)
    gradient = (
        np.stack(
            [
                ((1 - fc) * (v10 - v00) + fc * (v11 - v01)) * free[:, 0],
                ((1 - fr) * (v01 - v00) + fr * (v11 - v10)) * free[:, 1],
            ],
            -1,
        )
        / bev.resolution
    )
    r_srcm = np.sqrt(c.srcm_weight * np.maximum(risk, 0) + c.srcm_epsilon)
    slope = np.where(risk > 0, c.srcm_weight / (2 * r_srcm), 0.0)
    srcm = np.einsum("is,ic->isc", eye, slope[:, None] * gradient).reshape(t, 2 * t)
    # DRCM: r = sqrt(w) exp(-D / (2 decay)) per (waypoint, box)
    cos, sin = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    dx, dy = traj[:, :1] - boxes[:, 0], traj[:, 1:] - boxes[:, 1]
    along_signed, across_signed = cos * dx + sin * dy, -sin * dx + cos * dy
    along, across = np.abs(along_signed) - boxes[:, 3] / 2, np.abs(across_signed) - boxes[:, 4] / 2
    along_out, across_out = np.maximum(along, 0), np.maximum(across, 0)
    outside = np.hypot(along_out, across_out)
    dist = outside + np.minimum(np.maximum(along, across), 0)
    inverse = np.divide(1.0, outside, out=np.zeros_like(outside), where=outside > 0)
    alpha, beta = along_out * np.sign(along_signed) * inverse, across_out * np.sign(across_signed) * inverse
    inside = outside == 0
    nearer_end = inside & (along >= across)
    alpha = np.where(nearer_end, np.sign(along_signed), alpha)
    beta = np.where(inside & ~nearer_end, np.sign(across_signed), beta)
    r_drcm = np.sqrt(c.drcm_weight) * np.exp(-dist / (2 * c.drcm_decay))
    d_drcm = (-r_drcm / (2 * c.drcm_decay))[..., None] * np.stack(
        [alpha * cos - beta * sin, alpha * sin + beta * cos], -1
    )
    drcm = np.einsum("is,ijc->ijsc", eye, d_drcm).reshape(t * j, 2 * t)
    # smoothness: kappa_i = unit_{i+1} - unit_i, unit_s = seg_s / n_s, d unit_s / d seg_s = I / n_s - seg_s seg_s^T /
    # n_s^3
    seg = np.diff(np.vstack([np.zeros((1, 2)), traj]), axis=0)
    norm = np.sqrt((seg**2).sum(-1) + c.tangent_epsilon**2)[:, None, None]
    m = np.eye(2) / norm - seg[:, :, None] * seg[:, None, :] / norm**3
    curvature = np.zeros((t - 1, 2, t, 2))
    i = np.arange(t - 1)
    curvature[i, :, i + 1] = m[1:]
    curvature[i, :, i] = -(m[1:] + m[:-1])
    curvature[i[1:], :, i[1:] - 1] = m[1:-1]
    band = np.eye(t - 1, t, 1) - 2 * np.eye(t - 1, t) + np.eye(t - 1, t, -1)
    return np.vstack(
        [
            np.sqrt(c.prior_weight) * np.eye(2 * t),
            srcm,
            drcm,
            np.sqrt(c.curvature_weight) * curvature.reshape(2 * (t - 1), 2 * t),
            np.sqrt(c.second_difference_weight) * np.kron(band, np.eye(2)),
        ]
    )


def run(quick: bool) -> CaseResult:
    samples = 32 if quick else 256
    repeat = repeats(quick)
    bev, config = BevGridSpec(), RefinementConfig()
    seg, boxes, cands = make_scene(samples, CANDIDATES, BOXES, 0, bev)

    def tensor(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(a).to(torch.float64)

    ours_timing, ours = time_call(
        lambda: refine_candidates(tensor(cands), None, tensor(seg), tensor(boxes), None, bev, config), repeat
    )
    refined = ours.refined.double().numpy()

    risk = np.einsum("bchw,c->bhw", seg, np.array(config.class_weights))

    def scipy_all(analytic: bool) -> np.ndarray:
        out = np.empty_like(cands)
        for b in range(samples):
            for k in range(CANDIDATES):
                args = (cands[b, k], risk[b], boxes[b], bev, config)
                jac = numpy_jacobian if analytic else "2-point"  # least_squares passes args to both
                out[b, k] = least_squares(
                    numpy_residuals, cands[b, k].ravel(), jac=jac, method="lm", max_nfev=2000, args=args
                ).x.reshape(-1, 2)
        return out

    def gamma(traj: np.ndarray) -> np.ndarray:
        out = np.empty(traj.shape[:2])
        for b in range(samples):
            for k in range(CANDIDATES):
                r = numpy_residuals(traj[b, k].ravel(), cands[b, k], risk[b], boxes[b], bev, config)
                out[b, k] = (r**2).sum() - config.srcm_epsilon * traj.shape[2]
        return out

    g_ours, g_start = gamma(refined), gamma(cands)
    anchors, details = [], {}
    for analytic, name in (
        (True, "the same closed-form Jacobian (jac=, MINPACK lmder)"),
        (False, "forward differences (MINPACK lmdif)"),
    ):
        timing, solution = time_call(lambda: scipy_all(analytic), repeat)
        g_scipy = gamma(solution)
        relative = np.abs(g_ours - g_scipy) / np.maximum(g_scipy, 1e-12)
        anchors.append(
            Anchor(
                f"scipy.optimize.least_squares(method='lm') per candidate, float64, {name}",
                timing,
                float(relative.max()),
            )
        )
        key = "scipy_jacobian" if analytic else "scipy_forward_differences"
        details[f"gamma_mean_{key}"] = round(float(g_scipy.mean()), 5)
        details[f"median_relative_cost_difference_{key}"] = float(np.median(relative))
        details[f"ours_lower_or_equal_share_{key}"] = round(float((g_ours <= g_scipy * (1 + 1e-9)).mean()), 4)
    difference = max(a.difference for a in anchors if a.difference is not None)
    ratio = speedup(ours_timing, anchors)
    assert ratio is not None
    return CaseResult(
        name="refine",
        description="batched LM refinement (POTR)",
        size=f"{samples} samples x {CANDIDATES} candidates x 8 waypoints, {BOXES} boxes, 180 x 180 risk map",
        ours=ours_timing,
        target=f">= {TARGET_SPEEDUP:g}x faster than the faster scipy, same costs",
        met=ratio >= TARGET_SPEEDUP and difference <= COST_TOLERANCE,
        anchors=tuple(anchors),
        agree=difference <= COST_TOLERANCE,
        difference=difference,
        details={
            "ours_iterations_mean": round(float(ours.iterations.float().mean()), 2),
            "ours_converged_share": round(float(ours.converged.float().mean()), 4),
            "gamma_mean_start_ours": [round(float(g.mean()), 5) for g in (g_start, g_ours)],
            **details,
        },
    )


CASE = Case(
    "refine",
    "batched LM refinement vs scipy least_squares (closed-form and finite-difference Jacobians)",
    f">= {TARGET_SPEEDUP:g}x the faster scipy, same costs",
    run,
)
