"""Map coordinates checked before a store is written: what `emp validate` would refuse never gets in.

Agents' positions are checked where each reader builds them; a map's lane and polygon points are
checked here, once per map object, for every adapter: a GeoJSON in projected metres read under a lat/lon
mapping, for example, projects to `inf`.
"""

from __future__ import annotations

import numpy as np

from emp_data.scene import MapData
from emp_data.validate import COORD_BOUND


def map_coordinate_problem(map_data: MapData) -> str | None:
    """One line naming the first lane (or polygon) whose points are not finite or lie beyond +-1e7 m."""
    for table, owners, name_col, ranges in (
        ("lane_points", "lanes", "lane_id", ("centerline", "left", "right")),
        ("polygon_points", "polygons", "polygon_id", ("point",)),
    ):
        pts = getattr(map_data, table)
        if not len(pts.get("x", ())):
            continue
        bad = np.zeros(len(pts["x"]), dtype=bool)
        for axis in ("x", "y", "z"):
            if axis in pts:
                values = np.asarray(pts[axis], dtype=np.float64)
                bad |= ~np.isfinite(values)
                if axis != "z":
                    bad |= np.abs(values) > COORD_BOUND
        if not bad.any():
            continue
        row = int(np.flatnonzero(bad)[0])
        owner = _owner(getattr(map_data, owners), name_col, ranges, row)
        where = f"{owners[:-1]} {owner!r}" if owner is not None else f"{table} row {row}"
        x, y = float(pts["x"][row]), float(pts["y"][row])
        return (
            f"{where}: point ({x:g}, {y:g}) is not a finite position within +-{COORD_BOUND:g} m "
            f"({int(bad.sum())} such {table.replace('_', ' ')}); map coordinates in the wrong unit or CRS?"
        )
    return None


def _owner(rows: dict, name_col: str, ranges: tuple[str, ...], point: int) -> str | None:
    for prefix in ranges:
        start, count = rows.get(f"{prefix}_start"), rows.get(f"{prefix}_count")
        if start is None or count is None:
            continue
        start, count = np.asarray(start, dtype=np.int64), np.asarray(count, dtype=np.int64)
        hit = np.flatnonzero((start <= point) & (point < start + count))
        if len(hit):
            return str(rows[name_col][int(hit[0])])
    return None
