"""duckdb views over a scenario store: `emp query` and `emp stats` run SQL on these.

Every table of the store is a view of the same name (scenes, agents, states, lanes, lane_points,
lane_links, timestamps, polygons, polygon_points), with the schema's columns plus a few derived ones
that make joins possible without knowing the (start, count) layout:

    scenes.scene_index                      row number of the scene
    agents.agent_index, agents.scene_index  global agent row, the scene it belongs to
    states.agent_index, .scene_index, .step the agent row, its scene, and the scene step of the state
    timestamps.scene_index, timestamps.step
    lanes.lane_index, lane_links.lane_index, lane_points.lane_index, lane_points.part
                                            ('centerline' | 'left' | 'right')
    polygons.polygon_index, polygon_points.polygon_index

Views are streamed from the store in chunk-aligned record batches, a fresh stream per scan (so a
table may appear several times in one query). Before a query runs, its plan (EXPLAIN) tells which
columns the scans project; only those are read from zarr, the rest of each batch is null and never
looked at. Nothing is materialised whole unless the query itself needs it.

The `*_named` views (agents_named, lanes_named, lane_links_named, polygons_named) are the same tables
with their code columns decoded to names by the store's code tables.

Safety and limits: emp_data/sql_sandbox.py. SQL cannot read or write any file (duckdb's temp folder is
a private one the toolkit creates and removes; COPY, ATTACH, INSTALL, ... are refused by statement type),
and memory, threads and time are bounded. Results are written by the toolkit (`write_parquet`), never by
SQL.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa

from emp_data.columnar import REFERENCES
from emp_data.errors import EmpError, StoreError
from emp_data.schema import CHUNK_ELEMENTS, CHUNKS_PER_SHARD, TABLES
from emp_data.sql_sandbox import SandboxedConnection
from emp_data.storage.codec import ArrayMeta, check_schema_dtype, decode_shard, parse_meta

DERIVED: dict[str, dict[str, pa.DataType]] = {
    "scenes": {"scene_index": pa.int64()},
    "agents": {"agent_index": pa.int64(), "scene_index": pa.int64()},
    "states": {"agent_index": pa.int64(), "scene_index": pa.int64(), "step": pa.int32()},
    "timestamps": {"scene_index": pa.int64(), "step": pa.int32()},
    "lanes": {"lane_index": pa.int64()},
    "lane_links": {"lane_index": pa.int64()},
    "lane_points": {"lane_index": pa.int64(), "part": pa.string()},
    "polygons": {"polygon_index": pa.int64()},
    "polygon_points": {"polygon_index": pa.int64()},
}
VIEWS = tuple(TABLES)
LANE_PARTS = ("centerline", "left", "right")


def _arrow_type(dtype: str) -> pa.DataType:
    return pa.large_string() if dtype == "str" else pa.from_numpy_dtype(np.dtype(dtype))


def table_schema(table: str) -> pa.Schema:
    fields = [pa.field(n, _arrow_type(c.dtype)) for n, c in TABLES[table].items()]
    fields += [pa.field(n, t) for n, t in DERIVED[table].items()]
    return pa.schema(fields)


def shards_of(store: Any) -> list[Any]:
    return list(getattr(store, "shards", [store]))


class ShardScan:
    """Sequential reads of one local array of a store: one read per shard file and no chunk cache, about
    twice as fast as chunk-by-chunk reads for scans. The bytes are decoded (and their checksums checked)
    by `emp_data.storage.codec`, as the store reader does. `open` gives None where the store is remote
    or the array's layout is not one the codec reads, and callers fall back to `store.column`."""

    def __init__(self, store_path: str, rel: str, meta: ArrayMeta) -> None:
        self.store_path, self.rel, self.meta = store_path, rel, meta
        self.path = os.path.join(store_path, rel)
        self.length, self.dtype, self.chunk, self.shard = meta.length, meta.dtype, meta.chunk, meta.shard
        self.per_shard = meta.per_shard
        self._prefix = os.path.join(self.path, meta.key_prefix)

    @classmethod
    def open(cls, store: Any, table: str, column: str) -> ShardScan | None:
        root = str(getattr(store, "path", ""))
        if "://" in root or not root:
            return None
        rel = f"{table}/{column}"
        where = f"{root}: array {rel} ({os.path.join(root, rel, 'zarr.json')})"
        try:
            with open(os.path.join(root, rel, "zarr.json"), encoding="utf-8") as f:
                meta = parse_meta(json.load(f), where)
        except (OSError, ValueError, StoreError):
            return None  # the store reader gives the message (it checked the same metadata at open)
        check_schema_dtype(meta, rel, where)
        return cls(root, rel, meta)

    def _where(self, s: int) -> str:
        return f"{self.store_path}: array {self.rel} ({self._prefix}{s})"

    def _shard_chunks(self, s: int, wanted: np.ndarray | None = None) -> dict[int, np.ndarray]:
        """Decoded chunks (index within the shard -> values) of shard `s`, all or only `wanted`."""
        try:
            with open(self._prefix + str(s), "rb") as f:
                buf = f.read()
        except FileNotFoundError as err:  # our writer writes every shard: a missing one is damage
            raise StoreError(f"{self._where(s)}: the shard file is missing") from err
        return decode_shard(buf, self.meta, self._where(s), None if wanted is None else wanted.tolist())

    def read(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        stop = self.length if stop is None else stop
        if not 0 <= start <= stop <= self.length:
            raise StoreError(f"{self.path}: rows {start}:{stop} outside the array of {self.length} rows")
        out = np.empty(stop - start, dtype=self.dtype)
        for s in range(start // self.shard, (stop - 1) // self.shard + 1 if stop > start else 0):
            base = s * self.shard
            k0 = max(start - base, 0) // self.chunk
            k1 = (min(stop - base, self.shard) - 1) // self.chunk
            for k, values in self._shard_chunks(s, np.arange(k0, k1 + 1)).items():
                lo = base + k * self.chunk
                a, b = max(lo, start), min(lo + self.chunk, stop)
                out[a - start : b - start] = values[a - lo : b - lo]
        return out

    def take(self, rows: np.ndarray) -> np.ndarray:
        """Values at arbitrary rows; only the chunks holding them are decoded."""
        rows = np.asarray(rows, dtype=np.int64)
        out = np.empty(len(rows), dtype=self.dtype)
        if len(rows) == 0:
            return out
        if rows.min() < 0 or rows.max() >= self.length:
            raise StoreError(f"{self.path}: row index outside the array of {self.length} rows")
        order = np.argsort(rows, kind="stable")
        srt = rows[order]
        shard_of = srt // self.shard
        cuts = np.flatnonzero(np.diff(shard_of)) + 1
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(srt)], strict=True):
            s = int(shard_of[lo])
            local = srt[lo:hi] - s * self.shard
            k = local // self.chunk
            chunks = self._shard_chunks(s, np.unique(k))
            vals = np.empty(hi - lo, dtype=self.dtype)
            for kk, values in chunks.items():
                sel = k == kk
                vals[sel] = values[local[sel] - kk * self.chunk]
            out[order[lo:hi]] = vals
        return out


