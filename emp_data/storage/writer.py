"""StoreWriter: the atomic, resumable writer of a scenario store.

`StoreWriter` appends scenes into numbered *parts* inside a hidden partial folder next to the final
path (``.<name>.partial/``). Each array of a part is cut on the final store's chunk grid and its whole
chunks are encoded as the store will hold them (`_chunked_entries`); the commit copies them into the shard
files and encodes only the chunks that straddle two parts, and the content hash is taken as the parts are
written, so every value is compressed once. A part is written to a temporary file and renamed, so after
a crash the folder holds only whole parts: re-running with ``resume=True`` keeps them and reports how
many scenes are durable. `commit()` streams the parts into the zarr group in one pass (the bytes do not
depend on how the work was split or interrupted), and renames the group into place. A lock (in a lock
folder under EMP_HOME, removed when the writer ends) keeps two writers off the same path.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
import tempfile
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numcodecs import blosc

from emp_data.columnar import MAP_TABLES, REFERENCES, concat_columns, flatten_scenes
from emp_data.errors import StoreError
from emp_data.registry import emp_home
from emp_data.scene import MapData, Scene
from emp_data.schema import CHUNKS_PER_SHARD, REQUIRED_ATTRS, SCHEMA_NAME, SCHEMA_VERSION, TABLES
from emp_data.storage.codec import (
    BLOSC,
    COMPRESSORS,
    array_codec,
    chunk_for,
    decode_chunk,
    encode_chunk,
    expected_dtypes,
    parse_meta,
    shard_bytes,
    store_arrays,
    zarr_compressors,
)
from emp_data.storage.reader import ScenarioStore, is_url
from emp_data.strings import encode_strings

PART_SCENES = 512  # scenes per part file: the unit of resume
PART_STATES = 4_000_000  # ... or fewer scenes when they are long (fleet logs): parts stay ~100 MB


def partial_dir(final: Path) -> Path:
    return final.parent / f".{final.name}.partial"


def lock_path(final: Path) -> Path:
    """Where the writer of `final` keeps its lock: a folder of locks under EMP_HOME, so that no lock file
    is left beside a store (the name is a hash of the store's real path, so two spellings of one path
    share a lock). Where EMP_HOME cannot be written, the system's temporary folder serves."""
    key = hashlib.blake2b(os.path.realpath(final).encode(), digest_size=12).hexdigest()
    for base in (emp_home() / "locks", Path(tempfile.gettempdir()) / f"emp-locks-{os.getuid()}"):
        try:
            base.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(base, os.W_OK):
            return base / f"{final.name[:64]}-{key}.lock"
    raise StoreError(f"{final}: no folder for the writer's lock ({emp_home() / 'locks'} cannot be created)")


def default_attrs() -> dict[str, Any]:
    from emp_data.schema import CODE_TABLES

    return {
        "schema": SCHEMA_NAME,
        "schema_version": SCHEMA_VERSION,
        "units": {"length": "m", "angle": "rad", "time": "s", "speed": "m/s"},
        "code_tables": CODE_TABLES,
    }


