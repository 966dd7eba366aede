"""Reader of Argoverse 1 forecasting CSVs (`TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME`) into Scenes.

Steps are the file's distinct timestamps in order (50 at 10 Hz; 20 in test_obs), kept exactly in ns:
TIMESTAMP is read as text and converted digit by digit, so no float rounding creeps in. Tracks are
ordered by first appearance in the file; OTHERS may appear or vanish mid-sequence (missing steps are
invalid). Roles map as follows (AV1 has no object types): AGENT -> vehicle, FOCAL category; AV ->
vehicle, UNSCORED category, track id "AV" (AV1 writes the constant all-zero UUID; AV2 names its ego
"AV"); OTHERS -> unknown type, UNSCORED. Velocity and heading are derived (adapters/argoverse/av1_kinematics.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from emp_adapters.argoverse.av1_kinematics import MIN_SPEED, derive_motion
from emp_adapters.argoverse.av1_map import CityMap
from emp_data.errors import InputError
from emp_data.scene import Scene
from emp_data.schema import ObjectType, TrackCategory

AV1_HZ = 10.0
AV1_OBS_STEPS = 20
AV1_CURRENT_STEP = AV1_OBS_STEPS - 1
AV1_RADIUS_M = 65.0
EGO_UUID = "00000000-0000-0000-0000-000000000000"
COLUMNS = ["TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME"]
_ROLE = {  # OBJECT_TYPE -> (object type, category)
    "AGENT": (ObjectType.VEHICLE, TrackCategory.FOCAL),
    "AV": (ObjectType.VEHICLE, TrackCategory.UNSCORED),
    "OTHERS": (ObjectType.UNKNOWN, TrackCategory.UNSCORED),
}
_READ = pacsv.ReadOptions(use_threads=False)
_CONVERT = pacsv.ConvertOptions(
    column_types={"TIMESTAMP": pa.string(), "TRACK_ID": pa.string(), "OBJECT_TYPE": pa.string(),
                  "X": pa.float64(), "Y": pa.float64(), "CITY_NAME": pa.string()},
    strings_can_be_null=False,
)


@dataclass
class AV1Sequence:
    """A parsed CSV before its map is attached: the scene, its city and the kinematics mask."""

    scene: Scene
    city: str
    underivable_steps: int  # valid states whose velocity or heading could not be derived
    anchor: np.ndarray  # (2,) focal agent's last observed position: the centre of the map radius


def timestamp_ns(text: str, where: str) -> int:
    """Seconds as decimal text -> integer ns, exactly (float seconds ~3e8 keep only ~0.1 us)."""
    try:
        return int((Decimal(text.strip()) * 1_000_000_000).to_integral_value())
    except (InvalidOperation, ValueError) as err:
        raise InputError(f"{where}: TIMESTAMP {text!r} is not a number") from err


def read_av1_csv(path: Path, *, split: str = "", min_speed: float = MIN_SPEED) -> AV1Sequence:
    """One AV1 forecasting CSV as a Scene without map. Raises InputError naming the file and row."""
    path = Path(path)
    try:
        # whole file in memory, one thread: ~3x faster than the default on files of a few kB
        table = pacsv.read_csv(pa.BufferReader(path.read_bytes()), read_options=_READ, convert_options=_CONVERT)
    except FileNotFoundError as err:
        raise InputError(f"{path}: file not found") from err
    except (OSError, pa.ArrowInvalid) as err:
        raise InputError(f"{path}: unreadable CSV ({str(err).splitlines()[0]})") from err
    absent = [c for c in COLUMNS if c not in table.column_names]
    if absent:
        header = ",".join(table.column_names)
        raise InputError(f"{path}: missing column {absent[0]!r} (header is {header})")
    if table.num_rows == 0:
        raise InputError(f"{path}: no rows")
    sid = path.stem

    ts_enc = table.column("TIMESTAMP").combine_chunks().dictionary_encode()
    ts_text = ts_enc.dictionary.to_pylist()
    ts_values = np.array([timestamp_ns(t, f"{path}") for t in ts_text], dtype=np.int64)
    ts_of_row = ts_values[ts_enc.indices.to_numpy(zero_copy_only=False)]
    back = np.flatnonzero(np.diff(ts_of_row) < 0)
    if len(back):
        r = int(back[0]) + 1
        raise InputError(
            f"{path}: row {r + 2}: non-monotonic timestamps (TIMESTAMP {ts_of_row[r] / 1e9:.6f} s after "
            f"{ts_of_row[r - 1] / 1e9:.6f} s)"
        )
    steps, step_of_row = np.unique(ts_of_row, return_inverse=True)
    n_steps = len(steps)

    city_enc = table.column("CITY_NAME").combine_chunks().dictionary_encode()
    cities = city_enc.dictionary.to_pylist()
    if len(cities) != 1:
        raise InputError(f"{path}: CITY_NAME must be one city per file, found {sorted(cities)}")
    city = str(cities[0]).strip()

    tr_enc = table.column("TRACK_ID").combine_chunks().dictionary_encode()
    track_of_row = tr_enc.indices.to_numpy(zero_copy_only=False).astype(np.int64)  # first-appearance order
    track_ids = np.asarray(tr_enc.dictionary.to_pylist(), dtype=object)
    n_tracks = len(track_ids)
    role_enc = table.column("OBJECT_TYPE").combine_chunks().dictionary_encode()
    role_names = [str(r).strip() for r in role_enc.dictionary.to_pylist()]
    unknown = [r for r in role_names if r not in _ROLE]
    if unknown:
        raise InputError(f"{path}: OBJECT_TYPE {unknown[0]!r} is not AGENT, AV or OTHERS")
    role_of_row = np.array([list(_ROLE).index(r) for r in role_names], dtype=np.int64)[
        role_enc.indices.to_numpy(zero_copy_only=False)
    ]
    first_row = np.full(n_tracks, len(track_of_row), dtype=np.int64)
    np.minimum.at(first_row, track_of_row, np.arange(len(track_of_row)))
    role = role_of_row[first_row]
    changed = role_of_row != role[track_of_row]
    if changed.any():
        r = int(np.flatnonzero(changed)[0])
        raise InputError(f"{path}: row {r + 2}: track {track_ids[track_of_row[r]]} changes OBJECT_TYPE")
    agents = np.flatnonzero(role == 0)
    if len(agents) != 1:
        what = "no focal agent (no AGENT rows)" if len(agents) == 0 else f"{len(agents)} AGENT tracks"
        raise InputError(f"{path}: {what}; exactly one AGENT track is required")

    x = table.column("X").to_numpy()
    y = table.column("Y").to_numpy()
    finite = np.isfinite(x) & np.isfinite(y)
    if not finite.all():
        r = int(np.flatnonzero(~finite)[0])
        raise InputError(
            f"{path}: row {r + 2} (track {track_ids[track_of_row[r]]}): NaN or infinite X/Y "
            f"({int((~finite).sum())} such rows)"
        )
    flat = track_of_row * n_steps + step_of_row
    seen = np.bincount(flat, minlength=n_tracks * n_steps)
    if (seen > 1).any():
        cell = int(np.flatnonzero(seen > 1)[0])
        raise InputError(
            f"{path}: track {track_ids[cell // n_steps]} has several rows at TIMESTAMP "
            f"{steps[cell % n_steps] / 1e9:.6f}"
        )
    valid = (seen > 0).reshape(n_tracks, n_steps)
    pos = np.zeros((n_tracks * n_steps, 2))
    pos[flat, 0], pos[flat, 1] = x, y
    pos = pos.reshape(n_tracks, n_steps, 2)
    vel, heading, ok = derive_motion(pos, valid, (steps - steps[0]) * 1e-9, min_speed)

    names = track_ids.copy()
    names[role == 1] = "AV"
    roles = list(_ROLE.values())
    scene = Scene.from_dense(
        scene_id=sid,
        track_ids=names,
        object_types=np.array([int(roles[r][0]) for r in role], dtype=np.int8),
        categories=np.array([int(roles[r][1]) for r in role], dtype=np.int8),
        position=pos,
        heading=heading,
        velocity=vel,
        valid=valid,
        motion_valid=ok,
        timestamps_ns=steps,
        hz=AV1_HZ,
        city=city,
        split=split,
        current_step=min(AV1_CURRENT_STEP, n_steps - 1),
        focal_agent=int(agents[0]),
        has_future=n_steps > AV1_OBS_STEPS,
    )
    f = int(agents[0])
    obs = np.flatnonzero(valid[f, : AV1_OBS_STEPS])
    anchor = pos[f, obs[-1] if len(obs) else np.flatnonzero(valid[f])[0]]
    return AV1Sequence(scene=scene, city=city, underivable_steps=int((valid & ~ok).sum()), anchor=anchor)


def attach_map(seq: AV1Sequence, city_map: CityMap, radius: float = AV1_RADIUS_M) -> tuple[Scene, int]:
    """Give the scene the city lanes within `radius` m of the focal agent's last observed position.

    Returns the scene and its dangling link count (links to lanes outside the radius).
    """
    scene = seq.scene
    scene.map = city_map.subset(city_map.lanes_within(seq.anchor, radius))
    return scene, int((scene.map.lane_links["target"] < 0).sum())
