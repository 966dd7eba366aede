"""Writers of spec-conformant Argoverse 1 files for tests and benchmarks (no real AV1 data is offline).

The XML follows ../shared/reference/argoverse_formats.md section 4.3 exactly: `<node id x y>` and
`<way lane_id>` children of the root, way children in the official order (tags, then `nd` refs, then
predecessor / successor tags), `k` before `v`, booleans "True"/"False", neighbours "None" when absent,
and a missing predecessor / successor list written as no tag at all. `node_order` places the nodes
before all ways (what the official loader needs), interleaved just before each way, or after all
ways (a quirk a clean reader tolerates). The CSV writer emits the forecasting layout
`TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME`, grouped by timestamp, with OTHERS that appear and
vanish mid-sequence.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

EGO_UUID = "00000000-0000-0000-0000-000000000000"

# The worked three-lane example of the reference (section 4.3), verbatim.
REFERENCE_THREE_LANES = """<?xml version="1.0" encoding="UTF-8"?>
<ArgoverseVectorMap>
  <node id="0" x="100.0" y="0.0" />
  <node id="1" x="100.0" y="10.0" />
  <node id="2" x="100.0" y="20.0" />
  <node id="3" x="100.0" y="30.0" />
  <node id="4" x="103.8" y="0.0" />
  <node id="5" x="103.8" y="20.0" />
  <node id="6" x="100.0" y="40.0" />
  <way lane_id="1001">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="1003" />
    <nd ref="0" /><nd ref="1" /><nd ref="2" />
    <tag k="successor" v="1002" />
  </way>
  <way lane_id="1002">
    <tag k="has_traffic_control" v="True" />
    <tag k="turn_direction" v="LEFT" />
    <tag k="is_intersection" v="True" />
    <tag k="l_neighbor_id" v="None" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="2" /><nd ref="3" /><nd ref="6" />
    <tag k="predecessor" v="1001" />
    <tag k="predecessor" v="1003" />
  </way>
  <way lane_id="1003">
    <tag k="has_traffic_control" v="False" />
    <tag k="turn_direction" v="NONE" />
    <tag k="is_intersection" v="False" />
    <tag k="l_neighbor_id" v="1001" />
    <tag k="r_neighbor_id" v="None" />
    <nd ref="4" /><nd ref="5" />
    <tag k="successor" v="1002" />
  </way>
