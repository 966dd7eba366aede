"""Read fleet-log files with polars and turn the user's columns into canonical per-log rows.

`plan_logs` makes one cheap pass over each file's log-id column to find the logs and where their rows
are (a contiguous row range is read with a slice, which Parquet serves from the row groups it needs);
`load_log` then reads one log, converts units and conventions, drops and reports bad rows, sorts,
de-duplicates and flags jumps, and returns `LogRows` ready for resampling. All of it is columnar:
polars expressions and numpy, no Python loop over rows.

Row numbers in messages count the file's data rows from 0 (a CSV header is not a row).
"""

from __future__ import annotations

import glob
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from emp_adapters.base import ImportReport
from emp_adapters.logs.geo import Projection
from emp_adapters.logs.mapping import NS_PER_UNIT, Mapping, ValueTable
from emp_adapters.logs.resample import TrackRows
from emp_data.errors import InputError
from emp_data.schema import ObjectType

SUFFIXES = {
    ".parquet": "parquet",
    ".pq": "parquet",
    ".csv": "csv",
    ".tsv": "csv",
    ".arrow": "ipc",
    ".ipc": "ipc",
    ".feather": "ipc",
    ".ndjson": "ndjson",
    ".jsonl": "ndjson",
}
ROW = "__row"


# ----------------------------------------------------------------------------------------------------
# Files


def expand_tracks(pattern: str) -> list[Path]:
    """A file, a folder (its readable files) or a glob, sorted; an error when it names nothing."""
    p = Path(pattern)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in SUFFIXES)
    elif any(ch in pattern for ch in "*?["):
        files = sorted(Path(f) for f in glob.glob(pattern, recursive=True) if Path(f).is_file())
    else:
        files = [p]
    if not files:
        raise InputError(f"{pattern}: no track files match (readable: {', '.join(SUFFIXES)})")
    for f in files:
        if not f.exists():
            raise InputError(f"{f}: track file not found")
        if f.suffix.lower() not in SUFFIXES:
            raise InputError(f"{f}: unknown track file type {f.suffix!r}; readable: {', '.join(SUFFIXES)}")
    return files


def scan(path: Path, mapping: Mapping) -> pl.LazyFrame:
    """A lazy frame over one track file (ids read as strings, so '007' stays '007')."""
    kind = SUFFIXES[path.suffix.lower()]
    try:
        if kind == "parquet":
            return pl.scan_parquet(path)
        if kind == "ipc":
            return pl.scan_ipc(path)
        if kind == "ndjson":
            return pl.scan_ndjson(path, infer_schema_length=10_000)
        ids = [c for c in (mapping.tracks.log_id, mapping.tracks.track_id) if c]
        if mapping.tracks.object_type is not None:
            ids.append(mapping.tracks.object_type.column)
        return pl.scan_csv(
            path,
            separator="\t" if path.suffix.lower() == ".tsv" else ",",
            schema_overrides={c: pl.String for c in ids},
            infer_schema_length=10_000,
        )
    except (OSError, pl.exceptions.PolarsError) as err:
        raise InputError(f"{path}: cannot read as {kind} ({err})") from err


def file_schema(path: Path, mapping: Mapping) -> pl.Schema:
    try:
        return scan(path, mapping).collect_schema()
    except (OSError, pl.exceptions.PolarsError) as err:
        raise InputError(f"{path}: cannot read as {SUFFIXES[path.suffix.lower()]} ({_short(err)})") from err


def missing_columns(path: Path, mapping: Mapping, schema: pl.Schema) -> str | None:
    """A message naming the first mapped column the file lacks, or None."""
    for target, column in mapping.tracks.source_columns().items():
        if column not in schema:
            have = ", ".join(list(schema)[:20])
            return f"column {column!r} (mapped to [tracks] {target}) is not in the file; its columns: {have}"
    return None


def _short(err: Exception) -> str:
    return str(err).strip().splitlines()[0][:200]


# ----------------------------------------------------------------------------------------------------
# Planning: which logs, in which files, at which rows


