"""EMP's training loss, as published (Forecast-MAE's `cal_loss`).

- Winner-takes-all: the best mode is argmin_k of the L2 distance summed over the horizon (ADE-like).
- reg: smooth-L1 (beta 1, mean) between the best mode and the focal future.
- cls: cross-entropy of the mode logits against the best mode.
- others: smooth-L1 between y_hat_others and the other agents' futures on their valid future steps.
- loss = reg + cls + others, equal weights.

Optional classification target (a deviation, off by default): ``cls_target="soft-fde"`` trains the mode
scores towards softmax(-FDE_k / T) over the modes' final displacement errors instead of the one-hot of
the winner: modes that end near the truth share the probability, so the scores can say how likely each
endpoint is (what brier-minFDE rewards) instead of which mode won by a few centimetres.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def emp_loss(out: dict, batch: dict, *, mask_missing_focal: bool = False, cls_target: str = "best-mode",
             cls_temperature: float = 1.0) -> dict[str, Tensor]:
    """Loss terms for a model output `out` (y_hat, pi, y_hat_others) and its collated `batch`.

    `mask_missing_focal=True` (a deviation, off by default) leaves the focal agent's missing future
    steps out of the winner choice and the regression; the published loss supervises all F steps, which
    is right for AV2 (the focal track is complete) but trains towards 0 on gaps in user logs.
    `cls_target`: "best-mode" (published) or "soft-fde" with `cls_temperature` in metres (module doc).
    Returns a dict with loss, reg_loss, cls_loss, others_reg_loss (scalars; loss carries the graph).
    """
    y_hat, pi, y_hat_others = out["y_hat"], out["pi"], out["y_hat_others"]
    y = batch["y"]
    h = batch["x"].shape[2]
    future_pad = batch["x_padding_mask"][:, :, h:]  # [B,N,F]
    y_focal = y[:, 0]  # [B,F,2]

    dist = torch.linalg.vector_norm(y_hat - y_focal[:, None], dim=-1)  # [B,K,F]
    if mask_missing_focal:
        valid = (~future_pad[:, 0]).to(dist.dtype)  # [B,F]
        best = torch.argmin((dist * valid[:, None]).sum(-1), dim=-1)
    else:
        best = torch.argmin(dist.sum(-1), dim=-1)
    y_best = y_hat[torch.arange(y_hat.shape[0], device=y_hat.device), best]  # [B,F,2]
    if mask_missing_focal:
        m = ~future_pad[:, 0]
        reg = _smooth_l1_or_zero(y_best[m], y_focal[m], y_hat)
    else:
        reg = F.smooth_l1_loss(y_best, y_focal)
    if cls_target == "best-mode":
        cls = F.cross_entropy(pi, best.detach())
    elif cls_target == "soft-fde":
        fde = dist[..., -1].detach()  # [B,K]: every mode's final displacement error
        cls = F.cross_entropy(pi, torch.softmax(-fde / cls_temperature, dim=-1))
    else:
        raise ValueError(f"cls_target must be 'best-mode' or 'soft-fde', got {cls_target!r}")

    others_mask = ~future_pad[:, 1:]  # [B,N-1,F]
    others = _smooth_l1_or_zero(y_hat_others[others_mask], y[:, 1:][others_mask], y_hat_others)
    loss = reg + cls + others
    return {"loss": loss, "reg_loss": reg.detach(), "cls_loss": cls.detach(), "others_reg_loss": others.detach()}


def _smooth_l1_or_zero(pred: Tensor, target: Tensor, anchor: Tensor) -> Tensor:
    """Mean smooth-L1, or 0 (still attached to the graph) when nothing is supervised: the published
    mean over an empty selection is NaN, e.g. for a batch whose scenes hold only the focal agent."""
    if pred.numel() == 0:
        return anchor.sum() * 0.0
    return F.smooth_l1_loss(pred, target)
