"""Keep the agents and lanes that matter around the focal agent: `emp filter`.

Rules, applied in this order to every scene (each counts what it removed; the focal agent is never
removed by any rule, since a scenario without its focal agent is meaningless):

1. `types`: agents whose object type is not listed.
2. `require_current`: agents without a valid state at the current step (the published extractor
   keeps only tracks observed at step 49).
3. `radius`: agents whose position at the current step is farther than `radius` metres (L2) from
   the focal agent's.
4. `min_history_steps`: agents with fewer valid states than this at steps 0..current_step.
5. `lane_radius` (lanes and polygons): a lane is kept when ANY part of its polylines (centre line,
   left or right boundary) lies inside the region around the focal agent's position at the current
   step. `lane_shape="box"` (default) is the published region: the square |dx'|, |dy'| <= lane_radius
   in the focal frame (x' along the focal heading); `"circle"` is the L2 disc. Polygons use the same
   test (their edges, the closing one included). `lane_test="segments"` (default) tests the polylines'
   segments; `"points"` tests only their vertices, which is the published waypoint test. On AV2's
   densely sampled lanes the two agree but for a segment crossing the region's edge between two
   vertices outside it; on maps with long straight segments (SUMO's and OpenStreetMap's networks, many
   fleet maps) the vertex test dropped the very lane the focal agent drives on: in the demo's generated
   grid and spider networks 37-46 % of the scenes were left with no lane at all.
5b. `lane_types`: of the lanes in the region, keep only those of these lane types. AV2's and AV1's
   maps hold vehicle, bike and bus lanes only; SUMO's and OpenStreetMap's networks (and many fleet
   maps) also hold sidewalks (`pedestrian`, 20-35 % of the lanes of the demo's networks), which the
   model sees as lanes like any other. Counted apart (`lanes_removed_by_type`). Off (None) by default.
6. `max_lane_distance`: agents whose position at the current step is farther than this from every
   kept lane's centre line (distance to the polyline's segments; the published code measures to 20
   resampled centre-line points, so it can only be larger by half a sample spacing). Skipped, and
   counted, for a scene that has no lanes left (a log without a map keeps its agents).

A filtered scene gets its own subset map (links re-resolved; links to removed lanes become dangling,
target -1, keeping their target_id). When nothing of the map is removed the scene keeps the same
MapData object, so scenes that shared a map still share it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np

from emp_data.errors import ConfigError, InputError
from emp_data.scene import MapData, Scene, gather_ranges
from emp_data.schema import LaneType, ObjectType
from emp_data.transforms.segment_grid import SegmentGrid
from emp_data.transforms.select import (
    lane_point_parts,
    polygon_point_rows,
    state_rows_at,
    subset_map,
    take_agents,
)

AGENT_RULES = ("types", "not_observed_at_current", "radius", "min_history", "off_lane")
LANE_SHAPES = ("box", "circle")
LANE_TESTS = ("segments", "points")


@dataclass(frozen=True)
class FilterConfig:
    radius: float | None = 150.0
    lane_radius: float | None = 150.0
    lane_shape: str = "box"
    lane_test: str = "segments"
    types: tuple[int, ...] | None = None
    min_history_steps: int = 0
    max_lane_distance: float | None = 5.0
    require_current: bool = True
    lane_types: tuple[int, ...] | None = None  # LaneType codes kept (None: every type)

    def check(self) -> None:
        for name in ("radius", "lane_radius", "max_lane_distance"):
            v = getattr(self, name)
            if v is not None and not v >= 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 0, got {v}")
        if self.lane_shape not in LANE_SHAPES:
            raise ConfigError(f"--lane-shape must be one of {', '.join(LANE_SHAPES)}, got {self.lane_shape!r}")
        if self.lane_test not in LANE_TESTS:
            raise ConfigError(f"--lane-test must be one of {', '.join(LANE_TESTS)}, got {self.lane_test!r}")
        if self.min_history_steps < 0:
            raise ConfigError("--min-history-steps must be >= 0")

    def as_dict(self) -> dict:
        d = asdict(self)
        if self.types is not None:
            d["types"] = [ObjectType(t).name.lower() for t in self.types]
        if self.lane_types is None:
            d.pop("lane_types")  # (the lineage of a filter without the rule reads as before the rule existed)
        else:
            d["lane_types"] = [LaneType(t).name.lower() for t in self.lane_types]
        return d


@dataclass
class FilterReport:
    scenes: int = 0
    agents_in: int = 0
    agents_out: int = 0
    agents_removed: dict[str, int] = field(default_factory=lambda: dict.fromkeys(AGENT_RULES, 0))
    lanes_in: int = 0
    lanes_out: int = 0
    lanes_removed: int = 0  # outside the lane region
    lanes_removed_by_type: int = 0  # in the region, of a type not in `lane_types`
    polygons_removed: int = 0
    off_lane_skipped_no_lanes: int = 0  # scenes where rule 6 could not apply

    def add(self, other: FilterReport) -> None:
        for k in ("scenes", "agents_in", "agents_out", "lanes_in", "lanes_out", "lanes_removed",
                  "lanes_removed_by_type", "polygons_removed", "off_lane_skipped_no_lanes"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        for k, v in other.agents_removed.items():
            self.agents_removed[k] = self.agents_removed.get(k, 0) + v

    def as_dict(self) -> dict:
        return asdict(self)


def _focal_pose(scene: Scene) -> tuple[float, float, float]:
    if scene.focal_agent < 0 or scene.current_step < 0:
        raise InputError(
            f"scene {scene.scene_id}: no focal agent / current step to filter around; run 'emp window' first"
        )
    ok, rows = state_rows_at(scene, scene.current_step)
    f = scene.focal_agent
    if not ok[f]:
        raise InputError(f"scene {scene.scene_id}: the focal agent has no valid state at the current step")
    r = rows[f]
    return float(scene.states["x"][r]), float(scene.states["y"][r]), float(scene.states["heading"][r])


class _MapIndex:
    """Per-lane / per-polygon bounding boxes of a map, so the region test only looks at the points
    of lanes near the focal agent. Windows of a log share one map object: the index is built once
    per map (a small cache holds the last few, with the map itself so its id stays unique)."""

    def __init__(self, m: MapData) -> None:
        self.map = m
        rows, owner = lane_point_parts(m)
        self.lane_rows, self.lane_owner = rows, owner
        self.lane_box = _boxes(m.lane_points["x"][rows], m.lane_points["y"][rows], owner, m.num_lanes)
        prow, powner = polygon_point_rows(m)
        self.poly_rows, self.poly_owner = prow, powner
        self.poly_box = _boxes(
            m.polygon_points["x"][prow], m.polygon_points["y"][prow], powner, len(m.polygons["polygon_id"])
        )

    # built on first use: the vertex test (--lane-test points) never needs them
    @cached_property
    def lane_segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        parts = ("centerline", "left", "right")
        m = self.map
        return _segments([m.lanes[f"{p}_start"] for p in parts], [m.lanes[f"{p}_count"] for p in parts], closed=False)

    @cached_property
    def centerline_segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = self.map
        return _segments([m.lanes["centerline_start"]], [m.lanes["centerline_count"]], closed=False)

    @cached_property
    def centerline_grid(self) -> SegmentGrid:
        a, b, _ = self.centerline_segments
        x, y = self.map.lane_points["x"], self.map.lane_points["y"]
        return SegmentGrid(x[a], y[a], x[b], y[b])

    @cached_property
    def poly_segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        m = self.map
        return _segments([m.polygons["point_start"]], [m.polygons["point_count"]], closed=True)


def _segments(starts: list, counts: list, closed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, owner): the point rows of every segment of the given polylines (one set of polylines per
    (starts, counts) pair, one polyline per owner in each), the closing edge of a ring when `closed`, and a
    one-point polyline as a zero-length segment."""
    a_all, b_all, o_all = [], [], []
    for st, ct in zip(starts, counts, strict=True):
        st, ct = np.asarray(st, dtype=np.int64), np.asarray(ct, dtype=np.int64)
        rows = gather_ranges(st, ct)
        owner = np.repeat(np.arange(len(ct)), ct)
        same = owner[1:] == owner[:-1]
        a_all += [rows[:-1][same]]
        b_all += [rows[1:][same]]
        o_all += [owner[:-1][same]]
        one = ct == 1 if not closed else ct >= 1
        firsts, lasts = st[one], st[one] + ct[one] - 1
        a_all += [lasts]  # a ring's closing edge (last -> first); for a one-point line, a point
        b_all += [firsts]
        o_all += [np.flatnonzero(one)]
    return np.concatenate(a_all), np.concatenate(b_all), np.concatenate(o_all)


