"""Body pose from SUMO's floating car data: the centre of the vehicle and the heading of its body.

SUMO reports a vehicle at the centre of its front bumper, heading along the lane under the bumper. A
fleet log (and AV2) gives the centre of the object's box and the heading of the body. For a rigid
body whose front and rear both follow the driven path, the rear is where the front was one length of
path ago: the centre is the midpoint of front and rear, the heading points from rear to front. In a
tight turn this differs a lot from "half a length behind the bumper along the lane direction" (a
16.5 m semi-trailer's centre would swing sideways by metres in one step).

Vectorised over all objects at once: each object's path length gets its own offset on one axis, so a
single np.interp finds every rear point. Pedestrians keep SUMO's pose (their "length" is a stride).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

_OBJECT_SPACING_M = 1.0e7  # more than any path in a simulation; keeps objects apart on the interp axis


@dataclass
class PoseCarry:
    """Where body_pose stopped, so that objects given in consecutive pieces (in id order, each object
    whole in one piece) get the bits of one call over all of them: the objects before this piece and
    the running path sum that the object axis is built on."""

    objects: int = 0
    travelled_m: float = 0.0


def body_pose(fcd: pl.DataFrame, rigid: pl.Expr, carry: PoseCarry | None = None) -> pl.DataFrame:
    """fcd with columns id, time, x, y, angle (compass deg), length; x, y, angle replaced by the body's
    centre and heading where `rigid` holds. Rows come back sorted by id, time. `carry` (updated) continues
    an earlier call on the objects before these (emp_sim/fcd_pieces.py)."""
    f = fcd.sort("id", "time")
    x = f.get_column("x").to_numpy().astype(np.float64)
    y = f.get_column("y").to_numpy().astype(np.float64)
    angle = np.radians(f.get_column("angle").to_numpy().astype(np.float64))
    length = f.get_column("length").to_numpy().astype(np.float64)
    obj = f.get_column("id").rle_id().to_numpy().astype(np.float64)
    if len(f) == 0:
        return f
    if carry is not None:
        obj += carry.objects
    first = np.r_[True, obj[1:] != obj[:-1]]
    start = np.flatnonzero(first)[np.cumsum(first) - 1]  # row of each row's object's first row
    step = np.hypot(np.diff(x, prepend=x[0]), np.diff(y, prepend=y[0]))
    step[first] = 0.0
    if carry is None:
        travelled = np.cumsum(step)
    else:  # the sum goes on from the earlier pieces' (cumsum adds in order: the same bits as one call)
        travelled = np.cumsum(np.r_[carry.travelled_m, step])[1:]
        carry.objects = int(obj[-1]) + 1
        carry.travelled_m = float(travelled[-1])
    travelled -= travelled[start]  # path length since the object appeared
    axis = travelled + obj * _OBJECT_SPACING_M
    behind = travelled - length  # where the rear is on the path
    rear_x = np.interp(behind + obj * _OBJECT_SPACING_M, axis, x)
    rear_y = np.interp(behind + obj * _OBJECT_SPACING_M, axis, y)
    # Within its first length of travel the rear is still on the straight it departed along.
    before = behind < 0
    back = -behind[before]
    rear_x[before] = x[start][before] - back * np.sin(angle[start][before])
    rear_y[before] = y[start][before] - back * np.cos(angle[start][before])
    heading = np.degrees(np.arctan2(x - rear_x, y - rear_y)) % 360.0  # compass: 0 = north, clockwise
    return f.with_columns(
        x=pl.when(rigid).then(pl.Series((x + rear_x) / 2.0)).otherwise(pl.col("x")),
        y=pl.when(rigid).then(pl.Series((y + rear_y) / 2.0)).otherwise(pl.col("y")),
        angle=pl.when(rigid).then(pl.Series(heading)).otherwise(pl.col("angle").cast(pl.Float64)),
    )


WALK_JUMP_SPEED = 2.5  # m/s: no walker covers more than this (plus 0.1 m) in one step
RAMP_SPEED = 1.0  # m/s: a jump is walked off at this extra speed


def smooth_walker_jumps(f: pl.DataFrame, walker: pl.Expr, hz: float) -> tuple[pl.DataFrame, dict]:
    """Spread SUMO's pedestrian position jumps over the following steps.

    SUMO's striping model re-assigns a walker's stripe where a sidewalk meets a walking area or a
    crossing, and moves a walker who waited at a crossing onto it, in one step: jumps of 0.4 to 7 m in
    0.1 s. A tracked walker never does that, so the excess over the walker's own speed is walked off
    at RAMP_SPEED: later positions are shifted back along the jump by a linearly shrinking amount (a
    loop over the few jumps, vectorised over their steps). f must be sorted by id, time. Returns the
    frame and {count, max_m} of the jumps, for meta.json."""
    dt = 1.0 / hz
    x = f.get_column("x").to_numpy().astype(np.float64)
    y = f.get_column("y").to_numpy().astype(np.float64)
    speed = f.get_column("speed").to_numpy().astype(np.float64)
    is_walker = f.select(walker).to_series().to_numpy()
    obj = f.get_column("id").rle_id().to_numpy()
    if len(f) < 2:
        return f, {"count": 0, "max_m": 0.0}
    dx, dy = np.diff(x, prepend=x[0]), np.diff(y, prepend=y[0])
    dist = np.hypot(dx, dy)
    same = np.r_[False, obj[1:] == obj[:-1]]
    jumps = np.flatnonzero(same & is_walker & (dist > WALK_JUMP_SPEED * dt + 0.1))
    if len(jumps) == 0:
        return f, {"count": 0, "max_m": 0.0}
    last_row = np.r_[np.flatnonzero(obj[1:] != obj[:-1]), len(obj) - 1][obj]  # each row's object's end
    shift_x = np.zeros_like(x)
    shift_y = np.zeros_like(y)
    excess = dist[jumps] - np.minimum(dist[jumps], speed[jumps] * dt)
    for j, e in zip(jumps, excess, strict=True):
        ux, uy = dx[j] / dist[j], dy[j] / dist[j]
        n = max(1, int(np.ceil(e / (RAMP_SPEED * dt))))
        stop = min(j + n, last_row[j] + 1)
        remaining = e * (1.0 - (np.arange(stop - j) + 1.0) / n)
        shift_x[j:stop] -= ux * remaining
        shift_y[j:stop] -= uy * remaining
    out = f.with_columns(x=pl.Series(x + shift_x), y=pl.Series(y + shift_y))
    return out, {"count": int(len(jumps)), "max_m": round(float(dist[jumps].max()), 2)}
