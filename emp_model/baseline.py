"""Constant-velocity baseline: the reference every evaluation is compared with.

Each agent keeps moving by its last observed per-step displacement (``x[..., t, :]`` at the latest
history step t where both t and t-1 are observed, the same quantity the model reads). An agent seen at
the current step only falls back to its speed and heading there, times ``1 / hz``. The output has the
model's shape: ``y_hat`` [B, K, F, 2] (focal positions relative to the origin, focal frame; the K modes
are identical), ``pi`` [B, K] all zero (uniform probabilities 1/K, so brier-minFDE_6 = minFDE_6 +
(5/6)^2 for K = 6 and = minFDE for K = 1), and ``y_hat_others`` [B, N-1, F, 2] relative to each
agent's own current position, like ``y``.
"""

from __future__ import annotations

import torch


@torch.no_grad()
def constant_velocity(
    batch: dict, num_modes: int = 6, future_steps: int | None = None, hz: float = 10.0, *,
    speed_fallback: bool = True,
) -> dict[str, torch.Tensor]:
    """Constant-velocity predictions for a collated batch (see the module doc). Without `speed_fallback`
    an agent seen at the current step only stands still, and the batch needs no x_velocity (the model's
    prior, `EMPConfig.residual_to_cv`: the exported graph's inputs have no speed)."""
    x = batch["x"]  # [B, N, H, 2]
    pad = batch["x_padding_mask"]
    b, n, h, _ = x.shape
    f = future_steps if future_steps is not None else pad.shape[-1] - h
    if f <= 0:
        raise ValueError("future_steps must be positive (the batch has no future steps to size from)")
    observed = ~pad[..., 1:h] & ~pad[..., : h - 1]  # displacement at step t (1..H-1) is defined
    has = observed.any(-1)
    last = (h - 2) - observed.flip(-1).int().argmax(-1)  # index into steps 1..H-1
    step = torch.gather(x[..., 1:, :], 2, last[..., None, None].expand(b, n, 1, 2))[:, :, 0]
    if speed_fallback:
        speed = batch["x_velocity"][..., h - 1]
        angle = batch["x_angles"][..., h - 1]
        fallback = torch.stack([torch.cos(angle), torch.sin(angle)], -1) * (speed / hz)[..., None]
    else:
        fallback = torch.zeros_like(step)
    step = torch.where(has[..., None], step, fallback)  # [B, N, 2]
    ahead = torch.arange(1, f + 1, dtype=x.dtype, device=x.device)[:, None]  # [F, 1]
    rel = step[:, :, None, :] * ahead  # [B, N, F, 2] relative to each agent's current position
    focal = batch["x_centers"][:, 0, None, :] + rel[:, 0]
    return {
        "y_hat": focal[:, None].expand(b, num_modes, f, 2).contiguous(),
        "pi": torch.zeros(b, num_modes, dtype=x.dtype, device=x.device),
        "y_hat_others": rel[:, 1:],
    }
