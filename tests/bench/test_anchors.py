"""The suite's anchors compute what ours computes: each case's agreement check, on small inputs."""

from __future__ import annotations

import numpy as np
import ot
import torch
from scipy.optimize import least_squares

from cmmi_bench.bench.cases import refine as refine_case
from cmmi_bench.bench.cases import sinkhorn as sinkhorn_case
from cmmi_bench.models.refine import BevGridSpec, RefinementConfig, refine_candidates
from cmmi_bench.models.sinkhorn import sinkhorn_log, squared_euclidean_cost


def test_pot_plain_sinkhorn_gives_our_plan_at_the_cases_settings() -> None:
    g = torch.Generator().manual_seed(0)
    cost = squared_euclidean_cost(
        torch.randn(2, 48, 32, generator=g, dtype=torch.float64),
        torch.randn(2, 20, 32, generator=g, dtype=torch.float64),
    )
    ours = sinkhorn_log(cost, sinkhorn_case.EPSILON, tol=sinkhorn_case.TOL, max_iterations=100_000).plan.numpy()
    a, b = np.full(48, 1 / 48), np.full(20, 1 / 20)
    for i in range(2):
        plain = ot.sinkhorn(a, b, cost[i].numpy(), sinkhorn_case.EPSILON, numItermax=100_000, stopThr=sinkhorn_case.TOL)
        assert np.abs(plain - ours[i]).max() <= sinkhorn_case.PLAN_TOLERANCE


def _scene(samples: int = 2):  # type: ignore[no-untyped-def]
    bev, config = BevGridSpec(), RefinementConfig()
    seg, boxes, cands = refine_case.make_scene(samples, refine_case.CANDIDATES, refine_case.BOXES, 1, bev)
    risk = np.einsum("bchw,c->bhw", seg, np.array(config.class_weights))
    return bev, config, seg, boxes, cands, risk


def test_the_numpy_jacobian_is_the_derivative_of_the_numpy_residuals() -> None:
    bev, config, _, boxes, cands, risk = _scene()
    step = 1e-6
    for b in range(cands.shape[0]):
        for k in range(cands.shape[1]):
            args = (cands[b, k] + 0.5, risk[b], boxes[b], bev, config)  # away from the prior: every term has a slope
            z = cands[b, k].ravel()
            jacobian = refine_case.numpy_jacobian(z, *args)
            central = np.stack(
                [
                    (
                        refine_case.numpy_residuals(z + step * e, *args)
                        - refine_case.numpy_residuals(z - step * e, *args)
                    )
                    / (2 * step)
                    for e in np.eye(z.size)
                ],
                axis=1,
            )
            np.testing.assert_allclose(jacobian, central, atol=1e-7)


def test_scipy_with_the_closed_form_jacobian_reaches_our_costs() -> None:
    bev, config, seg, boxes, cands, risk = _scene()
    ours = refine_candidates(
        torch.from_numpy(cands), None, torch.from_numpy(seg), torch.from_numpy(boxes), None, bev, config
    )
    refined = ours.refined.numpy()
    for b in range(cands.shape[0]):
        for k in range(cands.shape[1]):
            args = (cands[b, k], risk[b], boxes[b], bev, config)
            solution = least_squares(
                refine_case.numpy_residuals,
                cands[b, k].ravel(),
                jac=refine_case.numpy_jacobian,
                method="lm",
                max_nfev=2000,
                args=args,
            ).x
            cost_scipy = (refine_case.numpy_residuals(solution, *args) ** 2).sum()
            cost_ours = (refine_case.numpy_residuals(refined[b, k].ravel(), *args) ** 2).sum()
            assert abs(cost_ours - cost_scipy) <= refine_case.COST_TOLERANCE * cost_scipy
