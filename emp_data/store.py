"""ScenarioStore: the zarr v3 scenario store, its atomic resumable writer and its fast reader.

Writing. `StoreWriter` appends scenes into numbered *parts* inside a hidden partial folder next to
the final path (``.<name>.partial/``). A part is written to a temporary file and renamed, so after a
crash the folder holds only whole parts: re-running with ``resume=True`` keeps them and reports how
many scenes are durable. `commit()` streams the parts into the zarr group in one pass (shard-aligned
writes, so the bytes do not depend on how the work was split or interrupted), computes the content
hash and renames the group into place. A lock file keeps two writers off the same path.

Reading. A local store is read through `ChunkReader`, which decodes zarr v3 sharded chunks itself
(shard index + blosc) with an LRU cache of decoded chunks: zarr-python's per-call overhead is ~1.7 ms,
too slow for reading 32 random scenes per training step. Remote (fsspec URL) stores use zarr's API.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import shutil
import struct
import threading
import weakref
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
from numcodecs import blosc

if TYPE_CHECKING:
    import polars as pl

from emp_data.columnar import MAP_TABLES, REFERENCES, build_map, concat_columns, flatten_scenes
from emp_data.errors import StoreError
from emp_data.scene import Columns, MapData, Scene, gather_ranges
from emp_data.schema import (
    ADDED_SUMMARIES,
    CHUNK_ELEMENTS,
    CHUNKS_PER_SHARD,
    REQUIRED_ATTRS,
    SCHEMA_NAME,
    SCHEMA_VERSION,
    TABLES,
    check_schema_version,
)
from emp_data.strings import decode_strings, encode_strings, strings_to_arrow

PART_SCENES = 512  # scenes per part file: the unit of resume
PART_STATES = 4_000_000  # ... or fewer scenes when they are long (fleet logs): parts stay ~100 MB


def is_url(path: str | os.PathLike) -> bool:
    return "://" in str(path)


def _partial_dir(final: Path) -> Path:
    return final.parent / f".{final.name}.partial"


def _lock_path(final: Path) -> Path:
    return final.parent / f".{final.name}.lock"


def default_attrs() -> dict[str, Any]:
    from emp_data.schema import CODE_TABLES

    return {
        "schema": SCHEMA_NAME,
        "schema_version": SCHEMA_VERSION,
        "units": {"length": "m", "angle": "rad", "time": "s", "speed": "m/s"},
        "code_tables": CODE_TABLES,
    }


class StoreWriter:
    """Append scenes, then `commit()`; see the module doc for the crash and resume guarantees."""

    def __init__(
        self, path: str | os.PathLike, attrs: dict[str, Any], *, overwrite: bool = False, resume: bool = False
    ) -> None:
        if is_url(path):
            raise StoreError(f"{path}: writing to URLs is not supported; write locally and upload the folder")
        missing = [k for k in REQUIRED_ATTRS if k not in attrs]
        if missing:
            raise StoreError(f"{path}: store attributes miss {', '.join(missing)}")
        self.final = Path(path).absolute()
        self.attrs = {**default_attrs(), **attrs}
        compression = self.attrs.get("compression", BLOSC["cname"])
        if compression not in COMPRESSORS:
            raise StoreError(f"{path}: compression {compression!r}: choose one of {', '.join(COMPRESSORS)}")
        self.overwrite = overwrite
        try:
            self.final.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise StoreError(f"{self.final}: cannot create the output folder: {err.strerror or err}") from err
        if self.final.exists() and not overwrite:
            raise StoreError(f"{self.final}: already exists (pass --overwrite to replace it)")
        self._lock_file = self._acquire_lock()
        try:
            self._start(resume)
        except OSError as err:
            self._release()
            raise StoreError(f"{self.final}: cannot write here: {err.strerror or err}") from err

    def _start(self, resume: bool) -> None:
        self.partial = _partial_dir(self.final)
        self.parts_dir = self.partial / "parts"
        self._config_file = self.partial / "writer.json"
        self._pending: list[Scene] = []
        self._pending_states = 0
        self._map_rows: dict[int, tuple[int, int, int, int]] = {}
        self.base = {name: 0 for name in TABLES}
        self._parts = 0
        self._closed = False
        if self.partial.exists() and resume and self._resumable():
            self._load_progress()
        else:
            if self.partial.exists():
                shutil.rmtree(self.partial)
            self.parts_dir.mkdir(parents=True)
            self._config_file.write_text(json.dumps(self._fingerprint(), sort_keys=True))

    # --- locking and resume -------------------------------------------------------------------
    def _acquire_lock(self):
        lock = _lock_path(self.final)
        try:
            f = open(lock, "a+")  # noqa: SIM115 - held open for the writer's lifetime
        except OSError as err:
            raise StoreError(f"{self.final}: cannot write here: {err.strerror or err}") from err
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            f.close()
            raise StoreError(f"{self.final}: another process is writing this store (lock {lock})") from err
        return f

    def _fingerprint(self) -> dict[str, Any]:
        return {"attrs": self.attrs, "part_scenes": PART_SCENES}

    def _resumable(self) -> bool:
        try:
            previous = json.loads(self._config_file.read_text())
        except (OSError, ValueError):
            return False
        return previous == json.loads(json.dumps(self._fingerprint(), sort_keys=True))

    def _load_progress(self) -> None:
        for tmp in self.parts_dir.glob("*.tmp*"):
            tmp.unlink()
        for part in sorted(self.parts_dir.glob("part-*.npz")):
            with np.load(part, allow_pickle=False) as z:
                for table in TABLES:
                    first = next(iter(TABLES[table]))
                    key = f"{table}/{first}/offsets" if TABLES[table][first].is_string else f"{table}/{first}"
                    n = len(z[key]) - (1 if TABLES[table][first].is_string else 0)
                    self.base[table] += n
            self._parts += 1

    @property
    def scenes_written(self) -> int:
        """Scenes durably written (whole parts) plus those buffered in this process."""
        return self.base["scenes"] + len(self._pending)

    # --- writing ------------------------------------------------------------------------------
    def append(self, scenes: Sequence[Scene]) -> None:
        """Buffer scenes; a part is flushed only at an append boundary once PART_SCENES are pending.

        Append all scenes of one shared map in a single call: maps are deduplicated within a process,
        so splitting them across a crash would store the map twice after a resume.
        """
        if self._closed:
            raise StoreError(f"{self.final}: writer already closed")
        self._pending.extend(scenes)
        self._pending_states += sum(len(s.states["valid"]) for s in scenes)
        if len(self._pending) >= PART_SCENES or self._pending_states >= PART_STATES:
            self._flush()

    def flush(self) -> None:
        """Make everything appended so far durable now (a resume point), e.g. after each long log."""
        if self._closed:
            raise StoreError(f"{self.final}: writer already closed")
        self._flush()

    def _flush(self) -> None:
        if not self._pending:
            return
        base_before, maps_before = dict(self.base), dict(self._map_rows)
        try:
            self._write_part()
        except OSError as err:
            # nothing of this part counts; whole parts already written stay for a resume
            self.base, self._map_rows = base_before, maps_before
            self._pending = []
            for tmp in self.parts_dir.glob("*.tmp*"):
                tmp.unlink(missing_ok=True)
            self._release()
            raise StoreError(f"{self.final}: writing failed ({err.strerror or err}); "
                             f"{self.base['scenes']} scenes already written are kept for --resume") from err

    def _write_part(self) -> None:
        known = set(self._map_rows)
        arrays = part_arrays(self._pending, self.base, self._map_rows)
        for s in self._pending:
            # a map's rows are remembered only while the map object lives: its id can then not be reused
            if id(s.map) not in known:
                known.add(id(s.map))
                weakref.finalize(s.map, self._map_rows.pop, id(s.map), None)
        target = self.parts_dir / f"part-{self._parts:06d}.npz"
        tmp = target.with_suffix(f".tmp{os.getpid()}")
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
        self._parts += 1
        self._pending = []
        self._pending_states = 0

    def _parts_to_commit(self) -> tuple[list[Path], bool]:
        """The part files in store order, and whether their row references are part-relative."""
        return sorted(self.parts_dir.glob("part-*.npz")), False

    def commit(self) -> ScenarioStore:
        self._flush()
        staging = self.partial / "store.zarr"
        if staging.exists():
            shutil.rmtree(staging)
        try:
            parts, relative = self._parts_to_commit()
            content_hash = _write_zarr(staging, parts, self.attrs, relative=relative)
        except OSError as err:
            shutil.rmtree(staging, ignore_errors=True)
            self._release()
            raise StoreError(f"{self.final}: could not write the store ({err.strerror or err}); the scenes "
                             "written so far are kept for --resume") from err
        _replace_dir(staging, self.final)
        shutil.rmtree(self.partial, ignore_errors=True)
        self._release()
        store = ScenarioStore(self.final)
        assert store.attrs["lineage"].get("content_hash") == content_hash
        return store

    def abort(self) -> None:
        shutil.rmtree(self.partial, ignore_errors=True)
        self._release()

    def _release(self) -> None:
        if not self._closed:
            self._closed = True
            fcntl.flock(self._lock_file.fileno(), fcntl.LOCK_UN)
            self._lock_file.close()

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._closed:
            return
        if exc_type is None:
            self.commit()
        else:
            # keep whole parts for a resume, drop what was only buffered
            self._pending = []
            self._release()


def part_arrays(
    scenes: Sequence[Scene], base: dict[str, int] | None = None, map_rows: dict | None = None,
    shared_map: MapData | None = None,
) -> dict[str, np.ndarray]:
    """The arrays of one part file (keyed by zarr path) for `scenes`, after `base` rows of each table.

    Without `base` the part's row references start at 0 (a part written alone, by one unit of a job);
    its row counts are then kept under `_rows` so the commit can place it after the parts before it.
    `shared_map`: every scene uses this one map of the whole job, stored once in the job's map part
    (`map_part_arrays`), which the commit puts first; the part then holds no map rows and its scenes'
    lane and polygon references are already final."""
    relative = base is None
    if relative:
        base, map_rows = {t: 0 for t in TABLES}, {}
        if shared_map is not None:
            if any(s.map is not shared_map for s in scenes):
                raise StoreError("a part with a shared map holds a scene with a map of its own")
            map_rows[id(shared_map)] = (0, shared_map.num_lanes, 0, len(shared_map.polygons["polygon_id"]))
    arrays = _encode_part(flatten_scenes(scenes, base, {} if map_rows is None else map_rows))
    if relative:
        arrays["_shared_map"] = np.array([shared_map is not None])
    return arrays


def map_part_arrays(shared_map: MapData) -> dict[str, np.ndarray]:
    """A part of only the map tables of a job's shared map (see `part_arrays`)."""
    parts: dict[str, list] = {t: [] for t in TABLES}
    for table in MAP_TABLES:
        parts[table].append(getattr(shared_map, table))
    arrays = _encode_part(parts)
    arrays["_shared_map"] = np.array([False])
    return arrays


