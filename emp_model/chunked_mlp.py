"""The transformer MLP (Linear -> GELU -> Linear) for CPU training, forward and backward in row chunks.

With plain autograd, a training step of the temporal agent encoder streams each block's 512-wide hidden
activations (32,000 tokens x 512 x 4 B = 65 MB for a batch of 32 AV2 scenes) through main memory about
eight times: written by fc1, by GELU, read back for fc2's weight gradient, GELU's backward and fc1's
gradients. Its GEMMs then run at about half the matrix-product rate. Here the rows are taken in chunks of
`MLP_CHUNK_ROWS` (a 2,048 x 512 chunk is 4 MB, which stays in cache): the forward keeps only the
pre-activation of each chunk for the backward, and the backward recomputes the chunk's GELU in cache and
does all four of its products there, accumulating the weight gradients chunk by chunk.

The outputs are the published MLP's: every output row depends on its own input row only, so the chunks
compute the same numbers (a test holds outputs and input gradients to 1e-6 of nn.Linear/GELU; the whole
model's training outputs on the real AV2 batch are equal to the bit). The weight gradients are sums over
rows, taken chunk by chunk rather than in one product, so they differ from autograd's in the last bits
(tested to 1e-5 relative; within 4e-7 on the real batch).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from emp_model.cpu import plain_cpu_fp32

MLP_CHUNK_ROWS = 2048


class _ChunkedMlp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: Tensor, w1: Tensor, b1: Tensor, w2: Tensor, b2: Tensor, chunk: int) -> Tensor:  # type: ignore[override]
        n = x.shape[0]
        pre = x.new_empty(n, w1.shape[0])  # pre-activations, the only thing kept for the backward
        out = x.new_empty(n, w2.shape[0])
        w1t, w2t = w1.t(), w2.t()
        for s in range(0, n, chunk):
            e = min(s + chunk, n)
            h = torch.addmm(b1, x[s:e], w1t, out=pre[s:e])
            torch.addmm(b2, F.gelu(h), w2t, out=out[s:e])
        ctx.save_for_backward(x, w1, w2, pre)
        ctx.chunk = chunk
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):  # type: ignore[override]
        x, w1, w2, pre = ctx.saved_tensors
        chunk = ctx.chunk
        n = x.shape[0]
        grad_out = grad_out.contiguous()
        dx = torch.empty_like(x) if ctx.needs_input_grad[0] else None
        dw1, dw2 = torch.zeros_like(w1), torch.zeros_like(w2)
        db1 = w1.new_zeros(w1.shape[0])
        db2 = w2.new_zeros(w2.shape[0])
        for s in range(0, n, chunk):
            e = min(s + chunk, n)
            h, dy = pre[s:e], grad_out[s:e]
            dw2.addmm_(dy.t(), F.gelu(h))
            db2 += dy.sum(0)
            dh = torch.ops.aten.gelu_backward(dy @ w2, h)
            dw1.addmm_(dh.t(), x[s:e])
            db1 += dh.sum(0)
            if dx is not None:
                torch.mm(dh, w1, out=dx[s:e])
        return dx, dw1, db1, dw2, db2, None


def chunked_mlp(x: Tensor, w1: Tensor, b1: Tensor, w2: Tensor, b2: Tensor, chunk: int | None = None) -> Tensor:
    """fc2(GELU(fc1(x))) over the last dimension of `x`, with the chunked forward and backward above."""
    chunk = chunk or MLP_CHUNK_ROWS
    shape = x.shape
    out = _ChunkedMlp.apply(x.reshape(-1, shape[-1]).contiguous(), w1, b1, w2, b2, chunk)
    return out.view(*shape[:-1], w2.shape[0])


def use_chunked_mlp(x: Tensor) -> bool:
    """Worth it and exact: training on CPU in fp32, with more rows than two chunks."""
    return (
        torch.is_grad_enabled()
        and plain_cpu_fp32(x)
        and x.numel() // max(x.shape[-1], 1) > 2 * MLP_CHUNK_ROWS
    )
