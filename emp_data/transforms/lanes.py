"""Split long lanes into pieces of at most `max_lane_length` metres: `emp split-lanes`, and the default of
`emp import logs` and `emp simulate`.

The published lane features resample each lane to 20 points and centre its token on the lane's middle.
AV2's lane segments are short (a median of 19 m on the real sample, docs/transforms.md), so that
middle is near the agents that use the lane. SUMO, OpenStreetMap and fleet maps store a road between two
junctions as one lane of up to several hundred metres: its token sits far from the agent on it, and its 20
points are metres apart. Splitting restores AV2's scale.

A lane of length L becomes k = ceil(L / max_lane_length) pieces of equal length L / k (no short
leftover piece). Each piece:

- keeps the lane's type and intersection flag, and the part of its centre line between its two cut
  points (the source's vertices in between, plus the interpolated cut points, z included); the left and
  right boundaries are cut at the same fractions of their own length;
- is named `<lane id>#<j>` (j = 0 .. k-1 along the lane); a lane that is not split keeps its id, so the
  ids are stable and a short map comes back as the same object;
- is chained: piece j's successor is piece j+1 and its predecessor piece j-1; the first piece takes the
  lane's predecessors (as the last piece of each of them), the last piece its successors (as their first
  pieces);
- has as left / right neighbours the pieces of the neighbour lane that overlap it: the piece's two ends
  are projected onto the neighbour's centre line, and the neighbour's pieces whose arc-length interval
  overlaps the projected interval are its neighbours (the nearest one when the projection is a point).

Links that named no lane of the map (dangling) keep their id. Polygons are not changed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass

import numpy as np

from emp_data.errors import ConfigError, InputError
from emp_data.scene import MapData, Scene, gather_ranges
from emp_data.schema import LinkKind

# The default piece length: AV2's own lane segments on the real sample have a median of 19.3 m, a 90th
# percentile of 31.3 m and a maximum of 63.6 m (benchmarks/calibrate_av2.py). Equal pieces of at most
# 30 m are 15-30 m long: a split SUMO or fleet map gets AV2's lane scale (docs/transforms.md).
DEFAULT_MAX_LANE_LENGTH = 30.0

# Relative slack so a lane already split (and its points rounded, as lanes.geojson rounds them to cm) is
# not cut again: a piece may be 0.1 % longer than max_lane_length.
_SLACK = 1e-3
SIDES = (LinkKind.LEFT_NEIGHBOUR, LinkKind.RIGHT_NEIGHBOUR)


@dataclass
class LaneSplitReport:
    maps: int = 0  # distinct maps split (windows of one log share one)
    lanes_in: int = 0
    pieces_out: int = 0
    lanes_split: int = 0
    longest_in_m: float = 0.0
    longest_out_m: float = 0.0

    def add(self, other: LaneSplitReport) -> None:
        for k in ("maps", "lanes_in", "pieces_out", "lanes_split"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.longest_in_m = max(self.longest_in_m, other.longest_in_m)
        self.longest_out_m = max(self.longest_out_m, other.longest_out_m)

    def as_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        return (f"lane splitting: {self.lanes_in:,} lanes -> {self.pieces_out:,} pieces "
                f"({self.lanes_split:,} split; longest {self.longest_in_m:.0f} m -> {self.longest_out_m:.0f} m)")


def check_max_lane_length(value: float | None, option: str = "--max-lane-length") -> None:
    if value is not None and not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"{option} must be a positive number of metres (or 'off'), got {value}")


def parse_max_lane_length(text: str, option: str = "--max-lane-length") -> float | None:
    """Metres, or 'off' (None): the CLI form of the option."""
    if text.strip().lower() in ("off", "none", "0"):
        return None
    try:
        value = float(text)
    except ValueError as err:
        raise ConfigError(f"{option}: expected metres or 'off', got {text!r}") from err
    check_max_lane_length(value, option)
    return value


def polyline_length(points: np.ndarray) -> float:
    return float(np.hypot(*np.diff(points[:, :2], axis=0).T).sum()) if len(points) > 1 else 0.0


def lane_lengths(m: MapData) -> np.ndarray:
    """Centre-line length of every lane (m), vectorised over the point table."""
    counts = m.lanes["centerline_count"].astype(np.int64)
    rows = gather_ranges(m.lanes["centerline_start"], counts)
    owner = np.repeat(np.arange(m.num_lanes), counts)
    x, y = m.lane_points["x"][rows], m.lane_points["y"][rows]
    same = owner[1:] == owner[:-1]
    seg = np.hypot(np.diff(x), np.diff(y))[same]
    return np.bincount(owner[1:][same], weights=seg, minlength=m.num_lanes).astype(np.float64)


def piece_counts(lengths: np.ndarray, max_lane_length: float) -> np.ndarray:
    return np.maximum(1, np.ceil(np.asarray(lengths) / max_lane_length - _SLACK)).astype(np.int64)


def _arc(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each vertex (from 0)."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points[:, :2], axis=0).T))])


def cut_polyline(points: np.ndarray, fractions: np.ndarray) -> list[np.ndarray]:
    """The polyline cut at the given fractions of its length (sorted, 0 and 1 included): one piece per
    interval, each from its interpolated start to its interpolated end with the vertices in between."""
    if len(points) == 0:
        return [points] * (len(fractions) - 1)
    s = _arc(points)
    cuts = fractions * s[-1]
    at = np.stack([np.interp(cuts, s, points[:, d]) for d in range(points.shape[1])], axis=1)
    pieces = []
    for j in range(len(fractions) - 1):
        inside = (s > cuts[j]) & (s < cuts[j + 1])
        pieces.append(np.concatenate([at[j : j + 1], points[inside], at[j + 1 : j + 2]]))
    return pieces


def _project(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Arc length along `line` of each point's closest point on it."""
    s = _arc(line)
    if len(line) < 2:
        return np.zeros(len(points))
    a, b = line[:-1, :2], line[1:, :2]
    ab = b - a
    len2 = (ab * ab).sum(1)
    q = points[:, None, :2] - a[None]
    t = np.clip((q * ab[None]).sum(-1) / np.where(len2 > 0, len2, 1.0)[None], 0.0, 1.0)
    d2 = ((q - t[..., None] * ab[None]) ** 2).sum(-1)
    k = d2.argmin(axis=1)
    rows = np.arange(len(points))
    return s[k] + t[rows, k] * np.sqrt(len2[k])


