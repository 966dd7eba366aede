"""The mapping file of `emp import logs`: which of the user's columns hold what, in which units.

A mapping is TOML (see docs/adapters.md, "Fleet logs"). It is parsed into frozen dataclasses here, and
every mistake (an unknown key, a wrong type, a unit this toolkit does not know, a type label that is not
canonical) is a `ConfigError` naming the file, the section and the key, so a typo never silently turns
into a default.
"""

from __future__ import annotations

import difflib
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from emp_data.errors import ConfigError
from emp_data.schema import LaneType, ObjectType

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

NS_PER_UNIT = {"s": 1_000_000_000, "ms": 1_000_000, "us": 1_000, "ns": 1}
TIME_UNITS = (*NS_PER_UNIT, "datetime")
METRES_PER_UNIT = {"m": 1.0, "cm": 0.01, "mm": 0.001, "km": 1000.0, "ft": 0.3048}
MPS_PER_UNIT = {"m/s": 1.0, "km/h": 1 / 3.6, "mph": 0.44704, "kn": 1852 / 3600}
ANGLE_UNITS = ("rad", "deg")
HEADING_CONVENTIONS = ("enu", "compass")
MAP_COORDINATES = ("metres", "lonlat")
SPEC_FIELDS = ("timestamp", "x", "y", "z", "heading", "speed", "vx", "vy", "object_type", "length", "width")
MAP_PROPERTY_KEYS = (
    "lane_id",
    "successors",
    "predecessors",
    "left_neighbours",
    "right_neighbours",
    "neighbours",
    "is_intersection",
)


@dataclass(frozen=True)
class TimeSpec:
    column: str
    unit: str = "s"  # s / ms / us / ns, or "datetime" (a datetime column or strings to parse)
    format: str | None = None  # strptime format for datetime strings; None: ISO 8601 inferred


@dataclass(frozen=True)
class LengthSpec:
    column: str
    unit: str = "m"

    @property
    def scale(self) -> float:
        return METRES_PER_UNIT[self.unit]


@dataclass(frozen=True)
class HeadingSpec:
    column: str
    unit: str = "rad"
    convention: str = "enu"  # enu: 0 = east, counter-clockwise; compass: 0 = north, clockwise


@dataclass(frozen=True)
class SpeedSpec:
    column: str
    unit: str = "m/s"

    @property
    def scale(self) -> float:
        return MPS_PER_UNIT[self.unit]


@dataclass(frozen=True)
class ValueTable:
    """A column (or GeoJSON property) of labels and how they map to canonical code names."""

    column: str
    values: dict[str, str] = field(default_factory=dict)  # user label -> canonical name
    default: str = "unknown"  # what labels outside `values` become (and are counted)


