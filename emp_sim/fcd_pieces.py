"""SUMO's floating car data (FCD) turned into `emp simulate`'s tracks in bounded pieces.

A 1-hour city run writes an FCD of some 10^8 rows; converting it in one frame took 23 GB. Here no
stage holds more than one piece:

1. one pass over the FCD in batches counts each object's rows;
2. a second pass spools the rows into object pieces: consecutive objects in id order, about
   `piece_rows` rows each, an object never split (its body pose needs its whole life, warm-up
   included);
3. each object piece gets its body pose and smoothed walker jumps (carrying the few numbers that make
   pieces give the bits of one call, emp_sim/pose.py), is cut to the recording and spooled per log;
4. each log, in order, gets its perception noise (a NoiseStream gives each log the rows one call over
   the whole recording gives it) and is appended to tracks.parquet.

So the peak grows with the larger of a piece and a log (--log-minutes), not with the run, and the
tracks are those of the whole-frame conversion (`fcd_to_tracks` then `add_noise`), whatever the piece
size. Rows outside the recording (warm-up, after the end) are counted, not silently lost.
"""

from __future__ import annotations

import itertools
import shutil
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import polars as pl
import pyarrow.parquet as pq

from emp_data.errors import InputError
from emp_sim.noise import NoiseConfig, NoiseStream, NoiseSummary, add_summaries
from emp_sim.pose import PoseCarry, body_pose, smooth_walker_jumps

BATCH_ROWS = 1 << 20  # FCD rows read at a time
DEFAULT_PIECE_ROWS = 2_000_000  # FCD rows per object piece (about 1 GB at the peak of a piece)
FCD_SCHEMA = {
    "time": pl.Float64,
    "id": pl.String,
    "x": pl.Float64,
    "y": pl.Float64,
    "angle": pl.Float64,
    "speed": pl.Float64,
    "type": pl.String,
}
_ATTRS = ("id", "x", "y", "angle", "speed", "type")
EPOCH_MS = 1_717_401_600_000  # 2024-06-03T08:00:00Z: the recording starts on a Monday morning (UTC)


# --- reading the FCD in batches --------------------------------------------------------------------


def _coalesce(raw: pl.DataFrame, path: Path) -> pl.DataFrame:
    """SUMO names Parquet FCD columns element_attribute (vehicle_x, person_x ...): one column per attribute."""
    time_col = next((c for c in raw.columns if c.endswith("_time")), None)
    if time_col is None:
        raise InputError(f"{path}: SUMO's FCD has no time column (columns: {raw.columns})")
    cols = {"time": pl.col(time_col).cast(pl.Float64)}
    for attr in _ATTRS:
        names = [c for c in raw.columns if c.endswith(f"_{attr}") and c != time_col]
        if not names:
            raise InputError(f"{path}: SUMO's FCD has no '{attr}' column (columns: {raw.columns})")
        cols[attr] = pl.coalesce([pl.col(n) for n in names]).cast(FCD_SCHEMA[attr])
    return raw.select(**cols).drop_nulls("id")


def _xml_batches(path: Path) -> Iterator[pl.DataFrame]:
    rows: dict[str, list] = {k: [] for k in FCD_SCHEMA}
    now = 0.0
    for event, elem in ET.iterparse(path, events=("start", "end")):
        if event == "end":
            if elem.tag == "timestep":
                elem.clear()  # a parsed step is not kept: memory stays at one batch
            continue
        if elem.tag == "timestep":
            now = float(elem.get("time", "0"))
        elif elem.tag in ("vehicle", "person"):
            rows["time"].append(now)
            rows["id"].append(elem.get("id"))
            for attr in ("x", "y", "angle", "speed"):
                rows[attr].append(float(elem.get(attr, "nan")))
            rows["type"].append(elem.get("type"))
            if len(rows["id"]) >= BATCH_ROWS:
                yield pl.DataFrame(rows, schema=FCD_SCHEMA)
                rows = {k: [] for k in FCD_SCHEMA}
    if rows["id"]:
        yield pl.DataFrame(rows, schema=FCD_SCHEMA)


def _parquet_fcd(path: Path) -> pq.ParquetFile:
    try:
        return pq.ParquetFile(path)
    except Exception as err:  # pyarrow raises ArrowInvalid / OSError on a truncated file
        raise InputError(f"{path}: not a readable Parquet FCD ({err})") from err


def fcd_batches(path: Path) -> Iterator[pl.DataFrame]:
    """SUMO's FCD (Parquet or XML) in batches of columns time, id, x, y, angle, speed, type (vehicles
    and persons together), in the file's order."""
    path = Path(path)
    if path.suffix != ".parquet":
        yield from _xml_batches(path)
        return
    for batch in _parquet_fcd(path).iter_batches(batch_size=BATCH_ROWS):
        yield _coalesce(pl.from_arrow(batch), path)