@dataclass(frozen=True)
class Piece:
    file: Path
    offset: int  # first row of the log in the file (contiguous) ...
    length: int  # ... and its row count; length -1: the log's rows are scattered (filter on log id)


@dataclass
class LogTask:
    log_id: str
    pieces: list[Piece]
    rows: int


def plan_logs(files: list[Path], mapping: Mapping, issues: ImportReport) -> tuple[list[LogTask], tuple | None]:
    """Find every log and its row ranges; returns the tasks (in first-seen order) and, for lat/lon
    logs, the data's centre (lat, lon) for the default projection."""
    tasks: dict[str, LogTask] = {}
    lat_lo, lat_hi, lon_lo, lon_hi = math.inf, -math.inf, math.inf, -math.inf
    tm = mapping.tracks
    for path in files:
        schema = file_schema(path, mapping)
        msg = missing_columns(path, mapping, schema)
        if msg is not None:
            issues.problem(path, msg + "; file skipped")
            issues.count("files skipped")
            continue
        lf = scan(path, mapping)
        if tm.log_id is None:
            n = int(lf.select(pl.len()).collect().item())
            groups = [(path.stem, 0, n - 1, n)]
        else:
            df = (
                lf.select(pl.col(tm.log_id).cast(pl.String).alias("log"))
                .with_row_index(ROW)
                .group_by("log", maintain_order=True)
                .agg(pl.col(ROW).min().alias("lo"), pl.col(ROW).max().alias("hi"), pl.len().alias("n"))
                .collect(engine="streaming")
            )
            groups = list(df.iter_rows())
        for log, lo, hi, n in groups:
            if log is None:
                issues.problem(path, f"{n} rows (first: row {lo}) have no log id in column {tm.log_id!r}; dropped")
                issues.count("rows dropped: no log id", n)
                continue
            piece = Piece(path, int(lo), int(n)) if hi - lo + 1 == n else Piece(path, 0, -1)
            task = tasks.setdefault(str(log), LogTask(str(log), [], 0))
            task.pieces.append(piece)
            task.rows += int(n)
        if tm.geographic:
            # the centre of the in-range values only: an out-of-range row is reported by the row checks,
            # and a file of them (lat/lon swapped, metres) finds no centre and says so
            lat, lon = pl.col(tm.lat).cast(pl.Float64, strict=False), pl.col(tm.lon).cast(pl.Float64, strict=False)
            ok = (lat.abs() <= 90.0) & (lon.abs() <= 180.0)
            b = lf.select(
                lat.filter(ok).min().alias("a"),
                lat.filter(ok).max().alias("b"),
                lon.filter(ok).min().alias("c"),
                lon.filter(ok).max().alias("d"),
            ).collect()
            a, bb, c, d = (b.item(0, i) for i in range(4))
            if None not in (a, bb, c, d):
                lat_lo, lat_hi = min(lat_lo, a), max(lat_hi, bb)
                lon_lo, lon_hi = min(lon_lo, c), max(lon_hi, d)
    centre = None
    if tm.geographic and math.isfinite(lat_lo):
        centre = ((lat_lo + lat_hi) / 2, (lon_lo + lon_hi) / 2)
    return list(tasks.values()), centre


# ----------------------------------------------------------------------------------------------------
# Conversion of one file's columns to canonical ones


def _time_expr(mapping: Mapping, dtype: pl.DataType) -> pl.Expr:
    spec = mapping.tracks.timestamp
    c = pl.col(spec.column)
    if dtype == pl.Date:
        return c.cast(pl.Datetime("ns")).dt.epoch("ns")
    if isinstance(dtype, pl.Datetime):
        return c.dt.epoch("ns")
    if dtype == pl.String:
        if spec.unit == "datetime":
            parsed = c.str.to_datetime(format=spec.format, strict=False, time_unit="ns", time_zone="UTC")
            return parsed.dt.epoch("ns")
        c = c.cast(pl.Float64, strict=False)
        dtype = pl.Float64
    factor = NS_PER_UNIT.get(spec.unit, 1)
    if dtype.is_integer():
        return c.cast(pl.Int64) * factor
    # float64 epoch seconds resolve ~0.2 us; rounding float times to the microsecond keeps a log sampled on
    # round times (0.05 s, 0.10 s ...) exactly on the grid instead of 100 ns off it
    return (c.cast(pl.Float64).fill_nan(None) * (factor / 1000)).round(0).cast(pl.Int64) * 1000


