"""Reading a store on object storage (any fsspec URL) with the local reader's code and chunk cache.

`RemoteChunkReader` is `ChunkReader` with its two byte reads as ranged GETs on a `RemoteDir`. On an
object store a read costs round trips, not bytes, so `prefetch` fetches what a read of several columns
needs (the shard indexes not yet known, then the chunks not yet cached) in two batches of concurrent
requests, which the reads then take from memory.
"""

from __future__ import annotations

import struct

from emp_data.errors import StoreError
from emp_data.objstore import RemoteDir
from emp_data.storage.chunks import ChunkReader


class RemoteChunkReader(ChunkReader):
    """`ChunkReader` over an object store: the same decoding and chunk cache, its bytes from ranged GETs.

    On an object store a read costs round trips, not bytes: `prefetch` fetches what a read of several
    columns needs (shard indexes, then chunks) in two batches of concurrent requests, which the reads
    then take from memory."""

    def __init__(self, root: RemoteDir, rel: str, cache) -> None:
        self._prefetched: dict[tuple[int, int], bytes] = {}
        self._tails: dict[int, tuple[int, bytes]] = {}
        super().__init__(root, rel, cache)

    def _shard_key(self, shard: int) -> str:
        return f"{self._prefix}{shard}"

    def _size(self, shard: int) -> int:
        try:
            return self.root.size(self._shard_key(shard))
        except FileNotFoundError as err:
            where = f"{self.root.path}/{self._shard_key(shard)}"
            raise StoreError(f"{where}: shard {shard} is missing (store damaged)") from err

    def _tail(self, shard: int, size: int) -> tuple[int, bytes]:
        got = self._tails.pop(shard, None)
        if got is not None:
            return got
        end = self._size(shard)
        return end, (self.root.read_range(self._shard_key(shard), end - size, size) if end >= size else b"")

    def _read_at(self, shard: int, offset: int, nbytes: int) -> bytes:
        raw = self._prefetched.pop((shard, offset), None)
        return raw if raw is not None else self.root.read_range(self._shard_key(shard), offset, nbytes)

    def read(self, start: int, stop: int):
        if stop - start > self.chunk:
            prefetch([(self, range(start // self.chunk, (max(stop, start + 1) - 1) // self.chunk + 1))])
        return super().read(start, stop)

    def read_plan(self, plan):
        prefetch([(self, plan.needed)])
        return super().read_plan(plan)


_INDEX_BYTES_PER_CHUNK = 16
_NOT_STORED = (1 << 64) - 1


def prefetch(wants) -> None:
    """For (RemoteChunkReader, chunk numbers) pairs: fetch the missing shard indexes in one batch of
    concurrent requests, then the missing chunks in another."""
    wants = [(r, [int(k) for k in ks if (id(r), int(k)) not in r.cache._items]) for r, ks in wants]
    wants = [(r, ks) for r, ks in wants if ks]
    if not wants:
        return
    tails = []
    for r, ks in wants:
        for shard in sorted({k // r.per_shard for k in ks}):
            if shard not in r._indexes and shard not in r._tails:
                size = r.per_shard * _INDEX_BYTES_PER_CHUNK + 4
                end = r._size(shard)
                tails.append((r, shard, end, max(0, end - size)))
    if len(tails) > 1:
        got = _fetch([(r, shard, start, end) for r, shard, end, start in tails])
        for (r, shard, end, _), raw in zip(tails, got, strict=True):
            r._tails[shard] = (end, raw)
    chunks = []
    for r, ks in wants:
        for k in ks:
            shard, within = divmod(k, r.per_shard)
            index = r._shard_index(shard)
            raw_index = index if isinstance(index, bytes) else index.raw
            offset, nbytes = struct.unpack_from("<QQ", raw_index, _INDEX_BYTES_PER_CHUNK * within)
            if offset != _NOT_STORED and (shard, offset) not in r._prefetched:
                chunks.append((r, shard, offset, offset + nbytes))
    if len(chunks) > 1:
        for (r, shard, offset, _), raw in zip(chunks, _fetch(chunks), strict=True):
            r._prefetched[(shard, offset)] = raw


_MERGE_GAP = 1 << 20  # bytes: reading a gap this size costs less than another round trip


def _fetch(ranges) -> list[bytes]:
    """Byte ranges [(reader, shard, start, end)] of one store's objects. Ranges of one object that lie
    close together are read as one (the chunks of a shard are contiguous, so a column's chunks in one
    shard are usually one request); the requests run concurrently."""
    root = ranges[0][0].root
    order = sorted(range(len(ranges)), key=lambda i: (root._key(ranges[i][0]._shard_key(ranges[i][1])), ranges[i][2]))
    merged: list[list] = []  # [path, start, end, [(i, start, end), ...]]
    for i in order:
        r, shard, start, end = ranges[i]
        path = root._key(r._shard_key(shard))
        if merged and merged[-1][0] == path and start <= merged[-1][2] + _MERGE_GAP:
            merged[-1][2] = max(merged[-1][2], end)
            merged[-1][3].append((i, start, end))
        else:
            merged.append([path, start, end, [(i, start, end)]])
    try:
        datas = root.fs.cat_ranges([m[0] for m in merged], [m[1] for m in merged], [m[2] for m in merged])
    except OSError as err:
        raise StoreError(f"{root.path}: cannot read {len(merged)} byte ranges ({err})") from err
    out: list[bytes] = [b""] * len(ranges)
    for (path, start, _end, members), raw in zip(merged, datas, strict=True):
        if isinstance(raw, Exception):
            raise StoreError(f"{root.path}: cannot read {path} ({raw})")
        view = memoryview(raw)
        for i, a, b in members:
            out[i] = bytes(view[a - start : b - start])
    return out
