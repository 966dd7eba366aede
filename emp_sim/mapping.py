"""mapping.toml for a simulated fleet log, in the format `emp import logs --mapping` reads (issue 4).

Written by hand (the standard library reads TOML but does not write it); the values are our own column
names and labels, and every string goes through json.dumps, whose escapes are valid TOML basic strings.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(name: str) -> str:
    return name if _BARE_KEY.match(name) else json.dumps(name)


def _inline(values: dict[str, str]) -> str:
    return "{ " + ", ".join(f"{_key(k)} = {json.dumps(v)}" for k, v in values.items()) + " }"


def mapping_text(hz: float, class_values: dict[str, str], lane_type_values: dict[str, str]) -> str:
    max_gap = round(max(0.5, 2.5 / hz), 3)  # a gap of more than ~2 steps is a real gap, not jitter
    return f"""\
# Mapping of an `emp simulate` fleet log (SUMO FCD) onto the EMP schema.
# Import it with:
#   emp import logs --tracks tracks.parquet --mapping mapping.toml --map lanes.geojson --out STORE

[tracks]
log_id      = "log"
timestamp   = {{ column = "t_ms", unit = "ms" }}
track_id    = "object_id"
x           = "x"
y           = "y"
heading     = {{ column = "angle", unit = "deg", convention = "compass" }}
speed       = {{ column = "speed", unit = "m/s" }}
object_type = {{ column = "class", values = {_inline(class_values)} }}
length      = "length"
width       = "width"

[map]
format          = "geojson"
lane_id         = "id"
successors      = "next"
predecessors    = "prev"
left_neighbours  = "left"    # SUMO knows the side; the side-less list is in "neighbours" too
right_neighbours = "right"
is_intersection = "in_junction"
lane_type       = {{ property = "type", values = {_inline(lane_type_values)} }}

[resample]
hz      = {hz:g}
max_gap = {max_gap:g}   # seconds
"""


def write_mapping(path: Path, hz: float, class_values: dict[str, str], lane_type_values: dict[str, str]) -> None:
    path.write_text(mapping_text(hz, class_values, lane_type_values), encoding="utf-8")