def _float(column: str, scale: float = 1.0) -> pl.Expr:
    e = pl.col(column).cast(pl.Float64, strict=False)
    return e * scale if scale != 1.0 else e


def canonical_exprs(mapping: Mapping, schema: pl.Schema) -> list[pl.Expr]:
    """Expressions giving the canonical columns: track, t (int64 ns), x / y (metres, or lat / lon),
    heading (rad ENU), speed or vx / vy (m/s), label, length, width."""
    tm = mapping.tracks
    ts = tm.timestamp
    out = [
        pl.col(ROW).cast(pl.Int64),
        pl.col(tm.track_id).cast(pl.String).alias("track"),
        _time_expr(mapping, schema[ts.column]).alias("t"),
    ]
    if tm.geographic:
        out += [_float(tm.lat).alias("lat"), _float(tm.lon).alias("lon")]
    else:
        out += [_float(tm.x.column, tm.x.scale).alias("x"), _float(tm.y.column, tm.y.scale).alias("y")]
    if tm.heading is not None:
        h = _float(tm.heading.column)
        if tm.heading.unit == "deg":
            h = h * (math.pi / 180.0)
        if tm.heading.convention == "compass":  # 0 = north, clockwise -> 0 = east, counter-clockwise
            h = math.pi / 2 - h
        out.append(h.alias("heading"))
    for name in ("speed", "vx", "vy"):
        spec = getattr(tm, name)
        if spec is not None:
            out.append(_float(spec.column, spec.scale).alias(name))
    if tm.object_type is not None:
        out.append(pl.col(tm.object_type.column).cast(pl.String).alias("label"))
    for name in ("length", "width"):
        spec = getattr(tm, name)
        if spec is not None:
            out.append(_float(spec.column, spec.scale).alias(name))
    return out


def read_piece(piece: Piece, log_id: str, mapping: Mapping) -> pl.DataFrame:
    schema = file_schema(piece.file, mapping)
    # a fresh scan: building on a LazyFrame whose schema was collected loses the slice pushdown (10x slower)
    lf = scan(piece.file, mapping)
    if piece.length >= 0:
        lf = lf.slice(piece.offset, piece.length).with_row_index(ROW, offset=piece.offset)
    else:
        lf = lf.with_row_index(ROW).filter(pl.col(mapping.tracks.log_id).cast(pl.String) == log_id)
    try:
        return lf.select(canonical_exprs(mapping, schema)).collect()
    except pl.exceptions.PolarsError as err:
        raise InputError(f"{piece.file}: cannot convert log {log_id!r} ({_short(err)})") from err


def read_scattered(path: Path, log_ids: list[str], mapping: Mapping) -> dict[str, pl.DataFrame]:
    """Several logs whose rows are scattered over one file, in one pass over it (a filter per log would
    read the whole file once per log)."""
    schema = file_schema(path, mapping)
    log = pl.col(mapping.tracks.log_id).cast(pl.String)
    lf = scan(path, mapping).with_row_index(ROW).filter(log.is_in(log_ids))
    try:
        df = lf.select(log.alias("__log"), *canonical_exprs(mapping, schema)).collect()
    except pl.exceptions.PolarsError as err:
        raise InputError(f"{path}: cannot convert logs {log_ids[0]!r}... ({_short(err)})") from err
    return {key[0]: part for key, part in df.partition_by("__log", as_dict=True, include_key=False).items()}


def raw_value(path: Path, mapping: Mapping, row: int, column: str) -> str:
    """The user's raw value at one row, for an error message."""
    try:
        v = scan(path, mapping).slice(row, 1).select(pl.col(column).cast(pl.String)).collect().item()
    except pl.exceptions.PolarsError:
        return "?"
    return "null" if v is None else repr(v)


