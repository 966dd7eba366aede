"""`emp query`: SQL over a store's tables (duckdb views; no file access from SQL)."""

from __future__ import annotations

import json
import math
import os
import sys
from pathlib import Path

import typer
from rich.table import Table

from emp_cli.console import console
from emp_data.errors import ConfigError

FORMATS = ("table", "csv", "json", "parquet")
DEFAULT_TIMEOUT_S = 600.0


def _json_value(v):
    if isinstance(v, float) and (math.isnan(v) or math.isinf(v)):
        return None
    if isinstance(v, bytes):
        return v.hex()
    if isinstance(v, int | float | str | bool) or v is None:
        return v
    if isinstance(v, list):
        return [_json_value(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _json_value(x) for k, x in v.items()}
    return str(v)


def write_parquet(batches, schema, out: Path) -> int:
    """Stream the result into `out` (temporary file, then rename: never a half-written file)."""
    import pyarrow.parquet as pq

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
    rows = 0
    try:
        with pq.ParquetWriter(tmp, schema) as w:
            for b in batches:
                w.write_batch(b)
                rows += b.num_rows
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return rows


def register(app: typer.Typer) -> None:
    @app.command("query")
    def query(
        store: str = typer.Argument(..., help="Store path or registered name."),
        sql: str = typer.Argument(..., help="SQL over the views scenes, agents, states, lanes, lane_points, ..."),
        fmt: str = typer.Option("table", "--format", "-f", help="table, csv, json (an array of row objects) "
                                "or parquet (needs --out)."),
        out: Path = typer.Option(None, "--out", "-o", help="Output file for --format parquet."),
        max_rows: int = typer.Option(100, help="Rows shown by --format table."),
        timeout: float = typer.Option(DEFAULT_TIMEOUT_S, "--timeout", metavar="SECONDS",
                                      help="Stop the query after this many seconds (0: no limit)."),
        memory_limit: str = typer.Option(None, "--memory-limit", metavar="SIZE",
                                         help="Memory the query may use, e.g. 4GB, 512MiB or 50% of RAM "
                                              "[default: 25%]; beyond it duckdb spills to a private temp "
                                              "folder or stops with a one-line error."),
        threads: int = typer.Option(None, "--threads", min=1, help="duckdb threads [default: every core]."),
    ) -> None:
        """Run SQL (duckdb) over a store. SQL cannot read or write files; only --format parquet --out
        writes, and the toolkit does the writing. Columns and derived join keys: docs/stats.md; the
        views agents_named, lanes_named, lane_links_named and polygons_named show codes as names.

        Example: emp query av2-val "SELECT object_type, count(*) FROM agents_named GROUP BY object_type"
        """
        from emp_data.sql import StoreSQL
        from emp_data.store import open_store

        if fmt not in FORMATS:
            raise ConfigError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
        if fmt == "parquet" and out is None:
            raise ConfigError("--format parquet needs --out FILE")
        if out is not None and fmt != "parquet":
            raise ConfigError("--out is only for --format parquet (csv / json go to stdout)")
        with StoreSQL(open_store(store), threads=threads, memory_limit=memory_limit, timeout=timeout) as db:
            _run(db, sql, fmt, out, max_rows)


def _run(db, sql: str, fmt: str, out: Path | None, max_rows: int) -> None:
    """Print or write the result of `sql` in `fmt` (streamed, except the first rows of a table)."""
    if fmt == "table":
        schema, batches = db.batches(sql, rows_per_batch=max_rows + 1)
        rows: list[dict] = []
        for b in batches:
            rows.extend(b.to_pylist())
            if len(rows) > max_rows:
                break
        batches.close()  # stops the query's clock when the rows shown are read
        t = Table(show_lines=False)
        for name in schema.names:
            t.add_column(name, overflow="fold")
        for r in rows[:max_rows]:
            t.add_row(*("NULL" if v is None else str(v) for v in r.values()))
        console.print(t)
        if len(rows) > max_rows:
            console.print(f"(first {max_rows} rows shown; use --format csv for all)")
        return
    schema, batches = db.batches(sql)
    if fmt == "parquet":
        n = write_parquet(batches, schema, out)
        console.print(f"wrote {n:,} rows to {out}", highlight=False)
        return
    stream = sys.stdout
    if fmt == "csv":
        import pyarrow.csv as pacsv

        sink = sys.stdout.buffer
        header = True
        for b in batches:
            pacsv.write_csv(b, sink, pacsv.WriteOptions(include_header=header))
            header = False
        if header:  # no rows: still the header
            sink.write((",".join(schema.names) + "\n").encode())
        sink.flush()
        return
    stream.write("[")
    first = True
    for b in batches:
        for r in b.to_pylist():
            stream.write(("\n" if first else ",\n") + json.dumps({k: _json_value(v) for k, v in r.items()}))
            first = False
    stream.write("\n]\n" if not first else "]\n")
    stream.flush()