def split_map(m: MapData, max_lane_length: float, report: LaneSplitReport | None = None) -> MapData:
    """`m` with every lane longer than `max_lane_length` split into chained pieces (module docstring).
    A map without such a lane is returned as it is (the same object)."""
    return split_map_with_source(m, max_lane_length, report)[0]


def split_map_with_source(
    m: MapData, max_lane_length: float, report: LaneSplitReport | None = None
) -> tuple[MapData, np.ndarray]:
    """`split_map`, and for each piece the index of the lane it was cut from (so a caller can copy
    attributes the schema does not hold, such as a GeoJSON feature's properties)."""
    check_max_lane_length(max_lane_length, "max_lane_length")
    report = report if report is not None else LaneSplitReport()
    n = m.num_lanes
    lengths = lane_lengths(m)
    k = piece_counts(lengths, max_lane_length)
    report.maps += 1
    report.lanes_in += n
    report.pieces_out += int(k.sum())
    report.lanes_split += int((k > 1).sum())
    if n:
        report.longest_in_m = max(report.longest_in_m, float(lengths.max()))
        report.longest_out_m = max(report.longest_out_m, float((lengths / k).max()))
    source = np.repeat(np.arange(n), k)
    if not (k > 1).any():
        return m, source

    ids = [str(v) for v in m.lanes["lane_id"]]
    piece_ids = [[ids[i]] if k[i] == 1 else [f"{ids[i]}#{j}" for j in range(k[i])] for i in range(n)]
    flat_ids = [p for ps in piece_ids for p in ps]
    if len(set(flat_ids)) != len(flat_ids):
        seen: set[str] = set()
        dup = next(p for p in flat_ids if p in seen or seen.add(p))
        raise InputError(f"lane splitting: piece id {dup!r} is already a lane id of the map; rename that lane")
    index_of = {lid: i for i, lid in enumerate(ids)}
    pts = np.stack([m.lane_points["x"], m.lane_points["y"], m.lane_points["z"].astype(np.float64)], axis=1)

    def part(i: int, which: str) -> np.ndarray:
        start = int(m.lanes[f"{which}_start"][i])
        return pts[start : start + int(m.lanes[f"{which}_count"][i])]

    old_links = links_by_kind(m)
    new_centers, lefts, rights = [], [], []
    links: dict[LinkKind, list[list[str]]] = {kind: [] for kind in LinkKind}
    whole = np.array([0.0, 1.0])
    fractions = [whole if k[i] == 1 else np.linspace(0.0, 1.0, int(k[i]) + 1) for i in range(n)]
    centers = _LazyCenters(part)
    for i in range(n):
        succ = [_end_piece(t, index_of, piece_ids, first=True) for t in old_links[LinkKind.SUCCESSOR][i]]
        pred = [_end_piece(t, index_of, piece_ids, first=False) for t in old_links[LinkKind.PREDECESSOR][i]]
        if k[i] == 1:  # kept whole: its own points, its links renamed to the pieces they now reach
            new_centers.append(part(i, "centerline"))
            lefts.append(part(i, "left"))
            rights.append(part(i, "right"))
            links[LinkKind.SUCCESSOR].append(succ)
            links[LinkKind.PREDECESSOR].append(pred)
            for side in SIDES:
                links[side].append(_side_pieces(i, old_links[side][i], centers, lengths, fractions, index_of,
                                                piece_ids)[0])
            continue
        frac = fractions[i]
        new_centers += cut_polyline(centers[i], frac)
        lefts += cut_polyline(part(i, "left"), frac)
        rights += cut_polyline(part(i, "right"), frac)
        own = piece_ids[i]
        side_targets = {side: _side_pieces(i, old_links[side][i], centers, lengths, fractions, index_of, piece_ids)
                        for side in SIDES}
        for j in range(int(k[i])):
            links[LinkKind.SUCCESSOR].append([own[j + 1]] if j + 1 < k[i] else succ)
            links[LinkKind.PREDECESSOR].append([own[j - 1]] if j > 0 else pred)
            for side in SIDES:
                links[side].append(side_targets[side][j])
    return MapData.from_lanes(
        flat_ids, new_centers, m.lanes["lane_type"][source], m.lanes["is_intersection"][source], lefts, rights,
        links,
        polygons=[(str(m.polygons["polygon_id"][q]), int(m.polygons["kind"][q]), _polygon(m, q))
                  for q in range(len(m.polygons["polygon_id"]))],
    ), source


