"""Batched log-domain Sinkhorn: ours next to POT's solvers at the same epsilon and tolerance.

B = 32 problems (4 with ``--quick``) of 576 x 196 tokens of width d = 256 (the paper preset's
visual x BEV token sets), squared Euclidean cost divided by d, uniform marginals, epsilon
0.05, tolerance 1e-9, float64, outside autograd (inference). Ours solves all B problems in
one call (:func:`cmmi_bench.models.sinkhorn.sinkhorn_log`, whose tolerance mode iterates by
matrix-vector products with a stored plan, falling back to log-sum-exp where a scaling leaves
its safe range, and over-relaxes each item's iterations once its rate of convergence has
settled, returning to Sinkhorn's iteration where that falls behind). The anchors, each POT's
fastest call of its kind for these problems:

* ``ot.sinkhorn`` (``method="sinkhorn"``, Sinkhorn-Knopp in the scaling domain, numpy) once
  per batch item: the plain solver, valid here since cost / epsilon stays near 40, far from
  float64's exponent range;
* ``ot.bregman.sinkhorn_log`` once per batch item (numpy);
* ``ot.batch.solve_batch`` with ``method="log_sinkhorn"`` (torch, all items at once), where
  the installed POT has it.

The stopping rules differ in detail (ours: the max absolute violation of both marginals,
checked every iteration, each item stopping on its own; POT: the L2 norm, every 10
iterations), so the iteration counts are reported (ours: the most any item took). Every plan
must equal ours to :data:`PLAN_TOLERANCE`; the speed-up is against the fastest anchor.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import ot
import torch
from ot.bregman import sinkhorn_log as pot_sinkhorn_log

from cmmi_bench.bench.harness import Anchor, Case, CaseResult, repeats, speedup, time_call
from cmmi_bench.models.sinkhorn import sinkhorn_log, squared_euclidean_cost

TARGET_SPEEDUP = 2.0
ROWS, COLS, DIM, EPSILON, TOL = 576, 196, 256, 0.05, 1e-9
#: Largest absolute plan difference allowed. Each solver stops once its marginals are within
#: TOL, so two converged plans differ by no more than about TOL in any entry (the stopping
#: rules, not float64 rounding, which is ~1e-21 on entries of ~1e-5, set the difference); 10x
#: leaves room for POT checking only every 10 iterations, and stays far below the entries
#: themselves (1 / (576 x 196) ~ 9e-6 on average).
PLAN_TOLERANCE = 10 * TOL


def run(quick: bool) -> CaseResult:
    batch = 4 if quick else 32
    repeat = repeats(quick)
    g = torch.Generator().manual_seed(0)
    cost = squared_euclidean_cost(
        torch.randn(batch, ROWS, DIM, generator=g, dtype=torch.float64),
        torch.randn(batch, COLS, DIM, generator=g, dtype=torch.float64),
    )
    cost_np = cost.numpy()
    a, b = np.full(ROWS, 1.0 / ROWS), np.full(COLS, 1.0 / COLS)

    def ours():  # type: ignore[no-untyped-def]
        with torch.no_grad():
            return sinkhorn_log(cost, EPSILON, tol=TOL, max_iterations=100_000)

    ours_timing, result = time_call(ours, repeat)
    plan = result.plan.numpy()

    def per_item(solve: Callable[..., tuple[np.ndarray, dict[str, Any]]]) -> Callable[[], tuple[np.ndarray, list[int]]]:
        """POT's single-problem ``solve`` over the batch: the stacked plans and each item's iteration count."""

        def solved() -> tuple[np.ndarray, list[int]]:
            out = [solve(a, b, cost_np[i], EPSILON, numItermax=100_000, stopThr=TOL, log=True) for i in range(batch)]
            return np.stack([p for p, _ in out]), [log["niter"] + 1 for _, log in out]

        return solved

    anchors, iterations = [], {}
    pot = f"POT {ot.__version__}"
    for name, solve in (
        (f"{pot} ot.sinkhorn (method='sinkhorn', numpy) per item", ot.sinkhorn),
        (f"{pot} ot.bregman.sinkhorn_log (numpy) per item", pot_sinkhorn_log),
    ):
        timing, (anchor_plan, counts) = time_call(per_item(solve), repeat)
        anchors.append(Anchor(name, timing, float(np.abs(anchor_plan - plan).max())))
        iterations[name] = [min(counts), max(counts)]
    if hasattr(ot, "batch"):
        timing, batch_plan = time_call(
            lambda: ot.batch.solve_batch(cost, EPSILON, max_iter=100_000, tol=TOL, method="log_sinkhorn").plan, repeat
        )
        anchors.append(
            Anchor(
                f"{pot} ot.batch.solve_batch(method='log_sinkhorn') (torch)",
                timing,
                float(np.abs(batch_plan.numpy() - plan).max()),
            )
        )
    difference = max(x.difference for x in anchors if x.difference is not None)
    ratio = speedup(ours_timing, anchors)
    assert ratio is not None
    agree = difference <= PLAN_TOLERANCE
    return CaseResult(
        name="sinkhorn",
        description="batched log-domain Sinkhorn plans, outside autograd",
        size=f"B={batch}, {ROWS} x {COLS}, d={DIM}, eps={EPSILON:g}, tol={TOL:g}, float64",
        ours=ours_timing,
        target=f">= {TARGET_SPEEDUP:g}x faster than the fastest POT solver, plans equal to {PLAN_TOLERANCE:g}",
        met=ratio >= TARGET_SPEEDUP and agree,
        anchors=tuple(anchors),
        agree=agree,
        difference=difference,
        details={
            "ours_iterations": result.iterations,
            "torch_threads": torch.get_num_threads(),
            **{f"iterations (min, max): {name}": counts for name, counts in iterations.items()},
        },
    )


CASE = Case(
    "sinkhorn",
    "batched Sinkhorn vs POT (plain, log-domain, batch)",
    f">= {TARGET_SPEEDUP:g}x the fastest POT, plans equal to {PLAN_TOLERANCE:g}",
    run,
)