class StoreWriter:
    """Append scenes, then `commit()`; see the module doc for the crash and resume guarantees.

    A store at a URL (s3://bucket/prefix, any fsspec URL) is written in a local staging folder
    (`staging_for`, the same one on every run, so --resume works) and uploaded by the commit, its root
    zarr.json last (`emp_data.objstore.upload_store`): readers see no store there until it is whole."""

    def __init__(
        self, path: str | os.PathLike, attrs: dict[str, Any], *, overwrite: bool = False, resume: bool = False
    ) -> None:
        self.url = str(path).rstrip("/") if is_url(path) else None
        if self.url is not None:
            from emp_data.objstore import exists_store

            if exists_store(self.url) and not overwrite:
                raise StoreError(f"{self.url}: already exists (pass --overwrite to replace it)")
            path, overwrite = staging_for(self.url), True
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
        self.partial = partial_dir(self.final)
        self.parts_dir = self.partial / "parts"
        self._config_file = self.partial / "writer.json"
        self._pending: list[Scene | FlatBlock] = []
        self._pending_scenes = 0
        self._pending_states = 0
        self._map_rows: dict[int, tuple[int, int, int, int]] = {}
        self.base = {name: 0 for name in TABLES}
        # per array: values in the parts so far, the last string offset, and the content digest so far
        self._cursor = {path: 0 for _t, _n, path, _d in store_arrays()}
        self._offset_end = dict.fromkeys(self._cursor, 0)
        self._hashers = {path: hashlib.blake2b(path.encode(), digest_size=16) for path in self._cursor}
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
        """An exclusive flock on the lock file. The file is removed on release (no litter), so after
        locking we check that the path still names the file we locked: a writer that released between
        our open and our lock removed it, and we try again on the new file."""
        lock = lock_path(self.final)
        for _attempt in range(100):
            try:
                f = open(lock, "a+")  # noqa: SIM115 - held open for the writer's lifetime
            except OSError as err:
                raise StoreError(f"{self.final}: cannot write here: {err.strerror or err}") from err
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                f.close()
                raise StoreError(f"{self.final}: another process is writing this store (lock {lock})") from err
            try:
                same = os.stat(lock).st_ino == os.fstat(f.fileno()).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._lock_name = lock
                return f
            f.close()
        raise StoreError(f"{self.final}: could not take the writer's lock {lock}")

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
                chunked = _LAYOUT in z.files
                for table in TABLES:
                    first = next(iter(TABLES[table]))
                    key = f"{table}/{first}/offsets" if TABLES[table][first].is_string else f"{table}/{first}"
                    if chunked:
                        n = int(z["_rows"][list(TABLES).index(table)])
                    else:
                        n = part_length(z, key, part) - (1 if TABLES[table][first].is_string else 0)
                    self.base[table] += n
                # the digests and grid positions go on from the parts' values (read back: a resume only)
                for _t, _n, path, dtype in store_arrays():
                    values = read_part_array(z, path, dtype, part)
                    self._advance(path, values if chunked else self._final_values(path, values))
            self._parts += 1

    def _final_values(self, path: str, values: np.ndarray) -> np.ndarray:
        """A part's values of one array as the store holds them after the parts so far: a part's string
        offsets start at 0 with n+1 entries, the store's are one chain."""
        if path.endswith("/offsets") and self._cursor[path]:
            return values[1:] + self._offset_end[path]
        return values

    def _advance(self, path: str, values: np.ndarray) -> None:
        values = np.ascontiguousarray(values)
        self._hashers[path].update(values.data)
        self._cursor[path] += len(values)
        if path.endswith("/offsets") and len(values):
            self._offset_end[path] = int(values[-1])

    @property
    def scenes_written(self) -> int:
        """Scenes durably written (whole parts) plus those buffered in this process."""
        return self.base["scenes"] + self._pending_scenes

    # --- writing ------------------------------------------------------------------------------
    def append(self, scenes: Sequence[Scene | FlatBlock]) -> None:
        """Buffer scenes (or blocks of scenes a worker already flattened: `flat_block`); a part is flushed
        only at an append boundary once PART_SCENES are pending.

        Append all scenes of one shared map in a single call: maps are deduplicated within a process,
        so splitting them across a crash would store the map twice after a resume.
        """
        if self._closed:
            raise StoreError(f"{self.final}: writer already closed")
        self._pending.extend(scenes)
        self._pending_scenes += sum(s.num_scenes if isinstance(s, FlatBlock) else 1 for s in scenes)
        self._pending_states += sum(s.num_states if isinstance(s, FlatBlock) else len(s.states["valid"])
                                    for s in scenes)
        if self._pending_scenes >= PART_SCENES or self._pending_states >= PART_STATES:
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
            self._pending, self._pending_scenes, self._pending_states = [], 0, 0
            for tmp in self.parts_dir.glob("*.tmp*"):
                tmp.unlink(missing_ok=True)
            self._release()
            raise StoreError(f"{self.final}: writing failed ({err.strerror or err}); "
                             f"{self.base['scenes']} scenes already written are kept for --resume") from err

    def _write_part(self) -> None:
        known = set(self._map_rows)
        raw, rows = _raw_part(self._pending, self.base, self._map_rows)
        cname = self.attrs.get("compression", BLOSC["cname"])
        final = {path: self._final_values(path, values.astype(dtype, copy=False))
                 for (_t, _n, path, dtype), values in zip(store_arrays(), raw.values(), strict=True)}
        arrays: dict[str, np.ndarray] = {}
        for table, _n, path, _d in store_arrays():
            codec, clevel = array_codec(path, cname)
            arrays.update(_chunked_entries(path, final[path], self._cursor[path], chunk_for(table, path), codec,
                                           clevel, CHUNK_CHECKSUMS))
        arrays["_rows"] = np.array(rows, dtype=np.int64)
        arrays[_LAYOUT] = np.array([int(CHUNK_CHECKSUMS)], dtype=np.int64)
        for s in self._pending:
            if isinstance(s, FlatBlock):
                continue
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
        for path, values in final.items():  # only now: a part that failed to write counts for nothing
            self._advance(path, values)
        self._parts += 1
        self._pending, self._pending_scenes, self._pending_states = [], 0, 0

    def _parts_to_commit(self) -> tuple[list[Path], bool]:
        """The part files in store order, and whether their row references are part-relative (parts
        written by the units of a job, `emp_data.unit_parts`)."""
        return sorted(self.parts_dir.glob("part-*.npz")), False

    def commit(self, workers: int = 1) -> ScenarioStore:
        """Write the store from the parts and move it into place; `workers` processes write its arrays
        (large stores only; the bytes are the same for any number)."""
        self._flush()
        staging = self.partial / "store.zarr"
        if staging.exists():
            shutil.rmtree(staging)
        try:
            parts, relative = self._parts_to_commit()
            digests = None if relative else {path: h.digest() for path, h in self._hashers.items()}
            content_hash = _write_zarr(staging, parts, self.attrs, relative=relative, workers=workers,
                                       digests=digests)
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
        if self.url is None:
            return store
        from emp_data.objstore import upload_store

        upload_store(self.final, self.url)
        shutil.rmtree(self.final.parent, ignore_errors=True)  # the staging folder
        return ScenarioStore(self.url)

    @property
    def where(self) -> str:
        """The store's path or URL, for messages."""
        return self.url or str(self.final)

    def abort(self) -> None:
        shutil.rmtree(self.partial, ignore_errors=True)
        self._release()

    def _release(self) -> None:
        if not self._closed:
            self._closed = True
            # removed while still locked: a writer waiting on this file sees it gone and retries
            try:
                os.unlink(self._lock_name)
            except OSError:
                pass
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
            self._pending, self._pending_scenes, self._pending_states = [], 0, 0
            self._release()


