"""Dataset statistics for `emp stats`, computed with duckdb over the store's views (emp_data.sql).

Everything but the focal-motion split comes from the scenes table and the agents' summary columns
(valid_steps, path_length, mean/max speed, written at store time), so stats never scan the states
table. The focal-motion split reads the scenes' focal_displacement / focal_heading_change summaries
(schema 1.2; computed from the states for older stores).

`store_stats` returns one store's numbers as plain JSON data; `stats_document` wraps several stores in
the stable, versioned document that `emp stats --json` prints (documented in docs/stats.md).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pyarrow as pa

from emp_data.errors import StoreError
from emp_data.scene import first_last_motion, ranges_to_offsets
from emp_data.schema import LaneType, ObjectType, TrackCategory
from emp_data.sql import StoreSQL, read_column, shards_of, take_column

STATS_FORMAT = "emp-stats"
STATS_VERSION = 1
PERCENTILES = (5, 25, 50, 75, 95)
# Focal motion over a scenario (first to last valid state of the focal agent):
STATIONARY_M = 2.0  # displacement below this: stationary
TURN_DEG = 30.0  # otherwise, |heading change| at or above this: turning; else straight
TOP_LOGS = 10


def _f(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return None if math.isnan(x) else x


def _pcts(values: list | None) -> dict[str, float | None]:
    values = values or [None] * len(PERCENTILES)
    return {f"p{p}": _f(v) for p, v in zip(PERCENTILES, values, strict=True)}


def _code_name(enum, code: int) -> str:
    try:
        return enum(int(code)).name.lower()
    except ValueError:
        return f"code_{int(code)}"


def _named_counts(q, column: str, table: str, enum) -> dict[str, int]:
    rows = q(f"SELECT {column}, count(*) FROM {table} GROUP BY 1 ORDER BY 1").fetchall()
    return {_code_name(enum, code): n for code, n in rows}


AGENT_COLUMNS = ("object_type", "category", "valid_steps", "path_length", "mean_speed", "max_speed")


def agent_summary_table(store: Any) -> pa.Table:
    """The agents' summary columns, each read from the store once, plus observed seconds."""
    cols: dict[str, list[np.ndarray]] = {c: [] for c in (*AGENT_COLUMNS, "duration_s")}
    for shard in shards_of(store):
        for c in AGENT_COLUMNS:
            cols[c].append(read_column(shard, "agents", c))
        hz = np.repeat(shard.scene_table["hz"].astype(np.float64), shard.scene_table["agent_count"])
        if len(hz) != len(cols["valid_steps"][-1]):
            raise StoreError(f"{shard.path}: scenes claim {len(hz):,} agents, the agents table has "
                             f"{len(cols['valid_steps'][-1]):,} rows (run emp validate)")
        cols["duration_s"].append(cols["valid_steps"][-1] / hz)
    return pa.table({c: np.concatenate(v) for c, v in cols.items()})