def _boxes(x: np.ndarray, y: np.ndarray, owner: np.ndarray, n: int) -> np.ndarray:
    """(n, 4) min x, min y, max x, max y per owner (NaN for owners without points)."""
    box = np.full((n, 4), np.nan)
    if len(owner) == 0:
        return box
    order = np.argsort(owner, kind="stable")
    o = owner[order]
    starts = np.flatnonzero(np.r_[True, o[1:] != o[:-1]])
    who = o[starts]
    box[who, 0] = np.minimum.reduceat(x[order], starts)
    box[who, 1] = np.minimum.reduceat(y[order], starts)
    box[who, 2] = np.maximum.reduceat(x[order], starts)
    box[who, 3] = np.maximum.reduceat(y[order], starts)
    return box


_INDEX_CACHE: dict[int, _MapIndex] = {}
_INDEX_CACHE_SIZE = 8


def map_index(m: MapData) -> _MapIndex:
    idx = _INDEX_CACHE.get(id(m))
    if idx is None or idx.map is not m:
        if len(_INDEX_CACHE) >= _INDEX_CACHE_SIZE:
            _INDEX_CACHE.pop(next(iter(_INDEX_CACHE)))
        idx = _INDEX_CACHE[id(m)] = _MapIndex(m)
    return idx


