"""In-memory scenes: what adapters build, transforms edit and the store writes and reads.

A `Scene` holds the schema's tables as dicts of numpy columns (strings as object arrays), with every
``*_start`` column relative to the scene's own rows. The store shifts them to absolute rows on write
and back on read. A `MapData` is shared by reference: scenes that hold the same MapData object (the
windows of one log) are written with one copy of the map.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from emp_data.schema import TABLES, LinkKind

Columns = dict[str, np.ndarray]


def empty_columns(table: str) -> Columns:
    out: Columns = {}
    for name, col in TABLES[table].items():
        out[name] = np.empty(0, dtype=object) if col.is_string else np.empty(0, dtype=col.dtype)
    return out


def as_string_array(values: Sequence[str] | np.ndarray) -> np.ndarray:
    arr = np.empty(len(values), dtype=object)
    arr[:] = [str(v) for v in values]
    return arr


def ranges_to_offsets(counts: np.ndarray) -> np.ndarray:
    """Start row of each run given the run lengths (exclusive cumulative sum)."""
    starts = np.zeros(len(counts), dtype=np.int64)
    if len(counts) > 1:
        np.cumsum(counts[:-1], out=starts[1:])
    return starts


def gather_ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Row indices of the concatenation of [start, start+count) runs, vectorised."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    if total == 0:
        return np.empty(0, dtype=np.int64)
    run_of_row = np.repeat(np.arange(len(counts)), counts)
    offset_in_run = np.arange(total, dtype=np.int64) - np.repeat(ranges_to_offsets(counts), counts)
    return np.asarray(starts, dtype=np.int64)[run_of_row] + offset_in_run


@dataclass
class MapData:
    lanes: Columns = field(default_factory=lambda: empty_columns("lanes"))
    lane_points: Columns = field(default_factory=lambda: empty_columns("lane_points"))
    lane_links: Columns = field(default_factory=lambda: empty_columns("lane_links"))
    polygons: Columns = field(default_factory=lambda: empty_columns("polygons"))
    polygon_points: Columns = field(default_factory=lambda: empty_columns("polygon_points"))

    @property
    def num_lanes(self) -> int:
        return len(self.lanes["lane_id"])

    @classmethod
    def from_lanes(
        cls,
        lane_ids: Sequence[str],
        centerlines: Sequence[np.ndarray],
        lane_types: Sequence[int] | np.ndarray,
        is_intersection: Sequence[bool] | np.ndarray,
        left_boundaries: Sequence[np.ndarray] | None = None,
        right_boundaries: Sequence[np.ndarray] | None = None,
        links: dict[LinkKind, Sequence[Sequence[str]]] | None = None,
        polygons: Sequence[tuple[str, int, np.ndarray]] = (),
    ) -> MapData:
        """Build a map from per-lane point arrays ((n, 2) or (n, 3)) and per-lane id lists.

        Link targets are resolved to lane indices; ids that name no lane in this map stay as
        `target_id` with `target = -1` (dangling, counted by validate and the adapters).
        """
        n = len(lane_ids)
        empty = np.zeros((0, 3))
        lefts = left_boundaries if left_boundaries is not None else [empty] * n
        rights = right_boundaries if right_boundaries is not None else [empty] * n
        polylines: list[np.ndarray] = []
        for i in range(n):
            polylines.extend((centerlines[i], lefts[i], rights[i]))
        counts = np.array([len(p) for p in polylines], dtype=np.int64).reshape(max(n, 0), 3)
        starts = ranges_to_offsets(counts.reshape(-1)).reshape(max(n, 0), 3)
        pts = _stack_points(polylines)

        index_of = {str(lid): i for i, lid in enumerate(lane_ids)}
        link_kind: list[int] = []
        link_target_id: list[str] = []
        link_counts = np.zeros(n, dtype=np.int64)
        links = links or {}
        for i in range(n):
            for kind in LinkKind:
                targets = links.get(kind)
                if targets is None:
                    continue
                for t in targets[i]:
                    link_kind.append(int(kind))
                    link_target_id.append(str(t))
                    link_counts[i] += 1
        link_target = np.array([index_of.get(t, -1) for t in link_target_id], dtype=np.int32)

        lanes: Columns = {
            "lane_id": as_string_array(lane_ids),
            "lane_type": np.asarray(lane_types, dtype=np.int8).reshape(n),
            "is_intersection": np.asarray(is_intersection, dtype=bool).reshape(n),
            "centerline_start": starts[:, 0].copy(),
            "centerline_count": counts[:, 0].astype(np.int32),
            "left_start": starts[:, 1].copy(),
            "left_count": counts[:, 1].astype(np.int32),
            "right_start": starts[:, 2].copy(),
            "right_count": counts[:, 2].astype(np.int32),
            "link_start": ranges_to_offsets(link_counts),
            "link_count": link_counts.astype(np.int32),
        }
        poly_pts = _stack_points([p for _, _, p in polygons])
        poly_counts = np.array([len(p) for _, _, p in polygons], dtype=np.int64)
        return cls(
            lanes=lanes,
            lane_points={"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2].astype(np.float32)},
            lane_links={
                "kind": np.asarray(link_kind, dtype=np.int8),
                "target_id": as_string_array(link_target_id),
                "target": link_target,
            },
            polygons={
                "polygon_id": as_string_array([pid for pid, _, _ in polygons]),
                "kind": np.asarray([k for _, k, _ in polygons], dtype=np.int8),
                "point_start": ranges_to_offsets(poly_counts),
                "point_count": poly_counts.astype(np.int32),
            },
            polygon_points={"x": poly_pts[:, 0], "y": poly_pts[:, 1], "z": poly_pts[:, 2].astype(np.float32)},
        )

    def polyline(self, lane: int, which: str = "centerline") -> np.ndarray:
        """(n, 2) points of one lane's centerline / left / right polyline."""
        start = int(self.lanes[f"{which}_start"][lane])
        count = int(self.lanes[f"{which}_count"][lane])
        sl = slice(start, start + count)
        return np.stack([self.lane_points["x"][sl], self.lane_points["y"][sl]], axis=1)

    def links_of(self, lane: int, kind: LinkKind) -> list[str]:
        start = int(self.lanes["link_start"][lane])
        count = int(self.lanes["link_count"][lane])
        kinds = self.lane_links["kind"][start : start + count]
        ids = self.lane_links["target_id"][start : start + count]
        return [str(t) for t, k in zip(ids, kinds, strict=True) if k == int(kind)]


