"""`emp validate`: check every invariant of schema v1 on a store, vectorised over whole columns.

Each check yields a `Violation` (what, how many rows, the first offending row with its scene) instead of
stopping at the first problem, so one run shows everything that is wrong with a store.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from emp_data.errors import EmpError
from emp_data.schema import CODE_TABLES, REQUIRED_ATTRS, TABLES, Frame

COORD_BOUND = 1e7  # metres; anything farther is not a position on Earth in a local frame
SPEED_BOUND = 200.0  # m/s
STATE_BLOCK = 1 << 22


@dataclass
class Violation:
    check: str
    count: int
    example: str

    def __str__(self) -> str:
        return f"{self.check}: {self.count:,} row(s), e.g. {self.example}"


@dataclass
class ValidationReport:
    path: str
    scenes: int
    violations: list[Violation]
    checks_run: int

    @property
    def ok(self) -> bool:
        return not self.violations


class _Collector:
    def __init__(self) -> None:
        self.violations: list[Violation] = []
        self._names: set[str] = set()

    @property
    def checks(self) -> int:
        return len(self._names)

    def check(self, name: str, bad: np.ndarray | bool, describe) -> None:
        """Record a violation when any element of `bad` is True; `describe(i)` names the first one.

        A check run block by block (states, lane points) is one check: its counts add up, and the first
        block with a violation names the first row."""
        self._names.add(name)
        bad = np.asarray(bad)
        count = (1 if bool(bad) else 0) if bad.ndim == 0 else int(bad.sum())
        if not count:
            return
        for k, v in enumerate(self.violations):
            if v.check == name:
                self.violations[k] = replace(v, count=v.count + count)
                return
        first = 0 if bad.ndim == 0 else int(np.flatnonzero(bad)[0])
        self.violations.append(Violation(name, count, describe(first)))


def validate_store(path: str) -> ValidationReport:
    """Open and check a store. Problems that stop the store from opening become one violation."""
    from emp_data.store import ScenarioStore

    try:
        # one pass over every table: a chunk is not asked for twice, so a big cache would only hold memory
        # (the scene-level opening checks are left to the invariants below, so each gets its own name)
        store = ScenarioStore(path, cache_bytes=16 << 20, check_scenes=False)
    except EmpError as err:
        return ValidationReport(str(path), 0, [Violation("store opens", 1, str(err))], 1)
    c = _Collector()
    try:
        _check_attrs(store, c)
        _check_tables(store, c)
        _check_precision(store, c)
    except EmpError as err:
        c.violations.append(Violation("arrays readable", 1, str(err)))
    except (IndexError, ValueError) as err:  # ranges so broken that a later check cannot even index
        c.violations.append(Violation("store internally consistent", 1, f"{type(err).__name__}: {err}"))
    return ValidationReport(store.path, len(store), c.violations, c.checks)


def _check_attrs(store, c: _Collector) -> None:
    a = store.attrs
    for key in REQUIRED_ATTRS:
        c.check(f"attribute {key!r} present", key not in a, lambda _i, key=key: f"root attributes lack {key!r}")
    lineage = a.get("lineage") or {}
    c.check("lineage has a content hash", not lineage.get("content_hash"), lambda _i: "lineage.content_hash missing")
    c.check("frame is known", a.get("frame") not in (Frame.GLOBAL, Frame.FOCAL), lambda _i: f"frame={a.get('frame')!r}")
    hz = a.get("hz")
    c.check(
        "hz is positive",
        not (isinstance(hz, int | float) and math.isfinite(hz) and hz > 0),
        lambda _i: f"hz={hz!r}",
    )
    for name, table in CODE_TABLES.items():
        got = a.get("code_tables", {}).get(name)
        c.check(f"code table {name} matches schema v1", got != table, lambda _i, got=got: f"{got!r}")


def _check_precision(store, c: _Collector) -> None:
    """A store that declares a rounding grid (`emp normalize --precision mm`) must name a known one; the
    values are checked against it where each table's columns are read anyway (`_check_grid`)."""
    from emp_data.transforms.quantize import PRECISIONS

    name = store.attrs.get("precision", "exact")
    c.check("precision is known", name not in PRECISIONS, lambda _i: f"precision={name!r}")


def _grid(store) -> dict[str, dict[str, float | str]]:
    """{table: {column: step}} of the store's declared precision ({} for exact or unknown)."""
    from emp_data.transforms.quantize import PRECISIONS

    return PRECISIONS.get(store.attrs.get("precision", "exact"), {})