def part_arrays(
    scenes: Sequence[Scene], base: dict[str, int] | None = None, map_rows: dict | None = None,
    shared_map: MapData | None = None, map_key: str = "",
) -> dict[str, np.ndarray]:
    """The arrays of one part file (keyed by zarr path) for `scenes`, after `base` rows of each table.

    Without `base` the part's row references start at 0 (a part written alone, by one unit of a job);
    its row counts are then kept under `_rows` so the commit can place it after the parts before it.
    `shared_map`: every scene uses this one map of the whole job, stored once in the job's map part
    (`map_part_arrays`), which the commit puts first; the part then holds no map rows and its scenes'
    lane and polygon references are already final; scenes with another map hold it in the part.
    `map_key` names which map part it is, where a job has several (one per log: `map_part_arrays(m,
    key)`); the commit points the references at that part."""
    relative = base is None
    if relative:
        base, map_rows = {t: 0 for t in TABLES}, {}
        if shared_map is not None:
            map_rows[id(shared_map)] = (0, shared_map.num_lanes, 0, len(shared_map.polygons["polygon_id"]))
    arrays = _encode_part(flatten_scenes(scenes, base, {} if map_rows is None else map_rows))
    if relative:
        arrays["_shared_map"] = np.array([shared_map is not None])
        arrays["_map_key"] = np.frombuffer(map_key.encode(), dtype=np.uint8)
        if shared_map is not None:  # which scenes use it (the others hold maps of their own, in this part)
            arrays["_map_refs"] = np.array([s.map is shared_map for s in scenes], dtype=bool)
    return arrays


def map_part_arrays(shared_map: MapData, key: str = "") -> dict[str, np.ndarray]:
    """A part of only the map tables of a job's shared map `key` (see `part_arrays`)."""
    parts: dict[str, list] = {t: [] for t in TABLES}
    for table in MAP_TABLES:
        parts[table].append(getattr(shared_map, table))
    arrays = _encode_part(parts)
    arrays["_shared_map"] = np.array([False])
    arrays["_map_part"] = np.frombuffer(key.encode(), dtype=np.uint8)
    return arrays


def _path_arrays(parts: dict[str, list]) -> tuple[dict[str, np.ndarray], list[int]]:
    """Every array of a part (keyed by zarr path, string columns encoded), uncompressed, and the rows of
    each table (in TABLES order)."""
    arrays: dict[str, np.ndarray] = {}
    rows = []
    for table, cols_list in parts.items():
        cols = concat_columns(cols_list, table)
        rows.append(len(cols[next(iter(TABLES[table]))]))
        for name, column in TABLES[table].items():
            if column.is_string:
                arrays[f"{table}/{name}/data"], arrays[f"{table}/{name}/offsets"] = encode_strings(cols[name])
            else:
                arrays[f"{table}/{name}"] = cols[name].astype(column.dtype, copy=False)
    return arrays, rows


def _encode_part(parts: dict[str, list]) -> dict[str, np.ndarray]:
    arrays, rows = _path_arrays(parts)
    out: dict[str, np.ndarray] = {}
    for path, values in arrays.items():
        out.update(part_entry(path, values))
    out["_rows"] = np.array(rows, dtype=np.int64)  # in TABLES order (read only for relative parts)
    return out


@dataclass
class FlatBlock:
    """Scenes flattened where they were made (a shaping worker: `flat_block`), for `StoreWriter.append`.

    `arrays` are a part's arrays (keyed by zarr path, string columns encoded, uncompressed) with every
    row reference counted from the block's first row; `rows` the rows of each table (TABLES order). It
    pickles as a few plain buffers: a list of city scenarios pickles ~2,000 Python strings each (about
    3 ms a scenario to send and receive), and the writer would flatten and encode them again. Its
    scenes' maps are their own (never shared with another scene outside the block)."""

    arrays: dict[str, np.ndarray]
    rows: list[int]

    @property
    def num_scenes(self) -> int:
        return self.rows[list(TABLES).index("scenes")]

    @property
    def num_states(self) -> int:
        return self.rows[list(TABLES).index("states")]


