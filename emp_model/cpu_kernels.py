"""CPU kernels for EMP's layers: oneDNN's fused linear ops for fp32 inference, the chunked MLP for fp32
training. The layers (emp_model/layers.py) are written plainly, as the reference reads; each asks the
active kernel set first and computes the plain way when it answers None. `layers.use_kernels(None)`
swaps this module out (plain PyTorch everywhere), `fused_kernels(False)` switches off only the fused
inference ops (tests, FLOP counting: the flop counter sees aten matmuls, not oneDNN's fused ops).

What each kernel changes, and why it is the same maths:

- Inference (no autograd, fp32 on CPU, no autocast) uses oneDNN's fused linear kernels: bias, GELU,
  ReLU and the residual add happen in the GEMM epilogue instead of separate passes over memory. They are
  what torch.compile's CPU backend emits; here they are called eagerly, after a one-time check against
  the plain ops (`fused_ops_available`), so a build without them (or a changed op) falls back.
- The lane encoder's inference folds eval-mode BatchNorm (an affine map) into the layer before it and
  runs lanes in chunks of `LANE_CHUNK_POINTS` points, so its 256- and 512-wide per-point activations stay
  in cache. Every step is per point or per lane, so chunking changes at most the rounding.
- Training on CPU (fp32) runs the big MLPs forward and backward in row chunks with their own backward
  (emp_model/chunked_mlp.py): the same outputs, the hidden activations stay in cache.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from emp_model.chunked_mlp import chunked_mlp, use_chunked_mlp
from emp_model.cpu import plain_cpu_fp32

# fp32 CPU inference works through the lane encoder in chunks of about this many points (lanes x 20):
# its per-point activations then stay in cache
LANE_CHUNK_POINTS = 2048

_FUSED_OK: bool | None = None
_FUSED_ENABLED = True


def fused_ops_available() -> bool:
    """Whether oneDNN's fused linear ops (bias + GELU / + residual in the GEMM epilogue) work here
    (checked once against the plain ops)."""
    global _FUSED_OK
    if _FUSED_OK is None:
        try:
            lp = torch.ops.mkldnn._linear_pointwise
            g = torch.Generator().manual_seed(0)
            x, w, b = torch.randn(6, 8, generator=g), torch.randn(16, 8, generator=g), torch.randn(16, generator=g)
            r = torch.randn(6, 16, generator=g)
            ok_gelu = torch.allclose(lp(x, w, b, "gelu", [], "none"), F.gelu(F.linear(x, w, b)), atol=1e-5)
            ok_add = torch.allclose(lp.binary(x, r, w, b, "add"), F.linear(x, w, b) + r, atol=1e-5)
            _FUSED_OK = bool(ok_gelu and ok_add)
        except (AttributeError, RuntimeError, NotImplementedError):
            _FUSED_OK = False
    return _FUSED_OK


@contextlib.contextmanager
def fused_kernels(enabled: bool) -> Iterator[None]:
    """Switch the fused inference kernels on or off inside the block."""
    global _FUSED_ENABLED
    before = _FUSED_ENABLED
    _FUSED_ENABLED = enabled
    try:
        yield
    finally:
        _FUSED_ENABLED = before


def fused_applies(x: Tensor) -> bool:
    """Use the fused inference kernels: no autograd, fp32 on CPU, no autocast."""
    return _FUSED_ENABLED and not torch.is_grad_enabled() and plain_cpu_fp32(x) and fused_ops_available()


class CpuKernels:
    """The kernel set the layers use by default. Every method returns None where it does not apply
    (the layer then computes the plain way)."""

    def linear(self, x: Tensor, weight: Tensor, bias: Tensor) -> Tensor | None:
        """x @ W^T + b with the bias in the GEMM epilogue (no extra copy pass)."""
        if not fused_applies(x):
            return None
        y = torch.ops.mkldnn._linear_pointwise(x.reshape(-1, x.shape[-1]), weight, bias, "none", [], "")
        return y.view(*x.shape[:-1], weight.shape[0])

    def linear_add(self, x: Tensor, layer: nn.Linear, res: Tensor) -> Tensor | None:
        """layer(x) + res with the add in the GEMM epilogue."""
        if not fused_applies(x):
            return None
        d = res.shape[-1]
        y = torch.ops.mkldnn._linear_pointwise.binary(
            x.reshape(-1, x.shape[-1]), res.reshape(-1, d), layer.weight, layer.bias, "add"
        )
        return y.view(res.shape)

    def mlp(self, x: Tensor, fc1: nn.Linear, fc2: nn.Linear, residual: Tensor | None) -> Tensor | None:
        """fc2(GELU(fc1(x))) (+ residual): fused in inference (GELU in fc1's epilogue, the add in fc2's),
        chunked forward and backward in fp32 CPU training."""
        if fused_applies(x):
            hidden = torch.ops.mkldnn._linear_pointwise(
                x.reshape(-1, x.shape[-1]), fc1.weight, fc1.bias, "gelu", [], "none"
            )
            if residual is not None:
                return self.linear_add(hidden, fc2, residual)
            return fc2(hidden).view(*x.shape[:-1], -1)
        if use_chunked_mlp(x):
            out = chunked_mlp(x, fc1.weight, fc1.bias, fc2.weight, fc2.bias)
            return out if residual is None else out + residual
        return None

    def lane_encoder(self, x: Tensor, first_conv: nn.Sequential, second_conv: nn.Sequential) -> Tensor | None:
        """Eval-mode PointNet lane encoder [L, P, in] -> [L, D]: BatchNorm folded into the layer before it,
        ReLU in the GEMM epilogue, lanes in cache-sized chunks."""
        if not fused_applies(x):
            return None
        lin1, bn1, _, lin2 = first_conv
        lin3, bn2, _, lin4 = second_conv
        w1, b1 = _fold_bn(lin1.weight, lin1.bias, bn1)
        w3, b3 = _fold_bn(lin3.weight, lin3.bias, bn2)
        c = lin2.weight.shape[0]
        w3_point, w3_lane = w3[:, c:].contiguous(), w3[:, :c]
        n_lanes, n_points, _ = x.shape
        step = max(1, LANE_CHUNK_POINTS // max(n_points, 1))
        rows = (w1, b1, lin2, w3_point, w3_lane, b3, lin4)
        if n_lanes <= step:
            return _lane_rows(x, *rows)
        out = x.new_empty(n_lanes, lin4.weight.shape[0])
        for a in range(0, n_lanes, step):
            out[a : a + step] = _lane_rows(x[a : a + step], *rows)
        return out


def _lane_rows(x: Tensor, w1: Tensor, b1: Tensor, lin2: nn.Linear, w3_point: Tensor, w3_lane: Tensor, b3: Tensor,
               lin4: nn.Linear) -> Tensor:
    lp = torch.ops.mkldnn._linear_pointwise
    n_lanes, n_points, _ = x.shape
    f = lp(x.reshape(n_lanes * n_points, -1), w1, b1, "relu", [], "")
    f = lp(f, lin2.weight, lin2.bias, "none", [], "")
    g = f.view(n_lanes, n_points, -1).amax(dim=1)
    h = lp(f, w3_point, b3, "none", [], "").view(n_lanes, n_points, -1)
    h = h.add_(F.linear(g, w3_lane).unsqueeze(1)).relu_()
    out = lp(h.view(n_lanes * n_points, -1), lin4.weight, lin4.bias, "none", [], "")
    return out.view(n_lanes, n_points, -1).amax(dim=1)


def _fold_bn(weight: Tensor, bias: Tensor, bn: nn.BatchNorm1d) -> tuple[Tensor, Tensor]:
    """Weight and bias of Linear followed by eval-mode BatchNorm as one Linear."""
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    return weight * scale[:, None], (bias - bn.running_mean) * scale + bn.bias
