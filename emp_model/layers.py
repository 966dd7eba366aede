"""EMP building blocks: attention, the pre-norm transformer block, drop path, the PointNet lane encoder.

Every layer computes what the published layer computes (emp_model/reference.py holds straightforward
versions built from nn.MultiheadAttention / Conv1d, and tests/test_model.py checks the two agree to
1e-5). The layers are written plainly; where a CPU kernel can do a step faster (fused oneDNN ops in
inference, the chunked MLP in training) the layer asks the active kernel set (emp_model/cpu_kernels.py)
first, and `use_kernels(None)` runs everything as plain PyTorch. Two choices are the layers' own, not
kernels, because they change the work, not the result:

- `Attention` keeps nn.MultiheadAttention's parameters (`in_proj_weight`, `in_proj_bias`, `out_proj`) and
  runs one q/k/v projection plus `F.scaled_dot_product_attention`. The key padding mask is turned into an
  additive bias once per encoder (`AttnMask`), not once per block. Rows whose keys are all masked (a
  scene with no lanes in EMP-D's lane attention) get a zero attention context instead of NaN.
- `DropPath` is stochastic depth per sample, as timm's; `residual()` skips the branch for the dropped
  samples instead of computing it and multiplying by zero, which is the same result with less work.
- `LaneEncoder` is the PointNet-style encoder with 1x1 convolutions written as Linear layers over
  (lanes x points) rows, and the concat of the global feature done as a split matmul (global part once
  per lane, not per point): the same maths and BatchNorm statistics.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from emp_model.cpu_kernels import CpuKernels

# The kernel set the layers ask first (None = plain PyTorch). Any object with CpuKernels' methods works.
_KERNELS: CpuKernels | None = CpuKernels()


@contextlib.contextmanager
def use_kernels(kernels: CpuKernels | None) -> Iterator[None]:
    """Run the layers with another kernel set inside the block (None = plain PyTorch only)."""
    global _KERNELS
    before = _KERNELS
    _KERNELS = kernels
    try:
        yield
    finally:
        _KERNELS = before


def _linear(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    out = _KERNELS.linear(x, weight, bias) if _KERNELS is not None else None
    return F.linear(x, weight, bias) if out is None else out


def _linear_add(x: Tensor, layer: nn.Linear, res: Tensor) -> Tensor:
    """layer(x) + res."""
    out = _KERNELS.linear_add(x, layer, res) if _KERNELS is not None else None
    return layer(x) + res if out is None else out


@dataclass
class AttnMask:
    """A key padding mask prepared once for all blocks of an encoder.

    bias: additive float mask [n, 1, 1, Lk] (0 = attend, -inf = masked), None when nothing is masked.
    empty: bool [n], rows whose keys are all masked (their bias row is 0 and their context is zeroed).
    """

    bias: Tensor | None
    empty: Tensor | None

    @staticmethod
    def from_key_padding(key_padding_mask: Tensor | None, dtype: torch.dtype = torch.float32) -> AttnMask | None:
        """`key_padding_mask` [n, Lk] bool, True = ignore that key (nn.MultiheadAttention's convention)."""
        if key_padding_mask is None or not bool(key_padding_mask.any()):
            return None
        empty = key_padding_mask.all(-1)
        has_empty = bool(empty.any())
        masked = key_padding_mask & ~empty[:, None] if has_empty else key_padding_mask
        bias = torch.zeros(masked.shape, dtype=dtype, device=masked.device).masked_fill_(masked, float("-inf"))
        return AttnMask(bias[:, None, None, :], empty if has_empty else None)

    def rows(self, sl: slice) -> AttnMask:
        """The mask of a contiguous block of rows (views: the chunks of the inference encoder)."""
        return AttnMask(None if self.bias is None else self.bias[sl], None if self.empty is None else self.empty[sl])

    def select(self, idx: Tensor) -> AttnMask:
        """The mask of a subset of rows (the samples drop path keeps)."""
        return AttnMask(
            None if self.bias is None else self.bias.index_select(0, idx),
            None if self.empty is None else self.empty.index_select(0, idx),
        )


def _select(a: object, idx: Tensor) -> object:
    if a is None:
        return None
    if isinstance(a, AttnMask):
        return a.select(idx)
    return a.index_select(0, idx)


class DropPath(nn.Module):
    """Stochastic depth: in training, drop the residual branch of a whole sample with probability p and
    scale the kept ones by 1/(1-p) (timm's DropPath with scale_by_keep=True)."""

    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = float(p)

    @property
    def active(self) -> bool:
        return self.training and self.p > 0.0

    def keep_mask(self, n: int, like: Tensor) -> Tensor | None:
        """bool [n], True = sample kept; None when drop path is inactive (eval mode or p == 0)."""
        if not self.training or self.p == 0.0:
            return None
        return torch.empty(n, device=like.device).bernoulli_(1.0 - self.p).bool()

    def forward(self, x: Tensor) -> Tensor:
        keep = self.keep_mask(x.shape[0], x)
        if keep is None:
            return x
        scale = keep.to(x.dtype).div_(1.0 - self.p).view(-1, *([1] * (x.dim() - 1)))
        return x * scale

    def extra_repr(self) -> str:
        return f"p={self.p:.3f}"


def residual(base: Tensor, drop_path: DropPath, branch: Callable[..., Tensor], *inputs: object) -> Tensor:
    """`base + drop_path(branch(*inputs))`, running the branch only on the samples drop path keeps.

    `inputs` are per-sample along dim 0 (tensors, AttnMask or None). With drop path inactive this is a
    plain residual add.
    """
    keep = drop_path.keep_mask(base.shape[0], base)
    if keep is None:
        return base + branch(*inputs)
    scale = 1.0 / (1.0 - drop_path.p)
    idx = keep.nonzero().squeeze(1)
    if idx.numel() == base.shape[0]:
        return base + branch(*inputs) * scale
    if idx.numel() == 0:
        return base
    out = branch(*[_select(a, idx) for a in inputs])
    return base.index_add(0, idx, out.to(base.dtype), alpha=scale)


def max_over(x: Tensor, dim: int) -> Tensor:
    """Max over a dimension. With autograd this is torch.max (the published call: the gradient goes to
    one position per tie, and its backward is a cheap scatter); without, amax (no index output)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return torch.max(x, dim=dim).values
    return x.amax(dim=dim)


class Attention(nn.Module):
    """Multi-head attention with nn.MultiheadAttention's parameters and maths (batch_first, no dropout,
    no bias_k/bias_v), computed with one fused projection and F.scaled_dot_product_attention."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * dim, dim))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * dim))
        self.out_proj = nn.Linear(dim, dim)
        nn.init.xavier_uniform_(self.in_proj_weight)  # what nn.MultiheadAttention does
        nn.init.zeros_(self.out_proj.bias)

    def forward(
        self,
        q: Tensor,
        k: Tensor | None = None,
        v: Tensor | None = None,
        mask: AttnMask | None = None,
        residual: Tensor | None = None,
    ) -> Tensor:
        """Self-attention over `q` [n, L, D] when k is None, else q attends to k / v [n, Lk, D].
        With `residual`, returns residual + attention (the add fused into the output projection)."""
        n, lq, dim = q.shape
        h = self.num_heads
        d = dim // h
        w, b = self.in_proj_weight, self.in_proj_bias
        if k is None:
            # One projection for q, k and v; the head split is a view, SDPA reads the strides.
            qkv = _linear(q, w, b)
            qh, kh, vh = qkv.view(n, lq, 3, h, d).permute(2, 0, 3, 1, 4).unbind(0)
        else:
            if v is None:
                v = k
            lk = k.shape[1]
            qh = F.linear(q, w[:dim], b[:dim]).view(n, lq, h, d).transpose(1, 2)
            kh = F.linear(k, w[dim : 2 * dim], b[dim : 2 * dim]).view(n, lk, h, d).transpose(1, 2)
            vh = F.linear(v, w[2 * dim :], b[2 * dim :]).view(n, lk, h, d).transpose(1, 2)
        bias = None if mask is None else mask.bias
        if bias is not None and bias.dtype != qh.dtype:
            bias = bias.to(qh.dtype)
        ctx = F.scaled_dot_product_attention(qh, kh, vh, attn_mask=bias)
        ctx = ctx.transpose(1, 2).reshape(n, lq, dim)
        if mask is not None and mask.empty is not None:
            ctx = ctx.masked_fill(mask.empty[:, None, None], 0.0)
        if residual is not None:
            return _linear_add(ctx, self.out_proj, residual)
        return self.out_proj(ctx)