def flat_block(scenes: Sequence[Scene]) -> FlatBlock:
    """The scenes as one FlatBlock (maps shared within `scenes` are flattened once, as the writer does)."""
    arrays, rows = _path_arrays(flatten_scenes(scenes, {t: 0 for t in TABLES}, {}))
    return FlatBlock({k: np.ascontiguousarray(v) for k, v in arrays.items()}, rows)


def _shift_block(block: FlatBlock, base: dict[str, int]) -> dict[str, np.ndarray]:
    """The block's arrays with row references placed after `base` rows of each table (`base` advances)."""
    out = dict(block.arrays)
    for (table, col), target in REFERENCES.items():
        path = f"{table}/{col}"
        if base[target]:
            out[path] = (out[path].astype(np.int64) + base[target]).astype(out[path].dtype, copy=False)
    for table, n in zip(TABLES, block.rows, strict=True):
        base[table] += n
    return out


def _raw_part(items: Sequence[Scene | FlatBlock], base: dict[str, int], map_rows: dict,
              ) -> tuple[dict[str, np.ndarray], list[int]]:
    """A part's arrays (uncompressed, in `store_arrays` order, string offsets from 0) and its rows per
    table, from scenes and flat blocks in order (`base` advances past them)."""
    if not any(isinstance(s, FlatBlock) for s in items):
        arrays, rows = _path_arrays(flatten_scenes(list(items), base, map_rows))
        return {path: arrays[path] for _t, _n, path, _d in store_arrays()}, rows
    return _mixed_raw(items, base, map_rows)


def _mixed_raw(items: Sequence[Scene | FlatBlock], base: dict[str, int], map_rows: dict,
               ) -> tuple[dict[str, np.ndarray], list[int]]:
    pieces: list[dict[str, np.ndarray]] = []
    rows = np.zeros(len(TABLES), dtype=np.int64)
    run: list[Scene] = []

    def close_run() -> None:
        if run:
            arrays, r = _path_arrays(flatten_scenes(run, base, map_rows))
            pieces.append(arrays)
            rows[:] += r
            run.clear()

    for item in items:
        if isinstance(item, FlatBlock):
            close_run()
            pieces.append(_shift_block(item, base))
            rows[:] += item.rows
        else:
            run.append(item)
    close_run()
    out: dict[str, np.ndarray] = {}
    for _table, _name, path, dtype in store_arrays():
        values = [p[path] for p in pieces]
        if path.endswith("/offsets"):  # chain: each piece's offsets start at 0
            chained, end = [values[0]], int(values[0][-1])
            for v in values[1:]:
                chained.append(v[1:] + end)
                end += int(v[-1])
            joined = np.concatenate(chained)
        else:
            joined = np.concatenate(values).astype(dtype, copy=False)
        out[path] = joined
    return out, [int(r) for r in rows]


_MAP_REFERENCES = {("scenes", "lane_start"), ("scenes", "polygon_start")}  # into a shared map part


def _reference_shifts(parts: list[Path]) -> tuple[dict[str, np.ndarray], dict[str, list]]:
    """Per table, the rows of all parts before each part (what a part-relative reference is shifted by);
    and for the parts that use a shared map, what their scenes' lane and polygon references are shifted
    by instead: the rows before that map's part, per scene where only some use it (None: other parts)."""
    rows = np.zeros((len(parts), len(TABLES)), dtype=np.int64)
    uses: dict[int, tuple[str, np.ndarray | None]] = {}  # part -> (key of its map part, which scenes use it)
    map_at: dict[str, int] = {}  # map part key -> its position (the first, when a key repeats)
    for k, part in enumerate(parts):
        with np.load(part, allow_pickle=False) as z:
            rows[k] = z["_rows"]
            if bool(z["_shared_map"][0]):
                uses[k] = (z["_map_key"].tobytes().decode() if "_map_key" in z.files else "",
                           z["_map_refs"] if "_map_refs" in z.files else None)
            elif "_map_part" in z.files or k == 0:  # (a job's one map part before keys: the first part)
                map_at.setdefault(z["_map_part"].tobytes().decode() if "_map_part" in z.files else "", k)
    before = np.cumsum(rows, axis=0) - rows
    shifts = {table: before[:, j] for j, table in enumerate(TABLES)}
    map_shifts: dict[str, list] = {t: [None] * len(parts) for t in ("lanes", "polygons")}
    for k, (key, refs) in uses.items():
        if key not in map_at:
            raise StoreError(f"{parts[k]}: its scenes use the map part {key!r}, which is not among the parts")
        for t in map_shifts:
            at = shifts[t][map_at[key]]
            map_shifts[t][k] = at if refs is None else np.where(refs, at, shifts[t][k])  # per scene
    return shifts, map_shifts


def staging_for(url: str) -> Path:
    """Where this machine builds a store bound for `url` (the same place on every run, for --resume)."""
    name = url.rstrip("/").rpartition("/")[2] or "store"
    key = hashlib.blake2b(url.encode(), digest_size=8).hexdigest()
    return emp_home() / "staging" / key / name


