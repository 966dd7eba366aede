"""Schema v1: the code tables and the table/column layout of a scenario store.

A store is one zarr v3 group with one sub-group per table. Every table is a set of flat 1-D arrays of
equal length (one per column); tables link to each other through (start, count) ranges, so a scene is a
handful of contiguous slices. Strings are stored Arrow-style as a uint8 byte array plus int64 offsets.
docs/schema.md documents every column; this module is the executable version of that page.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from emp_data.errors import StoreError

SCHEMA_NAME = "emp-scenario"
SCHEMA_VERSION = "1.2"
SCHEMA_MAJOR = 1

# Root attributes every store carries (the writer refuses to create a store without them).
REQUIRED_ATTRS = ("frame", "hz", "history_steps", "future_steps", "source", "lineage")


class ObjectType(IntEnum):
    """Canonical object types; the first ten are AV2's, in AV2's order (the published code's codes)."""

    VEHICLE = 0
    PEDESTRIAN = 1
    MOTORCYCLIST = 2
    CYCLIST = 3
    BUS = 4
    STATIC = 5
    BACKGROUND = 6
    CONSTRUCTION = 7
    RIDERLESS_BICYCLE = 8
    UNKNOWN = 9
    TRUCK = 10  # fleet logs and simulators distinguish trucks; the model groups them with vehicles

    @classmethod
    def parse(cls, name: str) -> ObjectType:
        try:
            return cls[name.strip().upper()]
        except KeyError as err:
            known = ", ".join(t.name.lower() for t in cls)
            raise ValueError(f"unknown object type {name!r}; known types: {known}") from err


class TrackCategory(IntEnum):
    """AV2's track categories, in AV2's order."""

    FRAGMENT = 0
    UNSCORED = 1
    SCORED = 2
    FOCAL = 3


class LaneType(IntEnum):
    VEHICLE = 0
    BIKE = 1
    BUS = 2
    PEDESTRIAN = 3
    UNKNOWN = 4

    @classmethod
    def parse(cls, name: str) -> LaneType:
        try:
            return cls[name.strip().upper()]
        except KeyError as err:
            known = ", ".join(t.name.lower() for t in cls)
            raise ValueError(f"unknown lane type {name!r}; known types: {known}") from err


class LinkKind(IntEnum):
    """How a lane refers to another lane."""

    SUCCESSOR = 0
    PREDECESSOR = 1
    LEFT_NEIGHBOUR = 2
    RIGHT_NEIGHBOUR = 3


class PolygonKind(IntEnum):
    DRIVABLE_AREA = 0
    PEDESTRIAN_CROSSING = 1


class Frame:
    GLOBAL = "global"
    FOCAL = "focal"


def code_table(enum: type[IntEnum]) -> dict[str, int]:
    return {member.name.lower(): int(member.value) for member in enum}


CODE_TABLES: dict[str, dict[str, int]] = {
    "object_type": code_table(ObjectType),
    "track_category": code_table(TrackCategory),
    "lane_type": code_table(LaneType),
    "link_kind": code_table(LinkKind),
    "polygon_kind": code_table(PolygonKind),
}


@dataclass(frozen=True)
class Column:
    name: str
    dtype: str  # numpy dtype string, or "str" for Arrow-style strings
    unit: str = ""
    doc: str = ""

    @property
    def is_string(self) -> bool:
        return self.dtype == "str"


def _cols(*cols: Column) -> dict[str, Column]:
    return {c.name: c for c in cols}


# Columns a producer may leave out of its in-memory tables, with the column whose values stand in.
# (Added in 1.1; a transform that does not know a column keeps the default meaning.)
OPTIONAL_DEFAULTS: dict[tuple[str, str], str] = {("states", "motion_valid"): "valid"}

# Summary columns added in 1.2, absent from stores written before: read from such a store as NaN (stats
# then computes them from the states table instead).
ADDED_SUMMARIES: dict[tuple[str, str], str] = {
    ("scenes", "focal_displacement"): "1.2",
    ("scenes", "focal_heading_change"): "1.2",
}

# Table name -> columns. Order is the on-disk and Arrow order.
TABLES: dict[str, dict[str, Column]] = {
    "scenes": _cols(
        Column("scene_id", "str", doc="unique id of the scene (AV2 scenario id, log id + window, ...)"),
        Column("log_id", "str", doc="source log the scene was cut from"),
        Column("city", "str", doc="map / city name, '' when unknown"),
        Column("split", "str", doc="train / val / test / '' (free text)"),
        Column("start_time_ns", "int64", "ns", "timestamp of step 0"),
        Column("num_steps", "int32", doc="steps in the scene (history + future for scenarios)"),
        Column("current_step", "int32", doc="last observed step; -1 for un-windowed logs"),
        Column("focal_agent", "int32", doc="index of the focal agent within the scene's agents, or -1"),
        Column("has_future", "bool", doc="False for test splits: steps after current_step are not given"),
        Column("hz", "float32", "1/s", "sampling rate"),
        Column("origin_x", "float64", "m", "global x of the scene frame's origin"),
        Column("origin_y", "float64", "m", "global y of the scene frame's origin"),
        Column("origin_heading", "float64", "rad", "global heading of the scene frame's +x axis"),
        Column("agent_start", "int64", doc="first row in agents"),
        Column("agent_count", "int32", doc="rows in agents"),
        Column("step_start", "int64", doc="first row in timestamps (one row per step)"),
        Column("lane_start", "int64", doc="first row in lanes (several scenes may share a map)"),
        Column("lane_count", "int32", doc="rows in lanes"),
        Column("polygon_start", "int64", doc="first row in polygons"),
        Column("polygon_count", "int32", doc="rows in polygons"),
        Column("focal_displacement", "float32", "m",
               "summary: focal agent's first-to-last valid state distance; 0 with no valid state, NaN without a focal"),
        Column("focal_heading_change", "float32", "rad",
               "summary: |wrapped heading change| over the same states, in [0, pi]; NaN without a focal"),
    ),
    "timestamps": _cols(Column("timestamp_ns", "int64", "ns", "exact source timestamp of each step")),
    "agents": _cols(
        Column("track_id", "str", doc="source track id"),
        Column("object_type", "int8", doc="ObjectType code"),
        Column("category", "int8", doc="TrackCategory code"),
        Column("first_step", "int32", doc="scene step of the agent's first state row"),
        Column("step_count", "int32", doc="state rows of the agent: a dense run of steps"),
        Column("state_start", "int64", doc="first row in states"),
        Column("valid_steps", "int32", doc="summary: valid states"),
        Column("mean_speed", "float32", "m/s", "summary: mean speed over valid states"),
        Column("max_speed", "float32", "m/s", "summary: max speed over valid states"),
        Column("path_length", "float32", "m", "summary: length of the path through valid states"),
        Column("length", "float32", "m", "object length, NaN when the source has none"),
        Column("width", "float32", "m", "object width, NaN when the source has none"),
    ),
    "states": _cols(
        Column("x", "float64", "m", "position in the store's frame"),
        Column("y", "float64", "m", "position in the store's frame"),
        Column("heading", "float32", "rad", "in [-pi, pi], 0 = +x, counter-clockwise"),
        Column("vx", "float32", "m/s"),
        Column("vy", "float32", "m/s"),
        Column("valid", "bool", doc="False: the step is missing; its other columns are 0"),
        Column(
            "motion_valid",
            "bool",
            doc="heading and velocity are measured or derived; False where they could not be derived (then 0)",
        ),
    ),
    "lanes": _cols(
        Column("lane_id", "str", doc="source lane id"),
        Column("lane_type", "int8", doc="LaneType code"),
        Column("is_intersection", "bool"),
        Column("centerline_start", "int64", doc="first row in lane_points of the centre line"),
        Column("centerline_count", "int32"),
        Column("left_start", "int64", doc="first row in lane_points of the left boundary"),
        Column("left_count", "int32", doc="0 when the source has no boundaries"),
        Column("right_start", "int64"),
        Column("right_count", "int32"),
        Column("link_start", "int64", doc="first row in lane_links"),
        Column("link_count", "int32"),
    ),
    "lane_points": _cols(
        Column("x", "float64", "m"),
        Column("y", "float64", "m"),
        Column("z", "float32", "m", "0 when the source has no height"),
    ),
    "lane_links": _cols(
        Column("kind", "int8", doc="LinkKind code"),
        Column("target_id", "str", doc="lane id the link names (kept even when dangling)"),
        Column("target", "int32", doc="index of the target within the scene's lanes, -1 if dangling"),
    ),
    "polygons": _cols(
        Column("polygon_id", "str"),
        Column("kind", "int8", doc="PolygonKind code"),
        Column("point_start", "int64", doc="first row in polygon_points"),
        Column("point_count", "int32"),
    ),
    "polygon_points": _cols(
        Column("x", "float64", "m"),
        Column("y", "float64", "m"),
        Column("z", "float32", "m"),
    ),
}

# Elements per chunk for each table, close to one AV2 scene's rows (~6k states, ~4k points): a random
# scene then decodes about one chunk per column and little it does not use. Agents are the exception:
# their columns are 1-8 bytes, so 256 rows (one scene) made 1 kB chunks whose per-chunk cost dominated
# full-column scans (`emp stats`); 2048 rows (16 kB at most) decode in microseconds when a scene needs them.
CHUNK_ELEMENTS: dict[str, int] = {
    "scenes": 4096,
    "timestamps": 1024,
    "agents": 2048,
    "states": 8192,
    "lanes": 256,
    "lane_points": 4096,
    "lane_links": 512,
    "polygons": 256,
    "polygon_points": 4096,
}
CHUNKS_PER_SHARD = 64


def numpy_dtype(column: Column) -> np.dtype:
    if column.is_string:
        raise TypeError(f"{column.name} is a string column")
    return np.dtype(column.dtype)


def check_schema_version(attrs: dict, where: str) -> None:
    """Refuse stores of another schema or of a newer major version, with a clear message."""
    name = attrs.get("schema")
    if name != SCHEMA_NAME:
        raise StoreError(f"{where}: not an EMP scenario store (schema attribute is {name!r})")
    version = str(attrs.get("schema_version", ""))
    try:
        major = int(version.split(".")[0])
    except ValueError as err:
        raise StoreError(f"{where}: unreadable schema_version {version!r}") from err
    if major > SCHEMA_MAJOR:
        raise StoreError(
            f"{where}: store has schema version {version}, newer than this toolkit's {SCHEMA_VERSION}; "
            "upgrade emp-toolkit to read it"
        )
