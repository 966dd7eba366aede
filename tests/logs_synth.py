"""A realistic generated fleet log with known motion, and writers for it in several formats and units.

Objects drive circular arcs with constant acceleration (pedestrians walk slowly, lorries are long), start
and stop at different times, some have a gap in their track, and labels include one the mapping does not
know. Rows are at 20 Hz on round times, so on a 10 Hz grid every step is an input row and the expected
scene is known exactly: `truth_at_grid` gives it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import polars as pl

T0_MS = 1_700_000_000_000  # a round epoch time in ms (multiple of 100 ms)
LABELS = {"car": 0.45, "lorry": 0.15, "cyclist": 0.15, "walker": 0.15, "tram": 0.10}
VALUES = '{ car = "vehicle", lorry = "truck", cyclist = "cyclist", walker = "pedestrian" }'
SIZE = {"car": (4.5, 1.8), "lorry": (12.0, 2.5), "cyclist": (1.8, 0.6), "walker": (0.5, 0.5), "tram": (30.0, 2.6)}

# The smallest mapping that works: the required columns only (log, time in ms, track, x, y).
MINIMAL_MAPPING = """
[tracks]
log_id = "trip"
timestamp = { column = "t", unit = "ms" }
track_id = "obj"
x = "px"
y = "py"
"""

MAPPING_PARQUET = """
[tracks]
log_id      = "trip"
timestamp   = { column = "t", unit = "ms" }
track_id    = "obj_id"
x           = "px"
y           = "py"
heading     = { column = "yaw", unit = "deg", convention = "compass" }
speed       = { column = "v", unit = "km/h" }
object_type = { column = "class", values = @VALUES@ }
length      = "len"
width       = "wid"

[resample]
hz      = 10
max_gap = 0.5
"""


def fleet_log(seed: int = 0, n_logs: int = 3, n_tracks: int = 14, duration_s: float = 12.0) -> pl.DataFrame:
    """Canonical rows (SI units, ENU heading): log, t_ms, track, x, y, heading, speed, vx, vy, label, length,
    width; in (log, track, t) order."""
    rng = np.random.default_rng(seed)
    frames = []
    n_total = int(duration_s * 20)
    for log in range(n_logs):
        for k in range(n_tracks):
            label = str(rng.choice(list(LABELS), p=list(LABELS.values())))
            first = int(rng.integers(0, n_total // 2))
            count = int(rng.integers(8, n_total - first))
            step = np.arange(first, first + count)
            if k % 4 == 1 and count > 60:  # a 1.2 s hole in the track (max_gap is 0.5 s)
                hole = first + count // 2
                step = step[(step < hole) | (step >= hole + 24)]
            tau = (step - first) / 20.0
            slow = label == "walker"
            v0 = rng.uniform(0.8, 1.8) if slow else rng.uniform(3.0, 16.0)
            acc = rng.uniform(-0.05, 0.05) if slow else rng.uniform(-0.4, 0.6)
            curv = rng.uniform(-0.03, 0.03)
            h0 = rng.uniform(-math.pi, math.pi)
            x0, y0 = rng.uniform(-300, 300, 2)
            s = v0 * tau + 0.5 * acc * tau**2
            h = h0 + curv * s
            x = x0 + (np.sin(h) - math.sin(h0)) / curv
            y = y0 - (np.cos(h) - math.cos(h0)) / curv
            v = v0 + acc * tau
            length, width = SIZE[label]
            frames.append(
                pl.DataFrame(
                    {
                        "log": f"trip-{seed}-{log}",
                        "t_ms": T0_MS + log * 3_600_000 + step * 50,
                        "track": f"{log}{k:03d}",  # leading zeros must survive every format
                        "x": x,
                        "y": y,
                        "heading": np.angle(np.exp(1j * h)),
                        "speed": v,
                        "vx": v * np.cos(h),
                        "vy": v * np.sin(h),
                        "label": label,
                        "length": length,
                        "width": width,
                    }
                )
            )
    return pl.concat(frames)


def shuffled(df: pl.DataFrame, seed: int = 1) -> pl.DataFrame:
    return df.sample(fraction=1.0, shuffle=True, seed=seed)


def write_parquet_ms_compass_kmh(df: pl.DataFrame, path: Path) -> Path:
    """The issue's example conventions: ms timestamps, compass degrees, km/h."""
    out = df.select(
        pl.col("log").alias("trip"),
        pl.col("t_ms").alias("t"),
        pl.col("track").alias("obj_id"),
        pl.col("x").alias("px"),
        pl.col("y").alias("py"),
        ((90.0 - pl.col("heading") * (180 / math.pi)) % 360.0).alias("yaw"),
        (pl.col("speed") * 3.6).alias("v"),
        pl.col("label").alias("class"),
        pl.col("length").alias("len"),
        pl.col("width").alias("wid"),
    )
    out.write_parquet(path, row_group_size=2000)
    (path.parent / "mapping_parquet.toml").write_text(MAPPING_PARQUET.replace("@VALUES@", VALUES))
    return path.parent / "mapping_parquet.toml"