def read_column(shard: Any, table: str, column: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
    """A numeric column (or a row range of it) of one store: a shard scan where the layout allows."""
    scan = ShardScan.open(shard, table, column)
    if scan is None:
        return shard.column(table, column, start, stop)
    return scan.read(0 if start is None else start, stop)


def take_column(shard: Any, table: str, column: str, rows: np.ndarray) -> np.ndarray:
    scan = ShardScan.open(shard, table, column)
    if scan is not None:
        return scan.take(rows)
    rows = np.asarray(rows, dtype=np.int64)
    out = np.empty(len(rows), dtype=np.dtype(TABLES[table][column].dtype))
    order = np.argsort(rows, kind="stable")
    srt = rows[order]
    block = srt // (1 << 19)  # contiguous blocks: each chunk decoded once, memory bounded
    cuts = np.flatnonzero(np.diff(block)) + 1
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, len(srt)], strict=True):
        a, b = int(srt[lo]), int(srt[hi - 1]) + 1
        out[order[lo:hi]] = shard.column(table, column, a, b)[srt[lo:hi] - a]
    return out


class _Owners:
    """Row -> owning row lookups for one shard (agent of a state, scene of an agent, ...), loaded
    lazily and kept: they are small next to the tables they index."""

    def __init__(self, shard: Any) -> None:
        self.shard = shard
        self._cache: dict[str, Any] = {}

    def _col(self, table: str, col: str) -> np.ndarray:
        key = f"{table}.{col}"
        if key not in self._cache:
            self._cache[key] = np.asarray(read_column(self.shard, table, col), dtype=np.int64)
        return self._cache[key]

    def owner(self, starts: np.ndarray, rows: np.ndarray) -> np.ndarray:
        # the last range starting at or before the row: empty ranges share a start and are skipped
        return np.searchsorted(starts, rows, side="right") - 1

    def scene_of_agent(self, rows: np.ndarray) -> np.ndarray:
        return self.owner(self.shard.scene_table["agent_start"].astype(np.int64), rows)

    def agent_of_state(self, rows: np.ndarray) -> np.ndarray:
        return self.owner(self._col("agents", "state_start"), rows)

    def lane_parts(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(start, lane, part) of every non-empty lane polyline, sorted by start."""
        if "lane_parts" not in self._cache:
            starts, lanes, parts = [], [], []
            for k, p in enumerate(LANE_PARTS):
                s = self._col("lanes", f"{p}_start")
                c = self._col("lanes", f"{p}_count")
                nz = np.flatnonzero(c > 0)
                starts.append(s[nz])
                lanes.append(nz)
                parts.append(np.full(len(nz), k, dtype=np.int8))
            s, ln, pt = np.concatenate(starts), np.concatenate(lanes), np.concatenate(parts)
            order = np.argsort(s, kind="stable")
            self._cache["lane_parts"] = (s[order], ln[order], pt[order])
        return self._cache["lane_parts"]


class LazyTable:
    """One store table as an Arrow stream factory (the PyCapsule stream protocol duckdb scans)."""

    def __init__(self, store: Any, table: str, owners: list[_Owners]) -> None:
        self.store = store
        self.table = table
        self.schema = table_schema(table)
        self.owners = owners
        self.needed: set[str] | None = None  # None: every column
        # a store error raised while duckdb pulls batches reaches the caller wrapped in duckdb's own
        # error with a whole Python traceback flattened into it: keep the original to raise instead
        self.failure: EmpError | None = None
        self.batch_rows = CHUNK_ELEMENTS[table] * CHUNKS_PER_SHARD  # one zarr shard per batch

    def __arrow_c_stream__(self, requested_schema: Any = None) -> Any:
        reader = pa.RecordBatchReader.from_batches(self.schema, self._batches(self.needed))
        return reader.__arrow_c_stream__(requested_schema)

    def _batches(self, needed: set[str] | None) -> Iterator[pa.RecordBatch]:
        try:
            yield from self._shard_batches(needed)
        except EmpError as err:
            self.failure = err
            raise

    def _shard_batches(self, needed: set[str] | None) -> Iterator[pa.RecordBatch]:
        base = {t: 0 for t in TABLES}
        for shard, owners in zip(shards_of(self.store), self.owners, strict=True):
            n = shard.num_rows(self.table)
            for start in range(0, n, self.batch_rows):
                stop = min(start + self.batch_rows, n)
                yield self._batch(shard, owners, start, stop, base, needed)
            for t in TABLES:
                base[t] += shard.num_rows(t)

    def _batch(self, shard, owners: _Owners, start: int, stop: int, base: dict[str, int], needed) -> pa.RecordBatch:
        n = stop - start
        arrays = []
        rows = None
        for f in self.schema:
            name = f.name
            if needed is not None and name not in needed:
                arrays.append(pa.nulls(n, f.type))
                continue
            if name in TABLES[self.table]:
                if TABLES[self.table][name].is_string:
                    arrays.append(shard.arrow_column(self.table, name, start, stop))
                    continue
                a = read_column(shard, self.table, name, start, stop)
                target = REFERENCES.get((self.table, name))
                if target and base[target]:
                    a = a.astype(np.int64) + base[target]
                arrays.append(pa.array(a, type=f.type))
                continue
            if rows is None:
                rows = np.arange(start, stop, dtype=np.int64)
            arrays.append(pa.array(self._derived(name, owners, rows, base), type=f.type))
        return pa.RecordBatch.from_arrays(arrays, schema=self.schema)

    def _derived(self, name: str, owners: _Owners, rows: np.ndarray, base: dict[str, int]) -> Any:
        t = self.table
        if t == "scenes":
            return rows + base["scenes"]
        if t == "agents":
            return rows + base["agents"] if name == "agent_index" else owners.scene_of_agent(rows) + base["scenes"]
        if t == "states":
            agent = owners.agent_of_state(rows)
            if name == "agent_index":
                return agent + base["agents"]
            if name == "scene_index":
                return owners.scene_of_agent(agent) + base["scenes"]
            first = owners._col("agents", "first_step")[agent]
            return (first + rows - owners._col("agents", "state_start")[agent]).astype(np.int32)
        if t == "timestamps":
            starts = owners.shard.scene_table["step_start"].astype(np.int64)
            scene = owners.owner(starts, rows)
            return scene + base["scenes"] if name == "scene_index" else (rows - starts[scene]).astype(np.int32)
        if t in ("lanes", "polygons"):
            return rows + base[t]
        if t == "lane_links":
            return owners.owner(owners._col("lanes", "link_start"), rows) + base["lanes"]
        if t == "lane_points":
            s, lane, part = owners.lane_parts()
            k = owners.owner(s, rows)
            if name == "lane_index":
                return lane[k] + base["lanes"]
            return np.asarray(LANE_PARTS, dtype=object)[part[k]]
        if t == "polygon_points":
            return owners.owner(owners._col("polygons", "point_start"), rows) + base["polygons"]
        raise KeyError(name)


# Code columns and the code table that names their values: the `*_named` views decode them.
CODED_COLUMNS: dict[str, dict[str, str]] = {
    "agents": {"object_type": "object_type", "category": "track_category"},
    "lanes": {"lane_type": "lane_type"},
    "lane_links": {"kind": "link_kind"},
    "polygons": {"kind": "polygon_kind"},
}


def _decode(column: str, table: dict[str, int]) -> str:
    """A SQL CASE giving each code's name; a code the table lacks shows as 'code N', never NULL."""
    cases = " ".join(f"WHEN {int(code)} THEN '{name}'" for name, code in sorted(table.items(), key=lambda kv: kv[1])
                     if re.fullmatch(r"[A-Za-z0-9_ ]+", name))
    return f"CASE {column} {cases} ELSE 'code ' || {column} END"


def named_view_sql(store: Any, table: str) -> str:
    """`SELECT * REPLACE (...)` over a store view, with its code columns as names (store attributes'
    code tables, the schema's where a store has none)."""
    from emp_data.schema import CODE_TABLES

    parts = []
    for column, code_name in CODED_COLUMNS[table].items():
        try:
            codes = store.code_table(code_name) or CODE_TABLES[code_name]
        except (AttributeError, KeyError):
            codes = CODE_TABLES[code_name]
        parts.append(f"{_decode(column, codes)} AS {column}")
    return f"SELECT * REPLACE ({', '.join(parts)}) FROM {table}"


class StoreSQL:
    """A sandboxed duckdb connection (emp_data/sql_sandbox.py) with the store's tables as views;
    `sql()` runs one query safely.

    Besides the views of VIEWS, `agents_named`, `lanes_named`, `lane_links_named` and `polygons_named`
    are the same tables with their code columns (object_type, category, lane_type, kind) as names.
    `memory_limit` ("4GB", "25%"; default a quarter of RAM), `threads` and `timeout` (seconds, None or 0:
    none) are fixed for the connection's life. Run every query through `sql()` (or `arrow()` /
    `batches()`): it checks the statement, sets the columns each view streams and the clock, so the
    connection itself is kept private. `close()` (or a `with` block) removes the private temp folder.
    """

    def __init__(self, store: Any, *, threads: int | None = None, memory_limit: str | None = None,
                 timeout: float | None = None) -> None:
        self.store = store
        owners = [_Owners(s) for s in shards_of(store)]
        self._box = SandboxedConnection(memory_limit=memory_limit, threads=threads, timeout=timeout)
        self._con = self._box.raw
        self.tables: dict[str, LazyTable] = {}
        for name in VIEWS:
            lazy = LazyTable(store, name, owners)
            self.tables[name] = lazy
            self._con.register(name, lazy)
        for name in CODED_COLUMNS:
            self._con.execute(f"CREATE VIEW {name}_named AS {named_view_sql(store, name)}")
        self._box.lock()

    @property
    def temp_directory(self) -> str:
        """The private folder duckdb may spill to (the only path SQL could name)."""
        return self._box.folder.path

    def close(self) -> None:
        self._box.close()

    def __enter__(self) -> StoreSQL:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def register(self, name: str, table: pa.Table) -> None:
        """Add an in-memory Arrow table (e.g. columns already read for several queries)."""
        if name in self.tables:
            raise ValueError(f"{name!r} is a store view")
        self._con.register(name, table)

    def _plan_columns(self, query: str) -> set[str] | None:
        """Column names the plan's Arrow scans touch (projections and pushed filters), or None
        when the plan cannot be had (then every column is read)."""
        try:
            rows = self._con.execute(f"EXPLAIN (FORMAT json) {query}").fetchall()
        except duckdb.Error:
            return None
        words: set[str] = set()
        saw_scan = False

        def walk(node: Any) -> None:
            nonlocal saw_scan
            if isinstance(node, dict):
                info = node.get("extra_info") or {}
                if "ARROW" in str(node.get("name", "")).upper() or "ARROW" in str(info.get("Function", "")).upper():
                    saw_scan = True
                    words.update(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", json.dumps(info)))
                for child in node.get("children", []):
                    walk(child)
            elif isinstance(node, list):
                for child in node:
                    walk(child)

        try:
            for _, plan in rows:
                walk(json.loads(plan))
        except (ValueError, TypeError):
            return None
        return words if saw_scan else set()

    def _prepare(self, query: str) -> None:
        self._box.check_statements(query)
        needed = self._plan_columns(query)
        for t in self.tables.values():
            t.needed = None if needed is None else {c for c in t.schema.names if c in needed}
            t.failure = None

    def _error(self, err: Exception) -> EmpError:
        """The one line to raise for `err`: a store's own error (it names store, array and file) when a
        table stream failed underneath duckdb, else the sandbox's reading of the SQL error."""
        for t in self.tables.values():
            if t.failure is not None:
                return t.failure
        return self._box.sql_error(err)

    def sql(self, query: str) -> duckdb.DuckDBPyConnection:
        """Run `query` now and return the cursor (fetchall / fetchone). A SQL error, a refused
        statement, the time or memory limit each become one InputError line."""
        self._prepare(query)
        try:
            with self._box.limit():
                return self._con.execute(query)
        except duckdb.Error as err:
            raise self._error(err) from err

    def arrow(self, query: str) -> pa.Table:
        """The whole result as an Arrow table."""
        self._prepare(query)
        try:
            with self._box.limit():
                rel = self._con.sql(query)  # statements other than queries run here and give None
                return pa.table({}) if rel is None else rel.to_arrow_table()
        except duckdb.Error as err:
            raise self._error(err) from err

    def batches(self, query: str, rows_per_batch: int = 65536) -> tuple[pa.Schema, Iterator[pa.RecordBatch]]:
        """The result as a stream of record batches (csv / json / parquet output never hold it whole).
        The time limit runs until the last batch is read."""
        self._prepare(query)
        stop = self._box.start_timer()
        try:
            rel = self._con.sql(query)
            if rel is None:
                stop()
                return pa.schema([]), iter(())
            reader = rel.to_arrow_reader(rows_per_batch)
        except duckdb.Error as err:
            stop()
            raise self._error(err) from err

        def gen() -> Iterator[pa.RecordBatch]:
            try:
                yield from reader
            except (duckdb.Error, pa.ArrowException, OSError) as err:  # duckdb's, as Arrow's in a stream
                raise self._error(err) from err
            finally:
                stop()

        return reader.schema, gen()
