"""EMP's optimiser, as published (src/utils/optim.py of the EMP code); the schedules are in
emp_model/schedules.py.

- AdamW with two parameter groups: weight decay on the weights of Linear layers (incl. the 1x1 lane
  convolutions written as Linear) and of the attention in-projections; none on biases, norms,
  embeddings and bare parameters (type embeddings, EMP-D queries).
- A deviation, off by default: `trajectory_lr_scale` puts the two trajectory heads (the focal modes'
  `decoder.loc`, the other agents' `dense_predictor`) in groups of their own whose learning rate is the
  schedule's times that scale (the group's `lr_scale`; emp_model/schedules.py applies it).
"""

from __future__ import annotations

import torch
from torch import nn

from .layers import Attention
from .model import TRAJECTORY_HEADS


def parameter_groups(model: nn.Module, weight_decay: float = 1e-4, trajectory_lr_scale: float = 1.0) -> list[dict]:
    """[{params: decayed, weight_decay}, {params: the rest, weight_decay: 0}], every parameter once. With
    trajectory_lr_scale != 1 each of the two is split: the trajectory heads' parameters go to a group of
    their own with lr_scale = trajectory_lr_scale, after the other two (group 0 keeps the run's lr)."""
    decay: dict[int, nn.Parameter] = {}
    for module in model.modules():
        if isinstance(module, (nn.Linear, nn.Conv1d, nn.MultiheadAttention)):
            for name, p in module.named_parameters(recurse=False):
                if name == "weight" or name == "in_proj_weight":
                    decay[id(p)] = p
        elif isinstance(module, Attention):
            decay[id(module.in_proj_weight)] = module.in_proj_weight
    no_decay = [p for p in model.parameters() if id(p) not in decay]
    groups = [
        {"params": list(decay.values()), "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    if trajectory_lr_scale == 1.0:
        return groups
    heads = {id(p) for name in TRAJECTORY_HEADS for p in model.get_submodule(name).parameters()}
    split = [{**g, "params": [p for p in g["params"] if id(p) not in heads]} for g in groups]
    split += [{**g, "params": [p for p in g["params"] if id(p) in heads], "lr_scale": trajectory_lr_scale}
              for g in groups]
    return split


def build_optimizer(model: nn.Module, lr: float = 1e-3, weight_decay: float = 1e-4) -> torch.optim.AdamW:
    """AdamW over `parameter_groups(model, weight_decay)` (published: lr 1e-3, weight decay 1e-4)."""
    return torch.optim.AdamW(parameter_groups(model, weight_decay), lr=lr)

