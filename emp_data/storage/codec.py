"""The bytes of one zarr v3 sharded 1-D array, as `StoreWriter` writes them and every reader reads them.

An array is a folder with `zarr.json` and shard files `c/0`, `c/1`, ... (codec `sharding_indexed`). A
shard holds up to `per_shard` chunks, each `bytes` -> `blosc` -> `crc32c` encoded, followed by the shard
index: one little-endian (offset, nbytes) uint64 pair per chunk, and the index's own crc32c. Stores
written before chunk checksums (inner codecs `bytes`, `blosc`) still read: their chunks are trusted
as before.

Encoded by hand rather than through zarr-python: its per-call machinery costs ~15x the compression itself,
and its per-read overhead is too slow for 32 random scenes per training step (benchmarks/bench_store.py
compares both, and tensorstore). A test reads every store back through zarr's own API to prove the bytes
are standard.

Every check here answers with one line naming the array and file, and no allocation is larger than the
file it reads justifies: sizes are checked against the metadata and the file before anything is read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import google_crc32c
import numpy as np
from numcodecs import blosc

from emp_data.errors import StoreError
from emp_data.schema import CHUNK_ELEMENTS, TABLES

MISSING = (1 << 64) - 1  # the sharding codec's "chunk not stored" offset and size
INDEX_ENTRY = 16  # one (offset, nbytes) pair
CRC_BYTES = 4
_unpack_pair = struct.Struct("<QQ").unpack_from
_unpack_blosc_sizes = struct.Struct("<III").unpack_from  # nbytes, blocksize, cbytes at byte 4 of a blosc frame

# lz4 with byte shuffle: ~2.7x on trajectories, 2 GB/s to compress and 4 GB/s to decode, where
# zstd-3 gains 7 % in size but is 10x slower to write and 3x slower to read (measured on AV2 columns).
# zstd is the choice of stores whose floats were rounded to a grid (attrs "compression": "zstd", written
# by `emp normalize --precision mm`): on their zeroed low bytes it saves 3x what lz4 does.
BLOSC = {"cname": "lz4", "clevel": 5, "shuffle": "shuffle"}
COMPRESSORS = ("lz4", "zstd")


def array_codec(path: str, compression: str) -> tuple[str, int]:
    """(blosc compressor, level) of one array of a store whose attrs say `compression`. Under lz4 (exact
    values), the bytes of string columns (lane ids, link targets, track ids) are written with zstd at
    level 1: 0.45x what lz4 stores (~6 kB of a city scenario), in few large chunks, so it costs little
    time; level 1 writes them ~15x faster than level 5 for 1-2 % more bytes. Integer columns would
    shrink too (0.75x) but come in many small chunks where zstd's per-call cost made the whole commit
    1.6x slower (measured on a Berlin shape run); floats stay lz4 (zstd: 5 % smaller, 10x slower to
    write). A reader needs nothing for it: every blosc frame names its own compressor."""
    if compression == "lz4" and path.endswith("/data"):
        return "zstd", 1
    return compression, BLOSC["clevel"]


def store_arrays() -> list[tuple[str, str, str, np.dtype]]:
    """(table, column, array path, dtype) of every array a schema-v1 store holds, in schema order."""
    out = []
    for table, cols in TABLES.items():
        for name, col in cols.items():
            if col.is_string:
                out.append((table, name, f"{table}/{name}/data", np.dtype(np.uint8)))
                out.append((table, name, f"{table}/{name}/offsets", np.dtype(np.int64)))
            else:
                out.append((table, name, f"{table}/{name}", np.dtype(col.dtype)))
    return out


def expected_dtypes() -> dict[str, np.dtype]:
    return {path: dtype for _t, _c, path, dtype in store_arrays()}


def chunk_for(table: str, path: str) -> int:
    # string bytes are ~10x longer than their rows; keep their chunks proportionally larger
    base = CHUNK_ELEMENTS[table]
    return base * 16 if path.endswith("/data") else base


def crc32c(data: bytes | memoryview) -> bytes:
    return google_crc32c.value(data).to_bytes(4, "little")


def zarr_dtype(name: Any) -> np.dtype:
    return np.dtype({"bool": "bool"}.get(name, name))


# --- metadata -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ArrayMeta:
    """What a reader needs from an array's zarr.json, checked: 1-D, positive chunk and shard sizes, a
    layout this codec reads."""

    length: int
    dtype: np.dtype
    chunk: int
    shard: int
    compressed: bool
    checksummed: bool  # each chunk ends in its crc32c (stores written since chunk checksums)
    fill: Any
    key_prefix: str  # "c/" or "c.": the shard file of shard s is key_prefix + str(s)

    @property
    def per_shard(self) -> int:
        return self.shard // self.chunk

    @property
    def index_bytes(self) -> int:
        return self.per_shard * INDEX_ENTRY + CRC_BYTES

    @property
    def n_shards(self) -> int:
        return -(-self.length // self.shard)

    @property
    def chunk_nbytes(self) -> int:
        return self.chunk * self.dtype.itemsize


def parse_meta(meta: Any, where: str) -> ArrayMeta:
    """ArrayMeta of a zarr.json document; `where` (the zarr.json path) starts every message."""
    try:
        shape = meta["shape"]
        if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) and shape[0] >= 0):
            raise StoreError(f"{where}: shape {shape!r} is not one non-negative length")
        try:
            dtype = zarr_dtype(meta["data_type"]).newbyteorder("<")
        except TypeError as err:
            raise StoreError(f"{where}: unknown data_type {meta['data_type']!r}") from err
        codecs = meta["codecs"]
        if len(codecs) != 1 or codecs[0]["name"] != "sharding_indexed":
            raise StoreError(f"{where}: unsupported codec layout {codecs} (expected sharding_indexed)")
        conf = codecs[0]["configuration"]
        chunk = conf["chunk_shape"][0]
        shard = meta["chunk_grid"]["configuration"]["chunk_shape"][0]
        inner = [c["name"] for c in conf["codecs"]]
        index_codecs = [c["name"] for c in conf.get("index_codecs", [])]
        endian = conf["codecs"][0].get("configuration", {}).get("endian", "little")
        sep = meta.get("chunk_key_encoding", {}).get("configuration", {}).get("separator", "/")
        fill = meta.get("fill_value", 0)
    except StoreError:
        raise
    except (KeyError, IndexError, TypeError, AttributeError) as err:
        raise StoreError(f"{where}: incomplete array metadata ({type(err).__name__}: {err})") from err
    if not (isinstance(chunk, int) and isinstance(shard, int) and chunk > 0 and shard > 0 and shard % chunk == 0):
        raise StoreError(f"{where}: chunk shape {chunk!r} and shard shape {shard!r} must be positive, "
                         "the shard a multiple of the chunk")
    if inner not in (["bytes"], ["bytes", "blosc"], ["bytes", "crc32c"], ["bytes", "blosc", "crc32c"]):
        raise StoreError(f"{where}: unsupported inner codecs {inner}")
    if conf.get("index_location", "end") != "end" or index_codecs != ["bytes", "crc32c"] or endian != "little":
        raise StoreError(f"{where}: unsupported shard index layout (index_codecs {index_codecs})")
    if sep not in ("/", "."):
        raise StoreError(f"{where}: unsupported chunk key separator {sep!r}")
    return ArrayMeta(length=shape[0], dtype=dtype, chunk=chunk, shard=shard, compressed="blosc" in inner,
                     checksummed="crc32c" in inner, fill=fill or 0, key_prefix="c" + sep)


def check_schema_dtype(meta: ArrayMeta, path: str, where: str) -> None:
    """Refuse an array whose data type is not the schema's (an edited zarr.json reads as garbage)."""
    want = expected_dtypes().get(path)
    if want is not None and meta.dtype != want.newbyteorder("<"):
        raise StoreError(f"{where}: data_type is {meta.dtype} but the schema stores {path} as {want}")


