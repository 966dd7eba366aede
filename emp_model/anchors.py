"""Speed anchors for the modes: the training set's spread of progress around constant velocity.

With `EMPConfig.residual_to_cv` every mode decodes an offset from the same constant-velocity (CV)
extrapolation, so a short run has to break the modes' symmetry by winner-takes-all before they cover
braking or speeding up. `EMPConfig.cv_anchor_scales` gives mode k its own prior instead: the extrapolation
scaled by s_k. This module picks the s_k from the training data, the way anchor-based predictors pick
anchors from their training trajectories: s_k is the (k + 1/2)/K quantile of the ratio

    (the focal agent's true final position projected on the CV direction) / (the CV extrapolation's travel)

over the focal agents that the CV extrapolation moves at least `min_travel_m`. A ratio of 1 is an agent
that kept its speed, 0.7 one that covered 70 % of that distance. The scales are sorted, so mode k's
anchor is slower than mode k+1's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from emp_data.errors import ConfigError

MAX_SCENES = 4096  # enough for six quantiles to two decimals; the rest of a large store adds nothing
MIN_TRAVEL_M = 1.0  # an agent the extrapolation barely moves has no meaningful ratio


@dataclass(frozen=True)
class AnchorFit:
    """The fitted scales and what they were fitted on."""

    scales: tuple[float, ...]
    used: int  # focal agents whose ratio entered the quantiles
    read: int  # scenes read
    skipped_slow: int  # focal agents the extrapolation moves less than MIN_TRAVEL_M
    skipped_unobserved: int  # focal agents without an observed final future step


def fit_cv_anchor_scales(store: Any, num_modes: int, *, max_scenes: int = MAX_SCENES, seed: int = 0,
                         batch_size: int = 256) -> AnchorFit:
    """The K = `num_modes` speed-anchor scales of a normalized training store (module doc). At most
    `max_scenes` scenes are read, drawn without replacement with `seed`. ConfigError, naming the store,
    when fewer usable focal agents than modes remain."""
    import torch

    from emp_model.baseline import constant_velocity
    from emp_model.dataset import EMPDataset, collate
    from emp_model.model import MAX_ANCHOR_SCALE

    ds = EMPDataset(store)
    n = len(ds)
    rows = np.arange(n)
    if n > max_scenes:
        rows = np.sort(np.random.default_rng(seed).choice(n, max_scenes, replace=False))
    ratios, slow, unobserved = [], 0, 0
    for start in range(0, len(rows), batch_size):
        batch = collate(ds.__getitems__(rows[start:start + batch_size].tolist()))
        if "y" not in batch:
            raise ConfigError(f"{ds.store.path}: the store holds no futures; speed anchors are fitted on training data")
        prior = constant_velocity(batch, num_modes=1, speed_fallback=False)["y_hat"][:, 0, -1]  # [B,2]
        center = batch["x_centers"][:, 0]
        travel = prior - center
        dist = torch.linalg.vector_norm(travel, dim=-1)
        observed = ~batch["x_padding_mask"][:, 0, -1]
        moving = dist >= MIN_TRAVEL_M
        keep = observed & moving
        unobserved += int((~observed).sum())
        slow += int((observed & ~moving).sum())
        truth = batch["y"][:, 0, -1]  # relative to the focal agent's current position, like the travel
        ratio = (truth * travel).sum(-1) / dist.clamp_min(MIN_TRAVEL_M) ** 2
        ratios.append(ratio[keep].numpy())
    values = np.concatenate(ratios) if ratios else np.zeros(0)
    if len(values) < num_modes:
        raise ConfigError(f"{ds.store.path}: {len(values)} focal agents with an observed end that constant velocity "
                          f"moves at least {MIN_TRAVEL_M:g} m; speed anchors for {num_modes} modes need at least "
                          f"{num_modes}")
    quantiles = (np.arange(num_modes) + 0.5) / num_modes
    scales = np.clip(np.quantile(values, quantiles), 0.0, MAX_ANCHOR_SCALE)  # what EMPConfig accepts
    return AnchorFit(tuple(round(float(s), 3) for s in scales), len(values), len(rows), slow, unobserved)


def anchors_alone(model: Any) -> Any:
    """A copy of an anchored EMP that predicts its anchors and nothing it learned: the trajectory head's
    offsets and the mode scores are zero, so mode k is constant velocity x cv_anchor_scales[k] and the
    modes are equally likely. What the anchors give without training, the figure a trained model's gain
    is measured against (benchmarks/quality.py)."""
    import copy

    import torch

    if not model.cfg.cv_anchor_scales:
        raise ConfigError("the model has no speed anchors (cv_anchor_scales): nothing to predict alone")
    plain = copy.deepcopy(model).eval()
    with torch.no_grad():
        for head in (plain.decoder.loc, plain.decoder.pi):
            head[-1].weight.zero_()
            head[-1].bias.zero_()
    return plain