# --- part files ---------------------------------------------------------------------------------
# A part is an uncompressed .npz (a zip of .npy entries) whose entries are the arrays of the store, each
# compressed on its own as one blosc frame with the codec the final store gives it (`codec.array_codec`:
# zstd-1 for string bytes, lz4 for the rest), so the parts of a store are about its size rather than 3x. An
# entry "<path>.blosc" holds the frame; an entry "<path>" holds raw values: parts written before part
# compression (still read, so a --resume across the upgrade keeps them), and arrays too large for one
# blosc frame.
PART_FRAME_MAX = 1 << 30  # bytes; blosc frames hold < 2 GiB


def part_entry(path: str, values: np.ndarray) -> dict[str, np.ndarray]:
    values = np.ascontiguousarray(values)
    if values.nbytes == 0 or values.nbytes > PART_FRAME_MAX:
        return {path: values}
    raw = values.astype(values.dtype.newbyteorder("<"), copy=False)
    cname, clevel = array_codec(path, BLOSC["cname"])
    frame = blosc.compress(raw, cname.encode(), clevel, blosc.SHUFFLE)
    return {f"{path}.blosc": np.frombuffer(frame, dtype=np.uint8)}


# The layout the streamed writer writes (`_write_part`): entry "_layout" (1: chunks end in their crc32c, 0:
# not) marks a part whose arrays hold their final values (string offsets chained, references absolute),
# each cut on the store's chunk grid as "<path>.start" (its first value's position in the array),
# "<path>.head" (values up to the next chunk boundary), "<path>.chunks" + "<path>.sizes" (whole chunks,
# encoded as the store holds them) and "<path>.tail" (the values after the last whole chunk).
_LAYOUT = "_layout"


def _chunked_entries(
    path: str, values: np.ndarray, start: int, chunk: int, cname: str, clevel: int, checksum: bool,
) -> dict[str, np.ndarray]:
    """One array of a part in the chunked layout; `start`: how many values of the array come before."""
    head = min(len(values), -start % chunk)
    body = (len(values) - head) // chunk * chunk
    encoded = [encode_chunk(values[i : i + chunk], chunk, cname, checksum, clevel)
               for i in range(head, head + body, chunk)]
    out = {f"{path}.start": np.array([start], dtype=np.int64),
           f"{path}.chunks": np.frombuffer(b"".join(encoded), dtype=np.uint8),
           f"{path}.sizes": np.array([len(e) for e in encoded], dtype=np.int64)}
    out.update(part_entry(f"{path}.head", values[:head]))
    out.update(part_entry(f"{path}.tail", values[head + body :]))
    return out


def _chunk_meta(path: str, dtype: np.dtype, checksum: bool) -> Any:
    """What `decode_chunk` needs to decode one of the array's encoded chunks."""
    table = path.split("/", 1)[0]
    chunk = chunk_for(table, path)
    conf = {"chunk_shape": [chunk], "codecs": [{"name": "bytes"}, {"name": "blosc"}]
            + ([{"name": "crc32c"}] if checksum else []), "index_codecs": [{"name": "bytes"}, {"name": "crc32c"}]}
    return parse_meta({"shape": [0], "data_type": np.dtype(dtype).name, "fill_value": 0,
                       "codecs": [{"name": "sharding_indexed", "configuration": conf}],
                       "chunk_grid": {"configuration": {"chunk_shape": [chunk * CHUNKS_PER_SHARD]}}}, path)


def _chunked_values(z, path: str, dtype: np.dtype, part: Path) -> np.ndarray:
    """The values of one array of a chunked part (its chunks decoded, checksums verified)."""
    meta = _chunk_meta(path, dtype, bool(z[_LAYOUT][0]))
    data, sizes = z[f"{path}.chunks"], z[f"{path}.sizes"]
    ends = np.cumsum(sizes)
    if len(ends) and int(ends[-1]) != len(data):
        raise StoreError(f"{part}: entry {path} holds {len(data)} bytes of chunks where its sizes give "
                         f"{int(ends[-1])}; the part is damaged: delete the partial folder and run again "
                         "without --resume")
    buf = data.tobytes()
    chunks = [decode_chunk(buf[e - n : e], meta, str(part), k)
              for k, (e, n) in enumerate(zip(ends.tolist(), sizes.tolist(), strict=True))]
    pieces = [read_part_array(z, f"{path}.head", dtype, part), *chunks,
              read_part_array(z, f"{path}.tail", dtype, part)]
    return np.concatenate(pieces).astype(np.dtype(dtype).newbyteorder("<"), copy=False)