# --- encoding -------------------------------------------------------------------------------------
def encode_chunk(
    values: np.ndarray, chunk: int, cname: str = BLOSC["cname"], checksum: bool = True, clevel: int = BLOSC["clevel"],
) -> bytes:
    """One stored chunk of `chunk` values: `bytes` -> `blosc` -> `crc32c`; a short (edge) chunk is stored at
    full shape, padded with the fill value."""
    if len(values) < chunk:
        values = np.concatenate([values, np.zeros(chunk - len(values), dtype=values.dtype)])
    raw = np.ascontiguousarray(values).astype(values.dtype.newbyteorder("<"), copy=False)
    enc = blosc.compress(raw, cname.encode(), clevel, blosc.SHUFFLE)
    return enc + crc32c(enc) if checksum else enc


def shard_bytes(chunks: list[bytes], per_shard: int) -> bytes:
    """A shard file of already encoded chunks (the first len(chunks) of the shard; the others missing):
    the chunks, then the (offset, nbytes) index and its crc32c."""
    index = np.full((per_shard, 2), MISSING, dtype="<u8")
    offset = 0
    for k, enc in enumerate(chunks):
        index[k] = (offset, len(enc))
        offset += len(enc)
    index_bytes = index.tobytes()
    return b"".join(chunks) + index_bytes + crc32c(index_bytes)


