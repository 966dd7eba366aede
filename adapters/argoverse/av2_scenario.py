"""Reader of AV2 motion-forecasting scenario parquet files into schema-v1 `Scene`s, without av2.

The parquet is one long table, one row per observed (track, timestep). It is read with pyarrow and
scattered into dense [tracks, steps] arrays by the `timestep` column (never by row position: tracks
are partial and may exist only in the future), then `Scene.from_dense` keeps each track's run.
Tracks are ordered by track id as strings, the order of av2's `scenario.tracks` (groupby), so agent
i of the store is track i of av2's loader. Object type and category come from each track's first row.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from emp_data.errors import InputError
from emp_data.scene import MapData, Scene
from emp_data.schema import ObjectType
from emp_data.validate import COORD_BOUND

AV2_HZ = 10.0
AV2_OBS_STEPS = 50  # av2's AV2_SCENARIO_OBS_TIMESTEPS: steps 0..49 are observed
AV2_CURRENT_STEP = AV2_OBS_STEPS - 1

STATE_COLUMNS = [
    "observed",
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
]
SCENARIO_COLUMNS = [
    "scenario_id", "start_timestamp", "end_timestamp", "num_timestamps", "focal_track_id", "city"
]


def exact_timestamps(start: float | int, end: float | int, count: int) -> np.ndarray:
    """int64 ns timestamps of `count` evenly spaced steps from start to end, in integer arithmetic.

    The files store only the first and last timestamp (as float64 in the sample; av2's loader rebuilds
    the rest with a float linspace). Integer arithmetic keeps every step exact when the span divides.
    """
    s, e = int(start), int(end)
    if count == 1:
        return np.array([s], dtype=np.int64)
    span = e - s
    steps = np.arange(count, dtype=np.int64)
    # (step * span + (count-1)//2) // (count-1): rounded, without float error at 1e17 ns
    return s + (steps * span + (count - 1) // 2) // (count - 1)


def _arrow_columns(table: pa.Table, names: list[str], path: Path) -> dict[str, pa.Array]:
    present = table.column_names
    missing = [n for n in names if n not in present]
    if missing:
        raise InputError(f"{path}: missing column {missing[0]!r}")
    for n in _NUMERIC:
        if n in names and not (pa.types.is_floating(table.schema.field(n).type)
                               or pa.types.is_integer(table.schema.field(n).type)):
            # a text column would only fail later deep inside numpy/arrow with an unhelpful message
            raise InputError(f"{path}: column {n!r} is {table.schema.field(n).type}, expected numbers")
    return {n: table.column(n).combine_chunks() for n in names}


_NUMERIC = ("position_x", "position_y", "heading", "velocity_x", "velocity_y")


def read_av2_scenario(
    parquet_path: Path,
    map_data: MapData | None = None,
    *,
    split: str = "",
    scene_id: str | None = None,
    counters: dict[str, int] | None = None,
) -> Scene:
    """One AV2 scenario as a Scene in the global (city) frame. Raises InputError on bad input.

    The `observed` column is not stored: it must equal `timestep <= 49`; rows where it does not are
    counted in `counters` (the store's current_step / has_future carry the same information).
    """
    path = Path(parquet_path)
    try:
        # ParquetFile on the bytes, named columns, one thread: ~40 % faster than read_table on small files
        pf = pq.ParquetFile(pa.BufferReader(path.read_bytes()))
        present = set(pf.schema_arrow.names)
        table = pf.read(columns=[c for c in STATE_COLUMNS + SCENARIO_COLUMNS if c in present], use_threads=False)
    except FileNotFoundError as err:
        raise InputError(f"{path}: scenario file not found") from err
    except (OSError, pa.ArrowException) as err:
        raise InputError(f"{path}: unreadable parquet ({err})") from err
    if table.num_rows == 0:
        raise InputError(f"{path}: parquet has no rows")
    cols = _arrow_columns(table, STATE_COLUMNS[1:] + SCENARIO_COLUMNS, path)

    first = {name: cols[name][0].as_py() for name in SCENARIO_COLUMNS}
    sid = scene_id or str(first["scenario_id"])
    num_steps = int(first["num_timestamps"])
    if num_steps < 1:
        raise InputError(f"{path}: scenario {sid}: num_timestamps is {num_steps}")
    start, end = first["start_timestamp"], first["end_timestamp"]
    if start is None or end is None or not np.isfinite([start, end]).all():
        raise InputError(f"{path}: scenario {sid}: start/end timestamp missing or not finite")
    if num_steps > 1 and not end > start:
        raise InputError(
            f"{path}: scenario {sid}: non-monotonic timestamps "
            f"(end_timestamp {end} <= start_timestamp {start})"
        )
    timestamps = exact_timestamps(start, end, num_steps)

    # Tracks: dictionary-encode the ids, order the dictionary as strings (av2's groupby order).
    enc = cols["track_id"].dictionary_encode()
    names = np.asarray(enc.dictionary.to_pylist(), dtype=object)
    order = np.argsort(names.astype(str), kind="stable")
    rank = np.empty(len(order), dtype=np.int64)
    rank[order] = np.arange(len(order))
    track_of_row = rank[enc.indices.to_numpy(zero_copy_only=False)]
    track_ids = names[order]
    n_tracks = len(track_ids)

    step = cols["timestep"].to_numpy()
    if step.dtype.kind not in "iu":
        raise InputError(f"{path}: scenario {sid}: timestep column is {step.dtype}, expected integers")
    bad = (step < 0) | (step >= num_steps)
    if bad.any():
        row = int(np.flatnonzero(bad)[0])
        raise InputError(
            f"{path}: row {row} (track {track_ids[track_of_row[row]]}): timestep {int(step[row])} "
            f"outside 0..{num_steps - 1}"
        )
    flat = track_of_row * num_steps + step
    seen = np.bincount(flat, minlength=n_tracks * num_steps)
    if (seen > 1).any():
        cell = int(np.flatnonzero(seen > 1)[0])
        raise InputError(
            f"{path}: track {track_ids[cell // num_steps]} has several rows for timestep {cell % num_steps}"
        )

    x = cols["position_x"].to_numpy()
    y = cols["position_y"].to_numpy()
    heading = cols["heading"].to_numpy()
    vx = cols["velocity_x"].to_numpy()
    vy = cols["velocity_y"].to_numpy()
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(heading) & np.isfinite(vx) & np.isfinite(vy)
    if not finite.all():
        row = int(np.flatnonzero(~finite)[0])
        raise InputError(
            f"{path}: row {row} (track {track_ids[track_of_row[row]]}, timestep {int(step[row])}): "
            f"NaN or infinite position/heading/velocity ({int((~finite).sum())} such rows)"
        )

    # Values the schema cannot hold would give a store that fails `emp validate`: refuse the scenario.
    far = (np.abs(x) > COORD_BOUND) | (np.abs(y) > COORD_BOUND)
    if far.any():
        row = int(np.flatnonzero(far)[0])
        raise InputError(
            f"{path}: row {row} (track {track_ids[track_of_row[row]]}, timestep {int(step[row])}): "
            f"position ({x[row]:.6g}, {y[row]:.6g}) beyond +-{COORD_BOUND:.0e} m ({int(far.sum())} such rows)"
        )
    wild = np.abs(heading) > math.pi + 1e-5
    if wild.any():
        row = int(np.flatnonzero(wild)[0])
        raise InputError(
            f"{path}: row {row} (track {track_ids[track_of_row[row]]}, timestep {int(step[row])}): "
            f"heading {heading[row]:.6g} outside [-pi, pi] ({int(wild.sum())} such rows; degrees stored as radians?)"
        )

    # Per-track type and category from the track's first row (as av2 does); a track must not change type.
    first_row = np.full(n_tracks, len(flat), dtype=np.int64)
    np.minimum.at(first_row, track_of_row, np.arange(len(flat)))
    type_enc = cols["object_type"].dictionary_encode()
    type_codes_of_value = np.empty(len(type_enc.dictionary), dtype=np.int8)
    for i, name in enumerate(type_enc.dictionary.to_pylist()):
        try:
            type_codes_of_value[i] = ObjectType.parse(str(name))
        except ValueError as err:
            raise InputError(f"{path}: {err}") from err
    type_of_row = type_codes_of_value[type_enc.indices.to_numpy(zero_copy_only=False)]
    category_of_row = cols["object_category"].to_numpy()
    for label, per_row in (("object type", type_of_row), ("category", category_of_row)):
        changed = per_row != per_row[first_row][track_of_row]
        if changed.any():
            row = int(np.flatnonzero(changed)[0])
            raise InputError(f"{path}: track {track_ids[track_of_row[row]]} changes {label} at row {row}")
    if ((category_of_row < 0) | (category_of_row > 3)).any():
        raise InputError(f"{path}: object_category outside 0..3")

    focal_id = str(first["focal_track_id"])
    focal = np.flatnonzero(track_ids == focal_id)
    if len(focal) == 0:
        raise InputError(f"{path}: scenario {sid}: no focal agent (focal_track_id {focal_id!r} has no rows)")

    def dense(values: np.ndarray, dtype) -> np.ndarray:
        out = np.zeros(n_tracks * num_steps, dtype=dtype)
        out[flat] = values
        return out.reshape(n_tracks, num_steps)

    valid = dense(np.ones(len(flat), dtype=bool), bool)
    has_future = bool(step.max() > AV2_CURRENT_STEP)
    if "observed" in table.column_names:
        observed = table.column("observed").to_numpy(zero_copy_only=False)
        has_future = has_future or bool((~observed).any())
        disagree = int((observed != (step <= AV2_CURRENT_STEP)).sum())
        if disagree and counters is not None:
            counters["rows whose observed flag differs from timestep <= 49"] = disagree

    return Scene.from_dense(
        scene_id=sid,
        track_ids=track_ids,
        object_types=type_of_row[first_row],
        categories=category_of_row[first_row],
        position=np.stack([dense(x, np.float64), dense(y, np.float64)], axis=-1),
        heading=dense(heading, np.float64),
        velocity=np.stack([dense(vx, np.float64), dense(vy, np.float64)], axis=-1),
        valid=valid,
        timestamps_ns=timestamps,
        hz=AV2_HZ,
        map=map_data if map_data is not None else MapData(),
        log_id=str(first["scenario_id"]),
        city=str(first["city"] or ""),
        split=split,
        current_step=min(AV2_CURRENT_STEP, num_steps - 1),
        focal_agent=int(focal[0]),
        has_future=has_future,
    )
