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


AGENT_COLUMNS = ("track_id", "object_type", "category", "first_step", "step_count", "state_start")
STATE_COLUMNS = ("x", "y", "heading", "vx", "vy", "valid")
LANE_COLUMNS = ("centerline_start", "centerline_count", "left_start", "left_count", "right_start", "right_count")
POINT_COLUMNS = ("x", "y", "z")


@dataclass
class SceneColumns:
    """Several scenes' feature inputs as flat columns (the only columns the features read).

    ``agents``/``states``/``lanes``/``lane_points`` hold the scenes' rows one scene after the other;
    ``agent_count`` / ``lane_count`` say how many rows each scene has; ``state_start`` and the lane
    ``*_start`` columns index the concatenated states / lane points. The loader builds this directly
    from batched store reads; `from_scenes` builds it from Scene objects.
    """

    scene_id: list[str]
    city: list[str]
    num_steps: np.ndarray  # [B]
    current_step: np.ndarray  # [B]
    focal_agent: np.ndarray  # [B], index within the scene's agents
    has_future: np.ndarray  # [B] bool
    origin: np.ndarray  # [B, 3] float64: x, y, heading of the focal frame in the global frame
    agent_count: np.ndarray  # [B]
    lane_count: np.ndarray  # [B]
    agents: dict[str, np.ndarray]
    states: dict[str, np.ndarray]
    lanes: dict[str, np.ndarray]
    lane_points: dict[str, np.ndarray]
    lane_ids: list[np.ndarray] | None = None  # only for error messages

    def __len__(self) -> int:
        return len(self.scene_id)

    @classmethod
    def from_scenes(cls, scenes: Sequence[Scene]) -> SceneColumns:
        n_agents = np.array([s.num_agents for s in scenes], dtype=np.int64)
        n_states = np.array([len(s.states["valid"]) for s in scenes], dtype=np.int64)
        n_lanes = np.array([len(s.map.lanes["centerline_count"]) for s in scenes], dtype=np.int64)
        n_points = np.array([len(s.map.lane_points["x"]) for s in scenes], dtype=np.int64)
        agents = {c: _concat([s.agents[c] for s in scenes]) for c in AGENT_COLUMNS}
        agents["state_start"] = agents["state_start"].astype(np.int64) + np.repeat(
            ranges_to_offsets(n_states), n_agents
        )
        lanes = {c: _concat([s.map.lanes[c] for s in scenes]) for c in LANE_COLUMNS}
        point_base = np.repeat(ranges_to_offsets(n_points), n_lanes)
        for part in ("centerline", "left", "right"):
            lanes[f"{part}_start"] = lanes[f"{part}_start"].astype(np.int64) + point_base
        return cls(
            scene_id=[s.scene_id for s in scenes],
            city=[s.city for s in scenes],
            num_steps=np.array([s.num_steps for s in scenes], dtype=np.int64),
            current_step=np.array([s.current_step for s in scenes], dtype=np.int64),
            focal_agent=np.array([s.focal_agent for s in scenes], dtype=np.int64),
            has_future=np.array([s.has_future for s in scenes], dtype=bool),
            origin=np.array([s.origin for s in scenes], dtype=np.float64).reshape(len(scenes), 3),
            agent_count=n_agents,
            lane_count=n_lanes,
            agents=agents,
            states={c: _concat([s.states[c] for s in scenes]) for c in STATE_COLUMNS},
            lanes=lanes,
            lane_points={c: _concat([s.map.lane_points[c] for s in scenes]) for c in POINT_COLUMNS},
            lane_ids=[s.map.lanes.get("lane_id") for s in scenes],
        )


def scene_features(scene: Scene, config: FeatureConfig | None = None) -> dict:
    """Features of one scene (see `batch_features`)."""
    return batch_features([scene], config)[0]