def _stack_points(polylines: Sequence[np.ndarray]) -> np.ndarray:
    if not polylines or sum(len(p) for p in polylines) == 0:
        return np.zeros((0, 3))
    padded = []
    for p in polylines:
        p = np.asarray(p, dtype=np.float64)
        if len(p) == 0:
            continue
        p = p.reshape(len(p), -1)
        if p.shape[1] == 2:
            p = np.concatenate([p, np.zeros((len(p), 1))], axis=1)
        padded.append(p[:, :3])
    return np.concatenate(padded, axis=0)


@dataclass
class Scene:
    scene_id: str
    num_steps: int
    hz: float
    agents: Columns
    states: Columns
    timestamps_ns: np.ndarray
    map: MapData = field(default_factory=MapData)
    log_id: str = ""
    city: str = ""
    split: str = ""
    current_step: int = -1
    focal_agent: int = -1
    has_future: bool = True
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def num_agents(self) -> int:
        return len(self.agents["track_id"])

    @property
    def start_time_ns(self) -> int:
        return int(self.timestamps_ns[0]) if len(self.timestamps_ns) else 0

    @classmethod
    def from_dense(
        cls,
        scene_id: str,
        track_ids: Sequence[str],
        object_types: np.ndarray,
        categories: np.ndarray,
        position: np.ndarray,
        heading: np.ndarray,
        velocity: np.ndarray,
        valid: np.ndarray,
        timestamps_ns: np.ndarray,
        hz: float,
        length: np.ndarray | None = None,
        width: np.ndarray | None = None,
        motion_valid: np.ndarray | None = None,
        **scene_fields,
    ) -> Scene:
        """Build a scene from dense [A, T] arrays, keeping each agent's first..last valid step run.

        Agents with no valid step are kept (step_count 0) so that nothing is dropped silently.
        `motion_valid` [A, T] marks steps whose heading and velocity could not be derived (False).
        """
        valid = np.asarray(valid, dtype=bool)
        n_agents, n_steps = valid.shape
        any_valid = valid.any(axis=1)
        first = np.where(any_valid, valid.argmax(axis=1), 0)
        last = np.where(any_valid, n_steps - 1 - valid[:, ::-1].argmax(axis=1), -1)
        counts = np.where(any_valid, last - first + 1, 0).astype(np.int64)
        rows = gather_ranges(np.arange(n_agents) * n_steps + first, counts)

        def take(a: np.ndarray, dtype) -> np.ndarray:
            return np.asarray(a, dtype=dtype).reshape(n_agents * n_steps)[rows]

        v = take(valid, bool)
        states = {
            "x": np.where(v, take(position[..., 0], np.float64), 0.0),
            "y": np.where(v, take(position[..., 1], np.float64), 0.0),
            "heading": np.where(v, take(heading, np.float32), 0.0).astype(np.float32),
            "vx": np.where(v, take(velocity[..., 0], np.float32), 0.0).astype(np.float32),
            "vy": np.where(v, take(velocity[..., 1], np.float32), 0.0).astype(np.float32),
            "valid": v,
            "motion_valid": v if motion_valid is None else v & take(motion_valid, bool),
        }
        nan = np.full(n_agents, np.nan, dtype=np.float32)
        agents: Columns = {
            "track_id": as_string_array(track_ids),
            "object_type": np.asarray(object_types, dtype=np.int8),
            "category": np.asarray(categories, dtype=np.int8),
            "first_step": first.astype(np.int32),
            "step_count": counts.astype(np.int32),
            "state_start": ranges_to_offsets(counts),
            "length": nan.copy() if length is None else np.asarray(length, dtype=np.float32),
            "width": nan.copy() if width is None else np.asarray(width, dtype=np.float32),
        }
        agents.update(agent_summaries(agents, states))
        return cls(
            scene_id=scene_id,
            num_steps=n_steps,
            hz=hz,
            agents=agents,
            states=states,
            timestamps_ns=np.asarray(timestamps_ns, dtype=np.int64),
            **scene_fields,
        )

    def dense(self) -> dict[str, np.ndarray]:
        """Dense [A, T] arrays x, y, heading, vx, vy, valid (invalid cells are 0 / False)."""
        a, t = self.num_agents, self.num_steps
        counts = self.agents["step_count"].astype(np.int64)
        starts = self.agents["state_start"].astype(np.int64)
        rows = gather_ranges(starts, counts)
        agent_of_row = np.repeat(np.arange(a), counts)
        step_of_row = np.repeat(self.agents["first_step"].astype(np.int64), counts) + (
            np.arange(len(rows)) - np.repeat(ranges_to_offsets(counts), counts)
        )
        flat = agent_of_row * t + step_of_row
        out: dict[str, np.ndarray] = {}
        for name in ("x", "y", "heading", "vx", "vy", "valid"):
            col = self.states[name]
            buf = np.zeros(a * t, dtype=col.dtype)
            buf[flat] = col[rows]
            out[name] = buf.reshape(a, t)
        return out


