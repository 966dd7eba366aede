"""EMP's optimiser and learning-rate schedule, as published (src/utils/optim.py of the EMP code).

- AdamW with two parameter groups: weight decay on the weights of Linear layers (incl. the 1x1 lane
  convolutions written as Linear) and of the attention in-projections; none on biases, norms,
  embeddings and bare parameters (type embeddings, EMP-D queries).
- Warm-up + cosine, stepped per epoch: lr*(e+1)/W for e < W, then
  min_lr + (lr - min_lr) * (1 + cos(pi (e - W) / (E - W))) / 2. The code decays to 1e-6; the paper
  says 1e-4 (docs/model.md: the project follows the code).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .layers import Attention


def parameter_groups(model: nn.Module, weight_decay: float = 1e-4) -> list[dict]:
    """[{params: decayed, weight_decay}, {params: the rest, weight_decay: 0}], every parameter once."""
    decay: dict[int, nn.Parameter] = {}
    for module in model.modules():
        if isinstance(module, (nn.Linear, nn.Conv1d, nn.MultiheadAttention)):
            for name, p in module.named_parameters(recurse=False):
                if name == "weight" or name == "in_proj_weight":
                    decay[id(p)] = p
        elif isinstance(module, Attention):
            decay[id(module.in_proj_weight)] = module.in_proj_weight
    no_decay = [p for p in model.parameters() if id(p) not in decay]
    return [
        {"params": list(decay.values()), "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]


def build_optimizer(model: nn.Module, lr: float = 1e-3, weight_decay: float = 1e-4) -> torch.optim.AdamW:
    """AdamW over `parameter_groups(model, weight_decay)` (published: lr 1e-3, weight decay 1e-4)."""
    return torch.optim.AdamW(parameter_groups(model, weight_decay), lr=lr)


def warmup_cosine_lr(
    epoch: int, *, lr: float = 1e-3, min_lr: float = 1e-6, warmup_epochs: int = 10, epochs: int = 60
) -> float:
    """The learning rate of `epoch` (0-based) under the published per-epoch warm-up + cosine schedule."""
    if epoch < warmup_epochs:
        return lr * (epoch + 1) / warmup_epochs
    span = max(epochs - warmup_epochs, 1)
    progress = min(epoch - warmup_epochs, span) / span
    return min_lr + 0.5 * (lr - min_lr) * (1.0 + math.cos(math.pi * progress))


def warmup_cosine_scheduler(
    optimizer: torch.optim.Optimizer,
    *,
    lr: float = 1e-3,
    min_lr: float = 1e-6,
    warmup_epochs: int = 10,
    epochs: int = 60,
) -> torch.optim.lr_scheduler.LambdaLR:
    """A LambdaLR to step once per epoch; the optimiser's lr must be `lr` (it scales by lr(e)/lr)."""

    def factor(epoch: int) -> float:
        return warmup_cosine_lr(epoch, lr=lr, min_lr=min_lr, warmup_epochs=warmup_epochs, epochs=epochs) / lr

    for group in optimizer.param_groups:
        group["lr"] = lr
    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)