</ArgoverseVectorMap>
"""


@dataclass
class LaneSpec:
    lane_id: int
    centerline: np.ndarray  # (n, 2) or (n, 3)
    is_intersection: bool = False
    has_traffic_control: bool = False
    turn_direction: str = "NONE"
    l_neighbor_id: int | None = None
    r_neighbor_id: int | None = None
    predecessors: list[int] | None = None  # None: no tag at all (the official loader's None list)
    successors: list[int] | None = None
    extra_tags: list[tuple[str, str]] = field(default_factory=list)


def _fmt(v: float) -> str:
    return repr(float(v))


def write_vector_map(
    path: Path, lanes: list[LaneSpec], *, node_order: str = "before", with_height: bool = False
) -> Path:
    """Write lanes as an AV1 vector-map XML. Points shared by lanes (same coordinates) share a node."""
    node_of: dict[tuple, int] = {}
    node_lines: list[str] = []
    lane_nodes: list[list[int]] = []
    lane_new_nodes: list[list[str]] = []
    for lane in lanes:
        refs, fresh = [], []
        for p in np.asarray(lane.centerline, dtype=float):
            key = tuple(np.round(p, 6))
            if key not in node_of:
                node_of[key] = len(node_of)
                attrs = f'id="{node_of[key]}" x="{_fmt(p[0])}" y="{_fmt(p[1])}"'
                if with_height:
                    attrs += f' height="{_fmt(p[2] if len(p) > 2 else 0.0)}"'
                line = f"  <node {attrs} />"
                node_lines.append(line)
                fresh.append(line)
            refs.append(node_of[key])
        lane_nodes.append(refs)
        lane_new_nodes.append(fresh)

    def way(lane: LaneSpec, refs: list[int]) -> str:
        rows = [f'  <way lane_id="{lane.lane_id}">']
        rows.append(f'    <tag k="has_traffic_control" v="{lane.has_traffic_control}" />')
        rows.append(f'    <tag k="turn_direction" v="{lane.turn_direction}" />')
        rows.append(f'    <tag k="is_intersection" v="{lane.is_intersection}" />')
        rows.append(f'    <tag k="l_neighbor_id" v="{lane.l_neighbor_id}" />')
        rows.append(f'    <tag k="r_neighbor_id" v="{lane.r_neighbor_id}" />')
        rows.extend(f'    <nd ref="{r}" />' for r in refs)
        for k, v in lane.extra_tags:
            rows.append(f'    <tag k="{k}" v="{v}" />')
        for p in lane.predecessors or ():
            rows.append(f'    <tag k="predecessor" v="{p}" />')
        for s in lane.successors or ():
            rows.append(f'    <tag k="successor" v="{s}" />')
        rows.append("  </way>")
        return "\n".join(rows)

    body: list[str] = []
    if node_order == "before":
        body.extend(node_lines)
        body.extend(way(lane, refs) for lane, refs in zip(lanes, lane_nodes, strict=True))
    elif node_order == "interleaved":
        for lane, refs, fresh in zip(lanes, lane_nodes, lane_new_nodes, strict=True):
            body.extend(fresh)
            body.append(way(lane, refs))
    elif node_order == "after":
        body.extend(way(lane, refs) for lane, refs in zip(lanes, lane_nodes, strict=True))
        body.extend(node_lines)
    else:
        raise ValueError(f"node_order {node_order!r}")
    text = '<?xml version="1.0" encoding="UTF-8"?>\n<ArgoverseVectorMap>\n' + "\n".join(body)
    text += "\n</ArgoverseVectorMap>\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def map_file_name(city: str) -> str:
    return f"pruned_argoverse_{city}_{ {'PIT': 10314, 'MIA': 10316}.get(city, 10000)}_vector_map.xml"


def grid_city(
    blocks: int, spacing: float = 25.0, points: int = 10, origin=(0.0, 0.0), first_id: int = 1
) -> list[LaneSpec]:
    """A Manhattan grid of `blocks` x `blocks` intersections: two opposite lanes per street segment.

    4 * blocks * (blocks - 1) lanes (72 -> 20,448), `points` centerline points each, offset 1.9 m
    right of the street axis; successors continue straight, the opposite lane is the left neighbour,
    every fifth lane is flagged as an intersection lane, and the map's edge lanes have no successor
    list at all (the official loader's None).
    """
    ox, oy = origin
    lanes: list[LaneSpec] = []
    ids: dict[tuple, int] = {}
    segs = []
    for axis in (0, 1):  # 0: streets along x, 1: along y
        for row in range(blocks):
            for k in range(blocks - 1):
                for direction in (1, -1):
                    ids[(axis, row, k, direction)] = first_id + len(segs)
                    segs.append((axis, row, k, direction))
    t = np.linspace(0.0, 1.0, points)
    for axis, row, k, direction in segs:
        a, b = (k, k + 1) if direction == 1 else (k + 1, k)
        along = (a + (b - a) * t) * spacing
        across = row * spacing - 1.9 * direction  # keep right
        xy = np.stack([along, np.full(points, across)], axis=1) if axis == 0 else np.stack(
            [np.full(points, row * spacing + 1.9 * direction), along], axis=1
        )
        xy = xy + np.array([ox, oy])
        nxt = (axis, row, k + direction, direction)
        prv = (axis, row, k - direction, direction)
        lane_id = ids[(axis, row, k, direction)]
        lanes.append(
            LaneSpec(
                lane_id=lane_id,
                centerline=xy,
                is_intersection=lane_id % 5 == 0,
                has_traffic_control=lane_id % 7 == 0,
                turn_direction="NONE",
                l_neighbor_id=ids[(axis, row, k, -direction)],
                r_neighbor_id=None,
                successors=[ids[nxt]] if nxt in ids else None,
                predecessors=[ids[prv]] if prv in ids else None,
            )
        )
    return lanes


@dataclass
class Track:
    track_id: str
    role: str  # AGENT / AV / OTHERS
    xy: np.ndarray  # (T, 2) positions; NaN rows = absent at that step


def straight_track(track_id: str, role: str, start, velocity, n_steps: int = 50, present=None, dt: float = 0.1):
    t = np.arange(n_steps) * dt
    xy = np.asarray(start, dtype=float) + t[:, None] * np.asarray(velocity, dtype=float)
    if present is not None:
        xy[~np.asarray(present, dtype=bool)] = np.nan
    return Track(track_id, role, xy)


def step_times(n_steps: int = 50, t0: float = 315969629.0197, dt: float = 0.1, jitter: float = 0.0, seed=0):
    """Decimal-text timestamps (s) of the steps, as the files write them, and their exact ns values."""
    rng = np.random.default_rng(seed)
    ns = np.round((t0 + np.arange(n_steps) * dt + rng.uniform(-jitter, jitter, n_steps)) * 1e6).astype(np.int64) * 1000
    text = [f"{v // 1_000_000_000}.{(v % 1_000_000_000) // 1000:06d}" for v in ns.tolist()]
    return text, ns


def write_sequence_csv(
    path: Path,
    tracks: list[Track],
    city: str = "PIT",
    *,
    times: list[str] | None = None,
    columns: tuple[str, ...] = ("TIMESTAMP", "TRACK_ID", "OBJECT_TYPE", "X", "Y", "CITY_NAME"),
) -> Path:
    """One forecasting CSV, rows grouped by timestamp (the files' order), tracks in the given order."""
    n_steps = len(tracks[0].xy)
    text_times = times if times is not None else step_times(n_steps)[0]
    lines = [",".join(columns)]
    for s in range(n_steps):
        for tr in tracks:
            x, y = tr.xy[s]
            if np.isnan(x) and np.isnan(y):
                continue
            row = {"TIMESTAMP": text_times[s], "TRACK_ID": tr.track_id, "OBJECT_TYPE": tr.role,
                   "X": repr(float(x)), "Y": repr(float(y)), "CITY_NAME": city}
            lines.append(",".join(row.get(c, "") for c in columns))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def random_sequence(seed: int, n_steps: int = 50, n_others: int = 12, blocks: int = 72, spacing: float = 25.0):
    """A plausible sequence on a grid_city: agent and AV driving a street, OTHERS coming and going."""
    rng = np.random.default_rng(seed)
    row = int(rng.integers(1, blocks - 1))
    x0 = float(rng.uniform(spacing, (blocks - 3) * spacing))
    agent = straight_track(f"agent-{seed}", "AGENT", (x0, row * spacing - 1.9), (rng.uniform(3, 12), 0), n_steps)
    av = straight_track(EGO_UUID, "AV", (x0 - 15, row * spacing - 1.9), (rng.uniform(3, 12), 0), n_steps)
    tracks = [av, agent]
    for k in range(n_others):
        present = np.zeros(n_steps, dtype=bool)
        a = int(rng.integers(0, n_steps - 5))
        b = int(rng.integers(a + 2, n_steps + 1))
        present[a:b] = True
        start = (x0 + rng.uniform(-60, 60), row * spacing + rng.uniform(-30, 30))
        tracks.append(straight_track(f"other-{seed}-{k}", "OTHERS", start, rng.uniform(-5, 5, 2), n_steps, present))
    return tracks
