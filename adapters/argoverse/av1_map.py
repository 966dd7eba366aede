"""Argoverse 1 vector maps: a streaming XML reader and a per-city spatial index of lane segments.

`read_vector_map` streams `pruned_argoverse_<CITY>_<ID>_vector_map.xml` through the stdlib expat parser
(callbacks per element, no tree: real city files are tens of MB). Nodes are collected into arrays and
way references are resolved at the end with one `searchsorted`, so nodes may come anywhere in the file
(the official loader needs them before the ways). Children of a `<way>` are told apart by their tag
name (the official loader looks at the first attribute's name instead).

`CityMap.lanes_within(xy, radius)` finds the lanes with any centerline segment within `radius` metres of
a point through a uniform grid over segment bounding boxes, built once per city: keys sorted once,
a query looks up the few cells under its square and tests only those segments exactly.
`CityMap.subset(lanes)` cuts a schema-v1 `MapData` for those lanes without a loop per point.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from xml.parsers import expat

import numpy as np

from emp_data.errors import InputError
from emp_data.scene import MapData, as_string_array, gather_ranges, ranges_to_offsets
from emp_data.schema import LaneType, LinkKind

MAP_FILE_RE = re.compile(r"^pruned_argoverse_([A-Z]+)_(\d+)_vector_map\.xml$")
DEFAULT_CELL_M = 40.0

_BOOL = {"True": True, "False": False}
_TURN = {"NONE": 0, "LEFT": 1, "RIGHT": 2}


def _link_id(value: str, what: str, where) -> int | None:
    """int lane id, or None for the string "None"; `where` is a str or a callable giving one (lazy)."""
    if value == "None":
        return None
    try:
        return int(value)
    except ValueError as err:
        place = where() if callable(where) else where
        raise InputError(f"{place}: {what} must be an integer lane id or None, got {value!r}") from err


@dataclass
class CityMap:
    """All lanes of one AV1 city, columnar, plus the grid index over their centerline segments."""

    city: str
    lane_ids: np.ndarray  # int64 [L]
    point_start: np.ndarray  # int64 [L] first row in xyz
    point_count: np.ndarray  # int64 [L]
    xyz: np.ndarray  # float64 [P, 3] (z = 0 when the file has no height)
    is_intersection: np.ndarray  # bool [L]
    has_traffic_control: np.ndarray  # bool [L] (kept here; the schema has no column for it)
    turn_direction: np.ndarray  # int8 [L] 0 none, 1 left, 2 right (idem)
    link_start: np.ndarray  # int64 [L]
    link_count: np.ndarray  # int64 [L]
    link_kind: np.ndarray  # int8 [K] LinkKind
    link_target_id: np.ndarray  # int64 [K]
    link_target: np.ndarray = field(init=False)  # int64 [K] city lane index or -1
    cell_m: float = DEFAULT_CELL_M
    _cell_keys: np.ndarray = field(init=False, repr=False)
    _cell_start: np.ndarray = field(init=False, repr=False)
    _cell_segs: np.ndarray = field(init=False, repr=False)
    _seg_lane: np.ndarray = field(init=False, repr=False)
    _seg_xy: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        order = np.argsort(self.lane_ids, kind="stable")
        pos = np.searchsorted(self.lane_ids, self.link_target_id, sorter=order)
        pos = np.clip(pos, 0, max(len(order) - 1, 0))
        hit = (
            self.lane_ids[order[pos]] == self.link_target_id
            if len(order)
            else np.zeros(len(self.link_target_id), bool)
        )
        self.link_target = np.where(hit, order[pos] if len(order) else -1, -1).astype(np.int64)
        self._build_index()

    @property
    def num_lanes(self) -> int:
        return len(self.lane_ids)

    # ---- spatial index -------------------------------------------------------------------------
    def _build_index(self) -> None:
        counts = self.point_count
        # segment k joins point k and k+1 of the same lane; a one-point lane is a zero-length segment
        nseg = np.maximum(counts - 1, 1)
        lane_of_seg = np.repeat(np.arange(self.num_lanes), nseg)
        first = np.repeat(self.point_start, nseg)
        offset = np.arange(int(nseg.sum())) - np.repeat(ranges_to_offsets(nseg), nseg)
        a = first + offset
        b = np.where(np.repeat(counts, nseg) > 1, a + 1, a)
        self._seg_lane = lane_of_seg
        pa, pb = self.xyz[a, :2], self.xyz[b, :2]
        self._seg_xy = np.ascontiguousarray(np.concatenate([pa, pb], axis=1))  # [S, 4] ax ay bx by
        lo = np.floor(np.minimum(pa, pb) / self.cell_m).astype(np.int64)
        hi = np.floor(np.maximum(pa, pb) / self.cell_m).astype(np.int64)
        span = hi - lo + 1
        ncell = span[:, 0] * span[:, 1]
        seg = np.repeat(np.arange(len(a)), ncell)
        k = np.arange(int(ncell.sum())) - np.repeat(ranges_to_offsets(ncell), ncell)
        sy = np.repeat(span[:, 1], ncell)
        cx = np.repeat(lo[:, 0], ncell) + k // sy
        cy = np.repeat(lo[:, 1], ncell) + k % sy
        keys = _cell_key(cx, cy)
        order = np.argsort(keys, kind="stable")
        keys, seg = keys[order], seg[order]
        uniq, start = np.unique(keys, return_index=True)
        self._cell_keys = uniq
        self._cell_start = np.append(start, len(keys)).astype(np.int64)
        self._cell_segs = seg

    def lanes_within(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """Sorted city lane indices with a centerline segment within `radius` m of point `xy`."""
        px, py = float(xy[0]), float(xy[1])
        x0, x1 = int(np.floor((px - radius) / self.cell_m)), int(np.floor((px + radius) / self.cell_m))
        y0, y1 = int(np.floor((py - radius) / self.cell_m)), int(np.floor((py + radius) / self.cell_m))
        gx, gy = np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1), indexing="ij")
        keys = _cell_key(gx.ravel(), gy.ravel())
        pos = np.searchsorted(self._cell_keys, keys)
        pos_c = np.minimum(pos, len(self._cell_keys) - 1)
        found = (len(self._cell_keys) > 0) & (self._cell_keys[pos_c] == keys)
        pos = pos_c[found]
        starts = self._cell_start[pos]
        # a segment spanning several cells is tested more than once; cheaper than de-duplicating first
        segs = self._cell_segs[gather_ranges(starts, self._cell_start[pos + 1] - starts)]
        if len(segs) == 0:
            return np.empty(0, dtype=np.int64)
        d = _point_segment_distance(px, py, self._seg_xy[segs])
        return _sorted_unique(self._seg_lane[segs[d <= radius]])

    # ---- cutting a scene's map -----------------------------------------------------------------
    def subset(self, lanes: np.ndarray) -> MapData:
        """MapData of the given city lanes (in that order); links to lanes outside stay dangling."""
        lanes = np.asarray(lanes, dtype=np.int64)
        n = len(lanes)
        counts = self.point_count[lanes]
        rows = gather_ranges(self.point_start[lanes], counts)
        pts = self.xyz[rows]
        lcounts = self.link_count[lanes]
        lrows = gather_ranges(self.link_start[lanes], lcounts)
        local = np.full(self.num_lanes + 1, -1, dtype=np.int32)  # slot -1 -> -1 for dangling targets
        local[lanes] = np.arange(n, dtype=np.int32)
        zeros = np.zeros(n, dtype=np.int64)
        return MapData(
            lanes={
                "lane_id": as_string_array(self.lane_ids[lanes]),
                "lane_type": np.full(n, int(LaneType.VEHICLE), dtype=np.int8),
                "is_intersection": self.is_intersection[lanes].copy(),
                "centerline_start": ranges_to_offsets(counts),
                "centerline_count": counts.astype(np.int32),
                "left_start": zeros.copy(),
                "left_count": zeros.astype(np.int32),
                "right_start": zeros.copy(),
                "right_count": zeros.astype(np.int32),
                "link_start": ranges_to_offsets(lcounts),
                "link_count": lcounts.astype(np.int32),
            },
            lane_points={"x": pts[:, 0].copy(), "y": pts[:, 1].copy(), "z": pts[:, 2].astype(np.float32)},
            lane_links={
                "kind": self.link_kind[lrows].copy(),
                "target_id": as_string_array(self.link_target_id[lrows]),
                "target": local[self.link_target[lrows]],
            },
        )

    def centerline(self, lane: int) -> np.ndarray:
        s, c = int(self.point_start[lane]), int(self.point_count[lane])
        return self.xyz[s : s + c]

    def links_of(self, lane: int, kind: LinkKind) -> list[int]:
        s, c = int(self.link_start[lane]), int(self.link_count[lane])
        sel = self.link_kind[s : s + c] == int(kind)
        return [int(t) for t in self.link_target_id[s : s + c][sel]]


def _cell_key(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    # 2**31 offset keeps negative cells distinct; city coordinates are far below 2**31 cells
    return (np.asarray(cx, np.int64) + 2**31) * 2**32 + (np.asarray(cy, np.int64) + 2**31)


def _point_segment_distance(px: float, py: float, seg: np.ndarray) -> np.ndarray:
    """Distance from (px, py) to each segment [k] = (ax, ay, bx, by)."""
    ax, ay, bx, by = seg[:, 0], seg[:, 1], seg[:, 2], seg[:, 3]
    dx, dy = bx - ax, by - ay
    denom = dx * dx + dy * dy
    t = ((px - ax) * dx + (py - ay) * dy) / np.where(denom > 0, denom, 1.0)
    t = np.clip(t, 0.0, 1.0)
    return np.hypot(ax + t * dx - px, ay + t * dy - py)


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    # sort-based: numpy's hash-based unique costs ~0.5 ms even on a few thousand ints
    if len(a) == 0:
        return a.astype(np.int64)
    a = np.sort(a)
    return a[np.concatenate(([True], a[1:] != a[:-1]))]


class _MapParser:
    """expat callbacks collecting nodes and ways into flat lists (no element tree is ever built)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.parser = expat.ParserCreate()
        self.parser.StartElementHandler = self.start
        self.parser.EndElementHandler = self.end
        self.seen_root = False
        self.tags: dict[str, str] = {}
        self.succ: list[int] = []
        self.pred: list[int] = []
        self.n_refs = 0
        self.node_ids: list[int] = []
        self.node_xyz: list[tuple[float, float, float]] = []
        self.lane_ids: list[int] = []
        self.refs: list[int] = []
        self.ref_counts: list[int] = []
        self.inter: list[bool] = []
        self.control: list[bool] = []
        self.turn: list[int] = []
        self.link_kind: list[int] = []
        self.link_target: list[int] = []
        self.link_counts: list[int] = []
        self.way: int | None = None

    def where(self) -> str:
        return f"{self.path}: line {self.parser.CurrentLineNumber}"

    def start(self, name: str, a: dict[str, str]) -> None:
        # hot path (one call per element): branch on the name; messages are built only on errors
        if name == "nd":
            if self.way is None:
                raise InputError(f"{self.where()}: <nd> outside a <way>")
            try:
                self.refs.append(int(a["ref"]))
            except (KeyError, ValueError) as err:
                raise InputError(f"{self.where()}: way {self.way}: <nd> without an integer ref") from err
            self.n_refs += 1
        elif name == "tag":
            if self.way is None:
                raise InputError(f"{self.where()}: <tag> outside a <way>")
            k, v = a.get("k"), a.get("v")
            if k is None or v is None:
                raise InputError(f"{self.where()}: way {self.way}: <tag> needs k and v attributes")
            if k == "successor" or k == "predecessor":
                t = _link_id(v, k, self.where)
                if t is not None:
                    (self.succ if k == "successor" else self.pred).append(t)
            else:
                self.tags[k] = v
        elif name == "node":
            if self.way is not None:
                raise InputError(f"{self.where()}: <node> inside way {self.way}")
            try:
                self.node_ids.append(int(a["id"]))
                self.node_xyz.append((float(a["x"]), float(a["y"]), float(a.get("height", 0.0))))
            except (KeyError, ValueError) as err:
                raise InputError(f"{self.where()}: bad <node> {a} ({err!r})") from err
        elif name == "way":
            if self.way is not None:
                raise InputError(f"{self.where()}: <way> inside way {self.way}")
            try:
                self.way = int(a["lane_id"])
            except (KeyError, ValueError) as err:
                raise InputError(f"{self.where()}: <way> without an integer lane_id ({a})") from err
            self.tags = {}
            self.succ = []
            self.pred = []
            self.n_refs = 0
        elif not self.seen_root:
            self.seen_root = True  # the root; its name is not checked (the official loader does not either)
        else:
            raise InputError(f"{self.where()}: unexpected <{name}> (AV1 maps hold only node and way)")

    def end(self, name: str) -> None:
        if name == "way":
            self._finish_way()
            self.way = None

    def _finish_way(self) -> None:
        where = f"{self.where()}: way {self.way}"
        if self.n_refs == 0:
            raise InputError(f"{where}: no <nd> nodes")
        flags = []
        for key in ("is_intersection", "has_traffic_control"):
            value = self.tags.get(key, "False")  # an absent flag reads as False rather than failing the city
            if value not in _BOOL:
                raise InputError(f"{where}: {key} must be True or False, got {value!r}")
            flags.append(_BOOL[value])
        direction = self.tags.get("turn_direction", "NONE")
        if direction not in _TURN:
            raise InputError(f"{where}: turn_direction must be LEFT, RIGHT or NONE, got {direction!r}")
        self.lane_ids.append(self.way)
        self.ref_counts.append(self.n_refs)
        self.inter.append(flags[0])
        self.control.append(flags[1])
        self.turn.append(_TURN[direction])
        links = [(LinkKind.SUCCESSOR, t) for t in self.succ] + [(LinkKind.PREDECESSOR, t) for t in self.pred]
        for kind, key in ((LinkKind.LEFT_NEIGHBOUR, "l_neighbor_id"), (LinkKind.RIGHT_NEIGHBOUR, "r_neighbor_id")):
            t = _link_id(self.tags.get(key, "None"), key, where)
            if t is not None:
                links.append((kind, t))
        self.link_kind.extend(int(k) for k, _ in links)
        self.link_target.extend(t for _, t in links)
        self.link_counts.append(len(links))


