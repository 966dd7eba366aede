"""Track runs on a step grid: cut a long scene at timeline gaps, change its rate, clip to a window.

A `Runs` is the ragged form of a scene's tracks on one uniform grid: per run the source agent, its
first step and step count, and the concatenated states. Rate change maps target step j to source
position u = j * src_hz / dst_hz (exact rational arithmetic). Where the rates divide, u is always an
integer and the result is an exact decimation (rows are copied, not computed); otherwise positions and
velocities are interpolated linearly and headings on the circle, and an interpolated state is valid
only when both source states around it are.
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from emp_data.errors import ConfigError, InputError
from emp_data.scene import Columns, Scene, gather_ranges, ranges_to_offsets
from emp_data.transforms.select import STATE_COLUMNS

# A step of more than this many periods between two timestamps is a gap in the log: windows never
# span it and no state is interpolated across it.
GAP_PERIODS = 1.5


# float32(pi) rounds up past pi; stored headings are clipped to the largest float32 inside [-pi, pi]
# so that the schema's heading invariant holds bit for bit.
PI32 = np.nextafter(np.float32(np.pi), np.float32(0.0))


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def heading32(a: np.ndarray) -> np.ndarray:
    """Wrapped float64 angles as float32 headings, inside [-pi, pi] even after rounding."""
    return np.clip(wrap_angle(a).astype(np.float32), -PI32, PI32)


@dataclass
class Runs:
    agent: np.ndarray  # int64: agent index in the source scene
    first: np.ndarray  # int64: first step of the run on this grid
    count: np.ndarray  # int64: steps in the run
    states: Columns  # concatenated, run i at rows offsets()[i] : +count[i]
    timestamps_ns: np.ndarray  # one per grid step

    def offsets(self) -> np.ndarray:
        return ranges_to_offsets(self.count)

    @property
    def num_steps(self) -> int:
        return len(self.timestamps_ns)


def rate_fraction(hz: float) -> Fraction:
    # str() first so that 12.5 or 0.1-style floats become the decimal the user typed
    return Fraction(str(float(hz))).limit_denominator(10_000)


def split_segments(scene: Scene) -> list[tuple[int, int]]:
    """[start, stop) step ranges of the scene's timeline without gaps (see GAP_PERIODS)."""
    t = np.asarray(scene.timestamps_ns, dtype=np.int64)
    if len(t) != scene.num_steps:
        raise InputError(
            f"scene {scene.scene_id}: {len(t)} timestamps for {scene.num_steps} steps"
        )
    return segment_bounds(t, float(scene.hz), scene.scene_id)


def segment_bounds(timestamps_ns: np.ndarray, hz: float, scene_id: str) -> list[tuple[int, int]]:
    """split_segments from the timestamps alone (a log's states need not be in memory)."""
    t = np.asarray(timestamps_ns, dtype=np.int64)
    if len(t) == 0:
        return []
    dt = np.diff(t)
    if (dt <= 0).any():
        bad = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise InputError(f"scene {scene_id}: timestamps do not increase at step {bad}")
    period_ns = 1e9 / float(hz)
    cuts = np.flatnonzero(dt > GAP_PERIODS * period_ns) + 1
    bounds = np.concatenate([[0], cuts, [len(t)]])
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def scene_runs(scene: Scene, start: int, stop: int) -> Runs:
    """The scene's tracks clipped to steps [start, stop), steps counted from `start`."""
    first = scene.agents["first_step"].astype(np.int64)
    count = scene.agents["step_count"].astype(np.int64)
    lo = np.maximum(first, start)
    hi = np.minimum(first + count, stop)
    agent = np.flatnonzero(hi > lo)
    n = hi[agent] - lo[agent]
    rows = gather_ranges(scene.agents["state_start"][agent].astype(np.int64) + lo[agent] - first[agent], n)
    return Runs(
        agent=agent,
        first=lo[agent] - start,
        count=n,
        states={c: scene.states[c][rows] for c in STATE_COLUMNS},
        timestamps_ns=np.asarray(scene.timestamps_ns[start:stop], dtype=np.int64),
    )


def clip_runs(runs: Runs, start: int, stop: int, candidates: np.ndarray | None = None,
              offsets: np.ndarray | None = None) -> Runs:
    """Runs clipped to grid steps [start, stop), steps counted from `start` (only `candidates`, sorted
    run indices, are looked at when given)."""
    cand = np.arange(len(runs.count)) if candidates is None else candidates
    offsets = runs.offsets() if offsets is None else offsets
    first = runs.first[cand]
    lo = np.maximum(first, start)
    hi = np.minimum(first + runs.count[cand], stop)
    ok = np.flatnonzero(hi > lo)
    keep = cand[ok]
    lo, hi, first = lo[ok], hi[ok], first[ok]
    n = hi - lo
    rows = gather_ranges(offsets[keep] + lo - first, n)
    return Runs(
        agent=runs.agent[keep],
        first=lo - start,
        count=n,
        states={c: v[rows] for c, v in runs.states.items()},
        timestamps_ns=runs.timestamps_ns[start:stop],
    )