def _check_grid(store, c: _Collector, table: str, cols: dict, first_row: int = 0) -> None:
    """The rounded columns of `table` among `cols` (rows from `first_row` on) lie on the store's grid."""
    from emp_data.transforms.quantize import FLOAT32, grid_text, off_grid

    name = store.attrs.get("precision", "exact")
    for column, step in _grid(store).get(table, {}).items():
        rule = "a float32 value" if step == FLOAT32 else f"a multiple of {grid_text(step)}"
        c.check(
            f"{table}.{column} on the {name} grid ({grid_text(step)})",
            off_grid(cols[column], step),
            lambda i, col=column, rule=rule: f"{table} row {first_row + i}: {col} is not {rule}",
        )


def _check_tables(store, c: _Collector) -> None:
    rows = {t: store.num_rows(t) for t in TABLES}
    # every column of a table has the table's length
    for table, cols in TABLES.items():
        for name, col in cols.items():
            if store._absent_summary(table, name):  # added in a later minor version: read as NaN
                continue
            if col.is_string:
                offsets = store._reader(f"{table}/{name}/offsets").read(0, rows[table] + 1)
                n_bytes = store._reader(f"{table}/{name}/data").length
                c.check(
                    f"{table}.{name} string offsets monotone and in range",
                    (np.diff(offsets) < 0).any() or offsets[0] != 0 or offsets[-1] != n_bytes,
                    lambda _i, t=table, n=name: f"{t}.{n}: offsets not monotone or not covering the bytes",
                )
            else:
                n = store._reader(f"{table}/{name}").length
                c.check(
                    f"{table}.{name} has the table's length",
                    n != rows[table],
                    lambda _i, t=table, nm=name, n=n: f"{t}.{nm} has {n} rows, {t} has {rows[t]}",
                )
    s = store.scene_table
    ids = s["scene_id"]

    def scene(i: int) -> str:
        return f"scene {i} ({ids[i]})"

    n_scenes = len(ids)
    agent_start = s["agent_start"].astype(np.int64)
    agent_count = s["agent_count"].astype(np.int64)
    num_steps = s["num_steps"].astype(np.int64)
    step_start = s["step_start"].astype(np.int64)
    c.check("scene agent ranges in bounds", (agent_start < 0) | (agent_start + agent_count > rows["agents"]), scene)
    c.check(
        "scene agent ranges contiguous (monotone offsets)",
        agent_start != np.concatenate([[0], np.cumsum(agent_count)[:-1]]) if n_scenes else False,
        scene,
    )
    c.check(
        "scene step ranges contiguous (monotone offsets)",
        step_start != np.concatenate([[0], np.cumsum(num_steps)[:-1]]) if n_scenes else False,
        scene,
    )
    c.check("num_steps non-negative", num_steps < 0, scene)
    for start, count, target in (("lane_start", "lane_count", "lanes"), ("polygon_start", "polygon_count", "polygons")):
        st, ct = s[start].astype(np.int64), s[count].astype(np.int64)
        c.check(f"scene {target} ranges in bounds", (st < 0) | (ct < 0) | (st + ct > rows[target]), scene)
    cur = s["current_step"].astype(np.int64)
    focal = s["focal_agent"].astype(np.int64)
    c.check("current_step within the scene", (cur < -1) | (cur >= np.maximum(num_steps, 0)), scene)
    c.check("focal_agent within the scene's agents", (focal < -1) | (focal >= agent_count), scene)
    for table, count_col in (("agents", "agent_count"), ("timestamps", "num_steps")):
        total = int(s[count_col].astype(np.int64).sum())
        c.check(f"scenes' {count_col} add up to the {table} table", total != rows[table],
                lambda _i, t=total, table=table: f"the scenes hold {t:,} {table} rows, the table {rows[table]:,}")
    c.check("hz positive and finite", ~np.isfinite(s["hz"]) | (s["hz"] <= 0), scene)
    for col in ("origin_x", "origin_y", "origin_heading"):
        c.check(f"{col} finite", ~np.isfinite(s[col]), scene)
    c.check("origin_heading in [-pi, pi]", np.abs(s["origin_heading"]) > math.pi + 1e-6, scene)
    c.check("scene ids unique", _duplicates(ids), scene)
    moved, turn = s["focal_displacement"], s["focal_heading_change"]
    if not store._absent_summary("scenes", "focal_displacement"):  # absent (NaN) before schema 1.2
        with_focal = focal >= 0
        c.check("focal_displacement finite and >= 0 with a focal agent",
                with_focal & ~(np.isfinite(moved) & (moved >= 0)), scene)
        c.check("focal_heading_change in [0, pi] with a focal agent",
                with_focal & ~(np.isfinite(turn) & (turn >= 0) & (turn <= math.pi + 1e-6)), scene)

    ts = store.column("timestamps", "timestamp_ns")
    if len(ts) > 1:
        same_scene = np.repeat(np.arange(n_scenes), np.maximum(num_steps, 0))
        if len(same_scene) == len(ts):
            back = (np.diff(ts) <= 0) & (same_scene[1:] == same_scene[:-1])
            c.check("timestamps strictly increasing within a scene", back, lambda i: scene(int(same_scene[i])))

    _check_agents(store, c, s, rows, scene)
    _check_map(store, c, s, rows, scene)


