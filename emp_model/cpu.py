"""CPU memory settings that matter for EMP's speed on CPU (see docs/model.md, "Speed").

EMP's temporal encoder works on tensors of tens of MB (640 agents x 50 steps x 512 features). glibc
returns such blocks to the kernel on free (they are mmap'ed) and the next step page-faults them back in,
which costs as much as the matrix products. Two process-wide remedies, both opt-in:

- `THP_MEM_ALLOC_ENABLE=1` (read by PyTorch's CPU allocator at its first allocation, so it must be in
  the environment before torch starts): 2 MB-aligned blocks advised as transparent huge pages, so a
  fault maps 2 MB instead of 4 kB.
- `keep_freed_memory()`: tells glibc (mallopt) to serve large blocks from the heap and never trim it,
  so freed blocks are reused without faults. The process keeps its peak memory.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4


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