def read_part_array(z, path: str, dtype: np.dtype, part: Path) -> np.ndarray:
    """One array of a part file (any layout), as `dtype` (the schema's)."""
    if f"{path}.sizes" in z.files:
        return _chunked_values(z, path, dtype, part)
    if f"{path}.blosc" in z.files:
        frame = z[f"{path}.blosc"]
        try:
            raw = blosc.decompress(frame.tobytes())
        except (RuntimeError, ValueError) as err:
            raise StoreError(f"{part}: entry {path} cannot be decompressed ({err}); the part is damaged: "
                             "delete the partial folder and run again without --resume") from err
        if len(raw) % np.dtype(dtype).itemsize:
            raise StoreError(f"{part}: entry {path} holds {len(raw)} bytes, not whole {np.dtype(dtype)} values; "
                             "the part is damaged: delete the partial folder and run again without --resume")
        return np.frombuffer(raw, dtype=np.dtype(dtype).newbyteorder("<"))
    if path not in z.files:
        raise StoreError(f"{part}: no entry {path}; this part was not written by a StoreWriter of this schema: "
                         "delete the partial folder and run again without --resume")
    return z[path]


def part_length(z, path: str, part: Path) -> int:
    """Values in one entry of a part, without decompressing it (a chunked part's: decoded)."""
    if f"{path}.sizes" in z.files:
        return len(_chunked_values(z, path, expected_dtypes()[path], part))
    if f"{path}.blosc" in z.files:
        frame = z[f"{path}.blosc"]
        if len(frame) < 16:
            raise StoreError(f"{part}: entry {path} is not a blosc frame; the part is damaged: delete the "
                             "partial folder and run again without --resume")
        nbytes = int(frame[4:8].view("<u4")[0])  # a blosc frame's header: uncompressed size at byte 4
        return nbytes // expected_dtypes()[path].itemsize
    return len(read_part_array(z, path, np.dtype(np.uint8), part))


class _PartEntries:
    """The entries of part files, read at their offsets: each part's zip directory is parsed once per
    commit, not once per array (a job of many small parts, e.g. one per unit and one per log's map, spent
    most of its commit parsing them), and no file stays open (stores of thousands of parts)."""

    def __init__(self) -> None:
        self._index: dict[Path, dict[str, tuple[int, int]]] = {}

    def of(self, part: Path) -> _PartView:
        index = self._index.get(part)
        if index is None:
            index = self._index[part] = _entry_offsets(part)
        return _PartView(part, index)


def _entry_offsets(part: Path) -> dict[str, tuple[int, int]]:
    """name -> (offset, size) of each stored (uncompressed) .npy entry of an .npz part."""
    import struct
    import zipfile

    out: dict[str, tuple[int, int]] = {}
    with open(part, "rb") as f, zipfile.ZipFile(f) as zf:
        for info in zf.infolist():
            if info.compress_type != zipfile.ZIP_STORED:
                raise StoreError(f"{part}: entry {info.filename} is compressed; this part was not written by a "
                                 "StoreWriter: delete the partial folder and run again without --resume")
            f.seek(info.header_offset)
            header = f.read(30)  # a zip local file header: name and extra-field lengths at bytes 26-29
            name_len, extra_len = struct.unpack("<HH", header[26:30])
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            out[name] = (info.header_offset + 30 + name_len + extra_len, info.file_size)
    return out


class _PartView:
    """What `read_part_array` reads of a part (`files`, `[name]`), from `_PartEntries`' offsets."""

    def __init__(self, part: Path, index: dict[str, tuple[int, int]]) -> None:
        self.part, self.index, self.files = part, index, list(index)

    def __getitem__(self, name: str) -> np.ndarray:
        offset, size = self.index[name]
        with open(self.part, "rb") as f:
            f.seek(offset)
            raw = f.read(size)
        return _plain_npy(raw, f"{self.part}: entry {name}")


_NPY_V1 = b"\x93NUMPY\x01\x00"
# The header np.save writes for a 1-D C-order array: {'descr': '<f4', 'fortran_order': False, 'shape': (12,), }
_NPY_1D = re.compile(rb"\{'descr': '([<|][a-z]\d+)', 'fortran_order': False, 'shape': \((\d+),\), \} *\n")


def _plain_npy(raw: bytes, where: str = "a part's entry") -> np.ndarray:
    """A .npy entry: one of version 1 and a 1-D array (what the writers store) without numpy's general header
    parser: the commit reads every array of every part, and that parser (a literal_eval per entry) was a
    quarter of a many-part commit's time. Any other header goes to numpy's reader. `where` names the
    entry in the error for a truncated one."""
    import io

    header_len = int.from_bytes(raw[8:10], "little")
    m = _NPY_1D.fullmatch(raw[10 : 10 + header_len]) if raw[:8] == _NPY_V1 else None
    if m is None:
        return np.lib.format.read_array(io.BytesIO(raw), allow_pickle=False)
    dtype, n = np.dtype(m.group(1).decode()), int(m.group(2))
    start = 10 + header_len
    if len(raw) - start != n * dtype.itemsize:
        raise StoreError(f"{where} holds {len(raw) - start} bytes where its header gives {n} x {dtype}; "
                         "the part is damaged: delete the partial folder and run again without --resume")
    return np.frombuffer(raw, dtype=dtype, count=n, offset=start)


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