class Mlp(nn.Module):
    """Linear(D, hidden) -> GELU -> Linear(hidden, D)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        """fc2(GELU(fc1(x))) (+ residual)."""
        out = _KERNELS.mlp(x, self.fc1, self.fc2, residual) if _KERNELS is not None else None
        if out is not None:
            return out
        out = self.fc2(self.act(self.fc1(x)))
        return out if residual is None else out + residual


class Block(nn.Module):
    """Pre-norm transformer block: x + DropPath(Attn(LN(x))), then x + DropPath(MLP(LN(x))).

    With `cross_attn=True` (EMP-D's decoder) the query attends to `kv`, normalised by two LayerNorms of
    its own (norm_k for keys, norm_kv for values) and, as published, the attention residual starts from
    the *normalised* query: `x = LN1(x) + DropPath(Attn(LN1(x), LNk(kv), LNkv(kv)))`.
    `residual_from_input=True` (a deviation option, off by default) uses the usual `x + ...` instead.
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        drop_path: float = 0.0,
        cross_attn: bool = False,
        residual_from_input: bool = False,
    ) -> None:
        super().__init__()
        self.cross_attn = cross_attn
        self.residual_from_input = residual_from_input
        self.norm1 = nn.LayerNorm(dim)
        if cross_attn:
            self.norm_k = nn.LayerNorm(dim)
            self.norm_kv = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads)
        self.drop_path1 = DropPath(drop_path)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.drop_path2 = DropPath(drop_path)

    def _self_attn(self, x: Tensor, mask: AttnMask | None) -> Tensor:
        return self.attn(self.norm1(x), mask=mask)

    def _mlp(self, x: Tensor) -> Tensor:
        return self.mlp(self.norm2(x))

    def forward(self, x: Tensor, mask: AttnMask | None = None, kv: Tensor | None = None) -> Tensor:
        if self.cross_attn:
            if kv is None:
                raise ValueError("a cross-attention Block needs kv")
            q = self.norm1(x)
            k, v = self.norm_k(kv), self.norm_kv(kv)
            x = residual(
                x if self.residual_from_input else q,
                self.drop_path1,
                lambda q_, k_, v_, m_: self.attn(q_, k_, v_, m_),
                q,
                k,
                v,
                mask,
            )
        elif self.drop_path1.active:
            x = residual(x, self.drop_path1, self._self_attn, x, mask)
        else:
            x = self.attn(self.norm1(x), mask=mask, residual=x)
        if self.drop_path2.active:
            return residual(x, self.drop_path2, self._mlp, x)
        return self.mlp(self.norm2(x), residual=x)


