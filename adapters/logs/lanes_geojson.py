"""Lane centre lines from a GeoJSON FeatureCollection into a `MapData`, with the mapping's property names.

Each feature is one lane: a LineString centre line (2-D or 3-D) and properties naming its id, type,
successors, predecessors, left / right neighbours and intersection flag (which property holds what is
the mapping file's [map] section). A link property may hold a list of ids, one id, or nothing. Anything
that is not a lane centre line (a Polygon, a MultiLineString) is an error naming the feature, never
skipped silently.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from emp_adapters.base import ImportReport
from emp_adapters.logs.geo import Projection
from emp_adapters.logs.mapping import Mapping
from emp_data.errors import ConfigError, InputError
from emp_data.scene import MapData
from emp_data.schema import LaneType, LinkKind
from emp_data.validate import COORD_BOUND

LINK_KEYS = {
    LinkKind.SUCCESSOR: "successors",
    LinkKind.PREDECESSOR: "predecessors",
    LinkKind.LEFT_NEIGHBOUR: "left_neighbours",
    LinkKind.RIGHT_NEIGHBOUR: "right_neighbours",
}
SIDES = (LinkKind.LEFT_NEIGHBOUR, LinkKind.RIGHT_NEIGHBOUR)


def _ids(value: Any, where: str) -> list[str]:
    if value is None or value == "":
        return []
    if isinstance(value, list):
        return [str(v) for v in value if v is not None and v != ""]
    if isinstance(value, str | int | float):
        return [str(value)]
    raise InputError(f"{where}: expected a lane id or a list of lane ids, got {type(value).__name__}")


def _points(coords: Any, where: str) -> np.ndarray:
    """(n, 2) or (n, 3) float array; positions mixing 2-D and 3-D get z = 0 where it is missing."""
    try:
        return np.asarray(coords, dtype=np.float64)
    except (ValueError, TypeError):
        pass
    try:
        return np.asarray([[*c[:3], *([0.0] * (3 - len(c[:3])))] for c in coords], dtype=np.float64)
    except (ValueError, TypeError) as err:
        raise InputError(f"{where}: coordinates are not lists of numbers") from err


def _flag(value: Any, where: str) -> bool:
    if value is None:
        return False
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "yes", "1", "false", "no", "0", ""):
        return value.strip().lower() in ("true", "yes", "1")
    raise InputError(f"{where}: expected true/false, got {value!r}")


def load_lanes(path: str | Path, mapping: Mapping, projection: Projection | None, issues: ImportReport) -> MapData:
    """Read a lanes GeoJSON; coordinates are metres, or lon/lat projected with the tracks' projection."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise InputError(f"{p}: map file not found") from err
    except json.JSONDecodeError as err:
        raise InputError(f"{p}: not valid JSON (line {err.lineno}: {err.msg})") from err
    if not isinstance(doc, dict) or doc.get("type") != "FeatureCollection":
        raise InputError(f"{p}: expected a GeoJSON FeatureCollection of lane centre lines")
    features = doc.get("features") or []
    mm = mapping.map
    lonlat = mm.coordinates == "lonlat" if mm.coordinates is not None else mapping.tracks.geographic
    if lonlat and projection is None:
        raise ConfigError(
            f"{p}: the map is lon/lat ([map] coordinates) but the tracks are in metres; "
            'set [map] coordinates = "metres" or give the tracks as lat/lon'
        )
    named = {k: getattr(mm, k) for k in ("lane_id", "is_intersection", "neighbours", *LINK_KEYS.values())}
    if mm.lane_type is not None:
        named["lane_type"] = mm.lane_type.column
    seen_props: set[str] = set()

    ids: list[str] = []
    lines: list[np.ndarray] = []
    types: list[int] = []
    inter: list[bool] = []
    links: dict[LinkKind, list[list[str]]] = {k: [] for k in LINK_KEYS}
    sideless: list[list[str]] = []
    type_table = mm.lane_type
    lane_codes = {t.name.lower(): int(t) for t in LaneType}
    lookup = {} if type_table is None else {k.strip().lower(): v for k, v in type_table.values.items()}
    for n, feat in enumerate(features):
        props = feat.get("properties") or {}
        seen_props.update(props)
        fid = props.get(mm.lane_id) if mm.lane_id else feat.get("id")
        where = f"{p} feature {n}" + (f" (id {fid!r})" if fid is not None else "")
        geom = feat.get("geometry") or {}
        gtype = geom.get("type")
        if gtype != "LineString":
            raise InputError(f"{where}: geometry is {gtype}, expected a LineString lane centre line")
        if fid is None:
            key = f"property {mm.lane_id!r}" if mm.lane_id else "an 'id' (or set [map] lane_id)"
            raise InputError(f"{where}: lane has no {key}")
        pts = _points(geom.get("coordinates") or [], where)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] not in (2, 3) or not np.isfinite(pts).all():
            raise InputError(f"{where}: a lane centre line needs at least 2 finite [x, y] or [x, y, z] points")
        if lonlat:
            lon, lat = pts[:, 0], pts[:, 1]
            if (np.abs(lat) > 90).any() or (np.abs(lon) > 180).any():
                k = int(np.flatnonzero((np.abs(lat) > 90) | (np.abs(lon) > 180))[0])
                raise InputError(
                    f"{where}: point {k} [{lon[k]:g}, {lat[k]:g}] is not [lon, lat] in degrees (the tracks are "
                    "lat/lon, so GeoJSON coordinates must be too; a file in projected metres needs x/y tracks)"
                )
            x, y = projection.to_xy(lat, lon)
            pts = np.column_stack([x, y, pts[:, 2]] if pts.shape[1] == 3 else [x, y])
        if (np.abs(pts[:, :2]) > COORD_BOUND).any():
            raise InputError(f"{where}: a point lies beyond +-{COORD_BOUND:g} m of the frame origin (wrong unit?)")
        ids.append(str(fid))
        lines.append(pts)
        if type_table is None:
            types.append(int(LaneType.VEHICLE))
        else:
            label = props.get(type_table.column)
            key = None if label is None else str(label).strip().lower()
            name = lookup.get(key) or (key if key in lane_codes else None)
            if name is None:
                name = type_table.default
                issues.count(f"lanes with unmapped type {label!r} -> {type_table.default}")
            types.append(lane_codes[name])
        inter.append(
            _flag(props.get(mm.is_intersection), f"{where} {mm.is_intersection!r}") if mm.is_intersection else False
        )
        for kind, key in LINK_KEYS.items():
            prop = getattr(mm, key)
            links[kind].append(_ids(props.get(prop), f"{where} {prop!r}") if prop else [])
        sideless.append(_ids(props.get(mm.neighbours), f"{where} {mm.neighbours!r}") if mm.neighbours else [])

    if features:
        for key, prop in named.items():
            if prop is not None and prop not in seen_props:
                have = ", ".join(sorted(seen_props)[:20]) or "none"
                raise ConfigError(
                    f"{mapping.path}: [map] {key} = {prop!r}, but no feature in {p} has that property "
                    f"(properties: {have})"
                )
    if len(set(ids)) != len(ids):
        seen: set[str] = set()
        dupes = [i for i in ids if i in seen or seen.add(i)]
        raise InputError(f"{p}: lane id {dupes[0]!r} is used by {ids.count(dupes[0])} features; ids must be unique")
    if mm.neighbours:
        _add_sided_neighbours(ids, lines, sideless, links, issues)
    used = {k: v for k, v in links.items() if getattr(mm, LINK_KEYS[k]) or (mm.neighbours and k in SIDES)}
    lanes = MapData.from_lanes(ids, lines, types, inter, links=used)
    dangling = int((lanes.lane_links["target"] < 0).sum())
    issues.count("lane links to ids not in the map (kept, target -1)", dangling)
    return lanes