def batch_features(scenes: Sequence[Scene] | SceneColumns, config: FeatureConfig | None = None) -> list[dict]:
    """Per-scene feature dicts (numpy arrays, published names and shapes; see docs/features.md).

    N agents, M lanes, H history and F future steps, P lane points. Keys: x [N,H,2] f32,
    x_velocity_diff [N,H] f32, x_padding_mask [N,H+F] bool, x_attr [N,3] i64, x_centers [N,2] f32,
    x_angles / x_velocity [N,H+F] f32, y [N,F,2] f32 (absent when the scene has no future),
    lane_positions [M,P,2] f32, lane_centers [M,2] f32, lane_angles [M] f32, lane_padding_mask [M,P]
    bool, origin [2] f32, theta f32, scenario_id, track_id (focal track id), city, agent_ids (track
    ids of the N agents, object array).
    """
    cfg = config or FeatureConfig()
    cols = scenes if isinstance(scenes, SceneColumns) else SceneColumns.from_scenes(scenes)
    if len(cols) == 0:
        return []
    hist, fut = _window(cols, cfg)
    agents, agent_off, focal_ids = _agent_features(cols, hist, fut, cfg)
    lanes, lane_off = _lane_features(cols, cfg)
    origin = cols.origin.astype(np.float32)
    out: list[dict] = []
    for i in range(len(cols)):
        a0, a1 = agent_off[i], agent_off[i + 1]
        l0, l1 = lane_off[i], lane_off[i + 1]
        sample = {k: v[a0:a1] for k, v in agents.items()}
        sample.update({k: v[l0:l1] for k, v in lanes.items()})
        if not cols.has_future[i]:
            sample.pop("y")
        sample["origin"] = origin[i, :2]
        sample["theta"] = origin[i, 2]
        sample["scenario_id"] = cols.scene_id[i]
        sample["track_id"] = str(focal_ids[i])
        sample["city"] = cols.city[i]
        out.append(sample)
    return out


def _window(cols: SceneColumns, cfg: FeatureConfig) -> tuple[int, int]:
    """The common history / future length of the scenes; refuses scenes the model cannot take."""
    hist = int(cols.current_step[0]) + 1
    bad_current = cols.current_step < 0
    bad_focal = (cols.focal_agent < 0) | (cols.focal_agent >= cols.agent_count)
    mismatch = cols.current_step + 1 != hist
    if cfg.future_steps is None:
        mismatch |= cols.num_steps != cols.num_steps[0]
    for bad, what in ((bad_current, "current"), (bad_focal, "focal"), (mismatch, "window")):
        if not bad.any():
            continue
        i = int(np.flatnonzero(bad)[0])
        sid = cols.scene_id[i]
        if what == "current":
            raise InputError(f"scene {sid}: no current step (un-windowed); run `emp window` first")
        if what == "focal":
            raise InputError(f"scene {sid}: no focal agent (focal_agent={int(cols.focal_agent[i])})")
        c, t = int(cols.current_step[i]), int(cols.num_steps[i])
        raise InputError(
            f"scene {sid}: window {c + 1}+{t - c - 1} steps differs from scene {cols.scene_id[0]}'s "
            f"{hist}+{int(cols.num_steps[0]) - hist}; a batch needs one history/future length"
        )
    fut = cfg.future_steps if cfg.future_steps is not None else int(cols.num_steps[0]) - hist
    if fut < 0:
        raise InputError(f"scene {cols.scene_id[0]}: future_steps must be >= 0, got {fut}")
    return hist, fut


def _concat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if len(parts) > 1 else np.asarray(parts[0])