def fcd_ids(path: Path) -> Iterator[pl.Series]:
    """Only the object id of each FCD row, in batches: the counting pass reads one column of a Parquet FCD
    instead of all of them (an XML FCD has to be parsed whole anyway)."""
    path = Path(path)
    if path.suffix != ".parquet":
        for batch in _xml_batches(path):
            yield batch.get_column("id")
        return
    file = _parquet_fcd(path)
    names = [c for c in file.schema_arrow.names if c.endswith("_id")]
    if not names:
        raise InputError(f"{path}: SUMO's FCD has no 'id' column (columns: {file.schema_arrow.names})")
    for batch in file.iter_batches(batch_size=BATCH_ROWS, columns=names):
        ids = pl.from_arrow(batch).select(id=pl.coalesce([pl.col(n) for n in names]).cast(pl.String))
        yield ids.get_column("id").drop_nulls()


def read_fcd(path: Path) -> pl.DataFrame:
    """The whole FCD in one frame (for short runs and as the reference of the piecewise conversion)."""
    frames = list(fcd_batches(path))
    return pl.concat(frames) if frames else pl.DataFrame(schema=FCD_SCHEMA)


# --- one object piece: body pose, the recording, logs -------------------------------------------------


def type_table(agent_types: list) -> pl.DataFrame:
    return pl.DataFrame(
        {
            "type": [t.type_id for t in agent_types],
            "class": [t.label for t in agent_types],
            "length": [t.length for t in agent_types],
            "width": [t.width for t in agent_types],
        },
        schema={"type": pl.String, "class": pl.String, "length": pl.Float32, "width": pl.Float32},
    )


@dataclass(frozen=True)
class Recording:
    """What fcd rows become tracks: the recorded window after the warm-up, cut into logs."""

    log_base: str
    warmup_s: float
    record_s: float
    log_s: float
    hz: float


@dataclass
class PieceCounts:
    """FCD rows in, and where they went: before the recording (warm-up), after it, or into the tracks."""

    fcd_rows: int = 0
    before_recording: int = 0
    after_recording: int = 0
    kept_rows: int = 0

    def add(self, other: PieceCounts) -> None:
        for name, value in asdict(other).items():
            setattr(self, name, getattr(self, name) + value)