@dataclass(frozen=True)
class TracksMapping:
    timestamp: TimeSpec
    track_id: str
    x: LengthSpec | None = None
    y: LengthSpec | None = None
    lat: str | None = None
    lon: str | None = None
    log_id: str | None = None  # None: one log per file, named by the file's stem
    z: LengthSpec | None = None
    heading: HeadingSpec | None = None
    speed: SpeedSpec | None = None
    vx: SpeedSpec | None = None
    vy: SpeedSpec | None = None
    object_type: ValueTable | None = None
    length: LengthSpec | None = None
    width: LengthSpec | None = None

    @property
    def geographic(self) -> bool:
        return self.lat is not None

    def source_columns(self) -> dict[str, str]:
        """Target field -> the user's column, for every field the mapping names."""
        out: dict[str, str] = {}
        for name in ("log_id", "track_id", "lat", "lon"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value
        for name in SPEC_FIELDS:
            spec = getattr(self, name)
            if spec is not None:
                out[name] = spec.column
        return out


@dataclass(frozen=True)
class MapMapping:
    format: str = "geojson"
    lane_id: str | None = None  # None: the feature's own "id"
    lane_type: ValueTable | None = None  # None: every lane is a vehicle lane
    successors: str | None = None
    predecessors: str | None = None
    left_neighbours: str | None = None
    right_neighbours: str | None = None
    neighbours: str | None = None  # neighbours without a side: left / right found from the geometry
    is_intersection: str | None = None
    coordinates: str | None = None  # None: like the tracks (lonlat when they are lat/lon)


@dataclass(frozen=True)
class ResampleConfig:
    hz: float = 10.0
    max_gap: float = 0.5  # seconds; no interpolation across a longer gap between two input rows
    heading_min_speed: float = 0.5  # m/s; slower, a heading derived from motion keeps its last value


@dataclass(frozen=True)
class ChecksConfig:
    max_speed: float = 100.0  # m/s between consecutive rows of a track; faster is a jump
    max_abs_coordinate: float = 1.0e7  # metres from the frame origin; farther is absurd


@dataclass(frozen=True)
class ProjectionConfig:
    origin: tuple[float, float] | None = None  # (lat, lon) of the local frame; None: data centre
    crs: str | None = None  # any metric pyproj CRS instead of the local transverse Mercator


@dataclass(frozen=True)
class SceneConfig:
    city: str = ""
    split: str = ""


@dataclass(frozen=True)
class Mapping:
    tracks: TracksMapping
    map: MapMapping = field(default_factory=MapMapping)
    resample: ResampleConfig = field(default_factory=ResampleConfig)
    checks: ChecksConfig = field(default_factory=ChecksConfig)
    projection: ProjectionConfig = field(default_factory=ProjectionConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    path: str = "<mapping>"

    def to_dict(self) -> dict[str, Any]:
        """Plain data (for the store's lineage config)."""
        out = asdict(self)
        out.pop("path")
        return out


# ----------------------------------------------------------------------------------------------------
# Parsing with precise errors


class _Section:
    """One TOML table being read: every key must be consumed, and types are checked as they are."""

    def __init__(self, path: str, name: str, data: Any):
        self.path, self.name = path, name
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: [{name}] must be a table, got {_type_name(data)}")
        self.data = dict(data)
        self.known: list[str] = []

    def where(self, key: str) -> str:
        return f"{self.path}: [{self.name}] {key}"

    def take(self, key: str, kinds: tuple[type, ...], default: Any = None, what: str = "") -> Any:
        self.known.append(key)
        if key not in self.data:
            return default
        value = self.data.pop(key)
        # bool is an int in Python; a number key must not accept true/false
        if isinstance(value, bool) and bool not in kinds:
            ok = False
        else:
            ok = isinstance(value, kinds)
        if not ok:
            want = what or " or ".join(_kind_name(k) for k in kinds)
            raise ConfigError(f"{self.where(key)} must be {want}, got {_type_name(value)} {value!r}")
        return value

    def number(self, key: str, default: float, positive: bool = True) -> float:
        value = float(self.take(key, (int, float), default))
        if not math.isfinite(value) or (positive and value <= 0):
            raise ConfigError(f"{self.where(key)} must be a positive number, got {value!r}")
        return value

    def choice(self, key: str, choices: tuple[str, ...] | list[str], default: str | None) -> str | None:
        value = self.take(key, (str,), default)
        if value is not None and value not in choices:
            raise ConfigError(
                f"{self.where(key)}: unknown {key} {value!r}; known: {', '.join(choices)}"
                + _did_you_mean(value, choices)
            )
        return value

    def finish(self) -> None:
        if self.data:
            key = next(iter(self.data))
            raise ConfigError(
                f"{self.where(key)}: unknown key; known keys: {', '.join(self.known)}" + _did_you_mean(key, self.known)
            )


def _did_you_mean(word: str, choices) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _kind_name(kind: type) -> str:
    names = {str: "a string", int: "an integer", float: "a number", dict: "a table", list: "a list"}
    return names.get(kind, kind.__name__)


def _type_name(value: Any) -> str:
    return {str: "string", int: "integer", float: "number", dict: "table", list: "list", bool: "boolean"}.get(
        type(value), type(value).__name__
    )


def _column_spec(sec: _Section, key: str, units: tuple[str, ...] | list[str], default_unit: str, extra=()):
    """`key = "col"` or `key = { column = "col", unit = ..., <extra> }` -> (column, unit, extras) or None."""
    value = sec.take(key, (str, dict), what="a column name or a table { column = ..., unit = ... }")
    if value is None:
        return None
    if isinstance(value, str):
        return value, default_unit, {}
    sub = _Section(sec.path, f"{sec.name}.{key}", value)
    column = sub.take("column", (str,))
    if column is None:
        raise ConfigError(f"{sec.where(key)}: missing 'column' (the name of your column)")
    unit = sub.choice("unit", units, default_unit)
    extras = {name: taker(sub) for name, taker in extra}
    sub.finish()
    return column, unit, extras


def _value_table(sec: _Section, key: str, canonical, column_key: str) -> ValueTable | None:
    what = f"a {column_key} name or a table {{ {column_key} = ..., values = ... }}"
    value = sec.take(key, (str, dict), what=what)
    if value is None:
        return None
    if isinstance(value, str):
        return ValueTable(column=value)
    sub = _Section(sec.path, f"{sec.name}.{key}", value)
    column = sub.take(column_key, (str,))
    if column is None:
        raise ConfigError(f"{sec.where(key)}: missing {column_key!r}")
    raw = sub.take("values", (dict,), {})
    default = sub.take("default", (str,), "unknown")
    sub.finish()
    known = [t.name.lower() for t in canonical]
    values: dict[str, str] = {}
    for label, target in {**raw, "<default>": default}.items():
        if not isinstance(target, str):
            got = _type_name(target)
            raise ConfigError(f"{sec.where(key)}: value for {label!r} must be a string, got {got}")
        name = target.strip().lower()
        if name not in known:
            raise ConfigError(
                f"{sec.where(key)}: {label!r} maps to {target!r}, which is not a known type; known: "
                + ", ".join(known)
                + _did_you_mean(name, known)
            )
        if label != "<default>":
            values[str(label)] = name
    return ValueTable(column=column, values=values, default=default.strip().lower())


def _tracks(path: str, data: Any) -> TracksMapping:
    sec = _Section(path, "tracks", data)
    log_id = sec.take("log_id", (str,))
    track_id = sec.take("track_id", (str,))
    ts = _column_spec(sec, "timestamp", TIME_UNITS, "s", extra=[("format", lambda s: s.take("format", (str,)))])
    lengths = list(METRES_PER_UNIT)
    specs = {k: _column_spec(sec, k, lengths, "m") for k in ("x", "y", "z", "length", "width")}
    lat = sec.take("lat", (str,))
    lon = sec.take("lon", (str,))
    heading = _column_spec(
        sec,
        "heading",
        ANGLE_UNITS,
        "rad",
        extra=[("convention", lambda s: s.choice("convention", HEADING_CONVENTIONS, "enu"))],
    )
    speeds = {k: _column_spec(sec, k, list(MPS_PER_UNIT), "m/s") for k in ("speed", "vx", "vy")}
    object_type = _value_table(sec, "object_type", ObjectType, "column")
    sec.finish()

    if ts is None:
        raise ConfigError(f"{path}: [tracks] timestamp is required (the column with each row's time)")
    if track_id is None:
        raise ConfigError(f"{path}: [tracks] track_id is required (the column naming each object)")
    has_xy = specs["x"] is not None or specs["y"] is not None
    has_ll = lat is not None or lon is not None
    if has_xy and has_ll:
        raise ConfigError(f"{path}: [tracks] give either x/y (metres) or lat/lon (degrees), not both")
    if has_xy and (specs["x"] is None or specs["y"] is None):
        raise ConfigError(f"{path}: [tracks] x and y must both be given")
    if has_ll and (lat is None or lon is None):
        raise ConfigError(f"{path}: [tracks] lat and lon must both be given")
    if not has_xy and not has_ll:
        raise ConfigError(f"{path}: [tracks] positions are required: x and y (metres) or lat and lon (degrees)")
    if (speeds["vx"] is None) != (speeds["vy"] is None):
        raise ConfigError(f"{path}: [tracks] vx and vy must both be given")
    if speeds["speed"] is not None and speeds["vx"] is not None:
        raise ConfigError(f"{path}: [tracks] give either speed or vx/vy, not both")

    def length(k: str) -> LengthSpec | None:
        return None if specs[k] is None else LengthSpec(specs[k][0], specs[k][1])

    def speed(k: str) -> SpeedSpec | None:
        return None if speeds[k] is None else SpeedSpec(speeds[k][0], speeds[k][1])

    return TracksMapping(
        timestamp=TimeSpec(ts[0], ts[1], ts[2].get("format")),
        track_id=track_id,
        x=length("x"),
        y=length("y"),
        lat=lat,
        lon=lon,
        log_id=log_id,
        z=length("z"),
        heading=None if heading is None else HeadingSpec(heading[0], heading[1], heading[2].get("convention", "enu")),
        speed=speed("speed"),
        vx=speed("vx"),
        vy=speed("vy"),
        object_type=object_type,
        length=length("length"),
        width=length("width"),
    )


def _map(path: str, data: Any) -> MapMapping:
    sec = _Section(path, "map", data)
    fmt = sec.choice("format", ("geojson",), "geojson")
    names = {k: sec.take(k, (str,)) for k in MAP_PROPERTY_KEYS}
    lane_type = _value_table(sec, "lane_type", LaneType, "property")
    coordinates = sec.choice("coordinates", MAP_COORDINATES, None)
    sec.finish()
    return MapMapping(format=fmt, lane_type=lane_type, coordinates=coordinates, **names)


def _resample(path: str, data: Any) -> ResampleConfig:
    sec = _Section(path, "resample", data)
    d = ResampleConfig()
    out = ResampleConfig(
        hz=sec.number("hz", d.hz),
        max_gap=sec.number("max_gap", d.max_gap),
        heading_min_speed=sec.number("heading_min_speed", d.heading_min_speed),
    )
    sec.finish()
    return out


def _checks(path: str, data: Any) -> ChecksConfig:
    sec = _Section(path, "checks", data)
    d = ChecksConfig()
    out = ChecksConfig(
        max_speed=sec.number("max_speed", d.max_speed),
        max_abs_coordinate=sec.number("max_abs_coordinate", d.max_abs_coordinate),
    )
    sec.finish()
    return out


def _projection(path: str, data: Any) -> ProjectionConfig:
    sec = _Section(path, "projection", data)
    origin = sec.take("origin", (list,), what="a list [lat, lon]")
    crs = sec.take("crs", (str,))
    sec.finish()
    if origin is not None:
        numbers = all(isinstance(v, int | float) and not isinstance(v, bool) for v in origin)
        if len(origin) != 2 or not numbers:
            raise ConfigError(f"{sec.where('origin')} must be [lat, lon] in degrees, got {origin!r}")
        lat, lon = float(origin[0]), float(origin[1])
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise ConfigError(f"{sec.where('origin')}: [lat, lon] = {origin!r} is outside the globe")
        origin = (lat, lon)
    if origin is not None and crs is not None:
        raise ConfigError(f"{path}: [projection] give either origin or crs, not both")
    return ProjectionConfig(origin=origin, crs=crs)


def _scene(path: str, data: Any) -> SceneConfig:
    sec = _Section(path, "scene", data)
    out = SceneConfig(city=sec.take("city", (str,), ""), split=sec.take("split", (str,), ""))
    sec.finish()
    return out


SECTIONS = {
    "tracks": _tracks,
    "map": _map,
    "resample": _resample,
    "checks": _checks,
    "projection": _projection,
    "scene": _scene,
}


def _refuse_shared_columns(mapping: Mapping) -> None:
    """One column read as two fields (`lon = "lat"`) is a typo, never a mapping: refuse it, naming both."""
    first: dict[str, str] = {}
    for target, column in mapping.tracks.source_columns().items():
        if column in first:
            raise ConfigError(
                f"{mapping.path}: [tracks] {first[column]} and {target} both read column {column!r}; "
                "each field needs its own column"
            )
        first[column] = target


def parse_mapping(data: dict[str, Any], path: str = "<mapping>") -> Mapping:
    """Validate a parsed TOML document and build the `Mapping`."""
    for key in data:
        if key not in SECTIONS:
            raise ConfigError(
                f"{path}: unknown section [{key}]; known sections: {', '.join(SECTIONS)}" + _did_you_mean(key, SECTIONS)
            )
    if "tracks" not in data:
        raise ConfigError(f"{path}: a [tracks] section is required")
    parts = {name: fn(path, data[name]) for name, fn in SECTIONS.items() if name in data}
    mapping = Mapping(path=path, **parts)
    _refuse_shared_columns(mapping)
    if mapping.projection.origin is not None or mapping.projection.crs is not None:
        if not mapping.tracks.geographic:
            raise ConfigError(f"{path}: [projection] only applies to lat/lon positions; [tracks] uses x/y")
    return mapping


def load_mapping(path: str | Path) -> Mapping:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ConfigError(f"{p}: mapping file not found") from err
    except OSError as err:
        raise ConfigError(f"{p}: cannot read the mapping file ({err.strerror})") from err
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML ({err})") from err
    return parse_mapping(data, str(p))
