"""Lane splitting for `emp simulate`'s lanes.geojson: SUMO's long lanes cut into pieces before they are
written, with every feature property kept (emp_data.transforms.lanes does the cutting and re-chaining).

A piece's feature has its lane's properties, its own id (`<lane id>#<j>`), `source_id` (the SUMO lane it
was cut from), its part of the centre line, and links re-chained through the pieces: `next` / `prev`
lists, `left` / `right` one id (or a list when a neighbour's pieces overlap it twice, or null), and
`neighbours` the two sides together.
"""

from __future__ import annotations

import numpy as np

from emp_data.scene import MapData
from emp_data.schema import LinkKind
from emp_data.transforms.lanes import LaneSplitReport, links_by_kind, split_map_with_source

_LINKS = {LinkKind.SUCCESSOR: "next", LinkKind.PREDECESSOR: "prev", LinkKind.LEFT_NEIGHBOUR: "left",
          LinkKind.RIGHT_NEIGHBOUR: "right"}


def _as_list(value) -> list[str]:
    if value is None:
        return []
    return [str(v) for v in value] if isinstance(value, list) else [str(value)]


def split_lane_features(features: list[dict], max_lane_length: float) -> tuple[list[dict], LaneSplitReport]:
    """The features with every lane longer than `max_lane_length` cut into pieces, and the counts."""
    report = LaneSplitReport()
    props = [f["properties"] for f in features]
    m = MapData.from_lanes(
        [p["id"] for p in props],
        [np.asarray(f["geometry"]["coordinates"], dtype=np.float64) for f in features],
        np.zeros(len(features), dtype=np.int8),  # the schema's type is not needed: properties are copied
        [bool(p.get("in_junction")) for p in props],
        links={kind: [_as_list(p.get(key)) for p in props] for kind, key in _LINKS.items()},
    )
    split, source = split_map_with_source(m, max_lane_length, report)
    if split is m:
        return features, report
    new_links = links_by_kind(split)
    out = []
    for i in range(split.num_lanes):
        p = dict(props[source[i]])
        p["id"] = str(split.lanes["lane_id"][i])
        p["source_id"] = props[source[i]]["id"]
        p["next"] = new_links[LinkKind.SUCCESSOR][i]
        p["prev"] = new_links[LinkKind.PREDECESSOR][i]
        sides = {key: new_links[kind][i] for kind, key in _LINKS.items() if key in ("left", "right")}
        for key, ids in sides.items():
            p[key] = None if not ids else ids[0] if len(ids) == 1 else ids
        p["neighbours"] = sides["left"] + sides["right"]
        coords = [[round(float(x), 2), round(float(y), 2)] for x, y in split.polyline(i)]
        out.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords}, "properties": p})
    return out, report