def encode_shard(
    block: np.ndarray, chunk: int, per_shard: int, cname: str = BLOSC["cname"], checksum: bool = True,
    clevel: int = BLOSC["clevel"],
) -> bytes:
    """One shard: `bytes`/`blosc`/`crc32c` chunks, then the (offset, nbytes) index and its crc32c."""
    n = min(per_shard, -(-len(block) // chunk))
    return shard_bytes([encode_chunk(block[k * chunk : (k + 1) * chunk], chunk, cname, checksum, clevel)
                        for k in range(n)], per_shard)


def zarr_compressors(cname: str, checksum: bool = True, clevel: int = BLOSC["clevel"]) -> list:
    """The zarr-python codecs that describe what `encode_shard` writes inside each shard."""
    from zarr.codecs import BloscCodec, Crc32cCodec

    blosc_codec = BloscCodec(cname=cname, clevel=clevel, shuffle=BLOSC["shuffle"])
    return [blosc_codec, Crc32cCodec()] if checksum else [blosc_codec]


# --- decoding -------------------------------------------------------------------------------------
class ShardIndex:
    """A checked shard index: every stored chunk lies inside the file's data region."""

    def __init__(self, raw: bytes, file_size: int, meta: ArrayMeta, file: str) -> None:
        body, crc = raw[:-CRC_BYTES], raw[-CRC_BYTES:]
        if crc32c(body) != crc:
            raise StoreError(f"{file}: the shard index fails its checksum (file damaged)")
        pairs = np.frombuffer(body, dtype="<u8").reshape(-1, 2)
        stored = pairs[:, 0] != MISSING
        data_end = file_size - meta.index_bytes
        if stored.any():
            off, nb = pairs[stored, 0], pairs[stored, 1]
            if (nb > data_end).any() or (off > data_end - nb).any():
                k = int(np.flatnonzero(stored)[np.flatnonzero((nb > data_end) | (off > data_end - nb))[0]])
                raise StoreError(f"{file}: the shard index places chunk {k} at bytes {int(pairs[k, 0])}.."
                                 f"{int(pairs[k, 0]) + int(pairs[k, 1])}, past the data of this "
                                 f"{file_size}-byte file (file damaged)")
        self.raw = body
        self.file = file

    def entry(self, k: int) -> tuple[int, int]:
        return _unpack_pair(self.raw, INDEX_ENTRY * k)


def check_shard_size(file_size: int, meta: ArrayMeta, file: str) -> None:
    if file_size == 0:
        raise StoreError(f"{file}: the shard file is empty (0 bytes)")
    if file_size < meta.index_bytes:
        raise StoreError(f"{file}: the shard file is truncated ({file_size} bytes, smaller than its "
                         f"{meta.index_bytes}-byte index)")


def decode_chunk(raw: bytes | memoryview, meta: ArrayMeta, file: str, k: int) -> np.ndarray:
    """The values of one stored chunk, its checksum verified; no allocation beyond the chunk's size."""
    if meta.checksummed:
        # (on a memoryview: slicing bytes would copy the chunk twice, a third of the checksum's cost)
        view = memoryview(raw)
        if len(view) < CRC_BYTES or google_crc32c.value(view[:-CRC_BYTES]) != int.from_bytes(view[-CRC_BYTES:],
                                                                                               "little"):
            raise StoreError(f"{file}: chunk {k} fails its checksum (file damaged)")
        raw = view[:-CRC_BYTES]
    want = meta.chunk_nbytes
    if meta.compressed:
        if len(raw) < 16:
            raise StoreError(f"{file}: chunk {k} is not a blosc frame ({len(raw)} bytes)")
        nbytes, _block, cbytes = _unpack_blosc_sizes(raw, 4)
        if nbytes != want or cbytes != len(raw):
            raise StoreError(f"{file}: chunk {k} claims {nbytes} bytes ({cbytes} compressed) where the "
                             f"metadata gives {want} ({len(raw)} stored): file damaged or metadata edited")
        try:
            raw = blosc.decompress(raw)
        except (RuntimeError, ValueError) as err:
            raise StoreError(f"{file}: chunk {k} cannot be decompressed ({err})") from err
    elif len(raw) != want:
        raise StoreError(f"{file}: chunk {k} holds {len(raw)} bytes where the metadata gives {want}")
    return np.frombuffer(raw, dtype=meta.dtype)


def fill_chunk(meta: ArrayMeta) -> np.ndarray:
    return np.full(meta.chunk, meta.fill, dtype=meta.dtype)


def decode_shard(buf: bytes, meta: ArrayMeta, file: str, wanted: list[int] | None = None) -> dict[int, np.ndarray]:
    """Decoded chunks (index within the shard -> values) of a whole shard file's bytes."""
    check_shard_size(len(buf), meta, file)
    index = ShardIndex(buf[-meta.index_bytes :], len(buf), meta, file)
    view = memoryview(buf)
    out = {}
    for k in range(meta.per_shard) if wanted is None else wanted:
        off, nbytes = index.entry(k)
        out[k] = fill_chunk(meta) if off == MISSING else decode_chunk(view[off : off + nbytes], meta, file, k)
    return out