class PointwiseLinear(nn.Linear):
    """A 1x1 Conv1d written as a Linear over (items x points) rows. Keeps Conv1d's default init: the
    published model's xavier init applies to nn.Linear only, not to its Conv1d layers."""


class LaneEncoder(nn.Module):
    """PointNet-like lane encoder (Forecast-MAE's LaneEmbeddingLayer): per point
    Conv(3,128)-BN-ReLU-Conv(128,256); concat [max over points, point feature] (512);
    Conv(512,256)-BN-ReLU-Conv(256,D); max over points."""

    def __init__(self, in_dim: int, dim: int) -> None:
        super().__init__()
        self.first_conv = nn.Sequential(
            PointwiseLinear(in_dim, 128), nn.BatchNorm1d(128), nn.ReLU(inplace=True), PointwiseLinear(128, 256)
        )
        self.second_conv = nn.Sequential(
            PointwiseLinear(512, 256), nn.BatchNorm1d(256), nn.ReLU(inplace=True), PointwiseLinear(256, dim)
        )

    def forward(self, x: Tensor) -> Tensor:
        """x [L, P, in_dim] -> [L, D]. BatchNorm statistics are over all L*P points (as published)."""
        if not self.training and _KERNELS is not None:
            out = _KERNELS.lane_encoder(x, self.first_conv, self.second_conv)
            if out is not None:
                return out
        n_lanes, n_points, _ = x.shape
        f = self.first_conv(x.reshape(n_lanes * n_points, -1))  # [L*P, 256]
        c = f.shape[1]
        f = f.view(n_lanes, n_points, c)
        g = max_over(f, 1)  # [L, 256]
        # Linear(cat[g, f]) == Linear_f(f) + Linear_g(g): the global half is computed once per lane.
        lin = self.second_conv[0]
        h = F.linear(f, lin.weight[:, c:], lin.bias) + F.linear(g, lin.weight[:, :c]).unsqueeze(1)
        h = self.second_conv[1:](h.view(n_lanes * n_points, -1))
        return max_over(h.view(n_lanes, n_points, -1), 1)


class MLPHead(nn.Sequential):
    """Linear layers with ReLU between them: MLPHead(128, 256, 120) = Linear-ReLU-Linear."""

    def __init__(self, *widths: int) -> None:
        layers: list[nn.Module] = []
        for i in range(len(widths) - 1):
            layers.append(nn.Linear(widths[i], widths[i + 1]))
            if i < len(widths) - 2:
                layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)