def _near(box: np.ndarray, cx: float, cy: float, heading: float, radius: float, shape: str) -> np.ndarray:
    """Bounding-box prefilter over owners: the region lies inside the axis-aligned square of half-size
    `reach` around the centre, so an owner whose box misses that square cannot meet the region."""
    reach = radius if shape == "circle" else radius * (abs(np.cos(heading)) + abs(np.sin(heading)))
    with np.errstate(invalid="ignore"):
        return (box[:, 0] <= cx + reach) & (box[:, 2] >= cx - reach) & (box[:, 1] <= cy + reach) & (
            box[:, 3] >= cy - reach
        )


def _in_region(
    px: np.ndarray, py: np.ndarray, rows: np.ndarray, owner: np.ndarray, box: np.ndarray,
    cx: float, cy: float, heading: float, radius: float, shape: str,
) -> np.ndarray:
    n = len(box)
    near = _near(box, cx, cy, heading, radius, shape)
    if not near.any():
        return np.zeros(n, dtype=bool)
    sel = near[owner]
    r, o = rows[sel], owner[sel]
    inside = _inside(px[r], py[r], cx, cy, heading, radius, shape)
    return np.bincount(o[inside], minlength=n) > 0


def lanes_in_region(
    scene: Scene, cx: float, cy: float, heading: float, radius: float, shape: str, test: str = "segments"
) -> np.ndarray:
    """Mask over the scene's lanes: any segment (test="segments") or any point ("points") of a lane's
    polylines inside the region (see the module docstring)."""
    idx = map_index(scene.map)
    pts = scene.map.lane_points
    if test == "points":
        return _in_region(pts["x"], pts["y"], idx.lane_rows, idx.lane_owner, idx.lane_box, cx, cy, heading,
                          radius, shape)
    return _segments_in_region(pts, idx.lane_segments, idx.lane_box, cx, cy, heading, radius, shape)