def _agent_features(
    cols: SceneColumns, hist: int, fut: int, cfg: FeatureConfig
) -> tuple[dict[str, np.ndarray], list[int], np.ndarray]:
    """Agent features of all scenes stacked, each scene's [start, end) rows in them, focal track ids."""
    steps = hist + fut
    cur = hist - 1
    n_agents = cols.agent_count
    b = len(cols)
    ag, st = cols.agents, cols.states
    first_step = ag["first_step"].astype(np.int64)
    step_count = ag["step_count"].astype(np.int64)
    state_start = ag["state_start"].astype(np.int64)
    scene_of_agent = np.repeat(np.arange(b), n_agents)
    focal_global = ranges_to_offsets(n_agents) + cols.focal_agent

    # present at the current step: the published extractor keeps only these
    off = cur - first_step
    has_row = (off >= 0) & (off < step_count)
    row = np.where(has_row, state_start + off, 0)
    present = has_row & (st["valid"][row] if len(row) else has_row)
    missing_focal = ~present[focal_global]
    if missing_focal.any():
        sid = cols.scene_id[int(np.flatnonzero(missing_focal)[0])]
        raise InputError(f"scene {sid}: the focal agent is not observed at the current step {cur}")
    kept = np.flatnonzero(present)
    is_focal = np.zeros(len(present), dtype=bool)
    is_focal[focal_global] = True
    # focal first, then store order, scene by scene
    kept = kept[np.lexsort((kept, ~is_focal[kept], scene_of_agent[kept]))]
    n = len(kept)
    per_scene = np.bincount(scene_of_agent[kept], minlength=b)

    # dense [n, steps] buffers of the kept agents, gathered cell by cell: each agent's states are one
    # run of rows from its first step, so cell (a, t) is row state_start + t - first_step when that lies
    # inside the run (steps beyond the window are never read). Cells without a valid state stay 0.
    kept_first = first_step[kept][:, None]
    off = np.arange(steps)[None, :] - kept_first
    inside = (off >= 0) & (off < step_count[kept][:, None])
    cell_row = np.where(inside, state_start[kept][:, None] + off, 0)
    valid = inside & st["valid"][cell_row] if len(st["valid"]) else inside
    # x and y as two [n, steps] planes: every later step is a plain 2-D elementwise pass (a mask
    # broadcast over an interleaved [n, steps, 2] array costs several times as much)
    px = np.where(valid, st["x"][cell_row], 0.0)
    py = np.where(valid, st["y"][cell_row], 0.0)
    h = st["heading"][cell_row]
    if not (np.abs(h[valid]) < np.pi).all():  # normalized stores are already wrapped; wrap like the extractor
        h = ((h.astype(np.float64) + np.pi) % (2 * np.pi) - np.pi).astype(np.float32)
    heading = np.where(valid, h, np.float32(0.0))
    # |v| of float32 components: squares and their sum are exact-or-once-rounded in float64, then one
    # sqrt and the cast, which is how glibc's hypotf computes it (bit-identical, 3x faster than np.hypot)
    vx, vy = st["vx"][cell_row].astype(np.float64), st["vy"][cell_row].astype(np.float64)
    speed = np.where(valid, np.sqrt(vx * vx + vy * vy).astype(np.float32), np.float32(0.0))

    a_type = ag["object_type"][kept].astype(np.int64)
    pad = ~valid
    unsupervised = np.zeros(256, dtype=bool)
    unsupervised[np.asarray(cfg.unsupervised_types, dtype=np.int64)] = True
    no_future = unsupervised[a_type & 0xFF]
    no_future |= np.repeat(~cols.has_future, per_scene)
    pad[:, hist:] |= no_future[:, None]

    # published zeroing: 0 at t = 0 and wherever t or t-1 is missing
    gap = pad[:, : hist - 1] | pad[:, 1:hist]
    x = np.zeros((n, hist, 2), dtype=np.float32)
    x[:, 1:, 0] = np.where(gap, 0.0, px[:, 1:hist] - px[:, : hist - 1])
    x[:, 1:, 1] = np.where(gap, 0.0, py[:, 1:hist] - py[:, : hist - 1])
    vdiff = np.zeros((n, hist), dtype=np.float32)
    vdiff[:, 1:] = speed[:, 1:hist] - speed[:, : hist - 1]
    vdiff[:, 1:][gap] = 0.0
    centers = np.stack([px[:, cur], py[:, cur]], axis=1)
    # the future relative to the current position, rounded to float32 once (as the extractor does)
    no_step = pad[:, hist:]
    y = np.empty((n, fut, 2), dtype=np.float32)
    y[..., 0] = np.where(no_step, 0.0, px[:, hist:] - centers[:, 0:1])
    y[..., 1] = np.where(no_step, 0.0, py[:, hist:] - centers[:, 1:2])
    attr = np.stack([a_type, ag["category"][kept].astype(np.int64), combined_type(a_type)], axis=1)

    features = {
        "x": x,
        "x_velocity_diff": vdiff,
        "x_padding_mask": pad,
        "x_attr": attr,
        "x_centers": centers.astype(np.float32),
        "x_angles": heading,
        "x_velocity": speed,
        "y": y,
        "agent_ids": ag["track_id"][kept],
    }
    return features, ranges_to_offsets(np.append(per_scene, 0)).tolist(), ag["track_id"][focal_global]


