"""Synthetic scenes with known motion, for the transform tests and benchmarks.

`constant_velocity_log` builds an un-windowed fleet log (current_step -1, no focal agent) whose
tracks move at constant velocity along straight parallel lanes, with optional timeline gaps, so every
count and position a transform produces has a closed form.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from emp_data.scene import MapData, Scene, agent_summaries, as_string_array, gather_ranges, ranges_to_offsets
from emp_data.schema import TABLES, LaneType, LinkKind, ObjectType, TrackCategory
from emp_data.transforms.resample import PI32


@dataclass(frozen=True)
class Track:
    track_id: str
    object_type: int
    x0: float  # position at the log's t = 0 (seconds)
    y0: float
    vx: float
    vy: float
    birth_step: int = 0  # first step (inclusive) on the log's grid
    death_step: int | None = None  # last step (exclusive); None: until the end


def straight_lanes(n_lanes: int = 4, length: float = 2000.0, spacing: float = 3.5, points: int = 201) -> MapData:
    """Parallel eastbound lanes y = i * spacing, x in [-length/2, length/2], chained by no links
    except left/right neighbours."""
    xs = np.linspace(-length / 2, length / 2, points)
    ids = [f"lane{i}" for i in range(n_lanes)]
    centers = [np.stack([xs, np.full(points, i * spacing)], axis=1) for i in range(n_lanes)]
    lefts = [c + [0.0, spacing / 2] for c in centers]
    rights = [c - [0.0, spacing / 2] for c in centers]
    left_n = [[ids[i + 1]] if i + 1 < n_lanes else [] for i in range(n_lanes)]
    right_n = [[ids[i - 1]] if i > 0 else [] for i in range(n_lanes)]
    return MapData.from_lanes(
        ids, centers, [int(LaneType.VEHICLE)] * n_lanes, [False] * n_lanes, lefts, rights,
        links={LinkKind.LEFT_NEIGHBOUR: left_n, LinkKind.RIGHT_NEIGHBOUR: right_n},
    )


def log_timestamps(
    num_steps: int, hz: float, gaps: Sequence[tuple[int, float]] = (), t0_ns: int = 1_000_000_000_000
) -> np.ndarray:
    """Uniform timestamps; each (step, seconds) in `gaps` adds that much extra time before `step`."""
    t = t0_ns + np.round(np.arange(num_steps) * 1e9 / hz).astype(np.int64)
    for step, seconds in gaps:
        t[step:] += int(round(seconds * 1e9))
    return t


def constant_velocity_log(
    log_id: str,
    tracks: Sequence[Track],
    num_steps: int,
    hz: float,
    gaps: Sequence[tuple[int, float]] = (),
    map_data: MapData | None = None,
    city: str = "synthetic",
    split: str = "train",
) -> Scene:
    """A log scene whose track positions are exactly x0 + v * t (t in seconds from the first stamp)."""
    ts = log_timestamps(num_steps, hz, gaps)
    t_s = (ts - ts[0]) / 1e9
    n = len(tracks)
    pos = np.zeros((n, num_steps, 2))
    vel = np.zeros((n, num_steps, 2))
    head = np.zeros((n, num_steps))
    valid = np.zeros((n, num_steps), dtype=bool)
    for i, tr in enumerate(tracks):
        pos[i, :, 0] = tr.x0 + tr.vx * t_s
        pos[i, :, 1] = tr.y0 + tr.vy * t_s
        vel[i, :, 0] = tr.vx
        vel[i, :, 1] = tr.vy
        head[i] = np.arctan2(tr.vy, tr.vx) if (tr.vx or tr.vy) else 0.0
        stop = num_steps if tr.death_step is None else tr.death_step
        valid[i, tr.birth_step : stop] = True
    return Scene.from_dense(
        log_id,
        [t.track_id for t in tracks],
        np.array([t.object_type for t in tracks], dtype=np.int8),
        np.full(n, int(TrackCategory.UNSCORED), dtype=np.int8),
        pos,
        head,
        vel,
        valid,
        ts,
        hz,
        map=map_data if map_data is not None else straight_lanes(),
        log_id=log_id,
        city=city,
        split=split,
    )


def fleet_log(log_id: str, minutes: float, hz: float = 10.0, agents_alive: int = 60, seed: int = 0) -> Scene:
    """A long synthetic fleet log (benchmarks): about `agents_alive` tracks at any time, each living
    20-120 s, mostly vehicles at 3-15 m/s along the lanes, some pedestrians and parked cars.
    Built ragged (no dense [A, T] arrays), so an hour-long log fits in little memory."""
    rng = np.random.default_rng(seed)
    num_steps = int(round(minutes * 60 * hz))
    n = max(agents_alive, int(agents_alive * num_steps / (70.0 * hz)))
    birth = rng.integers(0, max(num_steps - 1, 1), n)
    life = np.minimum((rng.uniform(20, 120, n) * hz).astype(np.int64), num_steps - birth)
    kind = rng.random(n)
    lane = rng.integers(0, 4, n)
    otype = np.where((kind >= 0.75) & (kind < 0.9), int(ObjectType.PEDESTRIAN), int(ObjectType.VEHICLE))
    speed = np.where(kind < 0.75, rng.uniform(3, 15, n), np.where(kind < 0.9, rng.uniform(0.5, 1.8, n), 0.0))
    vx = speed * np.where(lane < 2, 1.0, -1.0)
    x_birth = rng.uniform(-400, 400, n)
    y0 = lane * 3.5 + rng.normal(0, 0.3, n)
    ts = log_timestamps(num_steps, hz)
    step = gather_ranges(birth, life)  # the grid step of each state row, agent after agent
    owner = np.repeat(np.arange(n), life)
    t_rel = (step - birth[owner]) / hz  # seconds since the track's birth
    states = {
        "x": x_birth[owner] + vx[owner] * t_rel,
        "y": y0[owner].astype(np.float64),
        "heading": np.where(vx[owner] < 0, np.float32(PI32), np.float32(0.0)).astype(np.float32),
        "vx": vx[owner].astype(np.float32),
        "vy": np.zeros(len(step), dtype=np.float32),
        "valid": np.ones(len(step), dtype=bool),
    }
    agents = {
        "track_id": as_string_array([f"t{i}" for i in range(n)]),
        "object_type": otype.astype(np.int8),
        "category": np.full(n, int(TrackCategory.UNSCORED), dtype=np.int8),
        "first_step": birth.astype(np.int32),
        "step_count": life.astype(np.int32),
        "state_start": ranges_to_offsets(life),
        "length": np.full(n, 4.5, dtype=np.float32),
        "width": np.full(n, 1.8, dtype=np.float32),
    }
    agents.update(agent_summaries(agents, states))
    agents = {name: agents[name] for name in TABLES["agents"]}
    return Scene(
        scene_id=log_id, num_steps=num_steps, hz=hz, agents=agents, states=states, timestamps_ns=ts,
        map=straight_lanes(length=6000.0, points=601), log_id=log_id, city="synthetic", split="train",
    )
