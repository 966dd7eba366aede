"""Rows of one zarr v3 1-D array of a store: `ChunkReader` decodes its sharded chunks (`codec`) with an
LRU cache of decoded chunks (`ChunkCache`); `RangePlan` is the chunk arithmetic of many row ranges, done
once for all the columns of a table that share a chunk size.

The store's files are reached through two byte reads (`_tail`, `_read_at`) on an open shard file of a
local folder; `emp_data.storage.remote` swaps them for ranged GETs on an object store.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from pathlib import Path

import numpy as np

from emp_data.errors import StoreError
from emp_data.scene import gather_ranges
from emp_data.storage.codec import (
    MISSING,
    ArrayMeta,
    ShardIndex,
    check_schema_dtype,
    check_shard_size,
    decode_chunk,
    fill_chunk,
    parse_meta,
)
from emp_data.storage.files import OpenFiles, StoreDir, shared_open_files


class RangePlan:
    """Which chunks and which slices of them make the rows [start, start + count) of many ranges.

    Computed once per table and batch: every column of a table has the same chunk size and length, so
    the index arithmetic (vectorised) is shared and each column only fetches its chunks and slices."""

    def __init__(self, chunk: int, length: int, starts, counts, where: object = "array") -> None:
        starts = np.asarray(starts, dtype=np.int64)
        counts = np.asarray(counts, dtype=np.int64)
        self.chunk, self.length = chunk, length
        self.needed: list[int] = []
        self.pieces: list[tuple[int, int, int]] = []
        if len(counts) == 0:
            return
        # (a few numpy calls on ~32 ranges: the per-call overhead, not the arithmetic, is the cost)
        if counts.min() <= 0:
            keep = counts > 0
            if not keep.any():
                return
            starts, counts = starts[keep], counts[keep]
        a, b = starts, starts + counts
        if a.min() < 0 or b.max() > length:
            raise StoreError(f"{where}: a row range lies outside the array of {length} rows")
        k0 = a // chunk
        k1 = (b - 1) // chunk
        span = k1 - k0 + 1
        if span.max() == 1:
            ks, lo, hi = k0, a - k0 * chunk, b - k0 * chunk
        else:  # a range across chunk borders becomes one slice per chunk it touches
            ks = gather_ranges(k0, span)
            base = ks * chunk
            lo = np.maximum(np.repeat(a, span), base) - base
            hi = np.minimum(np.repeat(b, span), base + chunk) - base
        ks_list = ks.tolist()
        self.needed = list(dict.fromkeys(ks_list))
        self.pieces = list(zip(ks_list, lo.tolist(), hi.tolist(), strict=True))


class ChunkReader:
    """Rows of one zarr v3 1-D array, decoding sharded chunks (`codec`) with an LRU cache."""

    def __init__(self, root: StoreDir, rel: str, cache: ChunkCache, files: OpenFiles | None = None) -> None:
        where = f"{root.path}: array {rel} ({root.path}/{rel}/zarr.json)"
        try:
            doc = json.loads(root.read_bytes(f"{rel}/zarr.json"))
        except FileNotFoundError as err:
            raise StoreError(f"{root.path}: array {rel} is missing (or the store was replaced while open)") from err
        except ValueError as err:
            raise StoreError(f"{where}: not valid JSON ({err})") from err
        self.meta: ArrayMeta = parse_meta(doc, where)
        check_schema_dtype(self.meta, rel, where)
        self.root, self.rel = root, rel
        self.dir = Path(root.path) / rel
        self.length, self.dtype, self.chunk = self.meta.length, self.meta.dtype, self.meta.chunk
        self.shard, self.per_shard = self.meta.shard, self.meta.per_shard
        self.cache = cache
        self._indexes: dict[int, ShardIndex] = {}
        self._prefix = f"{rel}/{self.meta.key_prefix}"
        self.files = shared_open_files() if files is None else files
        self._fds: dict[int, int] = {}  # shard -> open descriptor, while the pool keeps the file open

    def _where(self, shard: int) -> str:
        return f"{self.root.path}: array {self.rel} ({self.root.path}/{self._prefix}{shard})"

    def check_files(self) -> None:
        """Every shard file the shape needs is there and can hold its index; none lies beyond the shape.
        (Our writer writes every shard of an array: a missing or empty one is damage, never fill values.)"""
        if self.meta.key_prefix == "c/":
            sizes = self.root.shard_sizes(f"{self.rel}/c")
        else:  # "c.0", "c.1", ... beside zarr.json
            sizes = {k[2:]: v for k, v in self.root.shard_sizes(self.rel).items() if k.startswith("c.")}
        present = sorted(int(name) for name in sizes if name.isdigit())
        n = self.meta.n_shards
        if present and present[-1] >= n:
            capacity = n * self.shard
            raise StoreError(f"{self._where(present[-1])}: a shard file beyond the {self.length:,} rows the "
                             f"metadata gives (the data holds more than {capacity:,} rows: shape edited?)")
        if len(present) < n:
            missing = next(s for s in range(n) if str(s) not in sizes)
            raise StoreError(f"{self._where(missing)}: the shard file is missing (metadata claims "
                             f"{self.length:,} rows, {n} shard files)")
        for s in range(n):
            check_shard_size(sizes[str(s)], self.meta, self._where(s))

    def _fd(self, shard: int) -> int:
        fd = self._fds.get(shard)
        if fd is not None:
            return fd
        if not 0 <= shard < self.meta.n_shards:
            raise StoreError(f"{self._where(shard)}: shard {shard} lies outside the array of {self.length} rows")
        try:
            return self.files.open(self.root, f"{self._prefix}{shard}", self._fds, shard)
        except FileNotFoundError as err:
            raise StoreError(
                f"{self._where(shard)}: the shard file is missing (store damaged, or replaced while open: reopen it)"
            ) from err

    # the two byte reads, apart so that a reader of another medium (objstore.RemoteChunkReader) swaps them
    def _tail(self, shard: int, size: int) -> tuple[int, bytes]:
        """(file size, its last `size` bytes) of a shard file, its size checked first."""
        with self.files.lock:
            fd = self._fd(shard)
            end = os.fstat(fd).st_size
            check_shard_size(end, self.meta, self._where(shard))
            return end, os.pread(fd, size, end - size)

    def _read_at(self, shard: int, offset: int, nbytes: int) -> bytes:
        with self.files.lock:  # no other thread may close the descriptor between the two
            return os.pread(self._fd(shard), nbytes, offset)

    def _shard_index(self, shard: int) -> ShardIndex:
        """The shard's checked index (kept as raw bytes, 16 per chunk: as Python ints it took ~150 bytes
        per chunk, ~0.5 GB per process for an AV2-sized store read in random order)."""
        idx = self._indexes.get(shard)
        if idx is None:
            size = self.meta.index_bytes
            end, raw = self._tail(shard, size)
            if len(raw) != size:
                raise StoreError(f"{self._where(shard)}: the shard file shrank while being read")
            idx = self._indexes[shard] = ShardIndex(raw, end, self.meta, self._where(shard))
        return idx

    def _chunk(self, k: int) -> np.ndarray:
        key = (id(self), k)
        hit = self.cache.get(key)
        if hit is not None:
            return hit
        shard, within = divmod(k, self.per_shard)
        offset, nbytes = self._shard_index(shard).entry(within)
        if offset == MISSING:
            out = fill_chunk(self.meta)
        else:
            raw = self._read_at(shard, offset, nbytes)  # (bounded: the index was checked)
            if len(raw) != nbytes:
                raise StoreError(f"{self._where(shard)}: the shard file shrank while being read")
            out = decode_chunk(raw, self.meta, self._where(shard), within)
        self.cache.put(key, out)
        return out

    def read(self, start: int, stop: int) -> np.ndarray:
        if start < 0 or stop > self.length or start > stop:
            raise StoreError(f"{self.dir}: rows {start}:{stop} outside the array of {self.length} rows")
        if start == stop:
            return np.empty(0, dtype=self.dtype)
        first, last = start // self.chunk, (stop - 1) // self.chunk
        if first == last:
            base = first * self.chunk
            return self._chunk(first)[start - base : stop - base]
        pieces = [self._chunk(k) for k in range(first, last + 1)]
        joined = np.concatenate(pieces)
        base = first * self.chunk
        return joined[start - base : stop - base]

    def read_ranges(self, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """The concatenation of rows [start, start + count) for many ranges; each chunk decoded once."""
        return self.read_plan(RangePlan(self.chunk, self.length, starts, counts, self.dir))

    def read_plan(self, plan: RangePlan) -> np.ndarray:
        """Rows of a RangePlan made for this array's chunk size and length (columns of one table share one)."""
        if plan.chunk != self.chunk or plan.length != self.length:
            raise StoreError(f"{self.dir}: a range plan for another chunk size or length")
        if not plan.pieces:
            return np.empty(0, dtype=self.dtype)
        # cache hits inline (a random batch looks up ~1,500 chunks, most of them hits)
        items, rid, fetch = self.cache._items, id(self), self._chunk
        got = {}
        for k in plan.needed:
            hit = items.get((rid, k))
            if hit is None:
                got[k] = fetch(k)
            else:
                items.move_to_end((rid, k))
                got[k] = hit
        pieces = [got[k][lo:hi] for k, lo, hi in plan.pieces]
        return pieces[0] if len(pieces) == 1 else np.concatenate(pieces)

    def take(self, rows: np.ndarray) -> np.ndarray:
        """Rows at arbitrary indices (sorted or not), chunk by chunk."""
        rows = np.asarray(rows, dtype=np.int64)
        out = np.empty(len(rows), dtype=self.dtype)
        if len(rows) == 0:
            return out
        if rows.min() < 0 or rows.max() >= self.length:
            raise StoreError(f"{self.dir}: row index outside the array of {self.length} rows")
        order = np.argsort(rows, kind="stable")
        sorted_rows = rows[order]
        chunks = sorted_rows // self.chunk
        bounds = np.flatnonzero(np.diff(chunks)) + 1
        for lo, hi in zip(np.r_[0, bounds].tolist(), np.r_[bounds, len(rows)].tolist(), strict=True):
            k = int(chunks[lo])
            out[order[lo:hi]] = self._chunk(k)[sorted_rows[lo:hi] - k * self.chunk]
        return out


class ChunkCache:
    """LRU of decoded chunks, bounded in bytes (shared by all columns of a store)."""

    def __init__(self, max_bytes: int = 256 << 20) -> None:
        self.max_bytes = max_bytes
        self.bytes = 0
        self.puts = 0  # chunks decoded into the cache over its life (benchmarks report decodes per scene)
        self._items: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()

    def get(self, key):
        item = self._items.get(key)
        if item is not None:
            self._items.move_to_end(key)
        return item

    def put(self, key, value: np.ndarray) -> None:
        self._items[key] = value
        self.puts += 1
        self.bytes += value.nbytes
        while self.bytes > self.max_bytes and len(self._items) > 1:
            _, old = self._items.popitem(last=False)
            self.bytes -= old.nbytes