def polygons_in_region(
    scene: Scene, cx: float, cy: float, heading: float, radius: float, shape: str, test: str = "segments"
) -> np.ndarray:
    idx = map_index(scene.map)
    pts = scene.map.polygon_points
    if test == "points":
        return _in_region(pts["x"], pts["y"], idx.poly_rows, idx.poly_owner, idx.poly_box, cx, cy, heading,
                          radius, shape)
    return _segments_in_region(pts, idx.poly_segments, idx.poly_box, cx, cy, heading, radius, shape)


def _segments_in_region(
    points, segments: tuple[np.ndarray, np.ndarray, np.ndarray], box: np.ndarray,
    cx: float, cy: float, heading: float, radius: float, shape: str,
) -> np.ndarray:
    """Mask over owners: any of their segments meets the region (a disc, or the square |x'|, |y'| <= r in
    the focal frame)."""
    n = len(box)
    a, b, owner = segments
    near = _near(box, cx, cy, heading, radius, shape)
    if not near.any() or len(owner) == 0:
        return np.zeros(n, dtype=bool)
    inner = near & _box_in_disc(box, cx, cy, radius)
    near &= ~inner
    sel = near[owner]
    a, b, o = a[sel], b[sel], owner[sel]
    meets = _segments_meet(points, a, b, cx, cy, np.cos(heading), np.sin(heading), radius, shape)
    return inner | (np.bincount(o[meets], minlength=n) > 0)


INNER_MARGIN = 1e-3  # metres: far above the rounding of the segment test at city coordinates


def _box_in_disc(box: np.ndarray, cx: float, cy: float, radius: float) -> np.ndarray:
    """Owners whose bounding box lies inside the disc of `radius` (less a margin) around the centre: the
    disc lies inside both region shapes, so every segment of such an owner meets the region and the
    segment test would say so; skipping it changes no answer (the owner has points: its box is finite)."""
    r = radius - INNER_MARGIN
    if r <= 0:
        return np.zeros(len(box), dtype=bool)
    with np.errstate(invalid="ignore"):
        fx = np.maximum(np.abs(box[:, 0] - cx), np.abs(box[:, 2] - cx))
        fy = np.maximum(np.abs(box[:, 1] - cy), np.abs(box[:, 3] - cy))
        return fx * fx + fy * fy <= r * r


def _inside(x, y, cx, cy, heading, radius, shape) -> np.ndarray:
    dx, dy = x - cx, y - cy
    if shape == "circle":
        return dx * dx + dy * dy <= radius * radius
    c, s = np.cos(heading), np.sin(heading)
    return (np.abs(c * dx + s * dy) <= radius) & (np.abs(-s * dx + c * dy) <= radius)