def _focal_motion_from_states(shard: Any, scenes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(displacement, |heading change|) of the focal agents of `scenes` from the states table, first to
    last valid state: for stores written before schema 1.2, which lack the summary columns."""
    s = shard.scene_table
    agent_rows = s["agent_start"][scenes].astype(np.int64) + s["focal_agent"][scenes].astype(np.int64)
    start = take_column(shard, "agents", "state_start", agent_rows).astype(np.int64)
    count = take_column(shard, "agents", "step_count", agent_rows).astype(np.int64)
    cols = {c: shard.read_ranges("states", c, start, count) for c in ("x", "y", "heading", "valid")}
    # the reads are concatenated: each focal agent's rows start where the previous one's end
    return first_last_motion(cols["x"], cols["y"], cols["heading"], cols["valid"], ranges_to_offsets(count), count)


def focal_motion(store: Any) -> dict[str, Any]:
    """Counts of scenarios whose focal agent is stationary / goes straight / turns (see thresholds), from
    the scenes' focal-motion summary columns (first to last valid state of the focal agent)."""
    counts = {"stationary": 0, "straight": 0, "turning": 0}
    with_focal = 0
    for shard in shards_of(store):
        s = shard.scene_table
        has = np.flatnonzero(s["focal_agent"] >= 0)
        with_focal += len(has)
        if len(has) == 0:
            continue
        moved = s["focal_displacement"][has].astype(np.float64)
        turn = s["focal_heading_change"][has].astype(np.float64)
        if not (np.isfinite(moved).all() and np.isfinite(turn).all()):
            moved, turn = _focal_motion_from_states(shard, has)
        stationary = moved < STATIONARY_M
        turning = ~stationary & (turn >= np.deg2rad(TURN_DEG))
        counts["stationary"] += int(stationary.sum())
        counts["turning"] += int(turning.sum())
        counts["straight"] += int((~stationary & ~turning).sum())
    return {
        "thresholds": {"stationary_displacement_m": STATIONARY_M, "turning_heading_change_deg": TURN_DEG},
        "scenes_with_focal": with_focal,
        **counts,
    }


def store_stats(store: Any, label: str | None = None, db: StoreSQL | None = None) -> dict[str, Any]:
    """One store's statistics as JSON-ready data (the layout is documented in docs/stats.md)."""
    db = db or StoreSQL(store)
    q = db.sql
    db.sql(
        "CREATE TEMP TABLE s AS SELECT scene_index, log_id, city, split, num_steps, hz, focal_agent, "
        "agent_count, lane_start, lane_count FROM scenes"
    )
    db.register("a", agent_summary_table(store))
    attrs = store.attrs
    pl = "[" + ", ".join(str(p / 100) for p in PERCENTILES) + "]"

    n_scenes, total_s, min_s, med_s, max_s = q(
        "SELECT count(*), sum(d), min(d), quantile_cont(d, 0.5), max(d) "
        "FROM (SELECT num_steps / hz::DOUBLE AS d FROM s)"
    ).fetchone()
    splits = dict(q("SELECT split, count(*) FROM s GROUP BY 1 ORDER BY 1").fetchall())
    cities = dict(q("SELECT city, count(*) FROM s GROUP BY 1 ORDER BY 1").fetchall())
    n_logs, lmin, lmed, lmax = q(
        "SELECT count(*), min(n), quantile_cont(n, 0.5), max(n) FROM (SELECT count(*) n FROM s GROUP BY log_id)"
    ).fetchone()
    top = q(
        f"SELECT log_id, count(*) n FROM s GROUP BY 1 ORDER BY n DESC, log_id LIMIT {TOP_LOGS}"
    ).fetchall()

    n_agents, = q("SELECT count(*) FROM a").fetchone()
    per_type = _named_counts(q, "object_type", "a", ObjectType)
    per_cat = _named_counts(q, "category", "a", TrackCategory)
    amean, amed, amax = q(
        "SELECT avg(agent_count), quantile_cont(agent_count, 0.5), max(agent_count) FROM s"
    ).fetchone()
    tracks: dict[str, Any] = {}
    for row in q(
        f"SELECT object_type, count(*), quantile_cont(duration_s, {pl}), quantile_cont(path_length, {pl}), "
        f"quantile_cont(mean_speed, {pl}), quantile_cont(max_speed, {pl}) FROM a WHERE valid_steps > 0 "
        "GROUP BY 1 ORDER BY 1"
    ).fetchall():
        t, n, dur, path, mean_v, max_v = row
        tracks[_code_name(ObjectType, t)] = {
            "count": n,
            "duration_s": _pcts(dur),
            "path_length_m": _pcts(path),
            "mean_speed_mps": _pcts(mean_v),
            "max_speed_mps": _pcts(max_v),
        }

    n_lanes, inter = q("SELECT count(*), avg(is_intersection::INTEGER) FROM lanes").fetchone()
    lanes_per_type = _named_counts(q, "lane_type", "lanes", LaneType)
    with_map, distinct_maps, lmean, lp50, lp95, lmax2 = q(
        "SELECT count(*) FILTER (lane_count > 0), count(DISTINCT lane_start) FILTER (lane_count > 0), "
        "avg(lane_count), quantile_cont(lane_count, 0.5), quantile_cont(lane_count, 0.95), max(lane_count) FROM s"
    ).fetchone()
    rows = {t: sum(sh.num_rows(t) for sh in shards_of(store)) for t in ("states", "lane_points", "polygons")}
    size = store.size_on_disk() if hasattr(store, "size_on_disk") else -1
    return {
        "label": label or str(store.path),
        "path": str(store.path),
        "content_hash": (attrs.get("lineage") or {}).get("content_hash", ""),
        "frame": attrs.get("frame"),
        "hz": attrs.get("hz"),
        "history_steps": attrs.get("history_steps"),
        "future_steps": attrs.get("future_steps"),
        "size_bytes": size,
        "scenes": {
            "count": n_scenes,
            "duration_s": {"total": _f(total_s) or 0.0, "min": _f(min_s), "p50": _f(med_s), "max": _f(max_s)},
        },
        "splits": splits,
        "cities": cities,
        "logs": {
            "count": n_logs,
            "scenes_per_log": {"min": lmin, "p50": _f(lmed), "max": lmax},
            "top": [{"log_id": lid, "scenes": n} for lid, n in top],
        },
        "agents": {
            "count": n_agents,
            "states": rows["states"],
            "per_type": per_type,
            "per_category": per_cat,
            "per_scene": {"mean": _f(amean), "p50": _f(amed), "max": amax},
        },
        "tracks": tracks,
        "lanes": {"count": n_lanes, "per_type": lanes_per_type, "intersection_fraction": _f(inter)},
        "focal_motion": focal_motion(store),
        "map": {
            "scenes_with_map": with_map,
            "scenes_with_map_fraction": (with_map / n_scenes) if n_scenes else None,
            "distinct_maps": distinct_maps,
            "lanes_per_scene": {"mean": _f(lmean), "p50": _f(lp50), "p95": _f(lp95), "max": lmax2},
            "lane_points": rows["lane_points"],
            "polygons": rows["polygons"],
        },
    }


def stats_document(stores: list[Any], labels: list[str] | None = None) -> dict[str, Any]:
    labels = labels or [str(s.path) for s in stores]
    return {
        "format": STATS_FORMAT,
        "version": STATS_VERSION,
        "percentiles": list(PERCENTILES),
        "stores": [store_stats(s, lab) for s, lab in zip(stores, labels, strict=True)],
    }
