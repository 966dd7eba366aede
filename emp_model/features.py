"""The published EMP / Forecast-MAE model inputs, built from normalized scenes (frame "focal").

One call handles a whole list of scenes at once: every step is vectorised over all agents (and all
lanes) of all the scenes, so the per-scene Python cost is a handful of list appends. The meaning of
every output follows src/datamodule/av2_extractor.py of the published code (see docs/features.md):

- agents: those valid at the current step (the store's filter stage already applied the radius and
  lane-distance rules; agents missing at the current step are dropped here, as the extractor does),
  focal agent first, the others in store order;
- ``x`` per-step displacement, ``x_velocity_diff`` change of speed, both 0 at t=0 and wherever t or
  t-1 is missing; ``y`` the future relative to each agent's own current position, 0 where missing;
- unsupervised types (static, background, construction, riderless bicycle, unknown) get their future
  masked;
- lanes: 20 points per lane, the midpoint of the left and right boundaries resampled by 3-D chordal
  arc length exactly as av2's ``compute_midpoint_line`` (via ``interp_arc``) does, or the stored
  centerline resampled the same way when the lane has no two boundaries of at least 2 points; centre
  = mean of points 9 and 10, angle = direction 9 -> 10 (both before masking, as published), points
  outside the +-150 m box masked and zeroed, lanes with every point masked dropped.

Values are computed in float64 from the store's float64 positions and cast to float32 at the end (the
published code works in float32 global coordinates, so its features carry ~1e-4 m of rounding that ours
do not).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from emp_data.errors import InputError
from emp_data.scene import Scene, gather_ranges, ranges_to_offsets
from emp_data.schema import ObjectType

# published ignore_type: static, background, construction, riderless_bicycle, unknown
UNSUPERVISED_TYPES: tuple[int, ...] = (
    ObjectType.STATIC,
    ObjectType.BACKGROUND,
    ObjectType.CONSTRUCTION,
    ObjectType.RIDERLESS_BICYCLE,
    ObjectType.UNKNOWN,
)
# combined 4-class type by ObjectType code: vehicle/bus/truck 0, pedestrian 1, motorcyclist/cyclist 2
_COMBINED = np.full(256, 3, dtype=np.int64)
_COMBINED[[ObjectType.VEHICLE, ObjectType.BUS, ObjectType.TRUCK]] = 0
_COMBINED[ObjectType.PEDESTRIAN] = 1
_COMBINED[[ObjectType.MOTORCYCLIST, ObjectType.CYCLIST]] = 2

AGENT_KEYS = ("x", "x_velocity_diff", "x_padding_mask", "x_attr", "x_centers", "x_angles", "x_velocity", "y")
LANE_KEYS = ("lane_positions", "lane_centers", "lane_angles", "lane_padding_mask")


@dataclass(frozen=True)
class FeatureConfig:
    """Feature options; the defaults are the published ones."""

    lane_points: int = 20
    lane_box_m: float = 150.0  # half side of the lane point box in the focal frame
    unsupervised_types: tuple[int, ...] = UNSUPERVISED_TYPES
    future_steps: int | None = None  # None: num_steps - history (the store's window)


def combined_type(object_type: np.ndarray) -> np.ndarray:
    """The published 4-class type (vehicle+bus(+truck) 0, pedestrian 1, two-wheelers 2, other 3)."""
    return _COMBINED[np.asarray(object_type).astype(np.int64) & 0xFF]


def scene_features(scene: Scene, config: FeatureConfig | None = None) -> dict:
    """Features of one scene (see `batch_features`)."""
    return batch_features([scene], config)[0]


def batch_features(scenes: Sequence[Scene], config: FeatureConfig | None = None) -> list[dict]:
    """Per-scene feature dicts (numpy arrays, published names and shapes; see docs/features.md).

    N agents, M lanes, H history and F future steps, P lane points. Keys: x [N,H,2] f32,
    x_velocity_diff [N,H] f32, x_padding_mask [N,H+F] bool, x_attr [N,3] i64, x_centers [N,2] f32,
    x_angles / x_velocity [N,H+F] f32, y [N,F,2] f32 (absent when the scene has no future),
    lane_positions [M,P,2] f32, lane_centers [M,2] f32, lane_angles [M] f32, lane_padding_mask [M,P]
    bool, origin [2] f32, theta f32, scenario_id, track_id (focal track id), city, agent_ids (track
    ids of the N agents, object array).
    """
    cfg = config or FeatureConfig()
    if not scenes:
        return []
    hist, fut = _window(scenes, cfg)
    agents, agent_off = _agent_features(scenes, hist, fut, cfg)
    lanes, lane_off = _lane_features(scenes, cfg)
    out: list[dict] = []
    for i, s in enumerate(scenes):
        a0, a1 = agent_off[i], agent_off[i + 1]
        l0, l1 = lane_off[i], lane_off[i + 1]
        sample = {k: v[a0:a1] for k, v in agents.items()}
        sample.update({k: v[l0:l1] for k, v in lanes.items()})
        if not s.has_future:
            sample.pop("y")
        focal = s.focal_agent
        sample["origin"] = np.asarray(s.origin[:2], dtype=np.float32)
        sample["theta"] = np.float32(s.origin[2])
        sample["scenario_id"] = s.scene_id
        sample["track_id"] = str(s.agents["track_id"][focal])
        sample["city"] = s.city
        out.append(sample)
    return out


def _window(scenes: Sequence[Scene], cfg: FeatureConfig) -> tuple[int, int]:
    """The common history / future length of the scenes; refuses scenes the model cannot take."""
    first = scenes[0]
    hist = first.current_step + 1
    for s in scenes:
        if s.current_step < 0:
            raise InputError(f"scene {s.scene_id}: no current step (un-windowed); run `emp window` first")
        if not 0 <= s.focal_agent < s.num_agents:
            raise InputError(f"scene {s.scene_id}: no focal agent (focal_agent={s.focal_agent})")
        if s.current_step + 1 != hist or (cfg.future_steps is None and s.num_steps != first.num_steps):
            raise InputError(
                f"scene {s.scene_id}: window {s.current_step + 1}+{s.num_steps - s.current_step - 1} steps "
                f"differs from scene {first.scene_id}'s {hist}+{first.num_steps - hist}; "
                "a batch needs one history/future length"
            )
    fut = cfg.future_steps if cfg.future_steps is not None else first.num_steps - hist
    if fut < 0:
        raise InputError(f"scene {first.scene_id}: future_steps must be >= 0, got {fut}")
    return hist, fut


def _concat(parts: list[np.ndarray], dtype=None) -> np.ndarray:
    return np.concatenate(parts) if len(parts) > 1 else np.asarray(parts[0], dtype=dtype)


def _agent_features(scenes: Sequence[Scene], hist: int, fut: int, cfg: FeatureConfig) -> dict[str, list[np.ndarray]]:
    steps = hist + fut
    cur = hist - 1
    n_agents = np.array([s.num_agents for s in scenes], dtype=np.int64)
    n_states = np.array([len(s.states["valid"]) for s in scenes], dtype=np.int64)
    agent_base = ranges_to_offsets(n_agents)
    state_base = ranges_to_offsets(n_states)

    first_step = _concat([s.agents["first_step"] for s in scenes]).astype(np.int64)
    step_count = _concat([s.agents["step_count"] for s in scenes]).astype(np.int64)
    state_start = _concat([s.agents["state_start"] for s in scenes]).astype(np.int64)
    state_start = state_start + np.repeat(state_base, n_agents)
    obj_type = _concat([s.agents["object_type"] for s in scenes]).astype(np.int64)
    track_ids = _concat([s.agents["track_id"] for s in scenes])
    category = _concat([s.agents["category"] for s in scenes]).astype(np.int64)
    st = {k: _concat([s.states[k] for s in scenes]) for k in ("x", "y", "heading", "vx", "vy", "valid")}
    scene_of_agent = np.repeat(np.arange(len(scenes)), n_agents)
    focal_global = agent_base + np.array([s.focal_agent for s in scenes], dtype=np.int64)

    # present at the current step: the published extractor keeps only these
    off = cur - first_step
    has_row = (off >= 0) & (off < step_count)
    row = np.where(has_row, state_start + off, 0)
    present = has_row & (st["valid"][row] if len(row) else has_row)
    missing_focal = ~present[focal_global]
    if missing_focal.any():
        s = scenes[int(np.flatnonzero(missing_focal)[0])]
        raise InputError(f"scene {s.scene_id}: the focal agent is not observed at the current step {cur}")
    kept = np.flatnonzero(present)
    is_focal = np.zeros(len(present), dtype=bool)
    is_focal[focal_global] = True
    # focal first, then store order, scene by scene
    kept = kept[np.lexsort((kept, ~is_focal[kept], scene_of_agent[kept]))]
    n = len(kept)
    per_scene = np.bincount(scene_of_agent[kept], minlength=len(scenes))

    # dense [n, steps] buffers of the kept agents (steps beyond the window are ignored)
    counts = step_count[kept]
    rows = gather_ranges(state_start[kept], counts)
    agent_of_row = np.repeat(np.arange(n), counts)
    step_of_row = np.repeat(first_step[kept], counts) + (
        np.arange(len(rows)) - np.repeat(ranges_to_offsets(counts), counts)
    )
    # only valid states inside the window are scattered; every other cell stays 0 / missing
    use = (step_of_row >= 0) & (step_of_row < steps)
    use[use] = st["valid"][rows[use]]
    rows, flat = rows[use], (agent_of_row * steps + step_of_row)[use]
    valid = np.zeros(n * steps, dtype=bool)
    valid[flat] = True
    valid = valid.reshape(n, steps)
    pos = np.zeros(n * steps * 2)
    pos[2 * flat] = st["x"][rows]
    pos[2 * flat + 1] = st["y"][rows]
    pos = pos.reshape(n, steps, 2)
    heading = np.zeros(n * steps, dtype=np.float32)
    h = st["heading"][rows]
    if not (np.abs(h) < np.pi).all():  # normalized stores are already wrapped; wrap like the extractor
        h = (h.astype(np.float64) + np.pi) % (2 * np.pi) - np.pi
    heading[flat] = h
    heading = heading.reshape(n, steps)
    speed = np.zeros(n * steps, dtype=np.float32)
    speed[flat] = np.hypot(st["vx"][rows], st["vy"][rows])  # float32, like the published norm
    speed = speed.reshape(n, steps)

    a_type = obj_type[kept]
    pad = ~valid
    unsupervised = np.zeros(256, dtype=bool)
    unsupervised[np.asarray(cfg.unsupervised_types, dtype=np.int64)] = True
    no_future = unsupervised[a_type & 0xFF]
    no_future |= np.repeat(np.array([not s.has_future for s in scenes]), per_scene)
    pad[:, hist:] |= no_future[:, None]

    # published zeroing: 0 at t = 0 and wherever t or t-1 is missing
    gap = pad[:, : hist - 1] | pad[:, 1:hist]
    x = np.zeros((n, hist, 2), dtype=np.float32)
    x[:, 1:] = np.where(gap[..., None], 0.0, pos[:, 1:hist] - pos[:, : hist - 1])
    vdiff = np.zeros((n, hist), dtype=np.float32)
    vdiff[:, 1:] = np.where(gap, 0.0, speed[:, 1:hist] - speed[:, : hist - 1])
    centers = pos[:, cur]
    y = np.where(pad[:, hist:, None], 0.0, pos[:, hist:] - centers[:, None]).astype(np.float32)
    attr = np.stack([a_type, category[kept], combined_type(a_type)], axis=1)

    features = {
        "x": x,
        "x_velocity_diff": vdiff,
        "x_padding_mask": pad,
        "x_attr": attr,
        "x_centers": centers.astype(np.float32),
        "x_angles": heading,
        "x_velocity": speed,
        "y": y,
        "agent_ids": track_ids[kept],
    }
    return features, np.concatenate([[0], np.cumsum(per_scene)]).tolist()


def _lane_features(scenes: Sequence[Scene], cfg: FeatureConfig) -> tuple[dict[str, np.ndarray], list[int]]:
    """Lane features of all scenes stacked, and each scene's [start, end) rows in them."""
    p = cfg.lane_points
    lanes = [s.map.lanes for s in scenes]
    n_lanes = np.array([len(ln["centerline_count"]) for ln in lanes], dtype=np.int64)
    n_points = np.array([len(s.map.lane_points["x"]) for s in scenes], dtype=np.int64)
    point_base = np.repeat(ranges_to_offsets(n_points), n_lanes)
    if n_lanes.sum() == 0:
        return _empty_lanes(len(scenes), p)

    def col(name: str) -> np.ndarray:
        return _concat([ln[name] for ln in lanes]).astype(np.int64)

    xyz = [_concat([s.map.lane_points[c] for s in scenes]) for c in ("x", "y", "z")]
    left_n, right_n, center_n = col("left_count"), col("right_count"), col("centerline_count")
    two_sided = (left_n >= 2) & (right_n >= 2)
    bad = ~two_sided & (center_n < 1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        scene = scenes[int(np.searchsorted(np.cumsum(n_lanes), i, side="right"))]
        lane = _lane_id(scenes, n_lanes, i)
        raise InputError(f"scene {scene.scene_id}: lane {lane} has no centerline and no two boundaries")
    # one resampling pass over every polyline: lefts and rights of two-sided lanes, centerlines of others
    ts = np.flatnonzero(two_sided)
    cl = np.flatnonzero(~two_sided)
    starts = np.concatenate([col("left_start")[ts], col("right_start")[ts], col("centerline_start")[cl]])
    starts = starts + np.concatenate([point_base[ts], point_base[ts], point_base[cl]])
    counts = np.concatenate([left_n[ts], right_n[ts], center_n[cl]])
    res = resample_polylines(xyz, starts, counts, p, out_dims=2)
    positions = np.empty((len(two_sided), p, 2))
    positions[ts] = (res[: len(ts)] + res[len(ts) : 2 * len(ts)]) / 2.0
    positions[cl] = res[2 * len(ts) :]

    a, b = p // 2 - 1, p // 2  # points 9 and 10 of 20
    centers = positions[:, a : b + 1].mean(axis=1)
    d = positions[:, b] - positions[:, a]
    angles = np.arctan2(d[:, 1], d[:, 0])
    box = cfg.lane_box_m
    mask = (np.abs(positions[..., 0]) > box) | (np.abs(positions[..., 1]) > box)
    keep = ~mask.all(axis=1)
    positions = np.where(mask[..., None], 0.0, positions)
    scene_of_lane = np.repeat(np.arange(len(scenes)), n_lanes)
    per_scene = np.bincount(scene_of_lane[keep], minlength=len(scenes))
    features = {
        "lane_positions": positions[keep].astype(np.float32),
        "lane_centers": centers[keep].astype(np.float32),
        "lane_angles": angles[keep].astype(np.float32),
        "lane_padding_mask": mask[keep],
    }
    return features, np.concatenate([[0], np.cumsum(per_scene)]).tolist()


def _lane_id(scenes: Sequence[Scene], n_lanes: np.ndarray, i: int) -> str:
    k = int(np.searchsorted(np.cumsum(n_lanes), i, side="right"))
    j = i - int(ranges_to_offsets(n_lanes)[k])
    ids = scenes[k].map.lanes.get("lane_id")
    return str(ids[j]) if ids is not None else f"#{j}"


def _empty_lanes(b: int, p: int) -> tuple[dict[str, np.ndarray], list[int]]:
    empty = {
        "lane_positions": np.zeros((0, p, 2), dtype=np.float32),
        "lane_centers": np.zeros((0, 2), dtype=np.float32),
        "lane_angles": np.zeros(0, dtype=np.float32),
        "lane_padding_mask": np.zeros((0, p), dtype=bool),
    }
    return empty, [0] * (b + 1)


def resample_polylines(
    points: np.ndarray | Sequence[np.ndarray],
    starts: np.ndarray,
    counts: np.ndarray,
    num: int,
    out_dims: int | None = None,
) -> np.ndarray:
    """Resample many polylines to ``num`` points equally spaced in chordal arc length: [Q, num, d].

    ``points`` is [N, D] (or D 1-D columns) holding the polylines as row ranges (starts, counts); arc
    length is measured in all D dimensions, the first ``out_dims`` (default D) are returned.

    The same curve as av2's ``interp_arc``: chord lengths normalised to a unit total, the point at
    arc fraction u interpolated linearly on the segment where ``cumarc[j-1] <= u < cumarc[j]``, ends
    at the first / last point. All polylines are done by one ``np.interp`` per coordinate, with each
    polyline's arc fraction offset by 2 * its index so that the knots are one non-decreasing sequence
    (zero-length chords are repeated knots, never the interval a query falls in). Where av2 would
    divide by zero (a zero-length first or last chord, or identical points) the result is the
    corresponding end point instead of NaN; a single point is repeated.
    """
    cols = [np.asarray(c, dtype=np.float64) for c in (points.T if isinstance(points, np.ndarray) else points)]
    starts = np.asarray(starts, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    q, dim = len(counts), len(cols)
    d_out = dim if out_dims is None else out_dims
    if q == 0:
        return np.zeros((0, num, d_out))
    if (counts < 1).any():
        raise ValueError("every polyline needs at least one point")
    rows = gather_ranges(starts, counts)
    first = ranges_to_offsets(counts)  # position of each polyline's first point in `rows`
    last = first + counts - 1
    pts = [np.take(c, rows) for c in cols]
    # chord from point i to i+1 (within a polyline; the last point's "chord" is 0)
    sq = np.zeros(len(rows))
    for c in pts:
        sq[:-1] += np.diff(c) ** 2
    chord = np.sqrt(sq)
    chord[last] = 0.0
    total = np.add.reduceat(chord, first)
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = np.repeat(np.where(total > 0, 1.0 / total, 0.0), counts)
    # knots: 2 * polyline + cumulative normalised arc length before each point
    inc = chord * norm
    cum = np.cumsum(inc) - inc  # exclusive prefix sum over all points
    knots = cum - np.repeat(cum[first], counts) + np.repeat(2.0 * np.arange(q), counts)
    u = np.linspace(0.0, 1.0, num)
    # av2 clamps u = 1 to the last point; cumarc[-1] may round to just below 1
    top = knots[last] - 2.0 * np.arange(q)
    query = (2.0 * np.arange(q))[:, None] + np.minimum(u[None], top[:, None])
    out = np.empty((q, num, d_out))
    for k in range(d_out):
        out[..., k] = np.interp(query, knots, pts[k])
    return out