def distance_to_centerlines(
    scene: Scene, lanes: np.ndarray, px: np.ndarray, py: np.ndarray, within: float | None = None
) -> np.ndarray:
    """Distance from each point to the nearest centre-line segment of the given lanes (inf if none).

    With `within`, distances above it may come back as inf (the off-lane rule only compares them with
    its threshold): the map's segment grid then picks the candidate segments, and every distance at
    most `within` is the same float as the exhaustive search gives (same expression, same segments)."""
    if within is not None:
        return _distance_within(scene, lanes, px, py, within)
    m = scene.map
    counts = m.lanes["centerline_count"][lanes].astype(np.int64)
    starts = m.lanes["centerline_start"][lanes].astype(np.int64)
    rows = gather_ranges(starts, counts)
    if len(rows) == 0 or len(px) == 0:
        return np.full(len(px), np.inf)
    owner = np.repeat(np.arange(len(lanes)), counts)
    same = owner[1:] == owner[:-1]
    a = rows[:-1][same]
    b = rows[1:][same]
    single = rows[np.isin(owner, np.flatnonzero(counts == 1))]  # one-point lanes: a zero-length segment
    a = np.concatenate([a, single])
    b = np.concatenate([b, single])
    ax, ay = m.lane_points["x"][a], m.lane_points["y"][a]
    ex, ey = m.lane_points["x"][b] - ax, m.lane_points["y"][b] - ay
    len2 = ex * ex + ey * ey
    out = np.full(len(px), np.inf)
    # Chunk agents so the (agents x segments) matrix stays around 4M entries.
    step = max(1, 4_000_000 // max(len(a), 1))
    for i in range(0, len(px), step):
        qx = px[i : i + step, None] - ax[None, :]
        qy = py[i : i + step, None] - ay[None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.where(len2 > 0, (qx * ex + qy * ey) / np.where(len2 > 0, len2, 1.0), 0.0)
        t = np.clip(t, 0.0, 1.0)
        d2 = (qx - t * ex) ** 2 + (qy - t * ey) ** 2
        out[i : i + step] = np.sqrt(d2.min(axis=1))
    return out


def _distance_within(scene: Scene, lanes: np.ndarray, px: np.ndarray, py: np.ndarray, within: float) -> np.ndarray:
    m = scene.map
    idx = map_index(m)
    a, b, owner = idx.centerline_segments
    out = np.full(len(px), np.inf)
    if len(px) == 0 or len(a) == 0:
        return out
    wanted = np.zeros(m.num_lanes, dtype=bool)
    wanted[lanes] = True
    pts, segs = idx.centerline_grid.candidates(px, py, within)
    ok = wanted[owner[segs]]
    pts, segs = pts[ok], segs[ok]
    np.minimum.at(out, pts, _segment_d2(m, a[segs], b[segs], px[pts], py[pts]))
    return np.sqrt(out)


def _segment_d2(m, a: np.ndarray, b: np.ndarray, qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """Squared distance of each point (qx, qy) to its centerline segment from lane point a to lane point b
    (a zero-length segment: the distance to its point). Shared by the one-scene and the block filter, so
    both give the same bits."""
    ax, ay = m.lane_points["x"][a], m.lane_points["y"][a]
    ex, ey = m.lane_points["x"][b] - ax, m.lane_points["y"][b] - ay
    len2 = ex * ex + ey * ey
    qx = qx - ax
    qy = qy - ay
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(len2 > 0, (qx * ex + qy * ey) / np.where(len2 > 0, len2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return (qx - t * ex) ** 2 + (qy - t * ey) ** 2


# --- the region test of many scenes at once --------------------------------------------------------
# The windows of one block share the log's map, and each scene's region test is a few dozen numpy calls
# on a few thousand segments: per call overhead, not arithmetic, was most of its cost. `filter_block`
# runs the test of all of a block's scenes in one set of calls, with the same expressions element by
# element (each scene's centre, heading and reach spread over its own rows), so every answer is the one
# `filter_scene` computes alone.
BLOCK_PAIRS = 1 << 20  # (scene, segment) pairs per vectorised batch: ~100 MB of temporaries


def _reach(heading: float, radius: float, shape: str) -> float:
    return radius if shape == "circle" else radius * (abs(np.cos(heading)) + abs(np.sin(heading)))


def _block_segments_in_region(
    points, segments: tuple[np.ndarray, np.ndarray, np.ndarray], box: np.ndarray, poses: list, radius: float,
    shape: str,
) -> np.ndarray:
    """(scenes, owners) mask: `_segments_in_region` of every pose (cx, cy, heading) at once."""
    n, k = len(box), len(poses)
    out = np.zeros((k, n), dtype=bool)
    a, b, owner = segments
    if k == 0 or n == 0 or len(owner) == 0:
        return out
    cx = np.array([p[0] for p in poses])
    cy = np.array([p[1] for p in poses])
    reach = np.array([_reach(p[2], radius, shape) for p in poses])
    cos = np.array([np.cos(p[2]) for p in poses])
    sin = np.array([np.sin(p[2]) for p in poses])
    with np.errstate(invalid="ignore"):
        near = ((box[None, :, 0] <= (cx + reach)[:, None]) & (box[None, :, 2] >= (cx - reach)[:, None])
                & (box[None, :, 1] <= (cy + reach)[:, None]) & (box[None, :, 3] >= (cy - reach)[:, None]))
    si, li = np.nonzero(near)
    r = radius - INNER_MARGIN
    if r > 0 and len(si):  # `_box_in_disc`, pair by pair
        with np.errstate(invalid="ignore"):
            fx = np.maximum(np.abs(box[li, 0] - cx[si]), np.abs(box[li, 2] - cx[si]))
            fy = np.maximum(np.abs(box[li, 1] - cy[si]), np.abs(box[li, 3] - cy[si]))
            inner = fx * fx + fy * fy <= r * r
        out[si[inner], li[inner]] = True
        si, li = si[~inner], li[~inner]
    order = np.argsort(owner, kind="stable")  # segments grouped by owner
    counts = np.bincount(owner, minlength=n)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    per_pair = counts[li]
    ends = np.cumsum(per_pair)
    lo_pair = 0
    while lo_pair < len(si):  # batches of pairs whose segments fit BLOCK_PAIRS
        hi_pair = max(lo_pair + 1, int(np.searchsorted(ends, (ends[lo_pair - 1] if lo_pair else 0) + BLOCK_PAIRS)))
        ps, pl = si[lo_pair:hi_pair], li[lo_pair:hi_pair]
        pair = np.repeat(np.arange(len(ps)), per_pair[lo_pair:hi_pair])
        seg = order[gather_ranges(first[pl], per_pair[lo_pair:hi_pair])]
        sc = ps[pair]
        meets = _segments_meet(points, a[seg], b[seg], cx[sc], cy[sc], cos[sc], sin[sc], radius, shape)
        out[sc[meets], pl[pair[meets]]] = True
        lo_pair = hi_pair
    return out


def _segments_meet(points, a, b, cx, cy, c, s, radius: float, shape: str) -> np.ndarray:
    """Per segment a -> b: it meets the region around (cx, cy) (scalars, or one value per segment)."""
    x0, y0 = points["x"][a] - cx, points["y"][a] - cy
    ex, ey = points["x"][b] - cx - x0, points["y"][b] - cy - y0
    if shape == "circle":  # the segment's closest point to the centre is within the radius
        len2 = ex * ex + ey * ey
        with np.errstate(invalid="ignore", divide="ignore"):
            t = np.clip(np.where(len2 > 0, -(x0 * ex + y0 * ey) / np.where(len2 > 0, len2, 1.0), 0.0), 0.0, 1.0)
        return (x0 + t * ex) ** 2 + (y0 + t * ey) ** 2 <= radius * radius
    # clip the segment, in the focal frame, against the square (Liang-Barsky)
    px, py = c * x0 + s * y0, -s * x0 + c * y0
    dx, dy = c * ex + s * ey, -s * ex + c * ey
    lo, hi = np.zeros(len(px)), np.ones(len(px))
    ok = np.ones(len(px), dtype=bool)
    for p, q in ((-dx, px + radius), (dx, radius - px), (-dy, py + radius), (dy, radius - py)):
        parallel = p == 0
        ok &= ~(parallel & (q < 0))
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
        lo = np.where(~parallel & (p < 0), np.maximum(lo, r), lo)
        hi = np.where(~parallel & (p > 0), np.minimum(hi, r), hi)
    return ok & (lo <= hi)


def filter_block(scenes: list[Scene], config: FilterConfig, report: FilterReport | None = None) -> list[Scene]:
    """`[filter_scene(s, config, report) for s in scenes]`, with the lane and polygon region test of all
    scenes that share one map run at once (see above): the same scenes, the same counts."""
    config.check()
    report = report if report is not None else FilterReport()
    poses = [_focal_pose(s) for s in scenes]
    regions: list[tuple | None] = [None] * len(scenes)
    if config.lane_radius is not None and config.lane_test == "segments":
        groups: dict[int, list[int]] = {}
        for i, s in enumerate(scenes):
            groups.setdefault(id(s.map), []).append(i)
        for members in groups.values():
            m = scenes[members[0]].map
            idx = map_index(m)
            at = [poses[i] for i in members]
            lanes = _block_segments_in_region(m.lane_points, idx.lane_segments, idx.lane_box, at,
                                              config.lane_radius, config.lane_shape)
            polys = _block_segments_in_region(m.polygon_points, idx.poly_segments, idx.poly_box, at,
                                              config.lane_radius, config.lane_shape)
            type_ok = None if config.lane_types is None else _type_ok(m, config)  # once per map
            typed = lanes if type_ok is None else lanes & type_ok[None, :]
            dists = _block_distances([scenes[i] for i in members], typed, config.max_lane_distance)
            for j, i in enumerate(members):
                regions[i] = (lanes[j], polys[j], None if dists is None else dists[j], type_ok)
    return [_filter_scene(s, config, report, pose, region) for s, pose, region in zip(scenes, poses, regions,
                                                                                       strict=True)]


def _block_distances(scenes: list[Scene], lanes: np.ndarray, within: float | None) -> list[np.ndarray] | None:
    """Per scene (sharing one map), each agent's distance at the current step to the centre lines of its
    scene's kept lanes (`lanes`: scenes x lanes), as `distance_to_centerlines(..., within)` gives it for
    the agent alone (inf above `within`; NaN where the agent has no valid state at the current step):
    one grid query for the agents of all scenes."""
    if within is None or not scenes:
        return None
    m = scenes[0].map
    px, py, owner_scene, sizes = [], [], [], []
    for j, s in enumerate(scenes):
        at, rows = state_rows_at(s, s.current_step)
        x = np.full(s.num_agents, np.nan)
        y = np.full(s.num_agents, np.nan)
        x[at], y[at] = s.states["x"][rows[at]], s.states["y"][rows[at]]
        px.append(x)
        py.append(y)
        owner_scene.append(np.full(s.num_agents, j))
        sizes.append(s.num_agents)
    px, py, who = np.concatenate(px), np.concatenate(py), np.concatenate(owner_scene)
    out = np.full(len(px), np.inf)
    idx = map_index(m)
    a, b, owner = idx.centerline_segments
    seen = np.isfinite(px)
    if seen.any() and len(a):
        point = np.flatnonzero(seen)
        pts, segs = idx.centerline_grid.candidates(px[point], py[point], within)
        pts = point[pts]
        ok = lanes[who[pts], owner[segs]]
        pts, segs = pts[ok], segs[ok]
        np.minimum.at(out, pts, _segment_d2(m, a[segs], b[segs], px[pts], py[pts]))
    out = np.sqrt(out)
    out[~seen] = np.nan
    return np.split(out, np.cumsum(sizes)[:-1])


def filter_scene(scene: Scene, config: FilterConfig, report: FilterReport | None = None) -> Scene:
    """The scene with only the agents, lanes and polygons the rules keep (see the module docstring)."""
    config.check()
    report = report if report is not None else FilterReport()
    return _filter_scene(scene, config, report, _focal_pose(scene), None)


def _filter_scene(scene: Scene, config: FilterConfig, report: FilterReport, pose: tuple[float, float, float],
                  region: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None) -> Scene:
    """`filter_scene` around `pose`; `region`: the lane and polygon masks, the agents' off-lane
    distances (`_block_distances`) and the map's lane-type mask (None without `lane_types`), already
    computed."""
    cx, cy, ch = pose
    n = scene.num_agents
    focal = scene.focal_agent
    keep = np.ones(n, dtype=bool)
    removed = dict.fromkeys(AGENT_RULES, 0)

    def apply(rule: str, ok: np.ndarray) -> None:
        ok = ok.copy()
        ok[focal] = True
        removed[rule] += int((keep & ~ok).sum())
        keep[:] &= ok

    if config.types is not None:
        apply("types", np.isin(scene.agents["object_type"], np.asarray(config.types, dtype=np.int8)))
    at_current, rows = state_rows_at(scene, scene.current_step)
    if config.require_current:
        apply("not_observed_at_current", at_current)
    px = np.full(n, np.nan)
    py = np.full(n, np.nan)
    px[at_current] = scene.states["x"][rows[at_current]]
    py[at_current] = scene.states["y"][rows[at_current]]
    if config.radius is not None:
        # agents unseen at the current step have no distance: this rule leaves them to rule 2
        d2 = (px - cx) ** 2 + (py - cy) ** 2
        apply("radius", ~(d2 > config.radius**2))
    if config.min_history_steps > 0:
        apply("min_history", _history_valid_steps(scene) >= config.min_history_steps)

    m = scene.map
    lane_keep = np.ones(m.num_lanes, dtype=bool)
    poly_keep = np.ones(len(m.polygons["polygon_id"]), dtype=bool)
    distances = type_ok = None
    if region is not None:
        lane_keep, poly_keep, distances, type_ok = region
    elif config.lane_radius is not None:
        lane_keep = lanes_in_region(scene, cx, cy, ch, config.lane_radius, config.lane_shape, config.lane_test)
        poly_keep = polygons_in_region(scene, cx, cy, ch, config.lane_radius, config.lane_shape, config.lane_test)
    removed_by_type = 0
    if config.lane_types is not None:
        typed = lane_keep & (type_ok if type_ok is not None else _type_ok(m, config))
        removed_by_type = int(lane_keep.sum()) - int(typed.sum())
        lane_keep = typed
    kept_lanes = np.flatnonzero(lane_keep)
    if config.max_lane_distance is not None:
        if len(kept_lanes) == 0:
            report.off_lane_skipped_no_lanes += 1
        else:
            cand = np.flatnonzero(keep & at_current)
            if distances is not None:
                d = distances[cand]
            else:
                d = distance_to_centerlines(scene, kept_lanes, px[cand], py[cand], config.max_lane_distance)
            ok = np.ones(n, dtype=bool)
            ok[cand] = d <= config.max_lane_distance
            apply("off_lane", ok)

    new_map = m
    if not (lane_keep.all() and poly_keep.all()):
        new_map = subset_map(m, kept_lanes, np.flatnonzero(poly_keep))
    out = take_agents(scene, np.flatnonzero(keep), map=new_map)

    report.scenes += 1
    report.agents_in += n
    report.agents_out += out.num_agents
    for k, v in removed.items():
        report.agents_removed[k] += v
    report.lanes_in += m.num_lanes
    report.lanes_out += len(kept_lanes)
    report.lanes_removed += m.num_lanes - len(kept_lanes) - removed_by_type
    report.lanes_removed_by_type += removed_by_type
    report.polygons_removed += int((~poly_keep).sum())
    return out


def _type_ok(m: MapData, config: FilterConfig) -> np.ndarray:
    """Which of the map's lanes have a type in the config's `lane_types`."""
    return np.isin(m.lanes["lane_type"], np.asarray(config.lane_types, dtype=np.int8))


def _history_valid_steps(scene: Scene) -> np.ndarray:
    """Valid states of each agent at steps 0..current_step."""
    first = scene.agents["first_step"].astype(np.int64)
    count = scene.agents["step_count"].astype(np.int64)
    start = scene.agents["state_start"].astype(np.int64)
    upto = np.clip(scene.current_step - first + 1, 0, count)  # rows at or before the current step
    csum = np.concatenate([[0], np.cumsum(scene.states["valid"], dtype=np.int64)])
    return csum[start + upto] - csum[start]
