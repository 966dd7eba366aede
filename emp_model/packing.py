"""One shared-memory buffer per batch between DataLoader workers and the main process.

A worker hands each batch to the main process by pickling it onto a queue, and torch gives every tensor
its own shared-memory segment: for an EMP batch (18 tensors) that costs 3-4 ms, as much as reading and
building the batch (docs/benchmarks.md). In a worker, `pack` copies all tensors of a batch into one
contiguous uint8 tensor (one segment); `PackedLoader` turns it back into the usual dict of tensors in the
main process, as zero-copy views of that buffer. Without workers nothing is packed.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import DataLoader, get_worker_info

_ALIGN = 64  # every tensor starts on a 64-byte boundary, so any dtype can view it


@dataclass
class PackedBatch:
    buffer: torch.Tensor  # uint8, all tensors back to back
    layout: list[tuple[str, torch.dtype, tuple[int, ...], int, int]]  # key, dtype, shape, offset, bytes
    rest: dict[str, Any]  # non-tensor entries (ids, names), pickled as usual
    keys: list[str]  # the batch's key order

    def pin_memory(self) -> PackedBatch:
        """For DataLoader(pin_memory=True): the one buffer is pinned, so every unpacked view is."""
        return PackedBatch(self.buffer.pin_memory(), self.layout, self.rest, self.keys)


def pack(batch: dict[str, Any]) -> PackedBatch:
    layout, offset = [], 0
    tensors = {k: v.contiguous() for k, v in batch.items() if torch.is_tensor(v)}
    for key, t in tensors.items():
        nbytes = t.numel() * t.element_size()
        layout.append((key, t.dtype, tuple(t.shape), offset, nbytes))
        offset += -(-nbytes // _ALIGN) * _ALIGN
    buffer = torch.empty(max(offset, 1), dtype=torch.uint8)
    for (_key, _dtype, _shape, off, nbytes), t in zip(layout, tensors.values(), strict=True):
        if nbytes:
            buffer[off : off + nbytes] = t.reshape(-1).view(torch.uint8)
    return PackedBatch(buffer, layout, {k: v for k, v in batch.items() if not torch.is_tensor(v)}, list(batch))


def unpack(packed: Any) -> Any:
    """The batch dict again (keys in their original order); anything else is returned unchanged."""
    if not isinstance(packed, PackedBatch):
        return packed
    out = dict(packed.rest)
    for key, dtype, shape, off, nbytes in packed.layout:
        out[key] = packed.buffer[off : off + nbytes].view(dtype).view(shape)
    return {k: out[k] for k in packed.keys}


class packing_collate:  # noqa: N801  (used like a function; a class so that spawned workers can pickle it)
    """`collate`, packed when it runs in a worker process."""

    def __init__(self, collate: Callable[[list], dict[str, Any]]) -> None:
        self.collate = collate

    def __call__(self, samples: list) -> Any:
        batch = self.collate(samples)
        return pack(batch) if get_worker_info() is not None else batch


class PackedLoader(DataLoader):
    """A DataLoader whose workers send one buffer per batch; iterating it yields ordinary batch dicts."""

    def __iter__(self) -> Iterator[Any]:  # type: ignore[override]
        for batch in super().__iter__():
            yield unpack(batch)
