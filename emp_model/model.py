"""The EMP model (Prutsch, Bischof, Possegger): EMP-M (MLP decoder) and EMP-D (DETR-like decoder).

One file a reader can hold in mind: `EMPConfig` says what is built, `EMP.forward(batch)` reads the
collated batch dict of docs/model.md and returns y_hat [B,K,F,2], pi [B,K], y_hat_others [B,N-1,F,2].
The defaults reproduce the published code (github a-pru/emp); every deviation is an option, off by
default, listed in docs/model.md with its reason.
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, fields

import torch
from torch import Tensor, nn

from .baseline import constant_velocity
from .cpu import plain_cpu_fp32
from .lane_paths import MAX_PATH_SCALE, along_path, lane_path
from .layers import AttnMask, Block, LaneEncoder, MLPHead, PointwiseLinear, max_over

DECODERS = ("mlp", "detr")
# Inference runs the temporal encoder on chunks of about this many tokens (agents x history steps): the
# MLP of 2,048-row blocks measured 24 % faster than one 32,000-row product on this CPU (L2-sized blocks).
TEMPORAL_CHUNK_TOKENS = 2048
# Sizes a config may ask for, checked before anything is built: a checkpoint's config is data from a
# file, and an absurd dim would otherwise end in a raw allocation error of hundreds of GB. The published
# EMP has 4 blocks of width 128 and about 2 M parameters; these bounds are generous by orders of magnitude.
SIZE_BOUNDS = {
    "dim": (1, 4096), "encoder_depth": (1, 64), "num_heads": (1, 256), "decoder_depth": (1, 64),
    "num_modes": (1, 64), "history_steps": (1, 10_000), "future_steps": (1, 10_000),
}
RATE_BOUNDS = {"mlp_ratio": (1e-3, 64.0), "drop_path": (0.0, 1.0)}
MAX_ANCHOR_SCALE = 10.0  # cv_anchor_scales lie in [0, this]: a mode ten times as fast as the extrapolation
MAX_PARAMETERS = 1_000_000_000  # 4 GB of fp32 weights


@dataclass
class EMPConfig:
    """What EMP builds. Defaults = the published EMP-M on AV2 (use decoder="detr" for EMP-D)."""

    dim: int = 128
    encoder_depth: int = 4  # temporal agent encoder and scene encoder, as published
    num_heads: int = 8
    mlp_ratio: float = 4.0
    drop_path: float = 0.2  # linspace(0, drop_path, depth) per block
    decoder: str = "mlp"  # "mlp" = EMP-M, "detr" = EMP-D
    decoder_depth: int = 3  # EMP-D cross-attention layers
    num_modes: int = 6
    history_steps: int = 50  # H: read from the store (AV2 50, AV1 20, or a user window)
    future_steps: int = 60  # F
    # --- deviation options (all off = the published model) ---
    decoder_residual_from_input: bool = False  # EMP-D: residual from the raw query, not LN(query)
    lane_bn_real_only: bool = False  # lane BatchNorm statistics over real lanes only, not batch padding
    normalized_time: bool = False  # time feature t/(H-1) in [0,1] instead of the raw step index
    autocast_bf16: bool = False  # run forward under CPU/CUDA bf16 autocast (outputs returned in fp32)
    # decode offsets from the constant-velocity extrapolation (emp_model/baseline.py) instead of absolute
    # positions: an untrained model starts at the baseline, so short CPU runs learn corrections to it
    residual_to_cv: bool = False
    # the mode scores also see each mode's own trajectory (its midpoint and endpoint, detached), so what a
    # score learns stays attached to the trajectory it scores while the modes move during training
    scores_see_modes: bool = False
    # with residual_to_cv: mode k decodes from the extrapolation scaled by cv_anchor_scales[k] (one scale per
    # mode, e.g. the training set's speed quantiles, emp_model/anchors.py), so the modes start spread along
    # the road instead of all on one line; () = every mode on the plain extrapolation
    cv_anchor_scales: tuple[float, ...] = ()
    # with cv_anchor_scales: mode k's anchor also turns, by cv_anchor_lateral[k] x the extrapolation's
    # displacement rotated 90 degrees left (so scale + i lateral is one complex factor on the displacement:
    # a faster or slower extrapolation in a slightly rotated direction); () = no turn for any mode
    cv_anchor_lateral: tuple[float, ...] = ()
    # with cv_anchor_scales: the anchors follow the lane ahead (emp_model/lane_paths.py) instead of the
    # straight extrapolation: mode k travels cv_anchor_scales[k] x its distance, along the lanes; no turns
    lane_anchors: bool = False
    # with residual_to_cv: the trajectory heads' output layers start at zero, so an untrained model predicts
    # exactly its anchors (and constant velocity for the other agents) instead of anchors plus random
    # offsets of about a metre that a short run first has to unlearn. Initialisation only: no weights change
    start_at_anchors: bool = False

    def __post_init__(self) -> None:
        self.cv_anchor_scales = tuple(float(s) for s in self.cv_anchor_scales)  # a list after a JSON round trip
        self.cv_anchor_lateral = tuple(float(s) for s in self.cv_anchor_lateral)
        if self.cv_anchor_lateral:
            if len(self.cv_anchor_lateral) != len(self.cv_anchor_scales):
                raise ValueError(f"EMPConfig.cv_anchor_lateral has {len(self.cv_anchor_lateral)} values for "
                                 f"{len(self.cv_anchor_scales)} cv_anchor_scales: give one per scale")
            if not all(abs(s) <= MAX_ANCHOR_SCALE for s in self.cv_anchor_lateral):
                raise ValueError(f"EMPConfig.cv_anchor_lateral {self.cv_anchor_lateral} must lie in "
                                 f"[-{MAX_ANCHOR_SCALE:g}, {MAX_ANCHOR_SCALE:g}]")
        if self.cv_anchor_scales:
            if not self.residual_to_cv:
                raise ValueError("EMPConfig.cv_anchor_scales needs residual_to_cv (the anchors scale its prior)")
            if len(self.cv_anchor_scales) != self.num_modes:
                raise ValueError(f"EMPConfig.cv_anchor_scales has {len(self.cv_anchor_scales)} scales for "
                                 f"{self.num_modes} modes: give one per mode")
            if not all(0.0 <= s <= MAX_ANCHOR_SCALE for s in self.cv_anchor_scales):
                raise ValueError(f"EMPConfig.cv_anchor_scales {self.cv_anchor_scales} must lie in "
                                 f"[0, {MAX_ANCHOR_SCALE:g}]")
        if self.lane_anchors:
            if not self.residual_to_cv:
                raise ValueError("EMPConfig.lane_anchors needs residual_to_cv (the anchors are its prior, along "
                                 "the lane)")
            if any(self.cv_anchor_lateral):
                raise ValueError("EMPConfig.lane_anchors follow the lane, which turns for them: "
                                 f"cv_anchor_lateral {self.cv_anchor_lateral} must be empty or zero")
            if not all(s <= MAX_PATH_SCALE for s in self.cv_anchor_scales):
                raise ValueError(f"EMPConfig.cv_anchor_scales {self.cv_anchor_scales} must lie in "
                                 f"[0, {MAX_PATH_SCALE:g}] with lane_anchors (the lane path's reach)")
        if self.start_at_anchors and not self.residual_to_cv:
            raise ValueError("EMPConfig.start_at_anchors needs residual_to_cv (without it a zero offset is the "
                             "frame's origin, not an anchor)")
        if self.decoder not in DECODERS:
            raise ValueError(f"EMPConfig.decoder must be one of {DECODERS}, got {self.decoder!r}")
        for name, (low, high) in SIZE_BOUNDS.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"EMPConfig.{name} must be an integer, got {v!r}")
            if not low <= v <= high:
                raise ValueError(f"EMPConfig.{name} = {v} is outside the sane range [{low}, {high}]")
        for name, (low, high) in RATE_BOUNDS.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not low <= v < high:
                raise ValueError(f"EMPConfig.{name} = {v!r} is outside [{low}, {high})")
        if self.dim % self.num_heads:
            raise ValueError(f"EMPConfig.dim {self.dim} is not divisible by num_heads {self.num_heads}")
        n = self.estimated_parameters()
        if n > MAX_PARAMETERS:
            raise ValueError(
                f"the model config (dim {self.dim}, encoder_depth {self.encoder_depth}, mlp_ratio {self.mlp_ratio:g}, "
                f"decoder_depth {self.decoder_depth}) would build about {n / 1e6:,.0f} M parameters "
                f"({4 * n / 1e9:,.1f} GB); at most {MAX_PARAMETERS / 1e6:,.0f} M are allowed"
            )

    def estimated_parameters(self) -> int:
        """About how many parameters EMP has with this config (blocks and heads; within a few %)."""
        d, f = self.dim, self.future_steps
        hidden = int(d * self.mlp_ratio)
        block = 4 * d * d + 2 * d * hidden  # attention (in + out projections) + MLP
        blocks = 2 * self.encoder_depth + (2 * self.decoder_depth if self.decoder == "detr" else 0)
        lanes = 3 * 128 + 128 * 256 + 512 * 256 + 256 * d
        heads = (d * 256 + 256 * 2 * f) + 2 * (d * 256 + 256 * d + d * 2 * f)
        return blocks * block + lanes + heads + self.num_modes * d

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> EMPConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown EMPConfig keys: {', '.join(unknown)}")
        return cls(**d)


def _drop_path_rates(rate: float, depth: int) -> list[float]:
    return [float(r) for r in torch.linspace(0, rate, depth)]


# EMP's modules that decode trajectories (the focal modes', the other agents'): what start_at_anchors zeroes
# and trajectory_lr_scale slows (emp_model/optim.py)
TRAJECTORY_HEADS = ("decoder.loc", "dense_predictor")


def zero_output_layer(head: nn.Sequential) -> None:
    """A head's last Linear to zero (weight and bias): the head then outputs zeros."""
    with torch.no_grad():
        head[-1].weight.zero_()
        head[-1].bias.zero_()