def _encode_part(parts: dict[str, list]) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {}
    rows = []
    for table, cols_list in parts.items():
        cols = concat_columns(cols_list, table)
        rows.append(len(cols[next(iter(TABLES[table]))]))
        for name, column in TABLES[table].items():
            if column.is_string:
                data, offsets = encode_strings(cols[name])
                arrays[f"{table}/{name}/data"] = data
                arrays[f"{table}/{name}/offsets"] = offsets
            else:
                arrays[f"{table}/{name}"] = cols[name]
    arrays["_rows"] = np.array(rows, dtype=np.int64)  # in TABLES order (read only for relative parts)
    return arrays


_FINAL_WITH_SHARED_MAP = {("scenes", "lane_start"), ("scenes", "polygon_start")}


def _reference_shifts(parts: list[Path]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per table, the rows of all parts before each part (what a part-relative reference is shifted by),
    and which parts use the job's shared map."""
    rows = np.zeros((len(parts), len(TABLES)), dtype=np.int64)
    shared = np.zeros(len(parts), dtype=bool)
    for k, part in enumerate(parts):
        with np.load(part, allow_pickle=False) as z:
            rows[k] = z["_rows"]
            shared[k] = bool(z["_shared_map"][0])
    before = np.cumsum(rows, axis=0) - rows
    return {table: before[:, j] for j, table in enumerate(TABLES)}, shared


def _replace_dir(new: Path, final: Path) -> None:
    """Move `new` to `final`; an existing `final` is swapped out, so readers see old or new, never a mix."""
    if final.exists():
        old = final.parent / f".{final.name}.old-{os.getpid()}"
        os.rename(final, old)
        os.rename(new, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(new, final)
    _fsync_dir(final.parent)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _array_names() -> list[tuple[str, str, str, np.dtype]]:
    """(table, column, zarr path, dtype) of every array in schema order."""
    out = []
    for table, cols in TABLES.items():
        for name, col in cols.items():
            if col.is_string:
                out.append((table, name, f"{table}/{name}/data", np.dtype(np.uint8)))
                out.append((table, name, f"{table}/{name}/offsets", np.dtype(np.int64)))
            else:
                out.append((table, name, f"{table}/{name}", np.dtype(col.dtype)))
    return out


def _chunk_for(table: str, path: str) -> int:
    # string bytes are ~10x longer than their rows; keep their chunks proportionally larger
    base = CHUNK_ELEMENTS[table]
    return base * 16 if path.endswith("/data") else base


# lz4 with byte shuffle: ~2.7x on trajectories, 2 GB/s to compress and 4 GB/s to decode, where
# zstd-3 gains 7 % in size but is 10x slower to write and 3x slower to read (measured on AV2 columns).
# zstd is the choice of stores whose floats were rounded to a grid (attrs "compression": "zstd", written
# by `emp normalize --precision mm`): on their zeroed low bytes it saves 3x what lz4 does.
BLOSC = {"cname": "lz4", "clevel": 5, "shuffle": "shuffle"}
COMPRESSORS = ("lz4", "zstd")


def _encode_shard(block: np.ndarray, chunk: int, per_shard: int, cname: str = BLOSC["cname"]) -> bytes:
    """One zarr v3 `sharding_indexed` shard: blosc chunks, then the (offset, nbytes) index and its crc32c.

    Written here rather than through zarr-python, whose per-call machinery costs ~15x the compression
    itself; a test reads every store back through zarr's own API to prove the bytes are standard.
    """
    import google_crc32c

    index = np.full((per_shard, 2), _MISSING, dtype="<u8")
    pieces: list[bytes] = []
    offset = 0
    for k in range(per_shard):
        part = block[k * chunk : (k + 1) * chunk]
        if len(part) == 0:
            break
        if len(part) < chunk:  # edge chunks are stored at full shape, padded with the fill value
            part = np.concatenate([part, np.zeros(chunk - len(part), dtype=block.dtype)])
        raw = np.ascontiguousarray(part).astype(part.dtype.newbyteorder("<"), copy=False)
        enc = blosc.compress(raw, cname.encode(), BLOSC["clevel"], blosc.SHUFFLE)
        index[k] = (offset, len(enc))
        pieces.append(enc)
        offset += len(enc)
    index_bytes = index.tobytes()
    crc = np.array([google_crc32c.value(index_bytes)], dtype="<u4").tobytes()
    return b"".join(pieces) + index_bytes + crc


class _ShardWriter:
    """Writes consecutive shard-aligned blocks of one array as shard files."""

    def __init__(self, shard_dir: Path, chunk: int, step: int, cname: str) -> None:
        self.dir, self.chunk, self.step, self.cname = shard_dir, chunk, step, cname
        self.written = 0
        shard_dir.mkdir(parents=True, exist_ok=True)

    def write(self, block: np.ndarray) -> None:
        for start in range(0, len(block), self.step):
            data = _encode_shard(block[start : start + self.step], self.chunk, CHUNKS_PER_SHARD, self.cname)
            (self.dir / str((self.written + start) // self.step)).write_bytes(data)
        self.written += len(block)


def _write_zarr(target: Path, parts: list[Path], attrs: dict[str, Any], relative: bool = False) -> str:
    """Stream `parts` (in order) into a zarr group at `target`; `relative`: the parts' row references
    start at 0 in each part (see `part_arrays`) and are shifted here by the rows of the parts before."""
    import zarr
    from zarr.codecs import BloscCodec

    shifts, shared = _reference_shifts(parts) if relative else ({}, None)

    hasher = hashlib.blake2b(digest_size=16)
    cname = attrs.get("compression", BLOSC["cname"])
    root = zarr.open_group(str(target), mode="w", zarr_format=3)
    lengths: dict[str, int] = {}
    for table, name, path, dtype in _array_names():
        is_offsets = path.endswith("/offsets")
        points_into = REFERENCES.get((table, name)) if relative else None
        chunk = _chunk_for(table, path)
        step = chunk * CHUNKS_PER_SHARD
        out = _ShardWriter(target / path / "c", chunk, step, cname)
        hasher.update(path.encode())
        buffer: list[np.ndarray] = []
        buffered = 0
        shift = 0
        for k, part in enumerate(parts):
            # each part is opened for one array at a time: holding all of them open ran out of file
            # descriptors on stores of more than ~1,000 parts (~500,000 scenes, or long fleet logs)
            with np.load(part, allow_pickle=False) as z:
                a = z[path]
            if is_offsets:
                # parts store 0-based offsets with n+1 entries: chain them into one
                a = a if k == 0 else a[1:] + shift
                if len(a):
                    shift = int(a[-1])
            if points_into is not None and shifts[points_into][k]:
                if not (shared[k] and (table, name) in _FINAL_WITH_SHARED_MAP):
                    a = a + shifts[points_into][k]
            a = np.ascontiguousarray(a.astype(dtype, copy=False))
            hasher.update(a.tobytes())
            buffer.append(a)
            buffered += len(a)
            if buffered >= step:
                joined = np.concatenate(buffer)
                cut = (len(joined) // step) * step
                out.write(joined[:cut])
                buffer, buffered = [joined[cut:]], len(joined) - cut
        if is_offsets and out.written == 0 and buffered == 0:
            buffer, buffered = [np.zeros(1, dtype=np.int64)], 1
            hasher.update(buffer[0].tobytes())
        if buffered:
            out.write(np.concatenate(buffer))
        written = out.written
        root.create_array(
            path,
            shape=(written,),
            dtype=dtype,
            chunks=(chunk,),
            shards=(step,),
            compressors=[BloscCodec(cname=cname, clevel=BLOSC["clevel"], shuffle=BLOSC["shuffle"])],
            fill_value=0,
        )
        if not path.endswith("/data"):
            lengths[table] = written - 1 if is_offsets else written
    final_attrs = json.loads(json.dumps(attrs))
    final_attrs["counts"] = {t: lengths.get(t, 0) for t in TABLES}
    lineage = dict(final_attrs.get("lineage") or {})
    lineage.pop("content_hash", None)
    final_attrs["lineage"] = lineage
    hasher.update(json.dumps(final_attrs, sort_keys=True).encode())
    content_hash = hasher.hexdigest()
    final_attrs["lineage"]["content_hash"] = content_hash
    root.attrs.update(final_attrs)
    return content_hash


# ------------------------------------------------------------------------------------------------
# Reading


_MISSING = (1 << 64) - 1  # the sharding codec's "chunk not stored" offset and size
_unpack_pair = struct.Struct("<QQ").unpack_from  # one (offset, nbytes) entry of a shard index


def _os_error_text(err: OSError) -> str:
    """An OS error in words; running out of descriptors says which limit and how to raise it."""
    if err.errno in (errno.EMFILE, errno.ENFILE):
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        return (f"too many open files (this process may have {soft:,}, at most {hard:,}): raise the limit "
                "with `ulimit -n`, or read fewer stores at once")
    return str(err.strerror or err)


class StoreDir:
    """A store folder opened once: every later file is opened relative to this descriptor.

    Replacing a store renames a new folder over the old one; a reader that had opened the old folder keeps
    reading the old folder's files (or fails cleanly if they were deleted), so it never mixes the two.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as err:
            raise StoreError(f"{path}: cannot open the store folder: {_os_error_text(err)}") from err

    def open(self, rel: str) -> int:
        try:
            return os.open(rel, os.O_RDONLY, dir_fd=self.fd)
        except FileNotFoundError:
            raise
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {_os_error_text(err)}") from err

    def read_bytes(self, rel: str) -> bytes:
        fd = self.open(rel)
        try:
            size = os.fstat(fd).st_size
            return os.pread(fd, size, 0)
        finally:
            os.close(fd)

    def listdir(self, rel: str) -> list[str]:
        try:
            fd = os.open(rel, os.O_RDONLY | os.O_DIRECTORY, dir_fd=self.fd)
        except FileNotFoundError:
            return []
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {_os_error_text(err)}") from err
        try:
            return os.listdir(fd)  # (which opens one more descriptor of its own)
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {_os_error_text(err)}") from err
        finally:
            os.close(fd)

    def __del__(self) -> None:
        try:
            if _shared_pool is not None:
                _shared_pool.forget(self)
            os.close(self.fd)
        except Exception:
            pass


def _file_budget() -> int:
    """How many shard files the process's pool keeps open: a quarter of its soft limit on open files.

    A training store of AV2's size has tens of thousands of shard files and a random epoch touches all
    of them; holding one descriptor per file ran out of descriptors at Linux's usual soft limit of 1,024
    ("Too many open files") after a few thousand scenes. Where the hard limit allows, the soft limit is
    first raised towards it (up to 65,536), as large-file readers do, so that big stores rarely reopen.
    """
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        want = 65536 if hard == resource.RLIM_INFINITY else min(hard, 65536)
        if soft != resource.RLIM_INFINITY and soft < want:
            try:
                resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
                soft = want
            except (ValueError, OSError):
                pass
    except ImportError:  # not a POSIX system
        return 128
    if soft == resource.RLIM_INFINITY:
        soft = 65536
    return max(16, int(soft) // 4)


class OpenFiles:
    """Shard files open for reading, at most `limit` of them; the oldest is closed first and opened again
    (through its store folder's descriptor) when it is next needed.

    The limit on open files is the process's, so one pool serves every store a process reads
    (`shared_open_files`): a dataset imported in shards opens one store per shard. A reader keeps the
    descriptors it was given in a dict of its own, so that a hit costs one dict lookup; the pool takes a
    descriptor out of that dict when it closes the file. A store folder's end closes its files (`forget`).
    (A forked process, a DataLoader worker, keeps using its copies of the descriptors: pread has no file
    position to share, and closing a copy leaves the parent's file open.)
    """

    def __init__(self, limit: int | None = None) -> None:
        self.limit = _file_budget() if limit is None else max(1, limit)
        self.opened = 0  # files opened over the pool's life (a benchmark's and a test's figure)
        self._entries: OrderedDict[tuple[int, str], tuple[int, dict[int, int], int]] = OrderedDict()
        # held from taking a descriptor to the end of its read: a thread that opened a file meanwhile
        # could close it, and its number could already name another file
        self.lock = threading.RLock()

    def open(self, root: StoreDir, rel: str, owner: dict[int, int], slot: int) -> int:
        """Open the file `rel` of the store at `root` and put its descriptor in owner[slot], from where the
        pool removes it when it closes the file (FileNotFoundError if the file is not there). Call it with
        `lock` held, and keep holding it while the descriptor is used."""
        key = (id(root), rel)
        if key in self._entries:  # a reader made again for the same array (after a fork) replaces the old
            self._close(key)
        while len(self._entries) >= self.limit:
            self._close(next(iter(self._entries)))
        fd = root.open(rel)
        self.opened += 1
        self._entries[key] = (fd, owner, slot)
        owner[slot] = fd
        return fd

    def _close(self, key: tuple[int, str]) -> None:
        fd, owner, slot = self._entries.pop(key)
        owner.pop(slot, None)
        os.close(fd)

    def forget(self, root: StoreDir) -> None:
        """Close the files of a store folder that is going away (before its id can be reused)."""
        with self.lock:
            for key in [key for key in self._entries if key[0] == id(root)]:
                self._close(key)

    def __len__(self) -> int:
        return len(self._entries)

    def close(self) -> None:
        with self.lock:
            while self._entries:
                self._close(next(iter(self._entries)))

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


_shared_pool: OpenFiles | None = None


def shared_open_files() -> OpenFiles:
    """The process's pool of open shard files (made on first use: it reads the limit on open files)."""
    global _shared_pool
    if _shared_pool is None:
        _shared_pool = OpenFiles()
    return _shared_pool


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
    """Rows of one zarr v3 1-D array, decoding sharded blosc chunks directly with an LRU cache."""

    def __init__(self, root: StoreDir, rel: str, cache: ChunkCache, files: OpenFiles | None = None) -> None:
        try:
            meta = json.loads(root.read_bytes(f"{rel}/zarr.json"))
        except FileNotFoundError as err:
            raise StoreError(f"{root.path}: array {rel} is missing (or the store was replaced while open)") from err
        array_dir = Path(root.path) / rel
        self.root, self.rel = root, rel
        self.dir = array_dir
        self.length = int(meta["shape"][0])
        self.dtype = _zarr_dtype(meta["data_type"])
        codecs = meta["codecs"]
        if len(codecs) != 1 or codecs[0]["name"] != "sharding_indexed":
            raise StoreError(f"{array_dir}: unsupported codec layout {codecs}")
        conf = codecs[0]["configuration"]
        self.chunk = int(conf["chunk_shape"][0])
        self.shard = int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])
        self.per_shard = self.shard // self.chunk
        inner = conf["codecs"]
        if inner[0]["name"] != "bytes" or conf.get("index_location", "end") != "end":
            raise StoreError(f"{array_dir}: unsupported inner codecs {inner}")
        self.compressed = any(c["name"] == "blosc" for c in inner)
        self.fill = meta.get("fill_value", 0)
        self.cache = cache
        self._indexes: dict[int, bytes] = {}
        sep = meta.get("chunk_key_encoding", {}).get("configuration", {}).get("separator", "/")
        prefix = f"{rel}/c" + ("/" if sep == "/" else ".")
        self._key = lambda i: prefix + str(i)
        self.files = shared_open_files() if files is None else files
        self._fds: dict[int, int] = {}  # shard -> open descriptor, while the pool keeps the file open
        self._check_claimed_length()

    def _check_claimed_length(self) -> None:
        """Refuse metadata that claims more rows than the shard files can hold, before allocating."""
        if self.length == 0:
            return
        present = [int(name) for name in self.root.listdir(f"{self.rel}/c") if name.isdigit()]
        capacity = (max(present) + 1) * self.shard if present else 0
        if self.length > capacity:
            raise StoreError(
                f"{self.dir}: metadata claims {self.length:,} rows but the data files hold at most {capacity:,}"
            )

    def _fd(self, shard: int) -> int:
        fd = self._fds.get(shard)
        if fd is not None:
            return fd
        try:
            return self.files.open(self.root, self._key(shard), self._fds, shard)
        except FileNotFoundError as err:
            # our writer writes every shard of an array, so a missing one is damage (or the store
            # was replaced and the old folder deleted under this reader), never "all fill values"
            raise StoreError(
                f"{self.dir}: shard {shard} is missing (store damaged, or replaced while open: reopen it)"
            ) from err

    # the two byte reads, apart so that a reader of another medium (objstore.RemoteChunkReader) swaps them
    def _tail(self, shard: int, size: int) -> tuple[int, bytes]:
        """(file size, its last `size` bytes) of a shard file."""
        with self.files.lock:
            fd = self._fd(shard)
            end = os.fstat(fd).st_size
            return end, (os.pread(fd, size, end - size) if end >= size else b"")

    def _read_at(self, shard: int, offset: int, nbytes: int) -> bytes:
        with self.files.lock:  # no other thread may close the descriptor between the two
            return os.pread(self._fd(shard), nbytes, offset)

    def _shard_index(self, shard: int) -> bytes:
        """The shard's index: (offset, nbytes) as little-endian uint64 pairs, one per chunk.

        Kept as the raw bytes (16 per chunk) and unpacked per decode: as lists of Python ints it took
        ~150 bytes per chunk, ~0.5 GB per process for an AV2-sized store read in random order."""
        idx = self._indexes.get(shard)
        if idx is None:
            size = self.per_shard * 16 + 4  # (offset, nbytes) uint64 pairs + crc32c
            end, raw = self._tail(shard, size)
            if len(raw) != size:
                raise StoreError(f"{self._key(shard)}: shard file is truncated")
            idx = raw[:-4]
            self._indexes[shard] = idx
        return idx

    def _chunk(self, k: int) -> np.ndarray:
        key = (id(self), k)
        hit = self.cache.get(key)
        if hit is not None:
            return hit
        shard, within = divmod(k, self.per_shard)
        offset, nbytes = _unpack_pair(self._shard_index(shard), 16 * within)
        if offset == _MISSING:
            out = np.full(self.chunk, self.fill, dtype=self.dtype)
        else:
            raw = self._read_at(shard, offset, nbytes)
            if len(raw) != nbytes:
                raise StoreError(f"{self._key(shard)}: shard file is truncated")
            if self.compressed:
                raw = blosc.decompress(raw)
            out = np.frombuffer(raw, dtype=self.dtype)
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


class ZarrReader:
    """Fallback for remote stores: zarr-python's own API."""

    def __init__(self, array) -> None:
        self.array = array
        self.length = int(array.shape[0])
        self.dtype = array.dtype

    def read(self, start: int, stop: int) -> np.ndarray:
        if start < 0 or stop > self.length or start > stop:
            raise StoreError(f"rows {start}:{stop} outside the array of {self.length} rows")
        return np.asarray(self.array[start:stop])

    def take(self, rows: np.ndarray) -> np.ndarray:
        return np.asarray(self.array.get_coordinate_selection(np.asarray(rows, dtype=np.int64)))

    def read_ranges(self, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
        return self.take(gather_ranges(starts, counts))


def _zarr_dtype(name: str) -> np.dtype:
    return np.dtype({"bool": "bool"}.get(name, name))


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


class ScenarioStore:
    """A schema-v1 store opened for reading. Scenes by index, tables as Arrow / polars.

    One object per thread: its chunk cache is not locked. Objects of one process share its pool of open
    shard files (`shared_open_files`), which is safe across threads.
    """

    def __init__(
        self, path: str | os.PathLike, cache_bytes: int = 256 << 20, max_open_files: int | None = None
    ) -> None:
        """`max_open_files`: a pool of open shard files of its own for this store, of that size; by default
        the store shares the process's pool (a quarter of its limit on open files, see `OpenFiles`)."""
        self.path = str(path) if is_url(path) else str(Path(path).absolute())
        self._cache = ChunkCache(cache_bytes)
        self._max_open_files = max_open_files
        self._readers: dict[str, Any] = {}
        self._absent: dict[str, bool] = {}
        self._num_rows: dict[str, int] = {}
        self._pid = os.getpid()
        self._open()

    def _open(self) -> None:
        where = self.path
        self._local = not is_url(where)
        if self._local:
            self._dir = StoreDir(where)
            # a pool of its own only when asked for a limit; otherwise the process's one
            self._files = shared_open_files() if self._max_open_files is None else OpenFiles(self._max_open_files)
            try:
                meta = json.loads(self._dir.read_bytes("zarr.json"))
            except FileNotFoundError as err:
                raise StoreError(f"{where}: no scenario store here (missing zarr.json)") from err
            except ValueError as err:
                raise StoreError(f"{where}: zarr.json is not valid JSON ({err})") from err
            if not isinstance(meta, dict) or meta.get("zarr_format") != 3 or meta.get("node_type") != "group":
                raise StoreError(f"{where}: not a zarr v3 group")
            attrs = dict(meta.get("attributes") or {})
        else:
            from emp_data.objstore import RemoteDir

            self._dir = RemoteDir(where)
            try:
                meta = json.loads(self._dir.read_bytes("zarr.json"))
            except FileNotFoundError as err:
                raise StoreError(f"{where}: no scenario store here (missing zarr.json)") from err
            except ValueError as err:
                raise StoreError(f"{where}: zarr.json is not valid JSON ({err})") from err
            if not isinstance(meta, dict) or meta.get("zarr_format") != 3 or meta.get("node_type") != "group":
                raise StoreError(f"{where}: not a zarr v3 group")
            attrs = dict(meta.get("attributes") or {})
        check_schema_version(attrs, where)
        self.attrs: dict[str, Any] = attrs
        self.scene_table = self._read_table_full("scenes")
        self._check_ranges()

    def _reader(self, path: str):
        if os.getpid() != self._pid:  # forked into a DataLoader worker: own file handles and cache
            self._pid = os.getpid()
            self._readers = {}
            self._cache = ChunkCache(self._cache.max_bytes)
        r = self._readers.get(path)
        if r is None:
            try:
                if self._local:
                    r = ChunkReader(self._dir, path, self._cache, self._files)
                else:
                    from emp_data.objstore import RemoteChunkReader

                    r = RemoteChunkReader(self._dir, path, self._cache)
            except (OSError, KeyError, ValueError) as err:
                raise StoreError(f"{self.path}: array {path} is missing or unreadable: {err}") from err
            # (setdefault: of two threads making the same reader, both use the first; a second one that
            # was used and dropped could hand its id, and so its cached chunks, to another column's reader)
            r = self._readers.setdefault(path, r)
        return r

    def num_rows(self, table: str) -> int:
        n = self._num_rows.get(table)
        if n is None:
            n = self._num_rows[table] = self._count_rows(table)
        return n

    def _count_rows(self, table: str) -> int:
        first_name, first = next(iter(TABLES[table].items()))
        if first.is_string:
            return self._reader(f"{table}/{first_name}/offsets").length - 1
        return self._reader(f"{table}/{first_name}").length

    def _check_ranges(self) -> None:
        """Refuse a store whose ranges point outside its tables before anything is allocated for them."""
        from emp_data.columnar import REFERENCES

        counts = {t: self.num_rows(t) for t in ("agents", "timestamps", "lanes", "polygons")}
        s = self.scene_table
        count_col = {"agent_start": "agent_count", "lane_start": "lane_count", "polygon_start": "polygon_count"}
        for (table, col), target in REFERENCES.items():
            if table != "scenes":
                continue
            start = s[col].astype(np.int64)
            n = s[count_col[col]].astype(np.int64) if col in count_col else s["num_steps"].astype(np.int64)
            bad = (start < 0) | (n < 0) | (start + n > counts[target])
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise StoreError(
                    f"{self.path}: scene {i} ({s['scene_id'][i]}) claims {target} rows "
                    f"{int(start[i])}..{int(start[i] + n[i])} but the table has {counts[target]}"
                )

    def __len__(self) -> int:
        return len(self.scene_table["scene_id"])

    def __repr__(self) -> str:
        return f"ScenarioStore({self.path!r}, scenes={len(self)})"

    # --- columns ------------------------------------------------------------------------------
    def _absent_summary(self, table: str, column: str) -> bool:
        """A summary column added after this store's schema version, so not on disk (read as NaN). A
        store of that version or newer without it is damaged, and reading it raises."""
        added = ADDED_SUMMARIES.get((table, column))
        if added is None:
            return False
        key = f"{table}/{column}"
        if key not in self._absent:
            def version(v: str) -> tuple[int, ...]:
                return tuple(int(p) for p in str(v).split(".") if p.isdigit())

            self._absent[key] = version(self.attrs.get("schema_version", "")) < version(added)
        return self._absent[key]

    def column(self, table: str, column: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
        col = TABLES[table][column]
        n = self.num_rows(table)
        start = 0 if start is None else start
        stop = n if stop is None else stop
        if self._absent_summary(table, column):
            return np.full(stop - start, np.nan, dtype=col.dtype)
        if col.is_string:
            offsets = self._reader(f"{table}/{column}/offsets").read(start, stop + 1)
            data = self._reader(f"{table}/{column}/data").read(int(offsets[0]), int(offsets[-1]))
            return decode_strings(data, offsets)
        return self._reader(f"{table}/{column}").read(start, stop)

    def arrow_column(self, table: str, column: str, start: int | None = None, stop: int | None = None):
        col = TABLES[table][column]
        n = self.num_rows(table)
        start = 0 if start is None else start
        stop = n if stop is None else stop
        if self._absent_summary(table, column):
            return pa.array(np.full(stop - start, np.nan, dtype=col.dtype))
        if col.is_string:
            offsets = self._reader(f"{table}/{column}/offsets").read(start, stop + 1)
            data = self._reader(f"{table}/{column}/data").read(int(offsets[0]), int(offsets[-1]))
            return strings_to_arrow(data, offsets)
        return pa.array(self._reader(f"{table}/{column}").read(start, stop))

    def _read_table_full(self, table: str) -> Columns:
        return {name: self.column(table, name) for name in TABLES[table]}

    def table(
        self, name: str, columns: Sequence[str] | None = None, start: int | None = None, stop: int | None = None
    ) -> pa.Table:
        cols = list(columns) if columns is not None else list(TABLES[name])
        return pa.table({c: self.arrow_column(name, c, start, stop) for c in cols})

    def iter_record_batches(
        self, name: str, columns: Sequence[str] | None = None, rows_per_batch: int = 1 << 20
    ) -> Iterator[pa.RecordBatch]:
        """A table in chunks, so a consumer (duckdb) never needs it whole in memory."""
        n = self.num_rows(name)
        for start in range(0, max(n, 1), rows_per_batch):
            t = self.table(name, columns, start, min(start + rows_per_batch, n))
            yield from t.to_batches()

    def polars(self, name: str, columns: Sequence[str] | None = None) -> pl.DataFrame:
        import polars as pl  # (imported here: 0.13 s that most commands opening a store never need)

        return pl.from_arrow(self.table(name, columns))

    # --- scenes -------------------------------------------------------------------------------
    def __getitem__(self, i: int) -> Scene:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"scene {i} out of range for a store of {n} scenes")
        return self._read_scene(int(i))

    def scenes(self, indices: Sequence[int]) -> list[Scene]:
        """Several scenes in one pass: each column decodes each chunk it needs once for the whole batch."""
        idx = np.asarray(indices, dtype=np.int64)
        n = len(self)
        if len(idx) and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"scene index out of range for a store of {n} scenes")
        idx = np.where(idx < 0, idx + n, idx)
        if len(idx) == 0:
            return []
        s = self.scene_table
        a_start, a_count = s["agent_start"][idx].astype(np.int64), s["agent_count"][idx].astype(np.int64)
        agents = self._read_ranges("agents", a_start, a_count)
        a_off = _offsets(a_count)
        st_start = agents["state_start"].astype(np.int64)
        st_count = agents["step_count"].astype(np.int64)
        # each scene's states are one contiguous block (checked by _check_block)
        first_agent = a_off[:-1]
        has = a_count > 0
        blk_start = np.zeros(len(idx), np.int64)
        blk_start[has] = st_start[first_agent[has]]
        blk_end = blk_start.copy()
        blk_end[has] = st_start[a_off[1:][has] - 1] + st_count[a_off[1:][has] - 1]
        expected = np.repeat(blk_start, a_count) + (
            _offsets(st_count)[:-1] - np.repeat(_offsets(st_count)[:-1][first_agent] if len(st_count) else
                                                 np.zeros(len(idx), np.int64), a_count)
        )
        if len(st_start) and (st_start != expected).any():
            bad = int(np.repeat(idx, a_count)[np.flatnonzero(st_start != expected)[0]])
            raise StoreError(f"{self.path}: scene {bad} has agent state ranges that are not contiguous")
        states = self._read_ranges("states", blk_start, blk_end - blk_start)
        s_off = _offsets(blk_end - blk_start)
        t_start, t_count = s["step_start"][idx].astype(np.int64), s["num_steps"][idx].astype(np.int64)
        times = self._reader("timestamps/timestamp_ns").read_ranges(t_start, t_count)
        t_off = _offsets(t_count)
        maps = self._read_maps(idx)
        out = []
        for k, i in enumerate(idx):
            ag = {name: col[a_off[k] : a_off[k + 1]] for name, col in agents.items()}
            ag["state_start"] = ag["state_start"].astype(np.int64) - blk_start[k]
            out.append(
                Scene(
                    scene_id=str(s["scene_id"][i]),
                    num_steps=int(t_count[k]),
                    hz=float(s["hz"][i]),
                    agents=ag,
                    states={name: col[s_off[k] : s_off[k + 1]] for name, col in states.items()},
                    timestamps_ns=times[t_off[k] : t_off[k + 1]],
                    map=maps[self._map_key(i)],
                    log_id=str(s["log_id"][i]),
                    city=str(s["city"][i]),
                    split=str(s["split"][i]),
                    current_step=int(s["current_step"][i]),
                    focal_agent=int(s["focal_agent"][i]),
                    has_future=bool(s["has_future"][i]),
                    origin=(float(s["origin_x"][i]), float(s["origin_y"][i]), float(s["origin_heading"][i])),
                )
            )
        return out

    def _read_ranges(self, table: str, starts: np.ndarray, counts: np.ndarray) -> Columns:
        return self.read_columns(table, list(TABLES[table]), starts, counts)

    def read_columns(self, table: str, columns: Sequence[str], starts: np.ndarray, counts: np.ndarray) -> Columns:
        """Several columns of one table for many row ranges, each concatenated: `read_ranges` per column,
        with the chunk arithmetic done once for all of them."""
        out: Columns = {}
        plans: dict[tuple[int, int], RangePlan] = {}  # one per chunk size: shared by the table's columns
        if not self._local:  # on an object store: every column's chunks in one batch of requests first
            self._prefetch_columns(table, columns, starts, counts, plans)
        for name in columns:
            col = TABLES[table][name]
            if col.is_string:
                out[name] = self._read_string_ranges(f"{table}/{name}", starts, counts)
                continue
            reader = self._reader(f"{table}/{name}")
            if not isinstance(reader, ChunkReader):
                out[name] = reader.read_ranges(starts, counts)
                continue
            key = (reader.chunk, reader.length)
            if key not in plans:
                plans[key] = RangePlan(reader.chunk, reader.length, starts, counts, reader.dir)
            out[name] = reader.read_plan(plans[key])
        return out

    def _prefetch_columns(self, table, columns, starts, counts, plans) -> None:
        from emp_data.objstore import prefetch

        wants = []
        for name in columns:
            if TABLES[table][name].is_string:
                continue
            reader = self._reader(f"{table}/{name}")
            key = (reader.chunk, reader.length)
            if key not in plans:
                plans[key] = RangePlan(reader.chunk, reader.length, starts, counts, reader.dir)
            wants.append((reader, plans[key].needed))
        prefetch(wants)

    def read_ranges(self, table: str, column: str, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """Rows [start, start + count) of one column for many ranges, concatenated; one pass over chunks.

        The fast path for loaders that need only some columns of many scenes (strings: object array).
        """
        col = TABLES[table][column]
        if col.is_string:
            return self._read_string_ranges(f"{table}/{column}", np.asarray(starts), np.asarray(counts))
        return self._reader(f"{table}/{column}").read_ranges(np.asarray(starts), np.asarray(counts))

    def _read_string_ranges(self, path: str, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """Strings of many row ranges: one offsets read and one contiguous byte block per range."""
        counts = np.asarray(counts, dtype=np.int64)
        keep = counts > 0
        starts, counts = np.asarray(starts, dtype=np.int64)[keep], counts[keep]
        if len(counts) == 0:
            return np.empty(0, dtype=object)
        off = self._reader(f"{path}/offsets").read_ranges(starts, counts + 1).astype(np.int64)
        pos = _offsets(counts + 1)
        first, last = off[pos[:-1]], off[pos[1:] - 1]
        data = self._reader(f"{path}/data").read_ranges(first, last - first)
        data_off = _offsets(last - first)
        rel = off - np.repeat(first, counts + 1) + np.repeat(data_off[:-1], counts + 1)
        boundary = np.zeros(len(off), bool)
        boundary[pos[1:-1]] = True  # each later range's leading offset repeats the previous range's end
        return decode_strings(data, rel[~boundary])

    def _map_key(self, i: int) -> tuple[int, int, int, int]:
        """What identifies scene i's map: its lane and polygon ranges. The counts belong to it: a scene
        without lanes or polygons has an empty map that starts where the next map starts."""
        s = self.scene_table
        return (int(s["lane_start"][i]), int(s["lane_count"][i]), int(s["polygon_start"][i]),
                int(s["polygon_count"][i]))

    def _read_maps(self, idx: np.ndarray) -> dict[tuple[int, int, int, int], MapData]:
        """The distinct maps of a batch of scenes, every map table read in one ranged pass."""
        s = self.scene_table
        keys = np.stack([s["lane_start"][idx], s["lane_count"][idx], s["polygon_start"][idx],
                         s["polygon_count"][idx]], axis=1).astype(np.int64)
        keys, first = np.unique(keys, axis=0, return_index=True)
        scene_rows = idx[first]
        l0, nl = s["lane_start"][scene_rows].astype(np.int64), s["lane_count"][scene_rows].astype(np.int64)
        p0, npoly = s["polygon_start"][scene_rows].astype(np.int64), s["polygon_count"][scene_rows].astype(np.int64)
        lanes = self._read_ranges("lanes", l0, nl)
        polys = self._read_ranges("polygons", p0, npoly)
        lane_off, poly_off = _offsets(nl), _offsets(npoly)
        pt_lo, pt_hi = self._spans(lanes, ("centerline", "left", "right"), lane_off)
        lk_lo, lk_hi = self._spans(lanes, ("link",), lane_off)
        pp_lo, pp_hi = self._spans(polys, ("point",), poly_off)
        points = self._read_ranges("lane_points", pt_lo, pt_hi - pt_lo)
        links = self._read_ranges("lane_links", lk_lo, lk_hi - lk_lo)
        ppoints = self._read_ranges("polygon_points", pp_lo, pp_hi - pp_lo)
        pt_off, lk_off, pp_off = _offsets(pt_hi - pt_lo), _offsets(lk_hi - lk_lo), _offsets(pp_hi - pp_lo)
        out: dict[tuple[int, int], MapData] = {}
        for m in range(len(keys)):
            def cut(cols: Columns, off: np.ndarray, m=m) -> Columns:
                return {name: col[off[m] : off[m + 1]] for name, col in cols.items()}

            base = {"lanes": int(l0[m]), "polygons": int(p0[m]), "lane_points": int(pt_lo[m]),
                    "lane_links": int(lk_lo[m]), "polygon_points": int(pp_lo[m])}
            tables = {"lanes": cut(lanes, lane_off), "polygons": cut(polys, poly_off),
                      "lane_points": cut(points, pt_off), "lane_links": cut(links, lk_off),
                      "polygon_points": cut(ppoints, pp_off)}
            out[tuple(int(v) for v in keys[m])] = build_map(tables, base)
        return out

    @staticmethod
    def _spans(rows: Columns, prefixes: tuple[str, ...], row_off: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per group of rows (a map), the [lo, hi) block of the child table their ranges cover."""
        n_groups = len(row_off) - 1
        lo = np.full(n_groups, np.iinfo(np.int64).max)
        hi = np.zeros(n_groups, np.int64)
        group = np.repeat(np.arange(n_groups), np.diff(row_off))
        for p in prefixes:
            st = rows[f"{p}_start"].astype(np.int64)
            en = st + rows[f"{p}_count"].astype(np.int64)
            keep = en > st
            np.minimum.at(lo, group[keep], st[keep])
            np.maximum.at(hi, group[keep], en[keep])
        empty = hi == 0
        lo[empty] = 0
        return lo, hi

    def iter_scenes(self, batch_size: int = 256) -> Iterator[Scene]:
        maps: dict[tuple[int, int], MapData] = {}
        for start in range(0, len(self), batch_size):
            for i in range(start, min(start + batch_size, len(self))):
                yield self._read_scene(i, maps)
            if len(maps) > 64:
                maps.clear()

    def _rows(self, table: str, start: int, stop: int) -> Columns:
        return {name: self.column(table, name, start, stop) for name in TABLES[table]}

    def _read_scene(self, i: int, maps: dict | None = None) -> Scene:
        s = self.scene_table
        a0, na = int(s["agent_start"][i]), int(s["agent_count"][i])
        agents = self._rows("agents", a0, a0 + na)
        starts = agents["state_start"].astype(np.int64)
        counts = agents["step_count"].astype(np.int64)
        s0 = int(starts[0]) if na else 0
        s1 = int(starts[-1] + counts[-1]) if na else 0
        n_states = self.num_rows("states")
        if na and (s0 < 0 or s1 > n_states or (np.diff(starts) != counts[:-1]).any()):
            raise StoreError(f"{self.path}: scene {i} has agent state ranges that are not contiguous/in range")
        states = self._rows("states", s0, s1)
        agents["state_start"] = starts - s0
        t0, nt = int(s["step_start"][i]), int(s["num_steps"][i])
        timestamps = self.column("timestamps", "timestamp_ns", t0, t0 + nt)
        map_key = self._map_key(i)
        m = maps.get(map_key) if maps is not None else None
        if m is None:
            m = self._read_map(i)
            if maps is not None:
                maps[map_key] = m
        return Scene(
            scene_id=str(s["scene_id"][i]),
            num_steps=nt,
            hz=float(s["hz"][i]),
            agents=agents,
            states=states,
            timestamps_ns=timestamps,
            map=m,
            log_id=str(s["log_id"][i]),
            city=str(s["city"][i]),
            split=str(s["split"][i]),
            current_step=int(s["current_step"][i]),
            focal_agent=int(s["focal_agent"][i]),
            has_future=bool(s["has_future"][i]),
            origin=(float(s["origin_x"][i]), float(s["origin_y"][i]), float(s["origin_heading"][i])),
        )

    def _read_map(self, i: int) -> MapData:
        s = self.scene_table
        l0, nl = int(s["lane_start"][i]), int(s["lane_count"][i])
        p0, npoly = int(s["polygon_start"][i]), int(s["polygon_count"][i])
        lanes = self._rows("lanes", l0, l0 + nl)
        polygons = self._rows("polygons", p0, p0 + npoly)
        base = {"lanes": l0, "polygons": p0}
        tables: dict[str, Columns] = {"lanes": lanes, "polygons": polygons}
        lane_polylines = ("centerline", "left", "right")
        base["lane_points"], tables["lane_points"] = self._span(lanes, lane_polylines, "lane_points")
        base["lane_links"], tables["lane_links"] = self._span(lanes, ("link",), "lane_links")
        base["polygon_points"], tables["polygon_points"] = self._span(polygons, ("point",), "polygon_points")
        for t in MAP_TABLES:
            base.setdefault(t, 0)
        return build_map(tables, base)

    def _span(self, rows: Columns, prefixes: tuple[str, ...], table: str) -> tuple[int, Columns]:
        """The contiguous block of `table` that the rows' (prefix_start, prefix_count) ranges cover."""
        starts = np.concatenate([rows[f"{p}_start"].astype(np.int64) for p in prefixes])
        ends = starts + np.concatenate([rows[f"{p}_count"].astype(np.int64) for p in prefixes])
        nonempty = ends > starts
        if not nonempty.any():
            return 0, {name: self.column(table, name, 0, 0) for name in TABLES[table]}
        lo, hi = int(starts[nonempty].min()), int(ends[nonempty].max())
        if hi - lo > 4 * int((ends - starts).sum()) + 1024:
            # Ranges far apart (a hand-edited store): gather exactly the rows needed
            rows_needed = gather_ranges(starts[nonempty], (ends - starts)[nonempty])
            raise StoreError(f"{self.path}: map rows of {table} are scattered ({len(rows_needed)} rows)")
        return lo, {name: self.column(table, name, lo, hi) for name in TABLES[table]}

    # --- info ---------------------------------------------------------------------------------
    def size_on_disk(self) -> int:
        if is_url(self.path):
            return -1
        return sum(f.stat().st_size for f in Path(self.path).rglob("*") if f.is_file())

    def code_table(self, name: str) -> dict[str, int]:
        return dict(self.attrs.get("code_tables", {}).get(name, {}))


def _offsets(counts: np.ndarray) -> np.ndarray:
    out = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def _has_root(path: str) -> bool:
    return not is_url(path) and (Path(path) / "zarr.json").is_file()


def open_store(path_or_name: str | os.PathLike) -> ScenarioStore:
    """Open a store by path, fsspec URL, or registered dataset name (several shards read as one)."""
    from emp_data.registry import resolve_paths

    paths = resolve_paths(str(path_or_name))
    if len(paths) == 1:
        from emp_data.manifest import has_manifest

        if not _has_root(paths[0]) and has_manifest(paths[0]):  # a dataset of many shards, committed as one
            from emp_data.manifest import ManifestStore

            return ManifestStore(paths[0])
        return ScenarioStore(paths[0])
    from emp_data.multistore import MultiStore

    return MultiStore([ScenarioStore(p) for p in paths])


__all__ = ["StoreWriter", "ScenarioStore", "open_store", "default_attrs"]