# ----------------------------------------------------------------------------------------------------
# One log: bad rows, sort, duplicates, jumps


@dataclass
class LogRows:
    log_id: str
    rows: TrackRows
    track_ids: np.ndarray  # object [n_tracks], sorted
    object_type: np.ndarray  # int8 [n_tracks]
    length: np.ndarray | None  # float32 [n_tracks] (mean over rows), None when not mapped
    width: np.ndarray | None
    input_rows: int


def _row_checks(mapping: Mapping) -> list[tuple[str, pl.Expr, str, str]]:
    """(name, bad-row expression, message, counter) of every per-row check, in reporting order."""
    tm = mapping.tracks
    ts = tm.timestamp
    unit = "a datetime" if ts.unit == "datetime" else f"a number of {ts.unit}"
    checks = [
        ("t", pl.col("t").is_null(), f"column {ts.column!r}: timestamp {{raw}} is not {unit}", "bad timestamp"),
        ("track", pl.col("track").is_null(), f"column {tm.track_id!r}: missing track id", "no track id"),
    ]
    if tm.geographic:
        for col, name, lim in (("lat", tm.lat, 90.0), ("lon", tm.lon, 180.0)):
            bad = pl.col(col).is_null() | pl.col(col).is_nan() | (pl.col(col).abs() > lim)
            msg = f"column {name!r}: missing or out-of-range {col} (|{col}| > {lim:g})"
            checks.append((col, bad, msg, "bad coordinates"))
    else:
        bound = mapping.checks.max_abs_coordinate
        for col, spec in (("x", tm.x), ("y", tm.y)):
            bad = pl.col(col).is_null() | ~pl.col(col).is_finite() | (pl.col(col).abs() > bound)
            msg = f"column {spec.column!r}: NaN or absurd coordinate (|{col}| > max_abs_coordinate {bound:g})"
            checks.append((col, bad, msg, "bad coordinates"))
    if tm.heading is not None and tm.heading.unit == "rad":
        # no radian heading (even an unwrapped compass one) goes past 2.5 pi: such values are degrees
        lim = 2.5 * math.pi + 1e-6
        bad = pl.col("heading").is_finite() & (pl.col("heading").abs() > lim)
        msg = (f"column {tm.heading.column!r}: heading beyond +-2.5 pi rad, implausible for radians "
               '(degrees? set unit = "deg")')
        checks.append(("heading", bad, msg, "implausible heading"))
    return checks


def check_rows(df: pl.DataFrame, file: Path, mapping: Mapping, issues: ImportReport) -> pl.DataFrame:
    """Drop the rows no check accepts, each reported (first row, how many) and counted once."""
    checks = _row_checks(mapping)
    # every check in one pass over the frame; the usual clean frame costs one select and no filter
    masks = df.select(*[expr.fill_null(True).alias(name) for name, expr, _, _ in checks])
    if not masks.select(pl.any_horizontal(pl.all()).any()).item():
        return df
    rows = df[ROW].to_numpy()
    dropped = np.zeros(df.height, dtype=bool)
    for name, _, message, key in checks:
        bad = masks[name].to_numpy() & ~dropped  # a row bad in two ways is reported and counted once
        n = int(bad.sum())
        if n == 0:
            continue
        first = int(rows[np.argmax(bad)])
        if "{raw}" in message:
            message = message.replace("{raw}", raw_value(file, mapping, first, mapping.tracks.timestamp.column))
        more = f" and {n - 1} more rows" if n > 1 else ""
        issues.problem(file, f"{message} (row {first}{more}); dropped")
        issues.count(f"rows dropped: {key}", n)
        dropped |= bad
    return df.filter(pl.Series(~dropped))


def _drop_bad(df: pl.DataFrame, mask: pl.Expr, file: Path, what: str, issues: ImportReport, key: str) -> pl.DataFrame:
    bad = df.select(mask.alias("m"))["m"].fill_null(True)
    n = int(bad.sum())
    if n == 0:
        return df
    first = int(df.filter(bad)[ROW][0])
    issues.problem(file, f"{what} (row {first}{f' and {n - 1} more rows' if n > 1 else ''}); dropped")
    issues.count(key, n)
    return df.filter(~bad)