# Chunks end in their crc32c (zarr's crc32c codec). False writes the layout of stores made before chunk
# checksums; only benchmarks and the compatibility tests set it.
CHUNK_CHECKSUMS = True


class _ShardWriter:
    """Writes one array's chunks, in order, as shard files: chunks encoded here from values (`add_values`)
    or already encoded by the part writer (`add_encoded`)."""

    def __init__(self, shard_dir: Path, chunk: int, cname: str, clevel: int, checksums: bool) -> None:
        self.dir, self.chunk, self.cname, self.clevel = shard_dir, chunk, cname, clevel
        self.checksums = checksums
        self.written = 0  # values in the chunks so far (a padded last chunk counts its real values)
        self._chunks: list[bytes] = []  # encoded chunks of the shard being filled
        self._shards = 0
        shard_dir.mkdir(parents=True, exist_ok=True)

    def add_values(self, values: np.ndarray) -> None:
        for i in range(0, len(values), self.chunk):
            piece = values[i : i + self.chunk]
            self._add(encode_chunk(piece, self.chunk, self.cname, self.checksums, self.clevel), len(piece))

    def add_encoded(self, chunks: list[bytes]) -> None:
        for enc in chunks:
            self._add(enc, self.chunk)

    def _add(self, enc: bytes, n: int) -> None:
        self._chunks.append(enc)
        self.written += n
        if len(self._chunks) == CHUNKS_PER_SHARD:
            self._write_shard()

    def close(self) -> None:
        if self._chunks:
            self._write_shard()

    def _write_shard(self) -> None:
        (self.dir / str(self._shards)).write_bytes(shard_bytes(self._chunks, CHUNKS_PER_SHARD))
        self._shards += 1
        self._chunks = []


def _write_array(
    target: Path, parts: list[Path], table: str, name: str, path: str, dtype: np.dtype, cname: str,
    relative: bool, shifts: dict[str, np.ndarray], map_shifts: dict[str, list], checksums: bool,
    entries: _PartEntries | None = None, digest: bytes | None = None,
) -> tuple[int, bytes]:
    """Stream one array of every part (in order) into its shard files; returns (rows written, digest).

    The digest is blake2b over the array's path and its bytes in store order: `_write_zarr` hashes the
    digests, so arrays can be written in any order, by any process, for the same content hash. `digest`:
    the writer already took it as it wrote the parts (their values are not read back to hash them).
    The whole chunks of a chunked part are copied as they are; only values between them are encoded.
    `entries`: the parts' parsed zip directories, shared by the arrays written in one process (None: this
    commit worker's own, `_start_commit_worker`)."""
    entries = entries if entries is not None else _WORKER_ENTRIES
    is_offsets = path.endswith("/offsets")
    points_into = REFERENCES.get((table, name)) if relative else None
    chunk = chunk_for(table, path)
    codec, clevel = array_codec(path, cname)
    out = _ShardWriter(target / path / "c", chunk, codec, clevel, checksums)
    hasher = None if digest is not None else hashlib.blake2b(path.encode(), digest_size=16)
    pending: list[np.ndarray] = []  # values after out's last whole chunk (fewer than a chunk, but transiently)
    pended = 0
    shift = None  # the last string offset so far (None: no value yet)

    def add(values: np.ndarray) -> None:
        nonlocal pending, pended
        values = np.ascontiguousarray(values.astype(dtype, copy=False))
        if hasher is not None:
            hasher.update(values.data)
        pending.append(values)
        pended += len(values)
        if pended >= chunk:
            joined = np.concatenate(pending)
            cut = len(joined) // chunk * chunk
            out.add_values(joined[:cut])
            pending, pended = [joined[cut:]], len(joined) - cut

    for k, part in enumerate(parts):
        # no part stays open between arrays: holding all of them open ran out of file descriptors on
        # stores of more than ~1,000 parts (~500,000 scenes, or long fleet logs)
        z = entries.of(part)
        if f"{path}.sizes" in z.files:  # final values, cut on the chunk grid
            head = read_part_array(z, f"{path}.head", dtype, part)
            add(head)
            sizes = z[f"{path}.sizes"]
            body = None
            if len(sizes):
                on_grid = pended == 0 and out.written == int(z[f"{path}.start"][0]) + len(head)
                if hasher is not None or not on_grid or bool(z[_LAYOUT][0]) != checksums:
                    body = _chunked_values(z, path, dtype, part)[len(head) : len(head) + len(sizes) * chunk]
                if on_grid and bool(z[_LAYOUT][0]) == checksums:
                    if hasher is not None:
                        hasher.update(np.ascontiguousarray(body).data)
                    data = z[f"{path}.chunks"].tobytes()
                    ends = np.cumsum(sizes)
                    out.add_encoded([data[e - n : e] for e, n in zip(ends.tolist(), sizes.tolist(), strict=True)])
                else:  # (not on this array's grid, or chunks of another format: encoded again)
                    add(body)
            tail = read_part_array(z, f"{path}.tail", dtype, part)
            add(tail)
            if is_offsets:  # (for a part of the other layout after this one)
                if len(tail) or not len(sizes):
                    last = tail if len(tail) else head
                else:
                    last = body if body is not None else _chunked_values(z, path, dtype, part)
                shift = int(last[-1]) if len(last) else shift
            continue
        a = read_part_array(z, path, dtype, part)
        if is_offsets:
            # these parts store 0-based offsets with n+1 entries: chain them into one
            a = a if shift is None else a[1:] + shift
            if len(a):
                shift = int(a[-1])
        if points_into is not None:
            shared_at = map_shifts[points_into][k] if (table, name) in _MAP_REFERENCES else None
            by = shifts[points_into][k] if shared_at is None else shared_at
            if np.any(by):
                a = a + by
        add(a)
    if is_offsets and out.written == 0 and pended == 0:
        if hasher is None:  # (no part held a value: the writer's digest has none either)
            hasher = hashlib.blake2b(path.encode(), digest_size=16)
        add(np.zeros(1, dtype=np.int64))
    if pended:
        out.add_values(np.concatenate(pending))
    out.close()
    return out.written, (hasher.digest() if hasher is not None else digest)


