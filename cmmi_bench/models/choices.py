"""The choices of how a model trains and runs that the command line offers as options.

``--precision`` (:class:`Precision`), ``--lr-schedule`` (:class:`LRSchedule`), ``--plan-loss``
(:class:`PlanLossForm`) and ``--score-prior`` (:class:`PriorSource`): plain string enums that
import nothing, so that declaring the commands loads neither torch nor the rest of the models
(:mod:`cmmi_bench.models.config` and :mod:`cmmi_bench.models.options` hold the settings they are
values of).

Examples
--------
>>> Precision("bf16"), PriorSource.given.value
(<Precision.bf16: 'bf16'>, 'given')
"""

from __future__ import annotations

from enum import Enum


class Precision(str, Enum):
    """The dtype of the forward pass; the weights and the optimiser are float32 in every case."""

    fp32 = "fp32"
    bf16 = "bf16"  # torch.autocast to bfloat16 (float32's range: no loss scaling)
    fp16 = "fp16"  # torch.autocast to float16 with a GradScaler (dynamic loss scaling)


class LRSchedule(str, Enum):
    """The learning rate over a stage's optimiser steps, after ``warmup_steps`` of linear warm-up."""

    constant = "constant"  # the preset's lr throughout (the paper states no schedule)
    cosine = "cosine"  # half a cosine from lr to 0 over the stage's remaining steps


class PlanLossForm(str, Enum):
    """How training makes the paper's ``L_plan`` (match - diversity + consistency) differentiable."""

    posterior = "posterior"  # match and consistency on each candidate posterior's expected distance to the target
    # the CMMI code: match = the smallest posterior cross-entropy, consistency on soft-decoded L2 distances
    public = "public"


class PriorSource(str, Enum):
    """Which trajectory ``tau~`` POTR's prior term pulls a candidate towards (:mod:`cmmi_bench.models.refine`)."""

    candidate = "candidate"  # the candidate itself, before refinement
    given = "given"  # one given trajectory for every candidate (the public code scores against the final DFM state)
