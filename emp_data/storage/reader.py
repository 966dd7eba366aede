"""ScenarioStore: a schema-v1 store opened for reading, with one batched scene reader and one batched
range reader (`scene_rows`, which the model's loader calls too).

A local store is read through `ChunkReader`, which decodes the shard files itself (`codec`) with an LRU
cache of decoded chunks: zarr-python's per-call overhead is ~1.7 ms, too slow for reading 32 random
scenes per training step (benchmarks/bench_store.py). A remote (fsspec URL) store is read by the same
code, its bytes from ranged GETs batched across columns (`emp_data.objstore.RemoteChunkReader`).

Opening a store checks what is cheap to check, so that a damaged store is refused with one line naming
the store, array and file before anything reads it: each array's metadata, dtype and shape against the
schema, every shard file present and not empty, no array folder that is a link out of the store, equal
column lengths per table, the row counts in the attributes, and the scenes table's ranges and counts.
Every chunk read is checked against its crc32c (stores written before chunk checksums: the index only).
A store pickles as its path and opens again on unpickling.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

if TYPE_CHECKING:
    import polars as pl

from emp_data.columnar import MAP_TABLES, REFERENCES, build_map
from emp_data.errors import StoreError
from emp_data.objstore import RemoteDir
from emp_data.scene import Columns, MapData, Scene
from emp_data.schema import ADDED_SUMMARIES, TABLES, check_schema_version
from emp_data.storage.chunks import ChunkCache, ChunkReader, RangePlan
from emp_data.storage.codec import (
    store_arrays,
)
from emp_data.storage.files import OpenFiles, StoreDir, shared_open_files
from emp_data.storage.remote import RemoteChunkReader, prefetch
from emp_data.strings import decode_strings, strings_to_arrow


def is_url(path: str | os.PathLike) -> bool:
    return "://" in str(path)


# How each table's rows are reached: from the scenes table by (start, count) columns, or from a parent
# table's rows by one or more (start, count) column pairs (a child block per parent range).
SCENE_LINKS = {"agents": ("agent_start", "agent_count"), "timestamps": ("step_start", "num_steps"),
               "lanes": ("lane_start", "lane_count"), "polygons": ("polygon_start", "polygon_count")}
CHILD_LINKS = {
    "states": ("agents", (("state_start", "step_count"),)),
    "lane_points": ("lanes", tuple((f"{p}_start", f"{p}_count") for p in ("centerline", "left", "right"))),
    "lane_links": ("lanes", (("link_start", "link_count"),)),
    "polygon_points": ("polygons", (("point_start", "point_count"),)),
}


@dataclass
class Rows:
    """Rows of one table for a batch of ranges, concatenated: range k is rows offsets[k]:offsets[k+1],
    which start at row first[k] of the table. In a parent's Rows, the start columns of a child read
    through `scene_rows` point into the child's concatenated rows."""

    columns: Columns
    offsets: np.ndarray
    first: np.ndarray