def _lane_features(cols: SceneColumns, cfg: FeatureConfig) -> tuple[dict[str, np.ndarray], list[int]]:
    """Lane features of all scenes stacked, and each scene's [start, end) rows in them."""
    p = cfg.lane_points
    b = len(cols)
    n_lanes = cols.lane_count
    if n_lanes.sum() == 0:
        return _empty_lanes(b, p)
    ln = cols.lanes
    left_n, right_n = ln["left_count"].astype(np.int64), ln["right_count"].astype(np.int64)
    center_n = ln["centerline_count"].astype(np.int64)
    two_sided = (left_n >= 2) & (right_n >= 2)
    bad = ~two_sided & (center_n < 1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        k = int(np.searchsorted(np.cumsum(n_lanes), i, side="right"))
        j = i - int(ranges_to_offsets(n_lanes)[k])
        ids = cols.lane_ids[k] if cols.lane_ids is not None else None
        lane = str(ids[j]) if ids is not None else f"#{j}"
        raise InputError(f"scene {cols.scene_id[k]}: lane {lane} has no centerline and no two boundaries")
    # one resampling pass over every polyline: lefts and rights of two-sided lanes, centerlines of others
    ts = np.flatnonzero(two_sided)
    cl = np.flatnonzero(~two_sided)
    starts = np.concatenate([ln["left_start"][ts], ln["right_start"][ts], ln["centerline_start"][cl]])
    counts = np.concatenate([left_n[ts], right_n[ts], center_n[cl]])
    xyz = [cols.lane_points[c] for c in POINT_COLUMNS]
    res = resample_polylines(xyz, starts.astype(np.int64), counts, p, out_dims=2)
    if len(cl) == 0:  # every lane has both boundaries (AV2, most maps): no scatter needed
        positions = (res[: len(ts)] + res[len(ts) :]) / 2.0
    else:
        positions = np.empty((len(two_sided), p, 2))
        positions[ts] = (res[: len(ts)] + res[len(ts) : 2 * len(ts)]) / 2.0
        positions[cl] = res[2 * len(ts) :]

    a, c = p // 2 - 1, p // 2  # points 9 and 10 of 20
    centers = (positions[:, a] + positions[:, c]) / 2.0  # (the mean of the two, to the last bit)
    d = positions[:, c] - positions[:, a]
    angles = np.arctan2(d[:, 1], d[:, 0])
    box = cfg.lane_box_m
    mask = (np.abs(positions[..., 0]) > box) | (np.abs(positions[..., 1]) > box)
    keep = ~mask.all(axis=1)
    positions[mask] = 0.0
    scene_of_lane = np.repeat(np.arange(b), n_lanes)
    per_scene = np.bincount(scene_of_lane[keep], minlength=b)
    if not keep.all():  # (fancy indexing copies: skipped when every lane is kept)
        positions, centers, angles, mask = positions[keep], centers[keep], angles[keep], mask[keep]
    features = {
        "lane_positions": positions.astype(np.float32),
        "lane_centers": centers.astype(np.float32),
        "lane_angles": angles.astype(np.float32),
        "lane_padding_mask": mask,
    }
    return features, ranges_to_offsets(np.append(per_scene, 0)).tolist()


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