def write_csv_s_rad(df: pl.DataFrame, path: Path) -> Path:
    """Float seconds, ENU radians, m/s; a log per file (no log column): one CSV per log."""
    for (log,), part in df.group_by(["log"], maintain_order=True):
        part.select(
            (pl.col("t_ms") / 1000.0).alias("time_s"),
            pl.col("track").alias("id"),
            pl.col("x").alias("east"),
            pl.col("y").alias("north"),
            pl.col("heading").alias("theta"),
            pl.col("speed").alias("spd"),
            pl.col("label").alias("kind"),
            pl.col("length").alias("len"),
            pl.col("width").alias("wid"),
        ).write_csv(path / f"{log}.csv", float_precision=10)
    mapping = path / "mapping_csv.toml"
    mapping.write_text(
        """
[tracks]
timestamp   = { column = "time_s", unit = "s" }
track_id    = "id"
x           = "east"
y           = "north"
heading     = "theta"
speed       = "spd"
object_type = { column = "kind", values = @VALUES@ }
length      = "len"
width       = "wid"
""".replace("@VALUES@", VALUES)
    )
    return mapping


def write_ipc_ns_vxvy(df: pl.DataFrame, path: Path) -> Path:
    """Integer nanoseconds, positions in centimetres, velocity components in m/s, heading in rad."""
    df.select(
        pl.col("log").alias("session"),
        (pl.col("t_ms") * 1_000_000).alias("stamp_ns"),
        pl.col("track").alias("tid"),
        (pl.col("x") * 100).alias("x_cm"),
        (pl.col("y") * 100).alias("y_cm"),
        pl.col("heading").alias("h"),
        pl.col("vx"),
        pl.col("vy"),
        pl.col("label").alias("cls"),
        pl.col("length").alias("len"),
        pl.col("width").alias("wid"),
    ).write_ipc(path)
    mapping = path.parent / "mapping_ipc.toml"
    mapping.write_text(
        """
[tracks]
log_id      = "session"
timestamp   = { column = "stamp_ns", unit = "ns" }
track_id    = "tid"
x           = { column = "x_cm", unit = "cm" }
y           = { column = "y_cm", unit = "cm" }
heading     = { column = "h", unit = "rad", convention = "enu" }
vx          = "vx"
vy          = "vy"
object_type = { column = "cls", values = @VALUES@ }
length      = "len"
width       = "wid"
""".replace("@VALUES@", VALUES)
    )
    return mapping


def write_ndjson_datetime_mph(df: pl.DataFrame, path: Path) -> Path:
    """ISO 8601 datetime strings, ENU degrees, mph."""
    out = df.select(
        pl.col("log").alias("drive"),
        pl.from_epoch(pl.col("t_ms"), time_unit="ms").dt.strftime("%Y-%m-%dT%H:%M:%S%.3fZ").alias("when"),
        pl.col("track").alias("object"),
        pl.col("x"),
        pl.col("y"),
        (pl.col("heading") * (180 / math.pi)).alias("yaw_deg"),
        (pl.col("speed") / 0.44704).alias("speed_mph"),
        pl.col("label"),
        pl.col("length").alias("len"),
        pl.col("width").alias("wid"),
    )
    with open(path, "w") as f:
        for row in out.iter_rows(named=True):
            f.write(json.dumps(row) + "\n")
    mapping = path.parent / "mapping_ndjson.toml"
    mapping.write_text(
        """
[tracks]
log_id      = "drive"
timestamp   = { column = "when", unit = "datetime" }
track_id    = "object"
x           = "x"
y           = "y"
heading     = { column = "yaw_deg", unit = "deg" }
speed       = { column = "speed_mph", unit = "mph" }
object_type = { column = "label", values = @VALUES@ }
length      = "len"
width       = "wid"
""".replace("@VALUES@", VALUES)
    )
    return mapping


def truth_at_grid(df: pl.DataFrame) -> pl.DataFrame:
    """The expected 10 Hz states: the input rows on multiples of 100 ms (every one is a grid step)."""
    return df.filter(pl.col("t_ms") % 100 == 0)