# Below this many bytes of parts, and this many parts, a commit runs in this process: a pool's start costs
# more than it saves. The part count matters on its own: the commit reads every array of every part, and
# a job's many small unit parts (2,000 AV2 scenes: 125 parts, 18 MB) spent 2.4 s on 9,250 such reads.
PARALLEL_COMMIT_BYTES = 32 << 20
PARALLEL_COMMIT_PARTS = 32

# A commit worker's parsed part directories (each worker parses a part's zip directory once, not once
# per array it writes); set in each worker by `_start_commit_worker`.
_WORKER_ENTRIES = _PartEntries()


def _start_commit_worker() -> None:
    global _WORKER_ENTRIES
    _WORKER_ENTRIES = _PartEntries()  # (a forked worker must not reuse an index the parent built)


def _commit_pool(workers: int, parts: list[Path]):
    """A process pool for the commit's arrays, or None: one worker, small stores, or where this process
    may not start children (a multiprocessing worker is daemonic)."""
    import multiprocessing as mp

    if workers <= 1 or mp.current_process().daemon or "fork" not in mp.get_all_start_methods():
        return None
    if len(parts) < PARALLEL_COMMIT_PARTS and sum(p.stat().st_size for p in parts) < PARALLEL_COMMIT_BYTES:
        return None
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_start_commit_worker)


def _write_zarr(
    target: Path, parts: list[Path], attrs: dict[str, Any], relative: bool = False, workers: int = 1,
    digests: dict[str, bytes] | None = None,
) -> str:
    """Stream `parts` (in order) into a zarr group at `target`; `relative`: the parts' row references
    start at 0 in each part (see `part_arrays`) and are shifted here by the rows of the parts before
    (lane and polygon references of scenes that use a shared map part: by the rows before that part).

    `workers` > 1 writes the arrays in that many processes (each array's shards are independent of the
    others'); the bytes and the content hash do not depend on it. The content hash is blake2b over
    every array's digest (`_write_array`) in schema order, then the other attributes; `digests`: those the
    writer took of the parts as it wrote them (by array path)."""
    import zarr

    cname = attrs.get("compression", BLOSC["cname"])
    shifts, map_shifts = _reference_shifts(parts) if relative else ({}, {})
    arrays = store_arrays()
    jobs = [(target, parts, table, name, path, dtype, cname, relative, shifts, map_shifts, CHUNK_CHECKSUMS)
            for table, name, path, dtype in arrays]
    known = [None if digests is None else digests[path] for _t, _n, path, _d in arrays]
    root = zarr.open_group(str(target), mode="w", zarr_format=3)  # (mode w clears the folder: first)
    pool = _commit_pool(workers, parts)
    if pool is None:
        entries = _PartEntries()  # each part's zip directory parsed once for all arrays
        results = [_write_array(*job, entries=entries, digest=d) for job, d in zip(jobs, known, strict=True)]
    else:
        with pool:
            futures = [pool.submit(_write_array, *job, digest=d) for job, d in zip(jobs, known, strict=True)]
            results = [f.result() for f in futures]
    hasher = hashlib.blake2b(digest_size=16)
    lengths: dict[str, int] = {}
    for (table, _name, path, dtype), (written, digest) in zip(arrays, results, strict=True):
        hasher.update(digest)
        chunk = chunk_for(table, path)
        codec, clevel = array_codec(path, cname)
        root.create_array(
            path,
            shape=(written,),
            dtype=dtype,
            chunks=(chunk,),
            shards=(chunk * CHUNKS_PER_SHARD,),
            compressors=zarr_compressors(codec, checksum=CHUNK_CHECKSUMS, clevel=clevel),
            fill_value=0,
        )
        if not path.endswith("/data"):
            lengths[table] = written - 1 if path.endswith("/offsets") else written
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
