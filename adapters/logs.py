"""`emp import logs`: the user's fleet logs, in their own columns and units, into a scenario store.

Pipeline: parse the mapping (logs_mapping) -> find the logs in the files (logs_read.plan_logs) -> read
the optional lanes GeoJSON once (logs_map) -> convert each log in a worker process (logs_scene:
read, check, resample, build the scene) -> write the scenes in log order through StoreWriter, all
sharing one MapData object so the map is stored once. Each log is read on its own (a contiguous row
range of a Parquet file reads only its row groups), so memory follows the largest log, not the input.

The plug-in entry point (`emp.adapters`: logs = "adapters.logs:ADAPTER") adds `emp import logs`.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import typer

from adapters.base import Adapter, ImportReport
from adapters.logs_geo import Projection
from adapters.logs_map import load_lanes
from adapters.logs_mapping import Mapping, load_mapping
from adapters.logs_read import Issues, LogTask, expand_tracks, plan_logs
from adapters.logs_scene import LogResult, convert_unit
from emp_data.errors import InputError
from emp_data.lineage import make_lineage
from emp_data.scene import MapData
from emp_data.store import ScenarioStore, StoreWriter
from emp_data.transforms.lanes import LaneSplitReport, check_max_lane_length, split_map

SOURCE = "logs"


@dataclass
class LogsPlan:
    """Everything decided before the conversion starts (cheap: one pass over the log-id columns)."""

    mapping: Mapping
    files: list[Path]
    tasks: list[LogTask]
    projection: Projection | None
    issues: Issues

    @property
    def rows(self) -> int:
        return sum(t.rows for t in self.tasks)


def plan_import(tracks: str, mapping_path: str | Path, strict: bool = False) -> LogsPlan:
    mapping = load_mapping(mapping_path)
    files = expand_tracks(str(tracks))
    issues = Issues(strict=strict)
    tasks, centre = plan_logs(files, mapping, issues)
    if not tasks:
        reasons = "; ".join(f"{f}: {r}" for f, r in issues.problems[:3])
        raise InputError(f"{tracks}: no logs to import" + (f" ({reasons})" if reasons else ""))
    projection = None
    if mapping.tracks.geographic:
        if centre is None and mapping.projection.origin is None and mapping.projection.crs is None:
            raise InputError(
                f"{tracks}: no valid lat/lon values in columns {mapping.tracks.lat!r}/{mapping.tracks.lon!r}"
            )
        projection = Projection.from_config(mapping.projection, centre, mapping.path)
    return LogsPlan(mapping, files, tasks, projection, issues)


def inputs_digest(tasks: list[LogTask]) -> str:
    h = hashlib.blake2b(digest_size=16)
    for t in tasks:
        h.update(json.dumps([t.log_id, t.rows, [[str(p.file), p.offset, p.length] for p in t.pieces]]).encode())
    return h.hexdigest()


def store_attrs(
    plan: LogsPlan, tracks: str, map_path: str | Path | None, max_lane_length: float | None = None
) -> dict:
    m = plan.mapping
    config = {
        "tracks": str(tracks),
        "mapping": m.to_dict(),
        "mapping_file": m.path,
        "map": None if map_path is None else str(map_path),
        "max_lane_length": max_lane_length,
        # which rows of which files make each log: a changed input never resumes an old partial store
        "inputs_digest": inputs_digest(plan.tasks),
    }
    return {
        "frame": "global",
        "hz": float(m.resample.hz),
        "history_steps": None,
        "future_steps": None,
        "source": SOURCE,
        "lineage": make_lineage([str(tracks)], "emp import logs", config),
        "projection": None if plan.projection is None else plan.projection.to_attrs(),
        "resample": {"hz": m.resample.hz, "max_gap_s": m.resample.max_gap, "method": "linear; heading on the circle"},
    }


@contextmanager
def _worker_env(workers: int) -> Iterator[None]:
    """Polars in each worker gets its share of the cores (read when the spawned worker imports it)."""
    key = "POLARS_MAX_THREADS"
    old = os.environ.get(key)
    if old is None:
        os.environ[key] = str(max(1, (os.cpu_count() or 1) // workers))
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(key, None)


SCATTERED_ROWS = 2_000_000  # rows of scattered logs read together: one pass over their file per batch


def work_units(tasks: list[LogTask]) -> list[list[LogTask]]:
    """Group consecutive logs that are scattered over the same file (up to SCATTERED_ROWS rows), so
    their file is read once per group; every other log is a unit of its own."""

    def scattered(t: LogTask) -> Path | None:
        return t.pieces[0].file if len(t.pieces) == 1 and t.pieces[0].length < 0 else None

    units: list[list[LogTask]] = []
    rows = 0
    for t in tasks:
        f = scattered(t)
        if f is not None and units and scattered(units[-1][0]) == f and rows + t.rows <= SCATTERED_ROWS:
            units[-1].append(t)
            rows += t.rows
        else:
            units.append([t])
            rows = t.rows
    return units


def _results(plan: LogsPlan, strict: bool, workers: int, start: int = 0) -> Iterator[LogResult]:
    """Converted logs in plan order from log `start`; at most 2 units per worker in flight (bounded memory)."""
    args = (plan.mapping, plan.projection, strict)
    units = work_units(plan.tasks[start:])
    if workers <= 1 or len(units) <= 1:
        for unit in units:
            yield from convert_unit(unit, *args)
        return
    with _worker_env(workers), ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        pending: deque[Future] = deque()
        todo = iter(units)
        try:
            for unit in todo:
                pending.append(pool.submit(convert_unit, unit, *args))
                if len(pending) >= 2 * workers:
                    break
            while pending:
                results = pending.popleft().result()
                nxt = next(todo, None)
                if nxt is not None:
                    pending.append(pool.submit(convert_unit, nxt, *args))
                yield from results
        finally:
            for f in pending:
                f.cancel()


def import_logs(
    tracks: str,
    mapping_path: str | Path,
    out: str | Path,
    *,
    map_path: str | Path | None = None,
    strict: bool = False,
    workers: int = 1,
    overwrite: bool = False,
    resume: bool = True,
    on_progress: Callable[[int, int], None] | None = None,
    plan: LogsPlan | None = None,
    log: Callable[[str], None] = lambda message: None,
    max_lane_length: float | None = None,
) -> tuple[ScenarioStore, ImportReport]:
    """Import fleet logs into a new store at `out`; returns it and the run's report.

    An interrupted run (a crash, Ctrl-C, a --strict failure) keeps its finished parts; the same command
    again resumes after the last durable scene (`resume=False` starts over). `on_progress(rows_done,
    rows_total)` is called after each log; `plan` is `plan_import(...)`'s result when the caller made it
    already (to fail before drawing a progress bar); `log` gets one-line notes such as "resuming: ...".
    `max_lane_length` cuts the map's longer lanes into chained pieces (emp_data.transforms.lanes; None:
    the map as given; `emp import logs` uses 30 m unless --max-lane-length off).
    """
    check_max_lane_length(max_lane_length)
    report = ImportReport(strict=strict)
    if plan is None:
        plan = plan_import(tracks, mapping_path, strict)
    _merge(report, plan.issues, "")
    shared_map = MapData()
    if map_path is not None:
        map_issues = Issues(strict=strict)
        shared_map = load_lanes(map_path, plan.mapping, plan.projection, map_issues)
        _merge(report, map_issues, "")
        if max_lane_length is not None:
            split = LaneSplitReport()
            shared_map = split_map(shared_map, max_lane_length, split)
            report.count("lanes in the map file", split.lanes_in)
            report.count(f"lanes longer than {max_lane_length:g} m, split into pieces", split.lanes_split)
        report.count("lanes", shared_map.num_lanes)
    attrs = store_attrs(plan, tracks, map_path, max_lane_length)
    writer = StoreWriter(out, attrs, overwrite=overwrite, resume=resume)
    journal_path = writer.partial / JOURNAL
    start, replayed = _resume_point(journal_path, writer.scenes_written) if resume else (0, [])
    if start is None:  # the partial store does not match its journal: not ours to continue
        log(f"restarting: the interrupted import at {out} cannot be resumed")
        writer.abort()
        writer = StoreWriter(out, attrs, overwrite=overwrite, resume=False)
        journal_path, start, replayed = writer.partial / JOURNAL, 0, []
    elif start:
        log(f"resuming: {writer.scenes_written} scenes already written, {start} of {len(plan.tasks)} logs done")
    for entry in replayed:
        _replay(report, entry)
    done = sum(t.rows for t in plan.tasks[:start])
    try:
        with open(journal_path, "w", encoding="utf-8") as journal:
            journal.writelines(json.dumps(e) + "\n" for e in replayed)
            for k, result in enumerate(_results(plan, strict, workers, start), start):
                entry = _journal_entry(k, result)
                # journalled before the append: a journalled scene may be lost, never an unjournalled one kept
                journal.write(json.dumps(entry) + "\n")
                journal.flush()
                _replay(report, entry)
                if result.scene is not None:
                    result.scene.map = shared_map
                    writer.append([result.scene])
                done += result.input_rows
                if on_progress is not None:
                    on_progress(done, plan.rows)
        if report.scenes_written == 0:
            raise InputError(f"{tracks}: no log had usable rows; nothing to write (see the problems above)")
        store = writer.commit()
        report.scenes_written = len(store)
    except BaseException as err:
        writer.__exit__(type(err), err, err.__traceback__)  # keeps whole parts for a resume
        raise
    return store, report


JOURNAL = "logs-journal.jsonl"


def _journal_entry(index: int, result: LogResult) -> dict:
    counts = dict(result.issues.counts)
    counts["input rows"] = result.input_rows
    for note in result.issues.notes:
        counts[note] = counts.get(note, 0) + 1
    if result.scene is not None:
        counts["tracks"] = result.tracks
        counts["states"] = len(result.scene.states["valid"])
    return {
        "index": index,
        "log_id": result.log_id,
        "scene": result.scene is not None,
        "problems": [list(p) for p in result.issues.problems],
        "counts": counts,
    }


def _replay(report: ImportReport, entry: dict) -> None:
    for file, reason in entry["problems"]:
        report.add_problem(entry["log_id"], file, reason)
    for key, n in entry["counts"].items():
        report.count(key, n)
    report.scenes_written += int(entry["scene"])


def _resume_point(path: Path, durable: int) -> tuple[int | None, list[dict]]:
    """(first log to convert, journal entries of the logs before it) given `durable` written scenes;
    (None, []) when the journal cannot account for them."""
    entries: list[dict] = []
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                entries.append(json.loads(line))
            except ValueError:
                break  # a torn last line after a crash: everything before it is whole
    kept: list[dict] = []
    scenes = 0
    for k, e in enumerate(entries):
        if e.get("index") != k:
            return (None, []) if durable else (0, [])
        if e["scene"] and scenes == durable:
            break  # its scene was only buffered: convert it again
        scenes += int(e["scene"])
        kept.append(e)
    if scenes != durable:
        return None, []
    return len(kept), kept


def _merge(report: ImportReport, issues: Issues, scene_id: str) -> None:
    for file, reason in issues.problems:
        report.add_problem(scene_id, file, reason)
    for key, n in issues.counts.items():
        report.count(key, n)
    for note in issues.notes:
        report.count(note, 1)


def _register(import_app: typer.Typer) -> None:
    # the command lives with the CLI; the adapter only points at it, like a plug-in would
    from cli.commands.import_logs import register

    register(import_app)


ADAPTER = Adapter(
    name="logs",
    help="Your fleet logs (Parquet / CSV / Arrow / NDJSON + a TOML column mapping) into a scenario store.",
    register=_register,
)