def _duplicates(values: np.ndarray) -> np.ndarray:
    if len(values) == 0:
        return np.zeros(0, bool)
    _, first_index = np.unique(values.astype(str), return_index=True)
    dup = np.ones(len(values), bool)
    dup[first_index] = False
    return dup


def _check_agents(store, c: _Collector, s, rows, scene) -> None:
    n_agents = rows["agents"]
    col = {name: store.column("agents", name) for name in TABLES["agents"] if name != "track_id"}
    counts = s["agent_count"].astype(np.int64)
    if counts.sum() != n_agents or (counts < 0).any():
        msg = f"scenes name {counts.sum()} agents, table has {n_agents}"
        c.check("agents partitioned by scenes", True, lambda _i: msg)
        return
    scene_of = np.repeat(np.arange(len(counts)), counts)

    def agent(i: int) -> str:
        return f"agent row {i} of {scene(int(scene_of[i]))}"

    types = np.array(sorted(CODE_TABLES["object_type"].values()))
    cats = np.array(sorted(CODE_TABLES["track_category"].values()))
    c.check("object_type codes known", ~np.isin(col["object_type"], types), agent)
    c.check("category codes known", ~np.isin(col["category"], cats), agent)
    first = col["first_step"].astype(np.int64)
    steps = col["step_count"].astype(np.int64)
    scene_steps = s["num_steps"].astype(np.int64)[scene_of]
    c.check("agent steps within the scene", (first < 0) | (steps < 0) | (first + steps > scene_steps), agent)
    start = col["state_start"].astype(np.int64)
    expected = np.concatenate([[0], np.cumsum(steps)[:-1]]) if n_agents else start
    bad_range = (start != expected) | (start + steps > rows["states"])
    c.check("agent state ranges contiguous and in bounds", bad_range, agent)
    for name in ("mean_speed", "max_speed", "path_length"):
        c.check(f"agent {name} finite and >= 0", ~np.isfinite(col[name]) | (col[name] < 0), agent)
    c.check("agent valid_steps within step_count", (col["valid_steps"] < 0) | (col["valid_steps"] > steps), agent)

    # focal agent valid at the current step
    focal = s["focal_agent"].astype(np.int64)
    cur = s["current_step"].astype(np.int64)
    has = (focal >= 0) & (cur >= 0) & (focal < s["agent_count"].astype(np.int64))
    focal_rows = s["agent_start"].astype(np.int64)[has] + focal[has]
    if len(focal_rows):
        f_first, f_steps = first[focal_rows], steps[focal_rows]
        offset = cur[has] - f_first
        inside = (offset >= 0) & (offset < f_steps)
        state_rows = np.where(inside, start[focal_rows] + np.clip(offset, 0, None), 0)
        valid_at = np.zeros(len(focal_rows), bool)
        if rows["states"]:
            valid_col = store._reader("states/valid")
            valid_at[inside] = valid_col.take(state_rows[inside])
        scenes_with = np.flatnonzero(has)
        c.check("focal agent valid at the current step", ~valid_at, lambda i: scene(int(scenes_with[i])))

    # states, in blocks so a huge store is never read whole
    n_states = rows["states"]
    for lo in range(0, n_states, STATE_BLOCK):
        hi = min(lo + STATE_BLOCK, n_states)
        st = {name: store.column("states", name, lo, hi) for name in TABLES["states"]}
        v = st["valid"]

        def state(i: int, lo=lo) -> str:
            return f"state row {lo + i}"

        for name in ("x", "y", "heading", "vx", "vy"):
            c.check(f"states.{name} finite where valid", v & ~np.isfinite(st[name]), state)
        c.check(
            "states.x/y within +-1e7 m",
            v & ((np.abs(st["x"]) > COORD_BOUND) | (np.abs(st["y"]) > COORD_BOUND)),
            state,
        )
        c.check("states.heading in [-pi, pi]", v & (np.abs(st["heading"]) > math.pi + 1e-5), state)
        speed = np.hypot(st["vx"].astype(np.float64), st["vy"].astype(np.float64))
        c.check(f"states speed below {SPEED_BOUND:.0f} m/s", v & (speed > SPEED_BOUND), state)
        c.check("states.motion_valid only where valid", st["motion_valid"] & ~v, state)
        _check_grid(store, c, "states", st, lo)
        c.check(
            "states are zero where not valid",
            ~v & ((st["x"] != 0) | (st["y"] != 0) | (st["heading"] != 0) | (st["vx"] != 0) | (st["vy"] != 0)),
            state,
        )