def pose_piece(
    fcd: pl.DataFrame, types: pl.DataFrame, rec: Recording, carry: PoseCarry | None = None
) -> tuple[pl.DataFrame, dict, PieceCounts]:
    """Body pose, walker jumps smoothed, the recorded window cut out and split into logs, in the
    logger's conventions, for whole objects (rows not sorted). Also the smoothed walker jumps and
    where the rows went."""
    step_ms = round(1000.0 / rec.hz)
    # Integer steps since the start of the recording: exact, whatever float noise the times carry.
    step = ((pl.col("time") - rec.warmup_s) * rec.hz).round().cast(pl.Int64)
    log_steps = max(1, round(rec.log_s * rec.hz))
    record_steps = round(rec.record_s * rec.hz)
    typed = fcd.join(types, on="type", how="left")
    unknown = typed.filter(pl.col("class").is_null()).get_column("type").unique().to_list()
    if unknown:  # only our own vTypes are ever loaded, so this is a bug, not bad input
        raise InputError(f"SUMO's FCD names vehicle types this simulation did not define: {unknown[:5]}")
    # The pose over each object's whole life (warm-up included), then the recorded window.
    posed = body_pose(typed, pl.col("class") != "pedestrian", carry)
    posed, walker_jumps = smooth_walker_jumps(posed, pl.col("class") == "pedestrian", rec.hz)
    stepped = posed.with_columns(step=step)
    steps = stepped.get_column("step")
    counts = PieceCounts(
        fcd_rows=fcd.height,
        before_recording=int((steps < 0).sum()),
        after_recording=int((steps >= record_steps).sum()),
    )
    framed = stepped.filter((pl.col("step") >= 0) & (pl.col("step") < record_steps))
    counts.kept_rows = framed.height
    tracks = framed.select(
        log=pl.format("{}-{}", pl.lit(rec.log_base), (pl.col("step") // log_steps).cast(pl.String).str.zfill(3)),
        t_ms=pl.lit(EPOCH_MS, pl.Int64) + pl.col("step") * step_ms,
        object_id=pl.col("id"),
        x=pl.col("x").round(3),
        y=pl.col("y").round(3),
        angle=pl.col("angle").round(2).cast(pl.Float32),
        speed=pl.col("speed").round(3).cast(pl.Float32),
        **{"class": pl.col("class")},
        length=pl.col("length"),
        width=pl.col("width"),
    )
    return tracks, walker_jumps, counts


# --- the whole conversion in pieces ----------------------------------------------------------------------


@dataclass
class Conversion:
    """What convert_fcd wrote and counted (for meta.json and the summary)."""

    rows: int = 0
    logs: list[dict] = field(default_factory=list)  # per log: log, start_ms, end_ms, rows, objects
    objects: dict[str, int] = field(default_factory=dict)  # class label -> distinct objects
    counts: PieceCounts = field(default_factory=PieceCounts)
    walker_jumps: dict = field(default_factory=lambda: {"count": 0, "max_m": 0.0})
    noise: NoiseSummary | None = None
    object_pieces: int = 0
    largest_piece_rows: int = 0
    largest_log_rows: int = 0


class _Spool:
    """Parquet files appended to frame by frame (one file per piece or log) in a scratch folder; each
    append is one row group, so it can be read back alone."""

    def __init__(self, folder: Path, prefix: str, row_group: int | None = None) -> None:
        self.folder, self.prefix, self.row_group = folder, prefix, row_group
        self.writers: dict[int, pq.ParquetWriter] = {}
        self.rows: dict[int, int] = {}

    def path(self, key: int) -> Path:
        return self.folder / f"{self.prefix}-{key:06d}.parquet"

    def append(self, key: int, frame: pl.DataFrame) -> None:
        table = frame.to_arrow(compat_level=pl.CompatLevel.oldest())
        if key not in self.writers:
            self.writers[key] = pq.ParquetWriter(self.path(key), table.schema, compression="lz4")
            self.rows[key] = 0
        self.writers[key].write_table(table, row_group_size=self.row_group or max(1, frame.height))
        self.rows[key] += frame.height

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()
        self.writers = {}

    def take(self, key: int) -> pl.DataFrame:
        """The spooled rows of `key`, in the order appended; the file is removed."""
        frame = pl.read_parquet(self.path(key))
        self.path(key).unlink()
        return frame

    def appends(self, key: int) -> Iterator[pl.DataFrame]:
        """The frames appended to `key`, one at a time, in order; the file is removed after."""
        file = pq.ParquetFile(self.path(key))
        for group in range(file.num_row_groups):
            yield pl.from_arrow(file.read_row_group(group))
        self.path(key).unlink()


def _object_pieces(fcd_path: Path, piece_rows: int) -> pl.DataFrame:
    """id -> piece: consecutive ids in sorted order, about piece_rows FCD rows per piece."""
    counts = [ids.to_frame().group_by("id").len() for ids in fcd_ids(fcd_path)]
    if not counts:
        return pl.DataFrame(schema={"id": pl.String, "piece": pl.Int64})
    per_id = pl.concat(counts).group_by("id").agg(pl.col("len").sum()).sort("id")
    before = per_id.get_column("len").cum_sum() - per_id.get_column("len")
    return per_id.select("id", piece=(before // piece_rows).cast(pl.Int64))


TIME_BLOCK_S = 60.0  # a log is written in blocks of this many recorded seconds


def _noisy(parts: Iterator[pl.DataFrame], stream: NoiseStream, total: NoiseSummary) -> Iterator[pl.DataFrame]:
    for part in parts:
        noisy, summary = stream.apply(part)
        add_summaries(total, summary)
        yield noisy


def _time_blocks(parts: Iterator[pl.DataFrame], scratch: Path, rec: Recording) -> Iterator[pl.DataFrame]:
    """One log's rows, given as object pieces, in the file's order (t_ms, object_id) and in blocks of
    TIME_BLOCK_S: the pieces are spooled in row groups sorted by t_ms, and each block reads only the row
    groups whose t_ms range meets it. A log that arrives as one piece is sorted in memory."""
    first = next(parts, None)
    if first is None:
        return
    second = next(parts, None)
    if second is None:
        yield first.sort("log", "t_ms", "object_id")
        return
    spool = _Spool(scratch, "sorted", row_group=1 << 16)
    for part in itertools.chain((first, second), parts):
        spool.append(0, part.sort("t_ms", "object_id"))
    spool.close()
    path = spool.path(0)
    block_ms = round(TIME_BLOCK_S * 1000)
    lo, hi = pl.scan_parquet(path).select(lo=pl.col("t_ms").min(), hi=pl.col("t_ms").max()).collect().row(0)
    for start in range(lo, hi + 1, block_ms):
        block = pl.scan_parquet(path).filter(pl.col("t_ms").is_between(start, start + block_ms, closed="left"))
        yield block.collect().sort("log", "t_ms", "object_id")
    path.unlink()


class _TracksWriter:
    """tracks.parquet, appended block by block, and the per-log table of meta.json."""

    def __init__(self, path: Path) -> None:
        self.path, self.rows = path, 0
        self.writer: pq.ParquetWriter | None = None
        self._log: dict | None = None
        self._ids: set[str] = set()

    def write(self, block: pl.DataFrame) -> None:
        if block.height == 0:
            return
        table = block.to_arrow(compat_level=pl.CompatLevel.oldest())
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.path, table.schema, compression="zstd", write_statistics=True)
        self.writer.write_table(table, row_group_size=1 << 18)
        self.rows += block.height
        t = block.get_column("t_ms")
        if self._log is None:
            self._log = {"log": block.item(0, "log"), "start_ms": t.min(), "end_ms": t.max(), "rows": 0}
        self._log["start_ms"] = min(self._log["start_ms"], t.min())
        self._log["end_ms"] = max(self._log["end_ms"], t.max())
        self._log["rows"] += block.height
        self._ids.update(block.get_column("object_id").unique().to_list())

    def end_log(self) -> list[dict]:
        """The log just written as meta.json's row (none if all its rows were dropped)."""
        if self._log is None:
            return []
        row = {**self._log, "objects": len(self._ids)}
        self._log, self._ids = None, set()
        return [row]

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def convert_fcd(
    fcd_path: Path,
    tracks_path: Path,
    scratch: Path,
    types: pl.DataFrame,
    rec: Recording,
    noise: NoiseConfig | None,
    seed: int,
    piece_rows: int = DEFAULT_PIECE_ROWS,
) -> Conversion:
    """Write the tracks of SUMO's FCD at fcd_path to tracks_path (Parquet, zstd, sorted log, t_ms,
    object_id), with `noise` (None: exact tracks), holding at most a piece or a log at a time. Spools
    under `scratch` (created, removed at the end). Raises InputError when no row is in the recording."""
    if piece_rows < 1:
        raise InputError(f"piece_rows must be at least 1, got {piece_rows}")
    scratch.mkdir(parents=True, exist_ok=True)
    result = Conversion()
    try:
        pieces = _object_pieces(fcd_path, piece_rows)
        objects = _Spool(scratch, "objects")
        try:
            for batch in fcd_batches(fcd_path):
                for (key,), part in batch.join(pieces, on="id").partition_by("piece", as_dict=True).items():
                    objects.append(int(key), part.drop("piece"))
        finally:
            objects.close()

        logs = _Spool(scratch, "log")
        log_keys: dict[str, int] = {}
        tracks_per_log: dict[str, int] = {}
        carry = PoseCarry()
        try:
            for key in sorted(objects.rows):
                result.largest_piece_rows = max(result.largest_piece_rows, objects.rows[key])
                piece, jumps, counts = pose_piece(objects.take(key), types, rec, carry)
                result.object_pieces += 1
                result.counts.add(counts)
                result.walker_jumps["count"] += jumps["count"]
                result.walker_jumps["max_m"] = max(result.walker_jumps["max_m"], jumps["max_m"])
                for (log,), part in piece.partition_by("log", as_dict=True).items():
                    log_key = log_keys.setdefault(log, len(log_keys))
                    logs.append(log_key, part)
                    tracks_per_log[log] = tracks_per_log.get(log, 0) + part.get_column("object_id").n_unique()
        finally:
            logs.close()
        if result.counts.kept_rows == 0:
            raise InputError("no road user was on the network during the recording")

        stream = None
        if noise is not None:
            stream = NoiseStream(noise, seed, rec.hz, sum(tracks_per_log.values()), result.counts.kept_rows)
            result.noise = NoiseSummary()
        per_class: dict[str, set[str]] = {}
        out = _TracksWriter(tracks_path)
        try:
            for log in sorted(log_keys):
                result.largest_log_rows = max(result.largest_log_rows, logs.rows[log_keys[log]])
                if stream is None:
                    sorted_parts = logs.appends(log_keys[log])
                else:  # the noise stream takes the log's object pieces in id order, as one call would
                    sorted_parts = _noisy(logs.appends(log_keys[log]), stream, result.noise)
                for block in _time_blocks(sorted_parts, scratch, rec):
                    out.write(block)
                    for cls, ids in block.group_by("class").agg(pl.col("object_id").unique()).iter_rows():
                        per_class.setdefault(cls, set()).update(ids)
                result.logs.extend(out.end_log())
        finally:
            out.close()
        result.rows = out.rows
        result.objects = {cls: len(ids) for cls, ids in sorted(per_class.items())}
        return result
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