def _add_sided_neighbours(
    ids: list[str],
    lines: list[np.ndarray],
    sideless: list[list[str]],
    links: dict[LinkKind, list[list[str]]],
    issues: ImportReport,
) -> None:
    """Sort side-less neighbour ids into left / right: the side of the neighbour's nearest point to
    the lane's middle, seen along the lane's direction there (one lane at a time; maps are small)."""
    index = {lane: i for i, lane in enumerate(ids)}
    unknown = 0
    for i, names in enumerate(sideless):
        if not names:
            continue
        line = lines[i][:, :2]
        mid = max(min(len(line) // 2, len(line) - 1), 1)
        a, b = line[mid - 1], line[mid]
        direction = b - a
        centre = (a + b) / 2
        for name in names:
            j = index.get(name)
            if j is None:
                unknown += 1
                continue
            other = lines[j][:, :2]
            near = other[np.argmin(np.hypot(*(other - centre).T))]
            d = near - centre
            cross = direction[0] * d[1] - direction[1] * d[0]
            side = LinkKind.LEFT_NEIGHBOUR if cross > 0 else LinkKind.RIGHT_NEIGHBOUR
            if name not in links[side][i]:
                links[side][i].append(name)
    issues.count("side-less neighbour ids not in the map (side unknown, not stored)", unknown)
