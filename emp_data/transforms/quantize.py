"""Rounding a scene's measurements to fixed grids: the compact `--precision mm` of `emp normalize`.

A normalized store keeps float64 positions, and coordinates rotated into the focal frame have
full-entropy mantissas: they barely compress (~70 kB for an AV2 scenario, about the size of the
published per-scenario .pt). Rounded to a power-of-two grid, a float64 keeps its dtype (no reader
changes, the schema is the same) but its low mantissa bits become zeros, which blosc's byte shuffle
and zstd then remove: about a third of the bytes.

The grids are powers of two so that rounding is exact, idempotent and representable in the column's
dtype (float32 included). Errors are at most half a step; AV2's own tracks are accurate to centimetres:

    positions (states, lane and polygon points)  2^-10 m     (0.98 mm; error <= 0.49 mm)
    z (lane and polygon points)                   2^-7 m      (7.8 mm)
    velocities                                    2^-7 m/s    (7.8 mm/s)
    headings                                      2^-12 rad   (0.24 mrad), kept inside [-pi, pi]: within
                                                  a step of +-pi the error is up to one step

`--precision float32` rounds the positions (x, y of states, lane and polygon points: the schema's only
float64 measurements; headings, velocities and z are float32 already) to the nearest float32, the
precision of the published per-scenario .pt. The columns stay float64 (readers and the model change
nothing; a float32 value converts to float64 and back exactly); their four low mantissa bytes are zero,
which blosc's byte shuffle turns into zero byte planes that lz4 removes. The relative error is at most
2^-24: 4 micrometres at 100 m from the focal agent, where AV2's positions are given to centimetres.

What is not rounded: scene origins (the inverse transform stays exact), timestamps, integer and
boolean columns, and the agent summaries (computed from the exact states before rounding; they
differ from the rounded states by at most the errors above).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from emp_data.errors import ConfigError
from emp_data.scene import Columns, MapData, Scene

FLOAT32 = "float32"  # a column's rule: the nearest float32 rather than a multiple of a grid step

# precision name -> {table: {column: grid step, or FLOAT32}}
PRECISIONS: dict[str, dict[str, dict[str, float | str]]] = {
    "exact": {},
    "mm": {
        "states": {"x": 2.0**-10, "y": 2.0**-10, "vx": 2.0**-7, "vy": 2.0**-7, "heading": 2.0**-12},
        "lane_points": {"x": 2.0**-10, "y": 2.0**-10, "z": 2.0**-7},
        "polygon_points": {"x": 2.0**-10, "y": 2.0**-10, "z": 2.0**-7},
    },
    "float32": {
        "states": {"x": FLOAT32, "y": FLOAT32},
        "lane_points": {"x": FLOAT32, "y": FLOAT32},
        "polygon_points": {"x": FLOAT32, "y": FLOAT32},
    },
}
# the store codec each precision is written with: zstd is what turns the zero bits into savings
# (lz4 gains a third of what zstd does on the rounded columns); it decodes ~3x slower than lz4
# float32: lz4 (the zero bytes are whole byte planes after the shuffle, which lz4 removes as well)
COMPRESSION = {"exact": "lz4", "mm": "zstd", "float32": "lz4"}


def precision_grid(name: str) -> dict[str, dict[str, float | str]]:
    if name not in PRECISIONS:
        raise ConfigError(f"precision {name!r}: choose one of {', '.join(PRECISIONS)}")
    return PRECISIONS[name]


def round_to_grid(values: np.ndarray, step: float | str, column: str) -> np.ndarray:
    """Values rounded to multiples of `step` (or to the nearest float32), in their own dtype; headings
    stay inside [-pi, pi]."""
    v = np.asarray(values)
    if step == FLOAT32:
        return v.astype(np.float32).astype(v.dtype)
    k = np.round(v.astype(np.float64) / step)
    if column == "heading":  # +-pi would round to just outside the range validate enforces
        top = math.floor(math.pi / step)
        k = np.clip(k, -top, top)
    return (k * step).astype(v.dtype)


def _round_columns(cols: Columns, steps: dict[str, float | str]) -> Columns:
    out = dict(cols)
    for column, step in steps.items():
        if column in out:
            out[column] = round_to_grid(out[column], step, column)
    return out


def quantize_scene(scene: Scene, precision: str) -> Scene:
    """The scene with its states and map points rounded to the grids of `precision` (a new Scene)."""
    grid = precision_grid(precision)
    if not grid:
        return scene
    m = scene.map
    new_map = MapData(
        lanes=m.lanes,
        lane_points=_round_columns(m.lane_points, grid["lane_points"]),
        lane_links=m.lane_links,
        polygons=m.polygons,
        polygon_points=_round_columns(m.polygon_points, grid["polygon_points"]),
    )
    return replace(scene, states=_round_columns(scene.states, grid["states"]), map=new_map)


def off_grid(values: np.ndarray, step: float | str) -> np.ndarray:
    """Where values are not multiples of `step`, or not float32 values (for `emp validate` on a store that
    declares a precision)."""
    v = np.asarray(values, dtype=np.float64)
    if step == FLOAT32:
        return v.astype(np.float32).astype(np.float64) != v
    return np.round(v / step) * step != v


def grid_text(step: float | str) -> str:
    """How a message names a column's rule: '0.000976562' or 'float32'."""
    return step if isinstance(step, str) else f"{step:g}"