def _check_map(store, c: _Collector, s, rows, scene) -> None:
    lanes = {name: store.column("lanes", name) for name in TABLES["lanes"] if name != "lane_id"}
    n_lanes = rows["lanes"]

    def lane(i: int) -> str:
        return f"lane row {i}"

    lane_types = np.array(sorted(CODE_TABLES["lane_type"].values()))
    c.check("lane_type codes known", ~np.isin(lanes["lane_type"], lane_types), lane)
    for prefix, target in (("centerline", "lane_points"), ("left", "lane_points"), ("right", "lane_points"),
                           ("link", "lane_links")):
        st = lanes[f"{prefix}_start"].astype(np.int64)
        ct = lanes[f"{prefix}_count"].astype(np.int64)
        c.check(f"lane {prefix} ranges in bounds", (st < 0) | (ct < 0) | (st + ct > rows[target]), lane)
    # lane points, in blocks like the states (an AV2-sized store has ~5,000 per scene)
    for lo in range(0, rows["lane_points"], STATE_BLOCK):
        hi = min(lo + STATE_BLOCK, rows["lane_points"])
        pts = {name: store.column("lane_points", name, lo, hi) for name in ("x", "y", "z")}

        def lane_point(i: int, lo=lo) -> str:
            return f"lane point row {lo + i}"

        for name in ("x", "y", "z"):
            c.check(f"lane_points.{name} finite", ~np.isfinite(pts[name]), lane_point)
        _check_grid(store, c, "lane_points", pts, lo)
        c.check(
            "lane_points within +-1e7 m",
            (np.abs(pts["x"]) > COORD_BOUND) | (np.abs(pts["y"]) > COORD_BOUND),
            lane_point,
        )
    if "polygon_points" in _grid(store):  # (read only for a rounded store: nothing else checks them)
        for lo in range(0, rows["polygon_points"], STATE_BLOCK):
            hi = min(lo + STATE_BLOCK, rows["polygon_points"])
            ppts = {name: store.column("polygon_points", name, lo, hi) for name in _grid(store)["polygon_points"]}
            _check_grid(store, c, "polygon_points", ppts, lo)
    links = {name: store.column("lane_links", name) for name in ("kind", "target")}
    kinds = np.array(sorted(CODE_TABLES["link_kind"].values()))
    c.check("lane link kinds known", ~np.isin(links["kind"], kinds), lambda i: f"lane link row {i}")
    # a link's target indexes the lanes of the map its lane belongs to: check against the map's size
    if n_lanes and rows["lane_links"]:
        map_size = np.zeros(n_lanes, np.int64)
        st, ct = s["lane_start"].astype(np.int64), s["lane_count"].astype(np.int64)
        ok = (st >= 0) & (st + ct <= n_lanes)
        for a, b in zip(st[ok], ct[ok], strict=True):
            map_size[a : a + b] = np.maximum(map_size[a : a + b], b)
        lc = lanes["link_count"].astype(np.int64)
        lane_of_link = np.repeat(np.arange(n_lanes), np.clip(lc, 0, None))
        if len(lane_of_link) == rows["lane_links"]:
            tgt = links["target"].astype(np.int64)
            c.check(
                "lane link targets inside their map (or -1 dangling)",
                (tgt < -1) | (tgt >= map_size[lane_of_link]),
                lambda i: f"lane link row {i}",
            )
    polys = {name: store.column("polygons", name) for name in ("kind", "point_start", "point_count")}
    pkinds = np.array(sorted(CODE_TABLES["polygon_kind"].values()))
    c.check("polygon kinds known", ~np.isin(polys["kind"], pkinds), lambda i: f"polygon row {i}")
    pst, pct = polys["point_start"].astype(np.int64), polys["point_count"].astype(np.int64)
    c.check("polygon point ranges in bounds", (pst < 0) | (pct < 0) | (pst + pct > rows["polygon_points"]),
            lambda i: f"polygon row {i}")


def require_valid(store, command: str) -> None:
    """Refuse to transform a store (or any shard of a dataset) that fails `emp validate`.

    A transform would otherwise carry NaN positions, a broken rate or a dangling lane link into a new
    store that looks derived and trustworthy; the message is validate's own for the first problem."""
    for shard in getattr(store, "shards", [store]):
        report = validate_store(str(shard.path))
        if not report.ok:
            first = report.violations[0]
            more = len(report.violations) - 1
            extra = f" (and {more} more problem(s): run emp validate {report.path})" if more else ""
            raise EmpError(f"{report.path}: not a valid store, emp {command} refuses it: {first}{extra}")
