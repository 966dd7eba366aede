"""One fleet log -> one schema-v1 scene (global frame, variable length, no focal agent).

`convert_log` is what a worker process runs: read the log's rows, resample them, build the scene's
agent and state columns directly in the schema's ragged layout (a dense [agents, steps] array of a long
log would be mostly empty), and return the scene without its map: the parent attaches the one shared
MapData object, so the store keeps a single copy of the map.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emp_adapters.base import ImportReport
from emp_adapters.logs.geo import Projection
from emp_adapters.logs.mapping import Mapping
from emp_adapters.logs.read import LogRows, LogTask, load_log, read_scattered
from emp_adapters.logs.resample import Resampled, resample
from emp_data.scene import Scene, agent_summaries, as_string_array
from emp_data.schema import TrackCategory


@dataclass
class LogResult:
    log_id: str
    scene: Scene | None  # None when the log has no usable rows (reported in `issues`)
    issues: ImportReport
    input_rows: int
    tracks: int
    files: tuple[str, ...]


def scene_from_rows(log: LogRows, res: Resampled, mapping: Mapping) -> Scene:
    n = log.rows.n_tracks
    nan = np.full(n, np.nan, dtype=np.float32)
    agents = {
        "track_id": as_string_array(log.track_ids),
        "object_type": log.object_type.astype(np.int8),
        # an un-windowed log has no focal or scored agents yet; `emp window` assigns them
        "category": np.full(n, int(TrackCategory.UNSCORED), dtype=np.int8),
        "first_step": res.first_step,
        "step_count": res.step_count,
        "state_start": res.state_start,
        "length": nan.copy() if log.length is None else log.length,
        "width": nan.copy() if log.width is None else log.width,
    }
    states = {"x": res.x, "y": res.y, "heading": res.heading, "vx": res.vx, "vy": res.vy, "valid": res.valid}
    agents.update(agent_summaries(agents, states))
    return Scene(
        scene_id=log.log_id,
        num_steps=len(res.timestamps_ns),
        hz=float(mapping.resample.hz),
        agents=agents,
        states=states,
        timestamps_ns=res.timestamps_ns,
        log_id=log.log_id,
        city=mapping.scene.city,
        split=mapping.scene.split,
        current_step=-1,
        focal_agent=-1,
        has_future=True,
    )


def convert_unit(unit: list[LogTask], mapping: Mapping, projection: Projection | None, strict: bool) -> list[LogResult]:
    """Convert one unit of work: a log, or several logs scattered over one file (read in one pass)."""
    if len(unit) == 1:
        return [convert_log(unit[0], mapping, projection, strict)]
    frames = read_scattered(unit[0].pieces[0].file, [t.log_id for t in unit], mapping)
    return [convert_log(t, mapping, projection, strict, [frames.pop(t.log_id)]) for t in unit]


def convert_log(
    task: LogTask,
    mapping: Mapping,
    projection: Projection | None,
    strict: bool,
    frames: list | None = None,
) -> LogResult:
    """Read, check, resample and build one log's scene (run in a worker process)."""
    issues = ImportReport(strict=strict)
    files = tuple(str(p.file) for p in task.pieces)
    log = load_log(task, mapping, projection, issues, frames)
    if log.rows.n_tracks == 0:
        issues.problem(files[0], f"log {task.log_id!r}: no usable rows; no scene written")
        return LogResult(task.log_id, None, issues, task.rows, 0, files)
    rs = mapping.resample
    res = resample(log.rows, rs.hz, rs.max_gap, rs.heading_min_speed)
    issues.count("steps invalid inside a track (gaps, jumps)", res.gap_steps)
    empty = int((res.step_count == 0).sum())
    if empty:
        # kept as agents with no states, so the track is visible rather than silently gone
        issues.count(f"tracks too short for one {rs.hz:g} Hz step (kept with no states)", empty)
    return LogResult(task.log_id, scene_from_rows(log, res, mapping), issues, task.rows, log.rows.n_tracks, files)