class RunWindows:
    """Clip the runs of a long segment to many windows without scanning every run each time.

    Runs no longer than `reach` steps are kept sorted by first step: only those starting in
    [start - reach, stop) can overlap [start, stop). The few longer runs are always looked at.
    """

    def __init__(self, runs: Runs, window_steps: int) -> None:
        self.runs = runs
        self.offsets = runs.offsets()
        self.reach = max(8 * window_steps, 1024)
        long = runs.count > self.reach
        self.long = np.flatnonzero(long)
        short = np.flatnonzero(~long)
        self.short = short[np.argsort(runs.first[short], kind="stable")]
        self.short_first = runs.first[self.short]

    def clip(self, start: int, stop: int) -> Runs:
        i0 = np.searchsorted(self.short_first, start - self.reach, side="left")
        i1 = np.searchsorted(self.short_first, stop, side="left")
        cand = np.sort(np.concatenate([self.long, self.short[i0:i1]]))  # source agent order
        return clip_runs(self.runs, start, stop, cand, self.offsets)


def trim_invalid(runs: Runs) -> Runs:
    """Drop leading / trailing invalid states of every run, and runs with no valid state at all
    (an agent that is not seen in a window is not part of that window's scene)."""
    n_rows = int(runs.count.sum())
    owner = np.repeat(np.arange(len(runs.count)), runs.count)
    valid_rows = np.flatnonzero(runs.states["valid"]) if n_rows else np.empty(0, dtype=np.int64)
    if len(valid_rows) == 0:
        return Runs(
            agent=runs.agent[:0], first=runs.first[:0], count=runs.count[:0],
            states={c: v[:0] for c, v in runs.states.items()}, timestamps_ns=runs.timestamps_ns,
        )
    vo = owner[valid_rows]
    change = np.flatnonzero(np.diff(vo)) + 1
    first_row = valid_rows[np.concatenate([[0], change])]
    last_row = valid_rows[np.concatenate([change - 1, [len(vo) - 1]])]
    kept = vo[np.concatenate([[0], change])]
    offsets = runs.offsets()
    new_first = runs.first[kept] + first_row - offsets[kept]
    new_count = last_row - first_row + 1
    rows = gather_ranges(first_row, new_count)
    return Runs(
        agent=runs.agent[kept],
        first=new_first,
        count=new_count,
        states={c: v[rows] for c, v in runs.states.items()},
        timestamps_ns=runs.timestamps_ns,
    )


def resample_runs(runs: Runs, src_hz: float, dst_hz: float) -> Runs:
    """Runs on a grid of `dst_hz` that starts at the same instant (see the module docstring)."""
    if dst_hz <= 0:
        raise ConfigError(f"--hz must be positive, got {dst_hz}")
    ratio = rate_fraction(src_hz) / rate_fraction(dst_hz)  # source steps per target step
    if ratio == 1:
        return runs
    p, q = ratio.numerator, ratio.denominator
    n_src = runs.num_steps
    n_dst = ((n_src - 1) * q) // p + 1 if n_src else 0
    # Target steps covered by each run: u = j p / q within [first, first + count - 1].
    j_lo = -((-runs.first * q) // p)  # ceil
    j_hi = ((runs.first + runs.count - 1) * q) // p
    n = np.maximum(j_hi - j_lo + 1, 0)
    j = gather_ranges(j_lo, n)
    owner = np.repeat(np.arange(len(n)), n)
    num = j * p
    i0 = num // q  # source step at or below u
    frac_num = num - i0 * q
    row0 = runs.offsets()[owner] + i0 - runs.first[owner]
    exact = frac_num == 0
    row1 = np.where(exact, row0, row0 + 1)
    w = (frac_num / q).astype(np.float64)
    s = runs.states
    valid = s["valid"][row0] & s["valid"][row1]
    states: Columns = {}
    for c in ("x", "y", "vx", "vy"):
        a0 = s[c][row0].astype(np.float64)
        a1 = s[c][row1].astype(np.float64)
        states[c] = np.where(exact, a0, a0 + w * (a1 - a0))
    h0 = s["heading"][row0].astype(np.float64)
    h1 = s["heading"][row1].astype(np.float64)
    states["heading"] = np.where(exact, h0, wrap_angle(h0 + w * wrap_angle(h1 - h0)))
    for c in ("x", "y", "vx", "vy"):
        states[c] = np.where(valid, states[c], 0.0).astype(s[c].dtype)
    states["heading"] = np.where(valid, heading32(states["heading"]), np.float32(0.0))
    states["valid"] = valid

    t = runs.timestamps_ns
    jt = np.arange(n_dst, dtype=np.int64)
    t0 = (jt * p) // q
    tf = jt * p - t0 * q
    t1 = np.minimum(t0 + 1, n_src - 1)
    ts = t[t0] + np.round((t[t1] - t[t0]) * (tf / q)).astype(np.int64)
    out = Runs(agent=runs.agent, first=j_lo, count=n, states=states, timestamps_ns=ts)
    keep = np.flatnonzero(n > 0)
    if len(keep) < len(n):
        out = Runs(out.agent[keep], out.first[keep], out.count[keep], out.states, out.timestamps_ns)
    return out
