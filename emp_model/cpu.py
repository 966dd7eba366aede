"""CPU specifics of EMP's speed: memory settings (see docs/model.md, "Speed") and where the CPU paths apply.

EMP's temporal encoder works on tensors of tens of MB (640 agents x 50 steps x 512 features). glibc
returns such blocks to the kernel on free (they are mmap'ed) and the next step page-faults them back in,
which costs as much as the matrix products. Two process-wide remedies, both opt-in:

- `THP_MEM_ALLOC_ENABLE=1` (read by PyTorch's CPU allocator at its first allocation, so it must be in
  the environment before torch starts): 2 MB-aligned blocks advised as transparent huge pages, so a
  fault maps 2 MB instead of 4 kB.
- `keep_freed_memory()`: tells glibc (mallopt) to serve large blocks from the heap and never trim it,
  so freed blocks are reused without faults. The process keeps its peak memory.

`plain_cpu_fp32(x)` is the one test of where the CPU-only code paths (fused kernels, cache-sized chunks,
the chunked MLP backward) apply.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

import torch

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


def plain_cpu_fp32(x: torch.Tensor) -> bool:
    """x is an fp32 CPU tensor outside bf16 autocast: where the cache-sized chunking and the fused
    oneDNN kernels of the model apply (inference) and the chunked MLP backward (training)."""
    return x.device.type == "cpu" and x.dtype == torch.float32 and not torch.is_autocast_enabled("cpu")


def thp_enabled() -> bool:
    """Whether PyTorch's CPU allocator was asked for transparent huge pages."""
    return os.environ.get("THP_MEM_ALLOC_ENABLE", "") == "1"


def keep_freed_memory() -> bool:
    """Make glibc keep and reuse freed large blocks (no mmap, no trimming). Returns False where the C
    library is not glibc (nothing is changed there)."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    ok_mmap = mallopt(_M_MMAP_MAX, 0) == 1
    ok_trim = mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1
    return ok_mmap and ok_trim
