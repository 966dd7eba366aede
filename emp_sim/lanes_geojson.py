"""Lane centre lines of a SUMO network as a GeoJSON FeatureCollection (the map `emp import logs` reads).

Every lane of a normal edge, every internal junction lane and every pedestrian crossing becomes one
LineString feature in network coordinates (metres, the same frame as the FCD positions). Links follow
SUMO's connections: a lane's successor is the internal lane that crosses the junction (`via`), or the
next lane directly when the network has no internal lanes; predecessors are the inverse. Walking areas
are polygons, not centre lines, so they are left out; their count and the links that pointed into them
are reported in the summary (never dropped silently).
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Our lane `type` labels -> canonical LaneType names (emp_data.schema.LaneType), the [map] values table.
LANE_TYPE_VALUES: dict[str, str] = {
    "road": "vehicle",
    "service": "vehicle",
    "busway": "bus",
    "cycleway": "bike",
    "shared_path": "bike",
    "sidewalk": "pedestrian",
    "crossing": "pedestrian",
    "rail": "unknown",
    "other": "unknown",
}

_PEDESTRIAN = {"pedestrian", "wheelchair"}
_RAIL = {
    "tram",
    "rail",
    "rail_urban",
    "rail_electric",
    "rail_fast",
    "rail_slow",
    "cityrail",
    "lightrail",
    "subway",
    "cable_car",
}


def lane_type(function: str, allowed: set[str]) -> str:
    """A lane's kind from its edge function and the vehicle classes it allows."""
    if function == "crossing":
        return "crossing"
    if "passenger" in allowed:
        return "road"
    if not allowed:
        return "other"
    if allowed <= _PEDESTRIAN:
        return "sidewalk"
    if "bicycle" in allowed:
        return "shared_path" if "pedestrian" in allowed else "cycleway"
    if "bus" in allowed:
        return "busway"
    if allowed <= _RAIL:
        return "rail"
    if allowed & {"delivery", "taxi", "emergency", "authority", "private", "truck"}:
        return "service"  # access-restricted road (pedestrian zone with deliveries, taxi lane, ...)
    return "other"


@dataclass
class LaneSummary:
    lanes: int = 0
    by_type: dict[str, int] = field(default_factory=dict)
    in_junction: int = 0
    walkingareas_omitted: int = 0
    links_to_omitted: int = 0
    bbox: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    split: dict | None = None  # lane splitting's counts (None: not split)


def lane_features(net: Any) -> tuple[list[dict], LaneSummary]:
    """GeoJSON features (in the network's file order) and what was written or left out."""
    lanes = []
    omitted: set[str] = set()
    for edge in net.getEdges(withInternal=True):
        function = edge.getFunction()
        for lane in edge.getLanes():
            (omitted.add(lane.getID()) if function == "walkingarea" else lanes.append(lane))
    kept = {lane.getID() for lane in lanes}

    successors: dict[str, list[str]] = {}
    predecessors: dict[str, list[str]] = {lane_id: [] for lane_id in kept}
    dangling = 0
    for lane in lanes:
        nxt: list[str] = []
        for conn in lane.getOutgoing():
            target = conn.getViaLaneID() or conn.getToLane().getID()
            if target in omitted:
                dangling += 1
            elif target in kept and target not in nxt:
                nxt.append(target)
        successors[lane.getID()] = nxt
        for target in nxt:
            predecessors[target].append(lane.getID())

    features = []
    summary = LaneSummary(walkingareas_omitted=len(omitted), links_to_omitted=dangling)
    types: Counter[str] = Counter()
    xmin = ymin = float("inf")
    xmax = ymax = float("-inf")
    for lane in lanes:
        edge = lane.getEdge()
        function = edge.getFunction()
        siblings = edge.getLanes()  # SUMO lane index 0 is the rightmost lane
        index = lane.getIndex()
        right = siblings[index - 1].getID() if index > 0 else None
        left = siblings[index + 1].getID() if index + 1 < len(siblings) else None
        kind = lane_type(function, set(lane.getPermissions()))
        in_junction = function in ("internal", "crossing")
        coords = [[round(float(x), 2), round(float(y), 2)] for x, y, *_ in lane.getShape()]
        if len(coords) == 1:  # a LineString needs two positions; SUMO writes one only for zero-length lanes
            coords.append(list(coords[0]))
        xs = [c[0] for c in coords]
        ys = [c[1] for c in coords]
        xmin, xmax = min(xmin, *xs), max(xmax, *xs)
        ymin, ymax = min(ymin, *ys), max(ymax, *ys)
        types[kind] += 1
        summary.in_junction += in_junction
        features.append(
            {
                "type": "Feature",
                "geometry": {"type": "LineString", "coordinates": coords},
                "properties": {
                    "id": lane.getID(),
                    "type": kind,
                    "edge": edge.getID(),
                    "next": successors[lane.getID()],
                    "prev": predecessors[lane.getID()],
                    "neighbours": [n for n in (left, right) if n is not None],
                    "left": left,
                    "right": right,
                    "in_junction": in_junction,
                    "speed_limit": round(float(lane.getSpeed()), 2),
                    "width": round(float(lane.getWidth()), 2),
                },
            }
        )
    summary.lanes = len(features)
    summary.by_type = dict(sorted(types.items()))
    if features:
        summary.bbox = (xmin, ymin, xmax, ymax)
    return features, summary


def write_lanes_geojson(net: Any, path: Path, name: str, max_lane_length: float | None = None) -> LaneSummary:
    """Write lanes.geojson, one feature per line (diffable, and still one JSON document); lanes longer
    than `max_lane_length` are cut into pieces (emp_sim/lane_split.py)."""
    features, summary = lane_features(net)
    if max_lane_length is not None:
        from emp_sim.lane_split import split_lane_features

        features, report = split_lane_features(features, max_lane_length)
        summary.lanes = len(features)
        summary.split = {"max_lane_length": max_lane_length, **report.as_dict()}
    with open(path, "w", encoding="utf-8") as f:
        f.write('{"type":"FeatureCollection","name":' + json.dumps(name) + ",")
        # GeoJSON's default CRS is WGS84; ours is the SUMO network's local metric frame, so say it.
        f.write('"crs_note":"local metric frame of the SUMO network (m), same as tracks x/y",')
        f.write('"features":[\n')
        f.write(",\n".join(json.dumps(feat, separators=(",", ":")) for feat in features))
        f.write("\n]}\n")
    return summary