class ScenarioStore:
    """A schema-v1 store opened for reading. Scenes by index, tables as Arrow / polars.

    One object per thread: its chunk cache is not locked. Objects of one process share its pool of open
    shard files (`shared_open_files`), which is safe across threads. Pickles as its path.
    """

    def __init__(
        self, path: str | os.PathLike, cache_bytes: int = 256 << 20, max_open_files: int | None = None,
        check_scenes: bool = True,
    ) -> None:
        """`max_open_files`: a pool of open shard files of its own for this store, of that size; by default
        the store shares the process's pool (a quarter of its limit on open files, see `OpenFiles`).
        `check_scenes=False` leaves the scenes table's counts and focal agents unchecked (validate checks
        them as named invariants); the array checks and the ranges are checked always."""
        self.path = str(path) if is_url(path) else str(Path(path).absolute())
        self._cache = ChunkCache(cache_bytes)
        self._max_open_files = max_open_files
        self._readers: dict[str, Any] = {}
        self._absent: dict[str, bool] = {}
        self._num_rows: dict[str, int] = {}
        self._pid = os.getpid()
        self._check_scene_counts = check_scenes
        self._open()

    def __reduce__(self):
        # by path: a worker process opens the store itself (its own descriptors, cache and checks)
        return (ScenarioStore, (self.path, self._cache.max_bytes, self._max_open_files, self._check_scene_counts))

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
            self._dir = RemoteDir(where)  # an object store: the same reader, by ranged GETs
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
        self._check_arrays()
        if not self._local:  # the scenes table's columns in one batch of requests, not one by one
            n = self.num_rows("scenes")
            self._prefetch_columns("scenes", list(TABLES["scenes"]), np.array([0]), np.array([n]), {})
        self.scene_table = self._read_table_full("scenes")
        self._check_scenes()

    # --- opening checks -----------------------------------------------------------------------
    def _check_arrays(self) -> None:
        """Each array's metadata against the schema, its files, and equal lengths within each table."""
        lengths: dict[str, tuple[int, str]] = {}
        for table, column, path, _dtype in store_arrays():
            if self._absent_summary(table, column):
                continue
            if self._local:
                self._check_inside(path)
            reader = self._reader(path)
            reader.check_files()  # (a remote store's reader too: one listing per array)
            if path.endswith("/data"):
                continue
            n = reader.length - 1 if path.endswith("/offsets") else reader.length
            if path.endswith("/offsets") and reader.length == 0:
                raise StoreError(f"{self.path}: array {path} ({self._file(path)}): an offsets array needs at "
                                 "least one entry")
            if table not in lengths:
                lengths[table] = (n, path)
            elif lengths[table][0] != n:
                raise StoreError(f"{self.path}: array {path} ({self._file(path)}) has {n:,} rows but "
                                 f"{lengths[table][1]} has {lengths[table][0]:,}; the columns of table {table} "
                                 "must have equal lengths (shape edited?)")
        counts = self.attrs.get("counts")
        if isinstance(counts, dict):
            for table, (n, path) in lengths.items():
                if table in counts and counts[table] != n:
                    raise StoreError(f"{self.path}: array {path} ({self._file(path)}) has {n:,} rows but the "
                                     f"store's attributes count {counts[table]!r} {table} rows (shape edited?)")
        self._num_rows.update({t: n for t, (n, _p) in lengths.items()})

    def _file(self, path: str) -> str:
        return f"{self.path}/{path}/zarr.json"

    def _check_inside(self, path: str) -> None:
        """No folder of an array is a symbolic link: a column linked to another store's reads its rows."""
        parts = path.split("/")
        for depth in range(1, len(parts) + 2):
            rel = "/".join(parts[:depth]) if depth <= len(parts) else f"{path}/c"
            if self._dir.is_link(rel):
                target = os.readlink(f"{self.path}/{rel}")
                raise StoreError(f"{self.path}: array {path}: {self.path}/{rel} is a symbolic link (to {target}); "
                                 "a store's arrays must lie inside its folder")

    def _check_scenes(self) -> None:
        """The scenes table against the tables it points into: ranges inside them, agent and step counts
        adding up to the tables' rows, a focal agent among the scene's agents."""
        counts = {t: self.num_rows(t) for t in ("agents", "timestamps", "lanes", "polygons")}
        s = self.scene_table
        for table, (start_col, count_col) in SCENE_LINKS.items():
            assert REFERENCES[("scenes", start_col)] == table
            start = s[start_col].astype(np.int64)
            n = s[count_col].astype(np.int64)
            bad = (start < 0) | (n < 0) | (start > counts[table] - n)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise StoreError(
                    f"{self.path}: array scenes/{start_col} ({self._file('scenes/' + start_col)}): scene {i} "
                    f"({s['scene_id'][i]}) claims {table} rows {int(start[i])}..{int(start[i] + n[i])} but the "
                    f"table has {counts[table]}"
                )
        if not self._check_scene_counts:
            return
        for table, count_col in (("agents", "agent_count"), ("timestamps", "num_steps")):
            total = int(s[count_col].astype(np.int64).sum())
            if total != counts[table]:
                raise StoreError(f"{self.path}: array scenes/{count_col} ({self._file('scenes/' + count_col)}): "
                                 f"the scenes hold {total:,} {table} rows but the {table} table has "
                                 f"{counts[table]:,}")
        focal, n_agents = s["focal_agent"].astype(np.int64), s["agent_count"].astype(np.int64)
        bad = (focal < -1) | (focal >= n_agents)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise StoreError(f"{self.path}: array scenes/focal_agent ({self._file('scenes/focal_agent')}): scene "
                             f"{i} ({s['scene_id'][i]}) names focal agent {int(focal[i])} of its "
                             f"{int(n_agents[i])} agents")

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
    def scene_rows(
        self, indices: Sequence[int], columns: Mapping[str, Sequence[str] | None], batched: bool = True
    ) -> dict[str, Rows]:
        """The batched range reader: rows of the tables named in `columns` (table -> column names, None
        for all) for the scenes at `indices`, each table read in one ranged pass.

        A table under the scenes table (agents, timestamps, lanes, polygons) gives each scene's range; a
        table under one of those (states, lane points and links, polygon points) gives, per scene, the
        block its parent rows' (start, count) ranges cover, and the parent's start columns then point into
        that table's concatenated rows. A scene's agent states must tile its block in order.
        ``batched=False`` reads every range with `column` instead (the reference path for tests).
        """
        idx = np.asarray(indices, dtype=np.int64)
        s = self.scene_table
        wanted = {t: list(TABLES[t]) if c is None else list(c) for t, c in columns.items()}
        for child, (parent, links) in CHILD_LINKS.items():
            if child in wanted:  # the parent's link columns are needed to find the child's rows
                cols = wanted.setdefault(parent, [])
                cols += [c for pair in links for c in pair if c not in cols]
        out: dict[str, Rows] = {}
        for table, (start_col, count_col) in SCENE_LINKS.items():
            if table in wanted:
                out[table] = self._read_rows(table, wanted[table], s[start_col][idx].astype(np.int64),
                                             s[count_col][idx].astype(np.int64), batched)
        for child, (parent, links) in CHILD_LINKS.items():
            if child in wanted:
                out[child] = self._read_child(out[parent], links, child, wanted[child], idx, batched)
        return out

    def _read_rows(self, table: str, columns: list[str], starts: np.ndarray, counts: np.ndarray,
                   batched: bool) -> Rows:
        if batched:
            cols = self.read_columns(table, columns, starts, counts)
        else:
            cols = {}
            for c in columns:
                parts = [self.column(table, c, int(a), int(a + n)) for a, n in zip(starts, counts, strict=True)]
                cols[c] = np.concatenate(parts) if parts else self.column(table, c, 0, 0)
        return Rows(cols, _offsets(counts), starts)

    def _read_child(self, parent: Rows, links: tuple[tuple[str, str], ...], table: str, columns: list[str],
                    idx: np.ndarray, batched: bool) -> Rows:
        n_groups = len(parent.offsets) - 1
        group = np.repeat(np.arange(n_groups), np.diff(parent.offsets))
        lo = np.full(n_groups, np.iinfo(np.int64).max)
        hi = np.zeros(n_groups, np.int64)
        needed = np.zeros(n_groups, np.int64)
        for start_col, count_col in links:
            st = parent.columns[start_col].astype(np.int64)
            en = st + parent.columns[count_col].astype(np.int64)
            keep = en > st
            np.minimum.at(lo, group[keep], st[keep])
            np.maximum.at(hi, group[keep], en[keep])
            np.add.at(needed, group[keep], (en - st)[keep])
        lo[hi == 0] = 0
        if table == "states":  # each scene's agent states: one block, agent after agent
            st = parent.columns["state_start"].astype(np.int64)
            cnt = parent.columns["step_count"].astype(np.int64)
            expected = np.repeat(lo, np.diff(parent.offsets)) + (
                _offsets(cnt)[:-1] - np.repeat(_offsets(cnt)[parent.offsets[:-1]], np.diff(parent.offsets)))
            if len(st) and (st != expected).any():
                bad = int(idx[group[np.flatnonzero(st != expected)[0]]])
                raise StoreError(f"{self.path}: scene {bad} has agent state ranges that are not contiguous")
        elif ((hi - lo) > 4 * needed + 1024).any():
            bad = int(idx[np.flatnonzero((hi - lo) > 4 * needed + 1024)[0]]) if len(idx) == n_groups else -1
            raise StoreError(f"{self.path}: scene {bad}: map rows of {table} are scattered")
        rows = self._read_rows(table, columns, lo, hi - lo, batched)
        shift = np.repeat(rows.offsets[:-1] - lo, np.diff(parent.offsets))
        for start_col, _count_col in links:
            parent.columns[start_col] = parent.columns[start_col].astype(np.int64) + shift
        return rows

    def __getitem__(self, i: int) -> Scene:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"scene {i} out of range for a store of {n} scenes")
        return self.scenes([int(i)])[0]

    def scenes(self, indices: Sequence[int], maps: dict | None = None) -> list[Scene]:
        """Several scenes in one pass: each column decodes each chunk it needs once for the whole batch.
        `maps` (map key -> MapData) carries maps across calls, so scenes of one map share one object."""
        idx = np.asarray(indices, dtype=np.int64)
        n = len(self)
        if len(idx) and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"scene index out of range for a store of {n} scenes")
        idx = np.where(idx < 0, idx + n, idx)
        if len(idx) == 0:
            return []
        s = self.scene_table
        rows = self.scene_rows(idx, {"agents": None, "states": None, "timestamps": None})
        agents, states, times = rows["agents"], rows["states"], rows["timestamps"]
        # state_start relative to each scene's own states
        agents.columns["state_start"] = agents.columns["state_start"] - np.repeat(
            states.offsets[:-1], np.diff(agents.offsets))
        maps = self._read_maps(idx, {} if maps is None else maps)
        out = []
        for k, i in enumerate(idx.tolist()):
            a0, a1 = agents.offsets[k], agents.offsets[k + 1]
            s0, s1 = states.offsets[k], states.offsets[k + 1]
            out.append(
                Scene(
                    scene_id=str(s["scene_id"][i]),
                    num_steps=int(times.offsets[k + 1] - times.offsets[k]),
                    hz=float(s["hz"][i]),
                    agents={name: col[a0:a1] for name, col in agents.columns.items()},
                    states={name: col[s0:s1] for name, col in states.columns.items()},
                    timestamps_ns=times.columns["timestamp_ns"][times.offsets[k] : times.offsets[k + 1]],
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

    def scene_map(self, i: int, maps: dict | None = None) -> MapData:
        """Scene i's map alone, without its agents or states (a 1-hour log's states are not read for it):
        the same MapData a whole-scene read builds. `maps` (as in `scenes`) shares it with other reads."""
        n = len(self)
        j = i + n if i < 0 else i
        if not 0 <= j < n:
            raise IndexError(f"scene {i} out of range for a store of {n} scenes")
        known = {} if maps is None else maps
        return self._read_maps(np.array([j], dtype=np.int64), known)[self._map_key(j)]

    def _map_key(self, i: int) -> tuple[int, int, int, int]:
        """What identifies scene i's map: its lane and polygon ranges. The counts belong to it: a scene
        without lanes or polygons has an empty map that starts where the next map starts."""
        s = self.scene_table
        return (int(s["lane_start"][i]), int(s["lane_count"][i]), int(s["polygon_start"][i]),
                int(s["polygon_count"][i]))

    def _read_maps(self, idx: np.ndarray, known: dict) -> dict[tuple[int, int, int, int], MapData]:
        """The distinct maps of a batch of scenes (those not in `known`, which is updated), every map table
        read in one ranged pass."""
        todo: dict[tuple[int, int, int, int], int] = {}
        for i in idx.tolist():
            key = self._map_key(i)
            if key not in known and key not in todo:
                todo[key] = i
        if todo:
            scene_rows = np.array(list(todo.values()), dtype=np.int64)
            rows = self.scene_rows(scene_rows, {t: None for t in MAP_TABLES})
            for m, key in enumerate(todo):
                tables, base = {}, {}
                for t in MAP_TABLES:
                    lo, hi = rows[t].offsets[m], rows[t].offsets[m + 1]
                    tables[t] = {name: col[lo:hi] for name, col in rows[t].columns.items()}
                    base[t] = int(lo)
                known[key] = build_map(tables, base)
        return known

    def iter_scenes(self, batch_size: int = 256, batch_states: int = 1 << 22) -> Iterator[Scene]:
        """Every scene in order, read in batches of at most `batch_size` scenes and about `batch_states`
        states (bounded by agents x steps), so that long fleet-log scenes do not fill memory."""
        maps: dict[tuple[int, int, int, int], MapData] = {}
        s = self.scene_table
        bound = np.cumsum(s["agent_count"].astype(np.int64) * s["num_steps"].astype(np.int64))
        start, n = 0, len(self)
        while start < n:
            before = bound[start - 1] if start else 0
            stop = min(start + batch_size, int(np.searchsorted(bound, before + batch_states, side="right")), n)
            stop = max(stop, start + 1)
            yield from self.scenes(range(start, stop), maps)
            if len(maps) > 64:
                maps.clear()
            start = stop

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
            key = (reader.chunk, reader.length)
            if key not in plans:
                plans[key] = RangePlan(reader.chunk, reader.length, starts, counts, reader.dir)
            out[name] = reader.read_plan(plans[key])
        return out

    def _prefetch_columns(self, table, columns, starts, counts, plans) -> None:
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
