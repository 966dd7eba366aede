"""Subsets of a scene: keep some agents, keep some lanes / polygons of a map.

Shared by filter (drops agents and lanes) and window (builds scenes from track runs). Everything is
vectorised over rows; a subset never edits its input in place, so scenes and maps stay shareable.
"""

from __future__ import annotations

import numpy as np

from emp_data.scene import Columns, MapData, Scene, gather_ranges, ranges_to_offsets

STATE_COLUMNS = ("x", "y", "heading", "vx", "vy", "valid")


def take_agents(scene: Scene, keep: np.ndarray, **scene_fields) -> Scene:
    """A new scene with only the agents `keep` (indices, in the given order), their state rows and
    the focal index remapped. The focal agent must be among `keep` when the scene has one."""
    keep = np.asarray(keep, dtype=np.int64)
    counts = scene.agents["step_count"][keep].astype(np.int64)
    rows = gather_ranges(scene.agents["state_start"][keep], counts)
    agents: Columns = {name: col[keep] for name, col in scene.agents.items()}
    agents["state_start"] = ranges_to_offsets(counts)
    states: Columns = {name: scene.states[name][rows] for name in STATE_COLUMNS}
    focal = scene.focal_agent
    if focal >= 0:
        where = np.flatnonzero(keep == focal)
        if len(where) != 1:
            raise ValueError(f"scene {scene.scene_id}: the focal agent must be kept exactly once")
        focal = int(where[0])
    fields = dict(
        scene_id=scene.scene_id,
        num_steps=scene.num_steps,
        hz=scene.hz,
        agents=agents,
        states=states,
        timestamps_ns=scene.timestamps_ns,
        map=scene.map,
        log_id=scene.log_id,
        city=scene.city,
        split=scene.split,
        current_step=scene.current_step,
        focal_agent=focal,
        has_future=scene.has_future,
        origin=scene.origin,
    )
    fields.update(scene_fields)
    return Scene(**fields)


def lane_point_parts(m: MapData, lanes: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Rows in lane_points of every polyline (centre line, left, right) of `lanes`, and the position
    in `lanes` each row belongs to. Used for 'any point of the lane' tests."""
    lanes = np.arange(m.num_lanes) if lanes is None else np.asarray(lanes, dtype=np.int64)
    rows, owner = [], []
    for part in ("centerline", "left", "right"):
        counts = m.lanes[f"{part}_count"][lanes].astype(np.int64)
        rows.append(gather_ranges(m.lanes[f"{part}_start"][lanes], counts))
        owner.append(np.repeat(np.arange(len(lanes)), counts))
    return np.concatenate(rows), np.concatenate(owner)


def polygon_point_rows(m: MapData) -> tuple[np.ndarray, np.ndarray]:
    counts = m.polygons["point_count"].astype(np.int64)
    return gather_ranges(m.polygons["point_start"], counts), np.repeat(np.arange(len(counts)), counts)


def subset_map(m: MapData, keep_lanes: np.ndarray, keep_polygons: np.ndarray) -> MapData:
    """A self-contained map with only the given lanes and polygons (indices, in order).

    Links are re-resolved to the subset: a link to a removed lane becomes dangling (target -1) but
    keeps its target_id, so a consumer can still tell which lane it named.
    """
    keep_lanes = np.asarray(keep_lanes, dtype=np.int64)
    keep_polygons = np.asarray(keep_polygons, dtype=np.int64)
    lanes: Columns = {name: col[keep_lanes] for name, col in m.lanes.items()}

    # Points: the three polylines of each kept lane, in lane order, contiguous per lane.
    part_counts = np.stack(
        [m.lanes[f"{p}_count"][keep_lanes].astype(np.int64) for p in ("centerline", "left", "right")], axis=1
    )
    part_starts = np.stack(
        [m.lanes[f"{p}_start"][keep_lanes].astype(np.int64) for p in ("centerline", "left", "right")], axis=1
    )
    point_rows = gather_ranges(part_starts.reshape(-1), part_counts.reshape(-1))
    new_starts = ranges_to_offsets(part_counts.reshape(-1)).reshape(-1, 3)
    for j, p in enumerate(("centerline", "left", "right")):
        lanes[f"{p}_start"] = new_starts[:, j].copy()
    lane_points: Columns = {name: col[point_rows] for name, col in m.lane_points.items()}

    link_counts = m.lanes["link_count"][keep_lanes].astype(np.int64)
    link_rows = gather_ranges(m.lanes["link_start"][keep_lanes], link_counts)
    lanes["link_start"] = ranges_to_offsets(link_counts)
    lane_links: Columns = {name: col[link_rows] for name, col in m.lane_links.items()}
    remap = np.full(m.num_lanes + 1, -1, dtype=np.int32)  # last slot: old target -1 stays -1
    remap[keep_lanes] = np.arange(len(keep_lanes), dtype=np.int32)
    old_target = lane_links["target"].astype(np.int64)
    lane_links["target"] = remap[np.where(old_target >= 0, old_target, m.num_lanes)]

    poly_counts = m.polygons["point_count"][keep_polygons].astype(np.int64)
    poly_rows = gather_ranges(m.polygons["point_start"][keep_polygons], poly_counts)
    polygons: Columns = {name: col[keep_polygons] for name, col in m.polygons.items()}
    polygons["point_start"] = ranges_to_offsets(poly_counts)
    polygon_points: Columns = {name: col[poly_rows] for name, col in m.polygon_points.items()}
    return MapData(
        lanes=lanes,
        lane_points=lane_points,
        lane_links=lane_links,
        polygons=polygons,
        polygon_points=polygon_points,
    )


def state_rows_at(scene: Scene, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Per agent: (has a valid state at `step`, its row in states or 0)."""
    first = scene.agents["first_step"].astype(np.int64)
    count = scene.agents["step_count"].astype(np.int64)
    offset = step - first
    inside = (offset >= 0) & (offset < count)
    rows = np.where(inside, scene.agents["state_start"].astype(np.int64) + offset, 0)
    if len(scene.states["valid"]) == 0:
        return np.zeros(len(first), dtype=bool), rows
    return inside & scene.states["valid"][rows], rows