def first_last_motion(
    x: np.ndarray, y: np.ndarray, heading: np.ndarray, valid: np.ndarray, starts: np.ndarray, counts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per row range [start, start + count) of state columns: (displacement m, |wrapped heading change|
    rad) from its first to its last valid state; (0, 0) for a range without a valid state. Vectorised
    over the ranges; the focal-motion summaries (written per scene, and recomputed by `emp stats` for
    stores older than schema 1.2) both come from here."""
    starts = np.asarray(starts, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    moved, turn = np.zeros(len(counts)), np.zeros(len(counts))
    rows = gather_ranges(starts, counts)
    ok = np.asarray(valid)[rows]
    if not ok.any():
        return moved, turn
    owner = np.repeat(np.arange(len(counts)), counts)[ok]
    rows = rows[ok]
    first = np.full(len(counts), np.iinfo(np.int64).max)
    last = np.full(len(counts), -1)
    np.minimum.at(first, owner, rows)
    np.maximum.at(last, owner, rows)
    has = last >= 0
    a, b = first[has], last[has]
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    h = np.asarray(heading, dtype=np.float64)
    moved[has] = np.hypot(x[b] - x[a], y[b] - y[a])
    turn[has] = np.abs(np.angle(np.exp(1j * (h[b] - h[a]))))
    return moved, turn


def focal_motion_summary(scene: Scene) -> tuple[float, float]:
    """(displacement m, |heading change| rad) of the focal agent from its first to its last valid state;
    (0, 0) when it has no valid state, (NaN, NaN) without a focal agent. Frame-independent (a rotation or
    translation of the scene leaves both unchanged)."""
    f = scene.focal_agent
    if f < 0 or f >= scene.num_agents:
        return math.nan, math.nan
    st = scene.states
    moved, turn = first_last_motion(
        st["x"], st["y"], st["heading"], st["valid"], scene.agents["state_start"][f : f + 1],
        scene.agents["step_count"][f : f + 1],
    )
    return float(moved[0]), float(turn[0])


def agent_summaries(agents: Columns, states: Columns) -> Columns:
    """Per-agent valid step count, mean / max speed and path length over valid states (vectorised)."""
    counts = agents["step_count"].astype(np.int64)
    starts = agents["state_start"].astype(np.int64)
    n = len(counts)
    rows = gather_ranges(starts, counts)
    agent_of_row = np.repeat(np.arange(n), counts)
    valid = states["valid"][rows]
    speed = np.hypot(states["vx"][rows].astype(np.float64), states["vy"][rows].astype(np.float64))
    valid_steps = np.bincount(agent_of_row, weights=valid, minlength=n)
    speed_sum = np.bincount(agent_of_row, weights=np.where(valid, speed, 0.0), minlength=n)
    max_speed = np.zeros(n)
    np.maximum.at(max_speed, agent_of_row[valid], speed[valid])
    # path length: consecutive valid states of the same agent
    x, y = states["x"][rows], states["y"][rows]
    same = (agent_of_row[1:] == agent_of_row[:-1]) & valid[1:] & valid[:-1]
    seg = np.hypot(np.diff(x), np.diff(y))
    path = np.bincount(agent_of_row[1:][same], weights=seg[same], minlength=n) if len(rows) > 1 else np.zeros(n)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_speed = np.where(valid_steps > 0, speed_sum / np.maximum(valid_steps, 1), 0.0)
    return {
        "valid_steps": valid_steps.astype(np.int32),
        "mean_speed": mean_speed.astype(np.float32),
        "max_speed": max_speed.astype(np.float32),
        "path_length": np.asarray(path, dtype=np.float32),
    }