class _LazyCenters:
    """Centre lines by lane index, read from the point table on first use."""

    def __init__(self, part) -> None:
        self.part = part
        self.cache: dict[int, np.ndarray] = {}

    def __getitem__(self, i: int) -> np.ndarray:
        if i not in self.cache:
            self.cache[i] = self.part(i, "centerline")
        return self.cache[i]


def links_by_kind(m: MapData) -> dict[LinkKind, list[list[str]]]:
    """Every lane's link target ids by kind, in one pass over the link table."""
    out: dict[LinkKind, list[list[str]]] = {kind: [[] for _ in range(m.num_lanes)] for kind in LinkKind}
    owner = np.repeat(np.arange(m.num_lanes), m.lanes["link_count"].astype(np.int64))
    rows = gather_ranges(m.lanes["link_start"], m.lanes["link_count"])
    kinds = m.lane_links["kind"][rows].tolist()
    targets = m.lane_links["target_id"][rows].tolist()
    by_code = {int(kind): kind for kind in LinkKind}
    for i, kind, target in zip(owner.tolist(), kinds, targets, strict=True):
        out[by_code[kind]][i].append(str(target))
    return out


def _polygon(m: MapData, q: int) -> np.ndarray:
    start, count = int(m.polygons["point_start"][q]), int(m.polygons["point_count"][q])
    sl = slice(start, start + count)
    p = m.polygon_points
    return np.stack([p["x"][sl], p["y"][sl], p["z"][sl].astype(np.float64)], axis=1)


def _end_piece(target: str, index_of: dict[str, int], piece_ids: list[list[str]], first: bool) -> str:
    j = index_of.get(target)
    if j is None:
        return target  # dangling: keeps the id it named
    return piece_ids[j][0 if first else -1]


def _side_pieces(
    i: int, targets: list[str], centers: _LazyCenters, lengths: np.ndarray, fractions: list[np.ndarray],
    index_of: dict[str, int], piece_ids: list[list[str]],
) -> list[list[str]]:
    """For each piece of lane i, the pieces of the neighbour lanes `targets` (one side) that overlap it."""
    pieces = len(fractions[i]) - 1
    out: list[list[str]] = [[] for _ in range(pieces)]
    for target in targets:
        t = index_of.get(target)
        if t is None or len(piece_ids[t]) == 1:
            for row in out:
                row.append(target if t is None else piece_ids[t][0])
            continue
        line = centers[i]
        s = _arc(line)
        cuts = fractions[i] * s[-1]
        ends = np.stack([np.interp(cuts, s, line[:, d]) for d in range(2)], axis=1)
        mids = np.stack([np.interp((cuts[:-1] + cuts[1:]) / 2, s, line[:, d]) for d in range(2)], axis=1)
        u_ends, u_mid = _project(ends, centers[t]), _project(mids, centers[t])
        bounds = fractions[t] * lengths[t]
        for j in range(pieces):
            lo, hi = sorted((u_ends[j], u_ends[j + 1]))
            overlap = (np.minimum(hi, bounds[1:]) - np.maximum(lo, bounds[:-1])) > 1e-6
            hits = np.flatnonzero(overlap)
            if len(hits) == 0:  # the piece projects onto a point (e.g. past the neighbour's end)
                hits = [int(np.clip(np.searchsorted(bounds, u_mid[j]) - 1, 0, len(bounds) - 2))]
            out[j].extend(piece_ids[t][h] for h in hits)
    return out


def split_scenes(
    scenes: Iterable[Scene], max_lane_length: float, report: LaneSplitReport | None = None
) -> Iterator[Scene]:
    """Each scene with its map split. Scenes that share a MapData object share the split one too (the
    last few maps are remembered, with their source so an id is never reused for another map)."""
    report = report if report is not None else LaneSplitReport()
    done: dict[int, tuple[MapData, MapData]] = {}
    for scene in scenes:
        hit = done.get(id(scene.map))
        if hit is None or hit[0] is not scene.map:
            if len(done) >= 8:
                done.pop(next(iter(done)))
            hit = done[id(scene.map)] = (scene.map, split_map(scene.map, max_lane_length, report))
        yield Scene(**{**scene.__dict__, "map": hit[1]})
