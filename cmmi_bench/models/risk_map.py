"""POTR's risk cost map of one sample, on the BEV grid of a run's stored segmentation.

``Gamma_risk(x, y) = SRCM + DRCM`` is what POTR (:mod:`cmmi_bench.models.refine`) adds per
waypoint: the class-weighted BEV probabilities ``sum_c omega_c P(c | x, y)`` plus the detection
risk ``sum_j sigma_j exp(-D_j(x, y) / sigma)`` of the predicted boxes. Here it is evaluated at
every pixel centre of the grid by :func:`cmmi_bench.models.refine.potr_cost` itself, with one
single-waypoint "trajectory" per pixel and the prior and smoothness terms off, so the map is
the refinement's own cost, not a re-implementation.

Frames: ego rear-axle frame, metres; the map is ``(H, W)`` with row i along +x and column j
along +y (:class:`~cmmi_bench.models.refine.BevGridSpec`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from cmmi_bench.core.predictions import PredictedBox
from cmmi_bench.models.config import ModelConfig
from cmmi_bench.models.refine import BevGridSpec, RefinementConfig, model_refinement_config, potr_cost


@dataclass(frozen=True)
class RiskMap:
    """``values`` (H, W) float64 POTR risk at the pixel centres of ``grid``; ``terms`` names what it sums."""

    values: NDArray[np.float64]
    grid: BevGridSpec
    terms: tuple[str, ...]


def risk_config(config: ModelConfig) -> RefinementConfig:
    """The risk terms of a model's POTR: its class weights and DRCM / SRCM switches (both on when
    the model does not refine, so the map shows what POTR would use).

    Examples
    --------
    >>> from cmmi_bench.models.config import preset
    >>> risk_config(preset("tiny")).srcm, risk_config(preset("tiny")).class_weights == preset("tiny").seg_class_weights
    (True, True)
    """
    on = not config.refine
    return dataclasses.replace(
        model_refinement_config(config), drcm=config.refine_drcm or on, srcm=config.refine_srcm or on
    )


def risk_cost_map(
    seg_probs: NDArray[Any] | None,
    boxes: Sequence[PredictedBox],
    grid: BevGridSpec,
    config: RefinementConfig,
) -> RiskMap:
    """POTR's ``SRCM + DRCM`` at every pixel centre of ``grid`` (the terms ``config`` switches on).

    Parameters
    ----------
    seg_probs
        (C, H, W) BEV class probabilities on ``grid``, channels as ``config.seg_classes``
        (needed when ``config.srcm``).
    boxes
        Predicted boxes in the ego frame (the DRCM term, when ``config.drcm`` reads boxes).
    grid
        The raster of ``seg_probs`` and of the result.
    config
        The run's refinement settings; its prior and smoothness terms are ignored.

    Examples
    --------
    >>> grid = BevGridSpec(-2.0, 2.0, -2.0, 2.0, 1.0)
    >>> seg = np.zeros((6, 4, 4)); seg[2, 0, 3] = 1.0  # walkway (omega 1) in the rear-left cell
    >>> risk = risk_cost_map(seg, [], grid, RefinementConfig(drcm=False))
    >>> risk.values.shape, round(float(risk.values[0, 3]), 9), float(risk.values[1, 1]), risk.terms
    ((4, 4), 1.0, 0.0, ('srcm',))
    """
    config = dataclasses.replace(config, prior=False, smooth=False)
    rows, cols = grid.shape
    x, y = grid.pixel_centres()
    xy = np.stack(np.meshgrid(x, y, indexing="ij"), axis=-1).reshape(1, rows * cols, 1, 2)  # B=1, K=pixels, T=1
    seg = (
        None if seg_probs is None or not config.srcm else torch.as_tensor(np.asarray(seg_probs, dtype=np.float64))[None]
    )
    box_tensor = torch.tensor([[[*b.center, *b.size, b.yaw] for b in boxes]], dtype=torch.float64).reshape(
        1, len(boxes), 7
    )
    cost = potr_cost(
        torch.as_tensor(xy), torch.as_tensor(xy), seg, box_tensor if config.drcm else None, None, grid, config
    )
    terms = tuple(name for name, on in (("srcm", config.srcm), ("drcm", config.drcm)) if on)
    return RiskMap((cost.srcm + cost.drcm).reshape(rows, cols).numpy(), grid, terms)