def label_codes(labels: pl.Series, table: ValueTable | None, issues: ImportReport) -> np.ndarray:
    """ObjectType code per row: the mapping's value table, then canonical names, else the default;
    every label that falls to the default is counted."""
    if table is None:
        return np.full(len(labels), int(ObjectType.UNKNOWN), dtype=np.int8)
    canonical = {t.name.lower(): int(t) for t in ObjectType}
    lookup = {label.strip().lower(): name for label, name in table.values.items()}
    uniques = labels.unique().to_list()
    code_of: dict[str | None, int] = {}
    default = canonical[table.default]
    for u in uniques:
        key = None if u is None else u.strip().lower()
        if key in lookup:
            code_of[u] = canonical[lookup[key]]
        elif key in canonical:
            code_of[u] = canonical[key]
        else:  # counted per label (a few labels: one comparison pass each)
            code_of[u] = default
            n = labels.null_count() if u is None else int((labels == u).sum())
            issues.count(f"rows with unmapped type label {'<missing>' if u is None else repr(u)} -> {table.default}", n)
    codes = labels.replace_strict(
        {k: v for k, v in code_of.items() if k is not None}, default=default, return_dtype=pl.Int8
    )
    return codes.fill_null(default).to_numpy().astype(np.int8)


def _per_track_mean(values: np.ndarray, track: np.ndarray, n: int) -> np.ndarray:
    ok = np.isfinite(values)
    s = np.bincount(track[ok], weights=values[ok], minlength=n)
    c = np.bincount(track[ok], minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.maximum(c, 1), np.nan).astype(np.float32)


