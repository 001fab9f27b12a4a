"""How training runs, as opposed to what it trains: precision, accumulation, loading, schedule.

Torch-free (like :mod:`cmmi_bench.models.config`); :mod:`cmmi_bench.models.training` applies
them. The choices the command line offers are in :mod:`cmmi_bench.models.choices`.

Examples
--------
>>> TrainOptions(precision="bf16", accumulate=4).trajectory()
{'precision': 'bf16', 'accumulate': 4, 'lr_schedule': 'constant', 'warmup_steps': 0}
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from cmmi_bench.models.choices import LRSchedule, Precision


@dataclass(frozen=True)
class TrainOptions:
    """How training runs, as opposed to what is trained (the spec and the config).

    Attributes
    ----------
    precision : :class:`Precision` of the forward pass (master weights stay float32).
    accumulate : micro-batches per optimiser step (each loss scaled by 1 / accumulate).
    workers : loader worker processes (0: items are built in the training process).
    cache_dir : folder of the on-disk item cache (:class:`~cmmi_bench.models.data.ItemCache`), or None.
    grad_checkpointing : recompute a Hugging Face backbone's activations in the backward pass.
    checkpoint_every : also write ``last.pt`` every this many optimiser steps (None: at epoch ends only).
    lr_schedule, warmup_steps : the learning rate per stage (:func:`lr_factor`).
    """

    precision: Precision = Precision.fp32
    accumulate: int = 1
    workers: int = 0
    cache_dir: str | None = None
    grad_checkpointing: bool = False
    checkpoint_every: int | None = None
    lr_schedule: LRSchedule = LRSchedule.constant
    warmup_steps: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "precision", Precision(self.precision))
        object.__setattr__(self, "lr_schedule", LRSchedule(self.lr_schedule))
        if (
            self.accumulate < 1
            or self.workers < 0
            or self.warmup_steps < 0
            or (self.checkpoint_every is not None and self.checkpoint_every < 1)
        ):
            raise ValueError(f"accumulate and checkpoint_every must be >= 1, workers and warmup_steps >= 0: {self}")

    def trajectory(self) -> dict[str, Any]:
        """The options a resumed run must share with the run it resumes (they change the weights it reaches)."""
        return {
            "precision": self.precision.value,
            "accumulate": self.accumulate,
            "lr_schedule": self.lr_schedule.value,
            "warmup_steps": self.warmup_steps,
        }

    def to_json(self) -> dict[str, Any]:
        return {
            **self.trajectory(),
            "workers": self.workers,
            "cache_dir": self.cache_dir,
            "grad_checkpointing": self.grad_checkpointing,
            "checkpoint_every": self.checkpoint_every,
        }
