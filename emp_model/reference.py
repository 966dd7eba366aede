"""A straightforward EMP, written the way the published code is: nn.MultiheadAttention (need_weights on,
as called there), Conv1d lane encoder on [L, C, P] with a concat of the global feature, DropPath that
multiplies by a 0/1 mask, boolean indexing of the non-padding agents, every lane through the encoder.

It is the yardstick for emp_model.model.EMP: tests check that EMP gives the same outputs and gradients
(to 1e-5) with the same weights, and benchmarks/bench_model.py times both in one run. Not for training.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .layers import MLPHead
from .model import EMP, EMPConfig, _drop_path_rates


class RefDropPath(nn.Module):
    """x * bernoulli(1-p)/(1-p) per sample, drawn after the branch ran (timm's DropPath)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = float(p)

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.empty(x.shape[0], device=x.device).bernoulli_(1.0 - self.p).bool()
        return x * (keep.to(x.dtype).div_(1.0 - self.p).view(-1, *([1] * (x.dim() - 1))))


class RefMlp(nn.Module):
    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class RefBlock(nn.Module):
    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float,
        drop_path: float,
        cross_attn: bool = False,
        residual_from_input: bool = False,
    ) -> None:
        super().__init__()
        self.cross_attn, self.residual_from_input = cross_attn, residual_from_input
        self.norm1 = nn.LayerNorm(dim)
        if cross_attn:
            self.norm_k, self.norm_kv = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, num_heads, batch_first=True)
        self.drop_path1 = RefDropPath(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = RefMlp(dim, int(dim * mlp_ratio))
        self.drop_path2 = RefDropPath(drop_path)

    def forward(
        self, src: Tensor, key_padding_mask: Tensor | None = None, k: Tensor | None = None, v: Tensor | None = None
    ) -> Tensor:
        if self.cross_attn:
            q, k, v = self.norm1(src), self.norm_k(k), self.norm_kv(v)
            a = self.attn(q, k, v, key_padding_mask=key_padding_mask)[0]
            src = (src if self.residual_from_input else q) + self.drop_path1(a)
        else:
            s = self.norm1(src)
            src = src + self.drop_path1(self.attn(s, s, s, key_padding_mask=key_padding_mask)[0])
        return src + self.drop_path2(self.mlp(self.norm2(src)))


class RefLaneEncoder(nn.Module):
    def __init__(self, in_dim: int, dim: int) -> None:
        super().__init__()
        self.first_conv = nn.Sequential(
            nn.Conv1d(in_dim, 128, 1), nn.BatchNorm1d(128), nn.ReLU(inplace=True), nn.Conv1d(128, 256, 1)
        )
        self.second_conv = nn.Sequential(
            nn.Conv1d(512, 256, 1), nn.BatchNorm1d(256), nn.ReLU(inplace=True), nn.Conv1d(256, dim, 1)
        )

    def forward(self, x: Tensor) -> Tensor:
        n = x.shape[1]
        f = self.first_conv(x.transpose(2, 1))
        g = torch.max(f, dim=2, keepdim=True)[0]
        f = self.second_conv(torch.cat([g.expand(-1, -1, n), f], dim=1))
        return torch.max(f, dim=2)[0]


class RefEMP(nn.Module):
    def __init__(self, cfg: EMPConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.dim
        rates = _drop_path_rates(cfg.drop_path, cfg.encoder_depth)
        self.h_proj = nn.Linear(5, d)
        self.h_embed = nn.ModuleList(RefBlock(d, cfg.num_heads, cfg.mlp_ratio, r) for r in rates)
        self.lane_embed = RefLaneEncoder(3, d)
        self.pos_embed = nn.Sequential(nn.Linear(4, d), nn.GELU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(RefBlock(d, cfg.num_heads, cfg.mlp_ratio, r) for r in rates)
        self.norm = nn.LayerNorm(d)
        self.actor_type_embed = nn.Parameter(torch.zeros(4, d))
        self.lane_type_embed = nn.Parameter(torch.zeros(1, 1, d))
        self.dense_predictor = MLPHead(d, 256, cfg.future_steps * 2)
        self.decoder = nn.Module()
        f = cfg.future_steps
        if cfg.decoder == "mlp":
            self.decoder.mode_embed = nn.Embedding(cfg.num_modes, d)
            self.decoder.loc = MLPHead(d, 256, d, f * 2)
            self.decoder.pi = MLPHead(d, 256, d, 1)
        else:
            self.decoder.query_embed = nn.Parameter(torch.zeros(cfg.num_modes, d))
            drates = _drop_path_rates(cfg.drop_path, cfg.decoder_depth)
            mk = [dict(cross_attn=True, residual_from_input=cfg.decoder_residual_from_input)] * len(drates)
            self.decoder.agent_blocks = nn.ModuleList(
                RefBlock(d, cfg.num_heads, cfg.mlp_ratio, r, **a) for r, a in zip(drates, mk, strict=True)
            )
            self.decoder.lane_blocks = nn.ModuleList(
                RefBlock(d, cfg.num_heads, cfg.mlp_ratio, r, **a) for r, a in zip(drates, mk, strict=True)
            )
            self.decoder.loc = MLPHead(d, 2 * d, f * 2)
            self.decoder.pi = MLPHead(d, 2 * d, 1)

    def forward(self, data: dict) -> dict:
        cfg = self.cfg
        hist_pad = data["x_padding_mask"][:, :, : cfg.history_steps]
        feat = torch.cat([data["x"], data["x_velocity_diff"][..., None], (~hist_pad[..., None]).float()], dim=-1)
        b, n, h, c = feat.shape
        feat = feat.view(b * n, h, c)
        t = torch.arange(h, dtype=feat.dtype, device=feat.device)
        if cfg.normalized_time:
            t = t / max(h - 1, 1)
        feat = torch.cat([feat, t.view(1, h, 1).expand(b * n, h, 1)], dim=-1)
        real = ~data["x_key_padding_mask"].view(-1)
        a = self.h_proj(feat[real])
        kpm = hist_pad.reshape(b * n, h)[real]
        for blk in self.h_embed:
            a = blk(a, key_padding_mask=kpm)
        a = torch.max(a, dim=1)[0]
        x_agent = torch.zeros(b * n, cfg.dim, device=a.device)
        x_agent[real] = a
        x_agent = x_agent.view(b, n, cfg.dim) + self.actor_type_embed[data["x_attr"][..., 2].long()]

        lane_pad = data["lane_padding_mask"]
        lf = torch.cat(
            [data["lane_positions"] - data["lane_centers"][..., None, :], (~lane_pad[..., None]).float()], dim=-1
        )
        _, m, p, _ = lf.shape
        x_lane = self.lane_embed(lf.view(-1, p, 3)).view(b, m, -1) + self.lane_type_embed

        ang = data["x_angles"][..., h - 1]
        lang = data["lane_angles"]
        x_pos = torch.cat([data["x_centers"], torch.stack([ang.cos(), ang.sin()], -1)], -1)
        l_pos = torch.cat([data["lane_centers"], torch.stack([lang.cos(), lang.sin()], -1)], -1)
        x_enc = torch.cat([x_agent, x_lane], dim=1) + self.pos_embed(torch.cat([x_pos, l_pos], dim=1))
        key_pad = torch.cat([data["x_key_padding_mask"], data["lane_key_padding_mask"]], dim=1)
        for blk in self.blocks:
            x_enc = blk(x_enc, key_padding_mask=key_pad)
        x_enc = self.norm(x_enc)

        x_focal = x_enc[:, 0]
        f = cfg.future_steps
        y_hat_others = self.dense_predictor(x_enc[:, 1:n]).view(b, n - 1, f, 2)
        dec = self.decoder
        if cfg.decoder == "mlp":
            q = x_focal[:, None] + dec.mode_embed.weight[None]
        else:
            q = dec.query_embed[None].expand(b, -1, -1)
            focal = x_focal[:, None]
            lanes = x_enc[:, n:]
            for ab, lb in zip(dec.agent_blocks, dec.lane_blocks, strict=True):
                q = ab(q, key_padding_mask=data["x_key_padding_mask"][:, :1], k=focal, v=focal)
                q = lb(q, key_padding_mask=data["lane_key_padding_mask"], k=lanes, v=lanes)
        y_hat = dec.loc(q).view(b, -1, f, 2)
        return {"y_hat": y_hat, "pi": dec.pi(q).squeeze(-1), "y_hat_others": y_hat_others}


def reference_from(model: EMP) -> RefEMP:
    """A RefEMP holding a copy of `model`'s weights and buffers (1x1 Linear -> Conv1d reshaped)."""
    ref = RefEMP(model.cfg)
    target = ref.state_dict()
    src = model.state_dict()
    if set(src) != set(target):
        raise RuntimeError(f"state dict keys differ: {sorted(set(src) ^ set(target))}")
    ref.load_state_dict({k: v.detach().clone().view(target[k].shape) for k, v in src.items()})
    ref.train(model.training)
    return ref