def read_vector_map(path: Path, city: str | None = None, cell_m: float = DEFAULT_CELL_M) -> CityMap:
    """Stream one AV1 vector-map XML into a CityMap. Raises InputError naming the file, line and element.

    expat (stdlib) calls back per element and never builds a tree: memory stays flat on big city files,
    and it is ~2.4x faster than an `ElementTree.iterparse` loop on a 20k-lane map (measured).
    """
    path = Path(path)
    if city is None:
        m = MAP_FILE_RE.match(path.name)
        city = m.group(1) if m else path.stem
    p = _MapParser(path)
    try:
        with open(path, "rb") as f:
            p.parser.ParseFile(f)
    except expat.ExpatError as err:
        raise InputError(f"{path}: not well-formed XML ({err})") from err
    except FileNotFoundError as err:
        raise InputError(f"{path}: map file not found") from err

    ids = np.asarray(p.node_ids, dtype=np.int64)
    xyz = np.asarray(p.node_xyz, dtype=np.float64).reshape(-1, 3)
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    dup = sorted_ids[1:] == sorted_ids[:-1]
    if dup.any():
        raise InputError(f"{path}: node id {int(sorted_ids[1:][dup][0])} defined more than once")
    ref_arr = np.asarray(p.refs, dtype=np.int64)
    pos = np.clip(np.searchsorted(sorted_ids, ref_arr), 0, max(len(ids) - 1, 0))
    ok = (sorted_ids[pos] == ref_arr) if len(ids) else np.zeros(len(ref_arr), bool)
    counts = np.asarray(p.ref_counts, dtype=np.int64)
    if not ok.all():
        bad = int(np.flatnonzero(~ok)[0])
        lane = p.lane_ids[int(np.searchsorted(np.cumsum(counts), bad, side="right"))]
        raise InputError(
            f"{path}: way {lane} references node {int(ref_arr[bad])}, which the file does not define"
        )
    lid = np.asarray(p.lane_ids, dtype=np.int64)
    s = np.sort(lid)
    if (s[1:] == s[:-1]).any():
        raise InputError(f"{path}: lane_id {int(s[1:][s[1:] == s[:-1]][0])} defined more than once")
    lcounts = np.asarray(p.link_counts, dtype=np.int64)
    return CityMap(
        city=city,
        lane_ids=lid,
        point_start=ranges_to_offsets(counts),
        point_count=counts,
        xyz=xyz[order[pos]] if len(ref_arr) else np.zeros((0, 3)),
        is_intersection=np.asarray(p.inter, dtype=bool),
        has_traffic_control=np.asarray(p.control, dtype=bool),
        turn_direction=np.asarray(p.turn, dtype=np.int8),
        link_start=ranges_to_offsets(lcounts),
        link_count=lcounts,
        link_kind=np.asarray(p.link_kind, dtype=np.int8),
        link_target_id=np.asarray(p.link_target, dtype=np.int64),
        cell_m=cell_m,
    )


def find_city_maps(map_dir: Path) -> dict[str, Path]:
    """City code -> vector-map XML in `map_dir` (or its `map_files/` sub-folder)."""
    map_dir = Path(map_dir)
    if not map_dir.is_dir():
        raise InputError(f"{map_dir}: map folder not found")
    found: dict[str, Path] = {}
    for folder in (map_dir, map_dir / "map_files"):
        if folder.is_dir():
            for p in sorted(folder.iterdir()):
                m = MAP_FILE_RE.match(p.name)
                if m and m.group(1) not in found:
                    found[m.group(1)] = p
    return found
