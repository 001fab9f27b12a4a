"""Batched log-domain Sinkhorn: ours next to POT at the same epsilon and tolerance.

B = 32 problems (4 with ``--quick``) of 576 x 196 tokens of width d = 256 (the paper preset's
visual x BEV token sets), squared Euclidean cost divided by d, uniform marginals, epsilon
0.05, tolerance 1e-9, float64. Ours solves all B problems at once
(:func:`cmmi_bench.models.sinkhorn.sinkhorn_log`, whose tolerance mode iterates by
matrix-vector products with a stored plan, falling back to log-sum-exp where a scaling
leaves its safe range); the anchors are POT's
``ot.bregman.sinkhorn_log`` once per batch item (numpy) and ``ot.batch.solve_batch`` with
``method="log_sinkhorn"`` (torch). The stopping rules differ in detail (ours: the max absolute
marginal violation, checked every iteration; POT: the L2 norm, every 10 iterations), so both
iteration counts are reported. The plans must agree to 1e-6. The speed-up is against the
faster of the two POT paths.
"""

from __future__ import annotations

import numpy as np
import ot
import torch
from ot.bregman import sinkhorn_log as pot_sinkhorn_log

from cmmi_bench.bench.harness import Case, CaseResult, best_of
from cmmi_bench.models.sinkhorn import sinkhorn_log, squared_euclidean_cost

TARGET_SPEEDUP = 2.0
ROWS, COLS, DIM, EPSILON, TOL = 576, 196, 256, 0.05, 1e-9


def run(quick: bool) -> CaseResult:
    batch = 4 if quick else 32
    g = torch.Generator().manual_seed(0)
    cost = squared_euclidean_cost(torch.randn(batch, ROWS, DIM, generator=g, dtype=torch.float64),
                                  torch.randn(batch, COLS, DIM, generator=g, dtype=torch.float64))
    cost_np = cost.numpy()
    a, b = np.full(ROWS, 1.0 / ROWS), np.full(COLS, 1.0 / COLS)
    sinkhorn_log(cost, EPSILON, iterations=2)  # warm-up

    def ours():
        with torch.no_grad():
            return sinkhorn_log(cost, EPSILON, tol=TOL, max_iterations=100_000)

    ours_s, result = best_of(1, ours)
    plan = result.plan.numpy()

    def pot_loop():
        solved = [pot_sinkhorn_log(a, b, cost_np[i], EPSILON, numItermax=100_000, stopThr=TOL, log=True) for i in range(batch)]
        return np.stack([p for p, _ in solved]), [log["niter"] + 1 for _, log in solved]

    loop_s, (loop_plan, loop_iterations) = best_of(1, pot_loop)
    differences = {"pot_loop": float(np.abs(loop_plan - plan).max())}
    anchors = {"pot_loop": loop_s}
    if hasattr(ot, "batch"):
        batch_s, batch_plan = best_of(1, lambda: ot.batch.solve_batch(cost, EPSILON, max_iter=100_000, tol=TOL,
                                                                       method="log_sinkhorn").plan)
        differences["pot_batch"] = float(np.abs(batch_plan.numpy() - plan).max())
        anchors["pot_batch"] = batch_s
    fastest = min(anchors, key=anchors.get)  # type: ignore[arg-type]
    difference = max(differences.values())
    speedup = anchors[fastest] / ours_s
    return CaseResult(
        name="sinkhorn",
        description="batched log-domain Sinkhorn plans",
        size=f"B={batch}, {ROWS} x {COLS}, d={DIM}, eps={EPSILON:g}, tol={TOL:g}, float64, {torch.get_num_threads()} torch threads",
        ours_s=ours_s,
        target=f">= {TARGET_SPEEDUP:g}x faster than POT, plans equal to 1e-6",
        met=speedup >= TARGET_SPEEDUP and difference <= 1e-6,
        anchor=f"POT {ot.__version__} " + ("ot.batch.solve_batch" if fastest == "pot_batch" else "ot.bregman.sinkhorn_log per item"),
        anchor_s=anchors[fastest],
        speedup=speedup,
        agree=difference <= 1e-6,
        difference=difference,
        details={"ours_iterations": result.iterations, "pot_loop_iterations": [min(loop_iterations), max(loop_iterations)],
                 **{f"{k}_s": round(v, 3) for k, v in anchors.items()}, **{f"{k}_max_plan_difference": v for k, v in differences.items()}},
    )


CASE = Case("sinkhorn", "batched Sinkhorn vs POT", f">= {TARGET_SPEEDUP:g}x, plans equal to 1e-6", run)
