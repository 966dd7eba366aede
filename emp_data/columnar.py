"""Turning lists of scenes into flat table columns and back (the store's in-memory format).

`flatten_scenes` shifts every scene-relative ``*_start`` column to absolute rows; `slice_scene` does the
inverse for one scene given its rows. Maps shared between scenes (same MapData object) are flattened once.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from emp_data.scene import Columns, MapData, Scene, empty_columns, focal_motion_summary
from emp_data.schema import OPTIONAL_DEFAULTS, TABLES

# (table, start column) -> the table its rows point into
REFERENCES: dict[tuple[str, str], str] = {
    ("scenes", "agent_start"): "agents",
    ("scenes", "step_start"): "timestamps",
    ("scenes", "lane_start"): "lanes",
    ("scenes", "polygon_start"): "polygons",
    ("agents", "state_start"): "states",
    ("lanes", "centerline_start"): "lane_points",
    ("lanes", "left_start"): "lane_points",
    ("lanes", "right_start"): "lane_points",
    ("lanes", "link_start"): "lane_links",
    ("polygons", "point_start"): "polygon_points",
}
MAP_TABLES = ("lanes", "lane_points", "lane_links", "polygons", "polygon_points")


def _shifted(columns: Columns, table: str, base: dict[str, int]) -> Columns:
    out = dict(columns)
    for (tab, col), target in REFERENCES.items():
        if tab == table and col in out:
            out[col] = np.asarray(out[col], dtype=np.int64) + base[target]
    return out


def flatten_scenes(
    scenes: Sequence[Scene], base: dict[str, int], map_rows: dict[int, tuple[int, int, int, int]]
) -> dict[str, list[Columns]]:
    """Columns of every table for `scenes`, appended after `base` rows already in each table.

    `map_rows` maps id(MapData) -> (lane_start, lane_count, polygon_start, polygon_count) of maps
    already written; it is updated in place so a later batch reuses them too. `base` is updated.
    """
    parts: dict[str, list[Columns]] = {name: [] for name in TABLES}
    for scene in scenes:
        key = id(scene.map)
        if key not in map_rows:
            m = scene.map
            map_rows[key] = (base["lanes"], m.num_lanes, base["polygons"], len(m.polygons["polygon_id"]))
            for table in MAP_TABLES:
                cols = getattr(m, table)
                parts[table].append(_shifted(cols, table, base))
            for table in MAP_TABLES:
                base[table] += _length(getattr(m, table), table)
        lane_start, lane_count, poly_start, poly_count = map_rows[key]
        n_agents = scene.num_agents
        focal_moved, focal_turn = focal_motion_summary(scene)
        parts["agents"].append(_shifted(scene.agents, "agents", base))
        parts["states"].append(scene.states)
        parts["timestamps"].append({"timestamp_ns": np.asarray(scene.timestamps_ns, dtype=np.int64)})
        parts["scenes"].append(
            {
                "scene_id": np.array([scene.scene_id], dtype=object),
                "log_id": np.array([scene.log_id], dtype=object),
                "city": np.array([scene.city], dtype=object),
                "split": np.array([scene.split], dtype=object),
                "start_time_ns": np.array([scene.start_time_ns], dtype=np.int64),
                "num_steps": np.array([scene.num_steps], dtype=np.int32),
                "current_step": np.array([scene.current_step], dtype=np.int32),
                "focal_agent": np.array([scene.focal_agent], dtype=np.int32),
                "has_future": np.array([scene.has_future], dtype=bool),
                "hz": np.array([scene.hz], dtype=np.float32),
                "origin_x": np.array([scene.origin[0]], dtype=np.float64),
                "origin_y": np.array([scene.origin[1]], dtype=np.float64),
                "origin_heading": np.array([scene.origin[2]], dtype=np.float64),
                "agent_start": np.array([base["agents"]], dtype=np.int64),
                "agent_count": np.array([n_agents], dtype=np.int32),
                "step_start": np.array([base["timestamps"]], dtype=np.int64),
                "lane_start": np.array([lane_start], dtype=np.int64),
                "lane_count": np.array([lane_count], dtype=np.int32),
                "polygon_start": np.array([poly_start], dtype=np.int64),
                "polygon_count": np.array([poly_count], dtype=np.int32),
                "focal_displacement": np.array([focal_moved], dtype=np.float32),
                "focal_heading_change": np.array([focal_turn], dtype=np.float32),
            }
        )
        base["agents"] += n_agents
        base["states"] += _length(scene.states, "states")
        base["timestamps"] += len(scene.timestamps_ns)
        base["scenes"] += 1
    return parts


def _length(columns: Columns, table: str) -> int:
    first = next(iter(TABLES[table]))
    return len(columns[first])


def concat_columns(parts: list[Columns], table: str) -> Columns:
    if not parts:
        return empty_columns(table)
    out: Columns = {}
    for name, col in TABLES[table].items():
        stand_in = OPTIONAL_DEFAULTS.get((table, name))
        arrays = [p[name] if name in p or stand_in is None else p[stand_in] for p in parts]
        if col.is_string:
            out[name] = np.concatenate([np.asarray(a, dtype=object) for a in arrays])
        else:
            out[name] = np.concatenate([np.asarray(a, dtype=col.dtype) for a in arrays])
    return out


def unshift(columns: Columns, table: str, base: dict[str, int]) -> Columns:
    return _shifted(columns, table, {k: -v for k, v in base.items()})


def build_map(tables: dict[str, Columns], base: dict[str, int]) -> MapData:
    return MapData(**{t: unshift(tables[t], t, base) for t in MAP_TABLES})