class ModeShape(nn.Module):
    """The embedding of a mode's midpoint and endpoint (scores_see_modes); gradients stop at the trajectory."""

    SCALE_M = 10.0  # metres: brings positions of a few seconds' travel to about unit size

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.embed = MLPHead(4, dim, dim)

    def forward(self, y_hat: Tensor) -> Tensor:  # [B,K,F,2] -> [B,K,D]
        f = y_hat.shape[2]
        points = y_hat.detach()[:, :, [(f - 1) // 2, f - 1]].flatten(2) / self.SCALE_M
        return self.embed(points)


class MLPDecoder(nn.Module):
    """EMP-M: learned mode embeddings (orthogonal init) added to the focal token, then two MLPs."""

    def __init__(self, cfg: EMPConfig) -> None:
        super().__init__()
        d, k, f = cfg.dim, cfg.num_modes, cfg.future_steps
        self.mode_embed = nn.Embedding(k, d)
        self.loc = MLPHead(d, 256, d, f * 2)
        self.pi = MLPHead(d, 256, d, 1)
        self.mode_shape = ModeShape(d) if cfg.scores_see_modes else None
        self.future_steps = f

    def forward(
        self, x_agent: Tensor, lanes: Tensor, lane_mask: AttnMask | None, agent_mask: AttnMask | None
    ) -> tuple[Tensor, Tensor]:
        q = x_agent[:, None] + self.mode_embed.weight[None]  # [B,K,D]
        y_hat = self.loc(q).view(q.shape[0], q.shape[1], self.future_steps, 2)
        if self.mode_shape is not None:
            q = q + self.mode_shape(y_hat)
        return y_hat, self.pi(q).squeeze(-1)


class DETRDecoder(nn.Module):
    """EMP-D: K learned queries; per layer cross-attention to the focal token, then to the lane tokens."""

    def __init__(self, cfg: EMPConfig) -> None:
        super().__init__()
        d, k, f = cfg.dim, cfg.num_modes, cfg.future_steps
        self.query_embed = nn.Parameter(torch.empty(k, d))
        rates = _drop_path_rates(cfg.drop_path, cfg.decoder_depth)
        blk = dict(
            num_heads=cfg.num_heads,
            mlp_ratio=cfg.mlp_ratio,
            cross_attn=True,
            residual_from_input=cfg.decoder_residual_from_input,
        )
        self.agent_blocks = nn.ModuleList(Block(d, drop_path=r, **blk) for r in rates)
        self.lane_blocks = nn.ModuleList(Block(d, drop_path=r, **blk) for r in rates)
        self.loc = MLPHead(d, 2 * d, f * 2)
        self.pi = MLPHead(d, 2 * d, 1)
        self.mode_shape = ModeShape(d) if cfg.scores_see_modes else None
        self.future_steps = f

    def forward(
        self, x_agent: Tensor, lanes: Tensor, lane_mask: AttnMask | None, agent_mask: AttnMask | None
    ) -> tuple[Tensor, Tensor]:
        b = x_agent.shape[0]
        q = self.query_embed[None].expand(b, -1, -1)
        focal = x_agent[:, None]  # [B,1,D]: key/value length 1
        for agent_blk, lane_blk in zip(self.agent_blocks, self.lane_blocks, strict=True):
            q = agent_blk(q, agent_mask, kv=focal)
            if lanes.shape[1]:
                q = lane_blk(q, lane_mask, kv=lanes)
            else:  # no lane tokens at all in this batch: every row attends to nothing (zero context)
                empty = torch.ones(b, dtype=torch.bool, device=q.device)
                q = lane_blk(q, AttnMask(None, empty), kv=q.new_zeros(b, 1, q.shape[-1]))
        y_hat = self.loc(q).view(b, q.shape[1], self.future_steps, 2)
        if self.mode_shape is not None:
            q = q + self.mode_shape(y_hat)
        return y_hat, self.pi(q).squeeze(-1)


class EMP(nn.Module):
    """EMP: temporal agent encoder + PointNet lane encoder -> scene encoder -> EMP-M or EMP-D decoder."""

    def __init__(self, cfg: EMPConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or EMPConfig()
        self.cfg = cfg
        d = cfg.dim
        rates = _drop_path_rates(cfg.drop_path, cfg.encoder_depth)
        blk = dict(num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio)
        self.h_proj = nn.Linear(5, d)
        self.h_embed = nn.ModuleList(Block(d, drop_path=r, **blk) for r in rates)
        self.lane_embed = LaneEncoder(3, d)
        self.pos_embed = nn.Sequential(nn.Linear(4, d), nn.GELU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(Block(d, drop_path=r, **blk) for r in rates)
        self.norm = nn.LayerNorm(d)
        self.actor_type_embed = nn.Parameter(torch.empty(4, d))
        self.lane_type_embed = nn.Parameter(torch.empty(1, 1, d))
        self.dense_predictor = MLPHead(d, 256, cfg.future_steps * 2)
        self.decoder = MLPDecoder(cfg) if cfg.decoder == "mlp" else DETRDecoder(cfg)
        # Export mode (emp_model/export.py, ONNX): no data-dependent shapes or branches. Every agent and
        # lane row is encoded and the padded rows are zeroed afterwards, and attention masks are always
        # materialised (all-masked rows attend to nothing, never NaN). Real rows get the same tokens as
        # the indexed path; tests/test_export.py checks the outputs are identical. Not a parameter.
        self.export_mode = False
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """The published initialisation: xavier_uniform on every nn.Linear (bias 0), LayerNorm (1, 0),
        type embeddings and EMP-D queries normal(0, 0.02), EMP-M mode embeddings orthogonal. The lane
        encoder's 1x1 convolutions and MHA's in_proj keep PyTorch's own init, as in the published code."""
        for m in self.modules():
            if isinstance(m, PointwiseLinear):
                m.reset_parameters()
            elif isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.actor_type_embed, std=0.02)
        nn.init.normal_(self.lane_type_embed, std=0.02)
        if isinstance(self.decoder, MLPDecoder):
            nn.init.orthogonal_(self.decoder.mode_embed.weight)
        else:
            nn.init.normal_(self.decoder.query_embed, std=0.02)
        if self.cfg.start_at_anchors:
            self.zero_trajectory_outputs()

    def zero_trajectory_outputs(self) -> None:
        """The output layers of the trajectory heads (the focal modes' and the other agents') to zero: with
        residual_to_cv the model then predicts its anchors. Their inputs still get gradients after the
        first step, so training moves away from the anchors only where the loss asks it to."""
        for name in TRAJECTORY_HEADS:
            zero_output_layer(self.get_submodule(name))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # --- encoders -------------------------------------------------------------------------------------
    def encode_agents(self, batch: dict) -> Tensor:
        """Temporal encoder over the observed agents only; returns [B, N, D] (zeros for the others)."""
        x = batch["x"]
        b, n, h, _ = x.shape
        hist_pad = batch["x_padding_mask"][:, :, :h].reshape(b * n, h)
        vdiff = batch["x_velocity_diff"].reshape(b * n, h, 1)
        if self.export_mode:  # every row; unobserved ones have empty attention rows and are zeroed
            z = self._temporal(x.reshape(b * n, h, 2), vdiff, hist_pad)
            return z.masked_fill(hist_pad.all(-1)[:, None], 0.0).view(b, n, self.cfg.dim)
        # Encode an agent iff it has an observed history step. In published data this is exactly the
        # non-padding agents (every kept agent is observed at the current step); an agent with no
        # observed history would give an all-masked attention row (NaN) there and a zero token here.
        idx = (~hist_pad.all(-1)).nonzero().squeeze(1)
        out = x.new_zeros(b * n, self.cfg.dim)
        if idx.numel() == 0:
            return out.view(b, n, self.cfg.dim)
        z = self._temporal(
            x.reshape(b * n, h, 2).index_select(0, idx), vdiff.index_select(0, idx), hist_pad.index_select(0, idx)
        )
        return out.index_copy(0, idx, z.to(out.dtype)).view(b, n, self.cfg.dim)

    def _temporal(self, xy: Tensor, vdiff: Tensor, pad: Tensor) -> Tensor:
        """[rows, H, 2] displacements, [rows, H, 1] speed changes, [rows, H] padding -> [rows, D]."""
        rows, h, _ = xy.shape
        t = torch.arange(h, dtype=xy.dtype, device=xy.device)
        if self.cfg.normalized_time:
            t = t / max(h - 1, 1)
        feat = torch.cat([xy, vdiff, (~pad).unsqueeze(-1).to(xy.dtype), t.view(1, h, 1).expand(rows, h, 1)], dim=-1)
        mask = self._key_mask(pad, feat.dtype)
        step = max(1, TEMPORAL_CHUNK_TOKENS // h)
        cpu_fp32_inference = not torch.is_grad_enabled() and plain_cpu_fp32(feat)
        if not cpu_fp32_inference or self.export_mode or rows <= step:
            return self._temporal_rows(feat, mask)
        # fp32 CPU inference: agents in chunks of ~2,048 tokens through all blocks, so each block's
        # activations (q/k/v, the 512-wide MLP hidden layer) stay in cache instead of streaming tens of MB
        # through memory. Every op is per agent or per row, so only rounding can differ: on the real AV2
        # batch the outputs are identical to the bit, in general within float rounding (oneDNN may pick
        # another kernel for a short last chunk; tested to 1e-5). Not in training (drop path draws per
        # agent), not under bf16 autocast (its kernels round visibly differently for few rows), not on
        # GPUs (which want the big products).
        out = feat.new_empty(rows, self.cfg.dim)
        for a in range(0, rows, step):
            sl = slice(a, min(a + step, rows))
            out[sl] = self._temporal_rows(feat[sl], None if mask is None else mask.rows(sl))
        return out

    def _temporal_rows(self, feat: Tensor, mask: AttnMask | None) -> Tensor:
        z = self.h_proj(feat)
        for blk in self.h_embed:
            z = blk(z, mask)
        return max_over(z, 1)

    def _key_mask(self, key_padding_mask: Tensor, dtype: torch.dtype) -> AttnMask | None:
        """AttnMask.from_key_padding; in export mode always materialised (no data-dependent `any()`
        branch, which tracing would freeze): the same bias and empty rows, never None."""
        if not self.export_mode:
            return AttnMask.from_key_padding(key_padding_mask, dtype)
        empty = key_padding_mask.all(-1)
        masked = key_padding_mask & ~empty[:, None]
        bias = torch.zeros(masked.shape, dtype=dtype, device=masked.device).masked_fill(masked, float("-inf"))
        return AttnMask(bias[:, None, None, :], empty)

    def encode_lanes(self, batch: dict) -> Tensor:
        """PointNet lane tokens [B, M, D]. In training all B*M lanes pass the encoder so that BatchNorm's
        batch statistics include the batch-padding lanes, as published; in eval mode (or with
        lane_bn_real_only) only real lanes are encoded, which gives the real lanes the same tokens."""
        pos = batch["lane_positions"]
        b, m, p, _ = pos.shape
        out = pos.new_zeros(b * m, self.cfg.dim)
        if b * m == 0:
            return out.view(b, m, self.cfg.dim)
        lane_pad = batch["lane_padding_mask"]
        feat = torch.cat(
            [pos - batch["lane_centers"][:, :, None], (~lane_pad).unsqueeze(-1).to(pos.dtype)], dim=-1
        ).view(b * m, p, 3)
        if self.training and not self.cfg.lane_bn_real_only:
            return self.lane_embed(feat).view(b, m, self.cfg.dim)
        if self.export_mode:  # every lane (eval BatchNorm works per row), padding lanes zeroed
            z = self.lane_embed(feat)
            return z.masked_fill(batch["lane_key_padding_mask"].reshape(-1, 1), 0.0).view(b, m, self.cfg.dim)
        idx = (~batch["lane_key_padding_mask"].reshape(-1)).nonzero().squeeze(1)
        if idx.numel() == 0:
            return out.view(b, m, self.cfg.dim)
        z = self.lane_embed(feat.index_select(0, idx))
        return out.index_copy(0, idx, z.to(out.dtype)).view(b, m, self.cfg.dim)

    # --- forward --------------------------------------------------------------------------------------
    def forward(self, batch: dict) -> dict:
        x = batch["x"]
        h = x.shape[2]
        if h != self.cfg.history_steps:
            raise ValueError(
                f"batch has {h} history steps but the model was built for history_steps={self.cfg.history_steps}"
            )
        f_total = batch["x_padding_mask"].shape[2]
        if f_total - h != self.cfg.future_steps:
            raise ValueError(
                f"batch has {f_total - h} future steps but the model was built for future_steps={self.cfg.future_steps}"
            )
        ctx = (
            torch.autocast(x.device.type, dtype=torch.bfloat16) if self.cfg.autocast_bf16 else contextlib.nullcontext()
        )
        with ctx:
            out = self._forward(batch)
        if self.cfg.autocast_bf16:
            out = {k: v.float() for k, v in out.items()}
        return out

    def _forward(self, batch: dict) -> dict:
        x = batch["x"]
        b, n, h, _ = x.shape
        x_agent = self.encode_agents(batch) + self.actor_type_embed[batch["x_attr"][..., 2].long()]
        x_lane = self.encode_lanes(batch) + self.lane_type_embed
        m = x_lane.shape[1]

        angles = batch["x_angles"][:, :, h - 1]
        lane_angles = batch["lane_angles"]
        pos_feat = torch.cat(
            [
                torch.cat([batch["x_centers"], angles.cos()[..., None], angles.sin()[..., None]], -1),
                torch.cat([batch["lane_centers"], lane_angles.cos()[..., None], lane_angles.sin()[..., None]], -1),
            ],
            dim=1,
        )
        tokens = torch.cat([x_agent, x_lane], dim=1) + self.pos_embed(pos_feat)
        key_pad = torch.cat([batch["x_key_padding_mask"], batch["lane_key_padding_mask"]], dim=1)
        mask = self._key_mask(key_pad, tokens.dtype)
        for blk in self.blocks:
            tokens = blk(tokens, mask)
        tokens = self.norm(tokens)

        x_focal = tokens[:, 0]
        f = self.cfg.future_steps
        y_hat_others = self.dense_predictor(tokens[:, 1:n]).view(b, n - 1, f, 2)
        lane_mask = self._key_mask(batch["lane_key_padding_mask"], tokens.dtype) if m else None
        agent_mask = self._key_mask(batch["x_key_padding_mask"][:, :1], tokens.dtype)
        y_hat, pi = self.decoder(x_focal, tokens[:, n:], lane_mask, agent_mask)
        if self.cfg.residual_to_cv:
            prior = constant_velocity(batch, num_modes=1, future_steps=f, speed_fallback=False)
            focal_prior = prior["y_hat"]  # [B,1,F,2]: the same prior under every mode
            if self.cfg.cv_anchor_scales and self.cfg.lane_anchors:  # [B,K,F,2]: as far, along the lane
                path = lane_path(batch, focal_prior[:, 0, -1])
                ahead = torch.arange(1, f + 1, dtype=path.dtype, device=path.device) / f
                fraction = path.new_tensor(self.cfg.cv_anchor_scales)[:, None] * ahead  # [K, F]
                focal_prior = along_path(path, fraction)
            elif self.cfg.cv_anchor_scales:  # [B,K,F,2]: mode k travels cv_anchor_scales[k] times as far
                center = batch["x_centers"][:, :1, None]
                rel = focal_prior - center
                scales = focal_prior.new_tensor(self.cfg.cv_anchor_scales).view(1, -1, 1, 1)
                focal_prior = center + scales * rel
                if self.cfg.cv_anchor_lateral:  # plus lateral[k] x the displacement turned 90 degrees left
                    left = torch.cat([-rel[..., 1:2], rel[..., 0:1]], -1)
                    lateral = focal_prior.new_tensor(self.cfg.cv_anchor_lateral).view(1, -1, 1, 1)
                    focal_prior = focal_prior + lateral * left
            y_hat = y_hat + focal_prior.to(y_hat.dtype)
            y_hat_others = y_hat_others + prior["y_hat_others"].to(y_hat_others.dtype)
        return {"y_hat": y_hat, "pi": pi, "y_hat_others": y_hat_others}
