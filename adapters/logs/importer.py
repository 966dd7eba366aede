"""`emp import logs`: the user's fleet logs, in their own columns and units, into a scenario store.

Pipeline: parse the mapping (mapping) -> find the logs in the files (read.plan_logs) -> read
the optional lanes GeoJSON once (lanes_geojson) -> convert each log in a worker process (scene:
read, check, resample, build the scene) -> write the scenes in log order through StoreWriter, all
sharing one MapData object so the map is stored once. Each log is read on its own (a contiguous row
range of a Parquet file reads only its row groups), so memory follows the largest log, not the input.

The entry point (`emp.adapters`: logs = "emp_adapters.logs.importer:ADAPTER") names this converter;
the command `emp import logs` is emp_cli.commands.import_logs.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from emp_adapters.base import Adapter, ImportReport, Problem
from emp_adapters.import_loop import Outcome, run_units
from emp_adapters.logs.geo import Projection
from emp_adapters.logs.lanes_geojson import load_lanes
from emp_adapters.logs.mapping import Mapping, load_mapping
from emp_adapters.logs.read import LogTask, expand_tracks, plan_logs
from emp_adapters.logs.scene import LogResult, convert_unit
from emp_data.errors import InputError
from emp_data.lineage import make_lineage
from emp_data.objstore import is_url
from emp_data.scene import MapData, Scene
from emp_data.store import ScenarioStore
from emp_data.transforms.lanes import LaneSplitReport, check_max_lane_length, split_map

SOURCE = "logs"


@dataclass
class LogsPlan:
    """Everything decided before the conversion starts (cheap: one pass over the log-id columns)."""

    mapping: Mapping
    files: list[Path]
    tasks: list[LogTask]
    projection: Projection | None
    issues: ImportReport

    @property
    def rows(self) -> int:
        return sum(t.rows for t in self.tasks)


def plan_import(tracks: str, mapping_path: str | Path, strict: bool = False) -> LogsPlan:
    mapping = load_mapping(mapping_path)
    files = expand_tracks(str(tracks))
    issues = ImportReport(strict=strict)
    tasks, centre = plan_logs(files, mapping, issues)
    if not tasks:
        reasons = "; ".join(f"{p.file}: {p.reason}" for p in issues.problems[:3])
        raise InputError(f"{tracks}: no logs to import" + (f" ({reasons})" if reasons else ""))
    projection = None
    if mapping.tracks.geographic:
        if centre is None and mapping.projection.origin is None and mapping.projection.crs is None:
            raise InputError(
                f"{tracks}: no valid lat/lon values in columns {mapping.tracks.lat!r}/{mapping.tracks.lon!r} "
                "(lat must lie in -90..90 and lon in -180..180 degrees: swapped, or positions in metres?)"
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


@dataclass(frozen=True)
class LogConverter:
    """The unit converter of the import loop: a unit's logs -> one Outcome each (picklable)."""

    mapping: Mapping
    projection: Projection | None
    strict: bool

    def __call__(self, tasks: Sequence[LogTask]) -> list[Outcome]:
        return [_outcome(r) for r in convert_unit(list(tasks), self.mapping, self.projection, self.strict)]


def _outcome(result: LogResult) -> Outcome:
    counts = dict(result.issues.counters)
    counts["input rows"] = result.input_rows
    for note in result.issues.notes:
        counts[note] = counts.get(note, 0) + 1
    if result.scene is not None:
        counts["tracks"] = result.tracks
        counts["states"] = len(result.scene.states["valid"])
    problems = tuple(Problem(result.log_id, p.file, p.reason) for p in result.issues.problems)
    file = result.files[0] if result.files else ""
    return Outcome(result.log_id, result.scene, problems, counts, weight=result.input_rows, file=file)


