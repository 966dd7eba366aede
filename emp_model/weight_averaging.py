"""An exponential moving average of the weights whose decay grows with the step (`emp train
--set ema_decay=...`).

A fixed decay of 0.99 keeps 45 % of the initial weights in the average after 80 steps, so the first
epochs of a short run validate a model that is mostly untrained (measured on the demo: validation
minFDE6 34 m after the first epoch). Here the decay of step t is min(decay, (1 + t) / (10 + t)): the
average follows the weights closely at first and settles on the full decay as the run goes on, so at
any point it averages roughly the last tenth of the steps taken so far.

Built on Lightning's `WeightAveraging` callback: validation and every checkpoint's `state_dict` use the
average, the trained weights are kept in the checkpoint (`current_model_state`) for `--resume`.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import WeightAveraging
from torch import Tensor


def step_decay(decay: float, step: int) -> float:
    """The decay used after optimiser step `step` (1-based): min(decay, (1 + step) / (10 + step))."""
    return min(decay, (1.0 + step) / (10.0 + step))


class GrowingDecayEMA(WeightAveraging):
    """EMA of parameters and buffers, updated after every optimiser step with `step_decay`."""

    def __init__(self, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"decay must be in (0, 1), got {decay}")
        self.decay = decay
        self._current = 0.0
        super().__init__(use_buffers=True, multi_avg_fn=self._average)

    def _average(self, averaged: list[Tensor], current: list[Tensor], num_averaged: Tensor) -> None:
        d = self._current
        for avg, cur in zip(averaged, current, strict=True):
            if avg.is_floating_point():
                avg.mul_(d).add_(cur, alpha=1.0 - d)
            else:  # integer buffers (BatchNorm's batch counter): the latest value
                avg.copy_(cur)

    def on_train_batch_end(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        self._current = step_decay(self.decay, trainer.global_step)
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
