"""Learning-rate schedules: the published per-epoch warm-up + cosine, and a per-step one for short runs.

- ``epoch`` (published, src/utils/optim.py of the EMP code), stepped once per epoch:
  lr*(e+1)/W for e < W, then min_lr + (lr - min_lr) * (1 + cos(pi (e - W) / (E - W))) / 2. The code decays
  to 1e-6; the paper says 1e-4 (docs/model.md: the project follows the code). With W = 1 epoch 0 runs at
  the full rate, and a 5-epoch run ends at lr/2-ish, never at the minimum.
- ``step``, stepped after every optimiser step over the T steps the run actually makes (epochs, batches
  per epoch after --limit-train-batches, --max-steps: Lightning's `estimated_stepping_batches`): a
  linear warm-up over W = round(fraction * T) steps, lr*(s+1)/W for s < W, then a cosine from lr to
  min_lr that reaches min_lr at the last step s = T - 1.
"""

from __future__ import annotations

import math

import torch


def warmup_cosine_lr(
    epoch: int, *, lr: float = 1e-3, min_lr: float = 1e-6, warmup_epochs: int = 10, epochs: int = 60
) -> float:
    """The learning rate of `epoch` (0-based) under the published per-epoch warm-up + cosine schedule."""
    if epoch < warmup_epochs:
        return lr * (epoch + 1) / warmup_epochs
    span = max(epochs - warmup_epochs, 1)
    progress = min(epoch - warmup_epochs, span) / span
    return min_lr + 0.5 * (lr - min_lr) * (1.0 + math.cos(math.pi * progress))


def warmup_steps(total_steps: int, warmup_fraction: float) -> int:
    """Warm-up steps of the per-step schedule: round(fraction * T), at least 1 when the fraction is > 0."""
    if warmup_fraction <= 0:
        return 0
    return max(1, min(total_steps, round(warmup_fraction * total_steps)))


def step_warmup_cosine_lr(step: int, *, lr: float, min_lr: float, total_steps: int, warmup_fraction: float) -> float:
    """The learning rate of optimiser step `step` (0-based) under the per-step schedule."""
    w = warmup_steps(total_steps, warmup_fraction)
    if step < w:
        return lr * (step + 1) / w
    span = total_steps - 1 - w
    if span <= 0:
        return min_lr if step >= total_steps - 1 and total_steps > 1 else lr
    progress = min(step - w, span) / span
    return min_lr + 0.5 * (lr - min_lr) * (1.0 + math.cos(math.pi * progress))


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    """Every group's lr to `lr`, times the group's lr_scale (emp_model/optim.py, trajectory_lr_scale)."""
    for group in optimizer.param_groups:
        group["lr"] = lr * group.get("lr_scale", 1.0)


def _lambda_scheduler(optimizer: torch.optim.Optimizer, lr: float, fn) -> torch.optim.lr_scheduler.LambdaLR:
    set_lr(optimizer, lr)
    for group in optimizer.param_groups:
        group["initial_lr"] = group["lr"]
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda i: fn(i) / lr)


def warmup_cosine_scheduler(
    optimizer: torch.optim.Optimizer,
    *,
    lr: float = 1e-3,
    min_lr: float = 1e-6,
    warmup_epochs: int = 10,
    epochs: int = 60,
) -> torch.optim.lr_scheduler.LambdaLR:
    """The published schedule as a LambdaLR to step once per epoch."""
    return _lambda_scheduler(optimizer, lr, lambda e: warmup_cosine_lr(
        e, lr=lr, min_lr=min_lr, warmup_epochs=warmup_epochs, epochs=epochs))


def step_warmup_cosine_scheduler(
    optimizer: torch.optim.Optimizer, *, lr: float, min_lr: float, total_steps: int, warmup_fraction: float
) -> torch.optim.lr_scheduler.LambdaLR:
    """The per-step schedule as a LambdaLR to step after every optimiser step."""
    return _lambda_scheduler(optimizer, lr, lambda s: step_warmup_cosine_lr(
        s, lr=lr, min_lr=min_lr, total_steps=total_steps, warmup_fraction=warmup_fraction))