def import_logs(
    tracks: str,
    mapping_path: str | Path,
    out: str | Path,
    *,
    map_path: str | Path | None = None,
    strict: bool = False,
    workers: int = 1,
    scheduler: str | None = None,
    overwrite: bool = False,
    resume: bool = True,
    on_progress: Callable[[int, int], None] | None = None,
    plan: LogsPlan | None = None,
    log: Callable[[str], None] = lambda message: None,
    max_lane_length: float | None = None,
    shards: bool = False,
) -> tuple[ScenarioStore, ImportReport]:
    """Import fleet logs into a new store at `out`; returns it and the run's report.

    An interrupted run (a crash, Ctrl-C, a --strict failure) keeps its finished parts; the same command
    again resumes after the last durable scene (`resume=False` starts over). `on_progress(rows_done,
    rows_total)` is called after each log; `plan` is `plan_import(...)`'s result when the caller made it
    already (to fail before drawing a progress bar); `log` gets one-line notes such as "resuming: ...".
    `max_lane_length` cuts the map's longer lanes into chained pieces (emp_data.transforms.lanes; None:
    the map as given; `emp import logs` uses 30 m unless --max-lane-length off). `shards`: a dataset of
    shard stores (one per unit of logs, each holding the map) and its manifest at `out`.
    """
    check_max_lane_length(max_lane_length)
    report = ImportReport(strict=strict)
    if plan is None:
        plan = plan_import(tracks, mapping_path, strict)
    _merge(report, plan.issues)
    shared_map = MapData()
    if map_path is not None:
        map_issues = ImportReport(strict=strict)
        shared_map = load_lanes(map_path, plan.mapping, plan.projection, map_issues)
        _merge(report, map_issues)
        if max_lane_length is not None:
            split = LaneSplitReport()
            shared_map = split_map(shared_map, max_lane_length, split)
            report.count("lanes in the map file", split.lanes_in)
            report.count(f"lanes longer than {max_lane_length:g} m, split into pieces", split.lanes_split)
        report.count("lanes", shared_map.num_lanes)
    extent = Extent()
    with _worker_env(workers):
        store = run_units(
            plan.tasks,
            LogConverter(plan.mapping, plan.projection, strict),
            out=out if is_url(out) else Path(out),
            attrs=store_attrs(plan, tracks, map_path, max_lane_length),
            report=report,
            group=work_units,
            weights=[t.rows for t in plan.tasks],
            workers=workers,
            scheduler=scheduler,
            shards=shards,
            start_method="spawn",  # the parent ran polars' thread pool (planning): never fork it
            resume=resume,
            overwrite=overwrite,
            on_scene=lambda scene: _with_map(scene, shared_map),
            scene_summary=scene_box, on_summary=extent.add_box,  # (computed where the scene is, on a cluster too)
            shared_map=shared_map,  # (the same map, when the units run on a cluster)
            on_progress=on_progress,
            log=log,
            noun="logs",
            empty_error=f"{tracks}: no log had usable rows; nothing to write (see the problems above)",
            sources=[*plan.files, *([] if map_path is None else [map_path])],
        )
    if shared_map.num_lanes and extent.seen:
        tracks_box = extent.box
        map_box = Extent.of(shared_map.lane_points["x"], shared_map.lane_points["y"])
        if not boxes_overlap(tracks_box, map_box, OVERLAP_MARGIN_M):
            report.count(NO_OVERLAP, 1)
            log(f"warning: the tracks ({_box_text(tracks_box)}) and the map ({_box_text(map_box)}) do not overlap: "
                "lat/lon swapped, or the map of another place?")
    return store, report


OVERLAP_MARGIN_M = 1000.0  # tracks may leave the mapped area a little; kilometres apart is a mistake
NO_OVERLAP = "tracks' extent does not overlap the map's extent"


class Extent:
    """The bounding box of the valid positions of the scenes seen so far."""

    def __init__(self) -> None:
        self.box = (np.inf, np.inf, -np.inf, -np.inf)

    @property
    def seen(self) -> bool:
        return bool(np.isfinite(self.box[0]))

    @staticmethod
    def of(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float, float]:
        if not len(x):
            return (np.inf, np.inf, -np.inf, -np.inf)
        return (float(np.min(x)), float(np.min(y)), float(np.max(x)), float(np.max(y)))

    def add(self, scene: Scene) -> Scene:
        self.add_box(scene_box(scene))
        return scene

    def add_box(self, box: Sequence[float]) -> None:
        x0, y0, x1, y1 = box
        b = self.box
        self.box = (min(b[0], x0), min(b[1], y0), max(b[2], x1), max(b[3], y1))


def scene_box(scene: Scene) -> list[float]:
    """The bounding box of a scene's valid positions (x0, y0, x1, y1), as plain floats."""
    valid = np.asarray(scene.states["valid"], dtype=bool)
    return [float(v) for v in Extent.of(np.asarray(scene.states["x"])[valid], np.asarray(scene.states["y"])[valid])]


def boxes_overlap(a: tuple, b: tuple, margin: float) -> bool:
    return a[0] <= b[2] + margin and b[0] <= a[2] + margin and a[1] <= b[3] + margin and b[1] <= a[3] + margin


def _box_text(b: tuple) -> str:
    return f"x {b[0]:,.0f}..{b[2]:,.0f} m, y {b[1]:,.0f}..{b[3]:,.0f} m"


def _with_map(scene: Scene, shared: MapData) -> Scene:
    scene.map = shared  # one MapData object for every scene: the store keeps one copy of the map
    return scene


def _merge(report: ImportReport, issues: ImportReport) -> None:
    """Planning's and the map's problems and counters into the run's report (notes are counted)."""
    for p in issues.problems:
        report.add_problem(p.scene_id, p.file, p.reason)
    for key, n in issues.counters.items():
        report.count(key, n)
    for note in issues.notes:
        report.count(note, 1)


ADAPTER = Adapter(
    name="logs",
    help="Your fleet logs (Parquet / CSV / Arrow / NDJSON + a TOML column mapping) into a scenario store.",
    run=import_logs,
)
