"""Reader of AV2 static maps (`log_map_archive_<id>.json`) into a schema-v1 `MapData`, without av2.

Lanes keep the file's order (the order of av2's `vector_lane_segments`). Each lane stores the JSON
centerline where the file has one (motion-forecasting maps; z is 0 there) and otherwise the boundary
midpoint line computed as av2's `compute_midpoint_line` does (10 points), plus both boundaries exactly
as given, so a feature builder can recompute av2's midpoint line from the store alone. Links are kept
in the order successors, predecessors, left neighbour, right neighbour; ids naming lanes that are not in
the file stay as `target_id` with `target = -1` (the sample map is cropped, so these are common).

Polygons: drivable areas are the JSON `area_boundary` ring (open: the first vertex is not repeated;
av2's `DrivableArea.xyz` appends it), pedestrian crossings are the ring edge1[0], edge1[1], edge2[1],
edge2[0] (av2's `PedestrianCrossing.polygon` without its closing vertex).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from itertools import chain
from operator import itemgetter
from pathlib import Path

import numpy as np

from emp_data.errors import InputError
from emp_data.scene import MapData, as_string_array, ranges_to_offsets
from emp_data.schema import LaneType, LinkKind, PolygonKind

try:  # orjson parses the map ~15 % faster when present; the stdlib reader gives the same objects
    from orjson import loads as _json_loads
except ImportError:  # pragma: no cover - depends on the environment
    _json_loads = json.loads

MIDPOINT_POINTS = 10  # av2's NUM_CENTERLINE_INTERP_PTS
_XYZ = itemgetter("x", "y", "z")


@dataclass(frozen=True)
class MapStats:
    lanes: int
    dangling_links: int
    computed_centerlines: int  # lanes without a JSON centerline (midpoint line computed)


def _points(polylines: list[list[dict]]) -> np.ndarray:
    """(n, 3) float64 from lists of {"x","y","z"} dicts, without a Python loop per coordinate."""
    flat = list(chain.from_iterable(polylines))
    return np.fromiter(chain.from_iterable(map(_XYZ, flat)), np.float64, count=3 * len(flat)).reshape(-1, 3)


def interp_arc(num: int, points: np.ndarray) -> np.ndarray:
    """`num` points equally spaced by chord length along a polyline (av2's interp_arc rule).

    Zero-length segments are dropped first: av2 divides by them (NaN); a repeated vertex carries no shape.
    """
    points = np.asarray(points, dtype=np.float64)
    chord = np.linalg.norm(np.diff(points, axis=0), axis=1)
    if (chord == 0).any():
        points = points[np.concatenate([[True], chord > 0])]
        chord = chord[chord > 0]
    if len(points) == 1:
        return np.repeat(points, num, axis=0)
    chord = chord / chord.sum()
    cum = np.zeros(len(chord) + 1)
    cum[1:] = np.cumsum(chord)
    target = np.linspace(0.0, 1.0, num)
    seg = np.clip(np.digitize(target, cum), 1, len(points) - 1)  # 1-based segment of each target
    seg[target >= 1.0] = len(points) - 1
    frac = (target - cum[seg - 1]) / chord[seg - 1]
    return points[seg - 1] + (points[seg] - points[seg - 1]) * frac[:, None]


def midpoint_line(left: np.ndarray, right: np.ndarray, num: int = MIDPOINT_POINTS) -> np.ndarray:
    """Centre line between two boundaries: both resampled to `num` points by arc length, averaged."""
    return (interp_arc(num, left) + interp_arc(num, right)) / 2.0


_LANE_TYPES = {t.name: int(t) for t in LaneType}


def _lane_type(name: str) -> int:
    code = _LANE_TYPES.get(name)
    return code if code is not None else int(LaneType.parse(name))  # parse raises the clear error


def read_av2_map(path: Path) -> tuple[MapData, MapStats]:
    """Parse one AV2 map JSON. Raises InputError naming the file on anything unreadable."""
    try:
        raw = _json_loads(Path(path).read_bytes())
    except FileNotFoundError as err:
        raise InputError(f"{path}: map file not found") from err
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: unreadable map JSON ({err})") from err
    try:
        return _build_map(raw)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise InputError(f"{path}: malformed map JSON ({type(err).__name__}: {err})") from err


def _build_map(raw: dict) -> tuple[MapData, MapStats]:
    if "lane_segments" not in raw:  # not an empty map: a different file, or a broken export
        raise ValueError("no 'lane_segments' key")
    segs = list(raw["lane_segments"].values())
    n = len(segs)
    lane_ids = [str(s["id"]) for s in segs]
    index_of = {lid: i for i, lid in enumerate(lane_ids)}

    # One flat point array: per lane [centerline?, left, right]; computed centerlines are spliced in.
    centers = [s.get("centerline") or [] for s in segs]
    lefts = [s["left_lane_boundary"] for s in segs]
    rights = [s["right_lane_boundary"] for s in segs]
    counts = np.array([(len(c), len(lb), len(rb)) for c, lb, rb in zip(centers, lefts, rights, strict=True)],
                      dtype=np.int64).reshape(n, 3)
    pts = _points([pl for triple in zip(centers, lefts, rights, strict=True) for pl in triple])
    missing_center = np.flatnonzero(counts[:, 0] == 0).tolist()
    if missing_center:
        pts, counts = _splice_midpoints(pts, counts, missing_center)
    starts = ranges_to_offsets(counts.reshape(-1)).reshape(n, 3)

    # Links: successors, predecessors, left, right (LinkKind order), kept even when dangling.
    succ, pred = int(LinkKind.SUCCESSOR), int(LinkKind.PREDECESSOR)
    left, right = int(LinkKind.LEFT_NEIGHBOUR), int(LinkKind.RIGHT_NEIGHBOUR)
    per_lane = [
        [(succ, t) for t in s.get("successors") or ()]
        + [(pred, t) for t in s.get("predecessors") or ()]
        + ([(left, s["left_neighbor_id"])] if s.get("left_neighbor_id") is not None else [])
        + ([(right, s["right_neighbor_id"])] if s.get("right_neighbor_id") is not None else [])
        for s in segs
    ]
    link_counts = np.fromiter(map(len, per_lane), np.int64, n)
    flat_links = list(chain.from_iterable(per_lane))
    link_kind = [k for k, _ in flat_links]
    link_target_id = [str(t) for _, t in flat_links]
    link_target = np.fromiter((index_of.get(t, -1) for t in link_target_id), np.int32, len(link_target_id))

    lanes = {
        "lane_id": as_string_array(lane_ids),
        "lane_type": np.fromiter((_lane_type(s["lane_type"]) for s in segs), np.int8, n),
        "is_intersection": np.fromiter((bool(s["is_intersection"]) for s in segs), bool, n),
        "centerline_start": starts[:, 0].copy(),
        "centerline_count": counts[:, 0].astype(np.int32),
        "left_start": starts[:, 1].copy(),
        "left_count": counts[:, 1].astype(np.int32),
        "right_start": starts[:, 2].copy(),
        "right_count": counts[:, 2].astype(np.int32),
        "link_start": ranges_to_offsets(link_counts),
        "link_count": link_counts.astype(np.int32),
    }

    # Polygons: drivable areas (open ring), then crossings (4-point ring).
    poly_ids: list[str] = []
    poly_kinds: list[int] = []
    rings: list[list[dict]] = []
    for area in raw.get("drivable_areas", {}).values():
        poly_ids.append(str(area["id"]))
        poly_kinds.append(int(PolygonKind.DRIVABLE_AREA))
        rings.append(area["area_boundary"])
    for cross in (raw.get("pedestrian_crossings") or {}).values():
        e1, e2 = cross["edge1"], cross["edge2"]
        if len(e1) != 2 or len(e2) != 2:
            raise ValueError(f"pedestrian crossing {cross['id']} edges must have 2 points each")
        poly_ids.append(str(cross["id"]))
        poly_kinds.append(int(PolygonKind.PEDESTRIAN_CROSSING))
        rings.append([e1[0], e1[1], e2[1], e2[0]])
    poly_pts = _points(rings)
    poly_counts = np.array([len(r) for r in rings], dtype=np.int64)

    data = MapData(
        lanes=lanes,
        lane_points={"x": pts[:, 0].copy(), "y": pts[:, 1].copy(), "z": pts[:, 2].astype(np.float32)},
        lane_links={
            "kind": np.asarray(link_kind, dtype=np.int8),
            "target_id": as_string_array(link_target_id),
            "target": link_target,
        },
        polygons={
            "polygon_id": as_string_array(poly_ids),
            "kind": np.asarray(poly_kinds, dtype=np.int8),
            "point_start": ranges_to_offsets(poly_counts),
            "point_count": poly_counts.astype(np.int32),
        },
        polygon_points={
            "x": poly_pts[:, 0].copy(),
            "y": poly_pts[:, 1].copy(),
            "z": poly_pts[:, 2].astype(np.float32),
        },
    )
    stats = MapStats(
        lanes=n, dangling_links=int((link_target < 0).sum()), computed_centerlines=len(missing_center)
    )
    return data, stats


def _splice_midpoints(
    pts: np.ndarray, counts: np.ndarray, lanes: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Insert a computed midpoint centre line for each lane in `lanes` (their centerline count is 0)."""
    starts = ranges_to_offsets(counts.reshape(-1)).reshape(-1, 3)
    pieces: list[np.ndarray] = []
    cursor = 0
    for i in lanes:
        left = pts[starts[i, 1] : starts[i, 1] + counts[i, 1]]
        right = pts[starts[i, 2] : starts[i, 2] + counts[i, 2]]
        pieces.append(pts[cursor : starts[i, 0]])
        pieces.append(midpoint_line(left, right))
        cursor = starts[i, 0]
        counts[i, 0] = MIDPOINT_POINTS
    pieces.append(pts[cursor:])
    return np.concatenate(pieces, axis=0), counts