def load_log(
    task: LogTask,
    mapping: Mapping,
    projection: Projection | None,
    issues: ImportReport,
    frames: list[pl.DataFrame] | None = None,
) -> LogRows:
    """One log's rows, checked, sorted and de-duplicated; `frames` are its pieces when already read."""
    if frames is None:
        frames = [read_piece(p, task.log_id, mapping) for p in task.pieces]
    file_of_piece = [p.file for p in task.pieces]
    checked = []
    for df, file in zip(frames, file_of_piece, strict=True):
        df = check_rows(df, file, mapping, issues)
        checked.append(df.with_columns(pl.lit(len(checked), dtype=pl.Int32).alias("__piece")))
    df = pl.concat(checked) if len(checked) > 1 else checked[0]
    del frames, checked
    tm = mapping.tracks
    file0 = file_of_piece[0]

    if tm.geographic:
        x, y = projection.to_xy(df["lat"].to_numpy(), df["lon"].to_numpy())
        df = df.drop("lat", "lon").with_columns(pl.Series("x", x), pl.Series("y", y))
        bound = mapping.checks.max_abs_coordinate
        df = _drop_bad(
            df,
            (pl.col("x").abs() > bound) | (pl.col("y").abs() > bound) | ~pl.col("x").is_finite(),
            file0,
            f"lat/lon projects farther than max_abs_coordinate = {bound:g} m from the origin",
            issues,
            "rows dropped: bad coordinates",
        )

    # dense track codes in the ids' lexical order (a scene's agents are sorted by track id)
    uniq = df["track"].unique().sort()
    codes_all = df["track"].replace_strict(uniq, pl.int_range(len(uniq), eager=True), return_dtype=pl.Int64)
    tc = codes_all.to_numpy()
    t = df["t"].to_numpy()
    pos = df["__piece"].to_numpy().astype(np.int64) * (1 << 40) + df[ROW].to_numpy()  # file order
    # sort by (track, time, file order): among duplicate timestamps the file's first row wins
    order = np.lexsort((pos, t, tc))
    tc, t, pos = tc[order], t[order], pos[order]
    same = tc[1:] == tc[:-1]
    issues.count("rows out of time order (sorted)", int(np.count_nonzero(same & (pos[1:] < pos[:-1]))))
    keep = np.ones(len(t), dtype=bool)
    keep[1:] = ~(same & (t[1:] == t[:-1]))
    take = order[keep]  # one gather per column: sorted, duplicates dropped

    def col(name: str) -> np.ndarray | None:
        if name not in df.columns:
            return None
        return df[name].to_numpy().astype(np.float64, copy=False)[take]

    x, y = col("x"), col("y")
    n_dup = int((~keep).sum())
    if n_dup:
        xs, ys = df["x"].to_numpy()[order], df["y"].to_numpy()[order]
        dup = ~keep[1:]
        differs = dup & ((xs[1:] != xs[:-1]) | (ys[1:] != ys[:-1]))
        issues.count("duplicate timestamps dropped (first row kept)", n_dup)
        issues.count("duplicate timestamps with different positions", int(differs.sum()))
    track, t, pos = tc[keep], t[keep], pos[keep]

    n_tracks = len(uniq)
    track_ids = uniq.to_numpy().astype(object)
    jump = _jumps(pos, track, t, x, y, track_ids, mapping, file_of_piece, issues)

    heading, speed, vx, vy = col("heading"), col("speed"), col("vx"), col("vy")
    for name, arr in (("heading", heading), ("speed", speed), ("vx", vx), ("vy", vy)):
        if arr is not None:
            missing = ~np.isfinite(arr)
            if missing.any():
                issues.count(f"rows with no {name} (derived from motion)", int(missing.sum()))

    if "label" in df.columns:
        codes = label_codes(df["label"], tm.object_type, issues)[take]
        # the track's most frequent type: one misclassified frame does not change it
        votes = np.bincount(track * len(ObjectType) + codes, minlength=n_tracks * len(ObjectType))
        object_type = votes.reshape(n_tracks, len(ObjectType)).argmax(axis=1).astype(np.int8)
    else:
        object_type = np.full(n_tracks, int(ObjectType.UNKNOWN), dtype=np.int8)

    length = _per_track_mean(col("length"), track, n_tracks) if "length" in df.columns else None
    width = _per_track_mean(col("width"), track, n_tracks) if "width" in df.columns else None
    rows = TrackRows(
        track=track,
        t=t,
        x=x,
        y=y,
        heading=heading,
        speed=speed,
        vx=vx,
        vy=vy,
        jump_after=jump,
        n_tracks=n_tracks,
    )
    return LogRows(task.log_id, rows, track_ids, object_type, length, width, task.rows)


def _jumps(pos, track, t, x, y, track_ids, mapping: Mapping, files: list[Path], issues: ImportReport) -> np.ndarray:
    """Row i -> i+1 of the same track faster than checks.max_speed: reported once per track, and never
    interpolated across (the resampler treats it like a gap)."""
    n = len(t)
    jump = np.zeros(n, dtype=bool)
    if n < 2:
        return jump
    same = track[1:] == track[:-1]
    dt = np.diff(t) * 1e-9
    dist = np.hypot(np.diff(x), np.diff(y))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = dist / dt
    fast = same & (v > mapping.checks.max_speed)
    jump[:-1] = fast
    if fast.any():
        idx = np.flatnonzero(fast)
        first_per_track = idx[np.r_[True, track[idx[1:]] != track[idx[:-1]]]]
        rows = pos & ((1 << 40) - 1)
        pieces = pos >> 40
        issues.count("jumps faster than max_speed (not interpolated across)", len(idx))
        for i in first_per_track[:20]:  # one message per track, the first few tracks
            issues.problem(
                files[int(pieces[i + 1])],
                f"track {track_ids[track[i]]!r} jumps {dist[i]:.1f} m in {dt[i]:.3f} s ({v[i]:.0f} m/s > "
                f"max_speed {mapping.checks.max_speed:g}) at row {int(rows[i + 1])}; not interpolated across",
            )
        if len(first_per_track) > 20:
            issues.notes.append(f"{len(first_per_track) - 20} more tracks with jumps")
    return jump
