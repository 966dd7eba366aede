"""Resample the tracks of one log onto a fixed-rate time grid, vectorised over all tracks at once.

Input rows are sorted by (track, time) with no repeated time within a track (read.py guarantees
it). Every grid step inside a track's time span is interpolated linearly between the two input rows
around it (heading on the circle), or taken as is when a row falls exactly on the step. A step between
two rows farther apart than `max_gap`, or on either side of a jump, is invalid: nothing is invented
across a gap. Velocities and headings the source does not give are derived from the input rows (a
second-order finite difference, exact for constant acceleration) before resampling, so a 20 Hz log
yields better derivatives than its 10 Hz grid would.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emp_data.scene import gather_ranges, ranges_to_offsets

_KEY_LIMIT = 1 << 62  # combined (track, time) search keys must stay inside int64


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Grid:
    """Step k of a log is at `start_ns + round(k * period_ns)`."""

    start_ns: int
    period_ns: float
    num_steps: int

    @staticmethod
    def covering(t_min: int, t_max: int, hz: float) -> Grid:
        """The grid of rate `hz` inside [t_min, t_max]. When the period is a whole number of
        nanoseconds (10 Hz, 20 Hz, ...) steps sit on multiples of it since the epoch, so a source
        already sampled on round times is taken exactly, with no interpolation."""
        period = 1e9 / hz
        if abs(period - round(period)) < 1e-6:
            p = int(round(period))
            start = -(-int(t_min) // p) * p
        else:
            start = int(t_min)
        grid = Grid(start, period, 0)
        last = int(grid.steps_at_or_before(np.array([t_max], dtype=np.int64))[0])
        return Grid(start, period, max(last + 1, 0))

    def times(self, steps: np.ndarray | None = None) -> np.ndarray:
        k = np.arange(self.num_steps, dtype=np.int64) if steps is None else np.asarray(steps, dtype=np.int64)
        return self.start_ns + np.rint(k * self.period_ns).astype(np.int64)

    def steps_at_or_after(self, t: np.ndarray) -> np.ndarray:
        k = np.ceil((t - self.start_ns) / self.period_ns).astype(np.int64)
        # the float estimate can be one off next to a step; correct against the exact step times
        k = np.where(self.times(k - 1) >= t, k - 1, k)
        return np.where(self.times(k) < t, k + 1, k)

    def steps_at_or_before(self, t: np.ndarray) -> np.ndarray:
        k = np.floor((t - self.start_ns) / self.period_ns).astype(np.int64)
        k = np.where(self.times(k + 1) <= t, k + 1, k)
        return np.where(self.times(k) > t, k - 1, k)


@dataclass
class TrackRows:
    """Rows of one log sorted by (track, t); `track` codes are 0..n_tracks-1 and every code has rows."""

    track: np.ndarray  # int64, non-decreasing
    t: np.ndarray  # int64 ns, strictly increasing within a track
    x: np.ndarray  # float64 m
    y: np.ndarray
    heading: np.ndarray | None = None  # float64 rad ENU; None: derived from motion
    speed: np.ndarray | None = None  # float64 m/s along the heading
    vx: np.ndarray | None = None  # float64 m/s; None (and no speed): derived from motion
    vy: np.ndarray | None = None
    jump_after: np.ndarray | None = None  # bool: row i -> i+1 is a jump (never interpolated across)
    n_tracks: int = 0


@dataclass
class Resampled:
    """Per track a dense run of grid steps (first valid to last valid step), concatenated."""

    grid: Grid  # the rate's grid; the scene's steps are `timestamps_ns`, a slice of it
    timestamps_ns: np.ndarray  # int64 [num_steps]
    first_step: np.ndarray  # int32 [n_tracks]
    step_count: np.ndarray  # int32 [n_tracks]; 0 for a track with no valid step on the grid
    state_start: np.ndarray  # int64 [n_tracks]
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray  # float32
    vx: np.ndarray  # float32
    vy: np.ndarray  # float32
    valid: np.ndarray  # bool
    gap_steps: int  # steps inside a track's run left invalid by a gap or jump


def track_bounds(track: np.ndarray, n_tracks: int) -> tuple[np.ndarray, np.ndarray]:
    counts = np.bincount(track, minlength=n_tracks).astype(np.int64)
    return ranges_to_offsets(counts), counts


def break_after(rows: TrackRows, max_gap_ns: float) -> np.ndarray:
    """True where row i must not be joined to row i+1: end of its track, a gap longer than max_gap,
    or a jump."""
    n = len(rows.t)
    out = np.ones(n, dtype=bool)
    if n > 1:
        out[:-1] = (rows.track[1:] != rows.track[:-1]) | (np.diff(rows.t) > max_gap_ns)
    if rows.jump_after is not None:
        out |= rows.jump_after
    return out


def derivative(t: np.ndarray, f: np.ndarray, brk: np.ndarray) -> np.ndarray:
    """df/dt at each row from its neighbours inside the same joined run (see `break_after`).

    Three-point non-uniform differences, exact for quadratics (constant acceleration): central where both
    neighbours are usable, one-sided over the next two (previous two) rows at the ends of a run, two-point
    where a run has only two rows, 0 for an isolated row.
    """
    n = len(t)
    out = np.zeros(n)
    if n < 2:
        return out
    has_next = ~brk  # row i joins i+1
    has_prev = np.zeros(n, dtype=bool)
    has_prev[1:] = has_next[:-1]
    h_next = np.zeros(n)
    h_prev = np.zeros(n)
    h_next[:-1] = np.diff(t) * 1e-9  # integer ns differences first: exact
    h_prev[1:] = h_next[:-1]
    d_next = np.zeros(n)
    d_prev = np.zeros(n)
    d_next[:-1] = np.diff(f)
    d_prev[1:] = d_next[:-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        s_next = d_next / h_next  # slope to the next row
        s_prev = d_prev / h_prev
        both = has_next & has_prev
        # weighted mean of the two slopes, weights = the other side's spacing
        central = (s_prev * h_next + s_next * h_prev) / (h_prev + h_next)
        # at a run's start: slope to the next row, corrected by the change of slope over the row after it
        has_next2 = has_next & np.r_[has_next[1:], False]
        s_next2 = np.r_[s_next[1:], 0.0]
        h_next2 = np.r_[h_next[1:], 0.0]
        start = s_next - h_next * (s_next2 - s_next) / (h_next + h_next2)
        has_prev2 = has_prev & np.r_[False, has_prev[:-1]]
        s_prev2 = np.r_[0.0, s_prev[:-1]]
        h_prev2 = np.r_[0.0, h_prev[:-1]]
        end = s_prev + h_prev * (s_prev - s_prev2) / (h_prev + h_prev2)
    one_sided = np.where(
        has_next,
        np.where(has_next2, start, s_next),
        np.where(has_prev, np.where(has_prev2, end, s_prev), 0.0),
    )
    out = np.where(both, central, one_sided)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def heading_from_motion(
    vx: np.ndarray, vy: np.ndarray, track: np.ndarray, starts: np.ndarray, min_speed: float
) -> np.ndarray:
    """atan2(vy, vx) where the object moves at least `min_speed`; slower, the heading of the last
    moving row of the same track (or the next one at the start of a track; 0 if it never moves):
    a parked car's position noise must not spin it."""
    n = len(vx)
    moving = np.hypot(vx, vy) >= min_speed
    raw = np.arctan2(vy, vx)
    idx = np.arange(n)
    last = np.maximum.accumulate(np.where(moving, idx, -1)) if n else idx
    first_of_row = starts[track]
    nxt = np.minimum.accumulate(np.where(moving, idx, n)[::-1])[::-1] if n else idx
    track_end = np.r_[starts[1:], n][track] if n else idx
    use = np.where(last >= first_of_row, last, np.where(nxt < track_end, nxt, -1))
    return np.where(use >= 0, raw[np.clip(use, 0, max(n - 1, 0))], 0.0)


def row_motion(rows: TrackRows, brk: np.ndarray, min_speed: float) -> tuple[np.ndarray, ...]:
    """(heading, vx, vy) at each input row: from the source where it has them (rows where a source
    column is NaN fall back too), else derived from motion."""
    starts, _ = track_bounds(rows.track, rows.n_tracks)

    def complete(a: np.ndarray | None) -> bool:
        return a is not None and bool(np.isfinite(a).all())

    motion: tuple[np.ndarray, np.ndarray] | None = None
    if not (complete(rows.heading) and (complete(rows.vx) or complete(rows.speed))):
        motion = (derivative(rows.t, rows.x, brk), derivative(rows.t, rows.y, brk))
        if rows.vx is not None:  # a given velocity is better than finite differences where present
            motion = (_fill(rows.vx, motion[0]), _fill(rows.vy, motion[1]))

    if complete(rows.heading):
        heading = rows.heading
    else:
        derived = heading_from_motion(motion[0], motion[1], rows.track, starts, min_speed)
        heading = derived if rows.heading is None else _fill(rows.heading, derived)
    if rows.vx is not None:
        vx, vy = (rows.vx, rows.vy) if motion is None else motion
    elif rows.speed is not None:
        vx, vy = rows.speed * np.cos(heading), rows.speed * np.sin(heading)
        if motion is not None:
            vx, vy = _fill(vx, motion[0]), _fill(vy, motion[1])
    else:
        vx, vy = motion
    return heading, vx, vy


def _fill(a: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(a), a, fallback)


def _search(rows: TrackRows, starts: np.ndarray, span: np.ndarray, g: np.ndarray, g_track: np.ndarray):
    """Index of the last row of the same track with t <= g, for every grid time g (vectorised)."""
    t_first = rows.t[starts]
    width = int(span.max()) + 1 if len(span) else 1
    per_group = max(1, _KEY_LIMIT // width)
    out = np.empty(len(g), dtype=np.int64)
    # one combined (track, time) key per row; tracks in groups only if the keys would overflow int64
    for lo in range(0, rows.n_tracks, per_group):
        hi = min(lo + per_group, rows.n_tracks)
        r0 = int(starts[lo])
        r1 = int(starts[hi]) if hi < rows.n_tracks else len(rows.t)
        sel = (g_track >= lo) & (g_track < hi) if (lo, hi) != (0, rows.n_tracks) else slice(None)
        tr = rows.track[r0:r1]
        row_key = (tr - lo) * width + (rows.t[r0:r1] - t_first[tr])
        gt = g_track[sel]
        g_key = (gt - lo) * width + (g[sel] - t_first[gt])
        out[sel] = r0 + np.searchsorted(row_key, g_key, side="right") - 1
    return out


def resample(rows: TrackRows, hz: float, max_gap: float, heading_min_speed: float = 0.5) -> Resampled:
    """Resample every track of one log onto the log's grid of rate `hz`."""
    n_tracks = rows.n_tracks
    starts, counts = track_bounds(rows.track, n_tracks)
    brk = break_after(rows, max_gap * 1e9)
    heading, vx, vy = row_motion(rows, brk, heading_min_speed)

    ends = starts + counts - 1
    t_first, t_last = rows.t[starts], rows.t[ends]
    if n_tracks == 0:
        grid = Grid(0, 1e9 / hz, 0)
    else:
        grid = Grid.covering(int(t_first.min()), int(t_last.max()), hz)
    k_first = grid.steps_at_or_after(t_first)
    k_last = grid.steps_at_or_before(t_last)
    n_steps = np.maximum(k_last - k_first + 1, 0)

    # every grid step inside every track's span, flattened
    g_track = np.repeat(np.arange(n_tracks, dtype=np.int64), n_steps)
    g_step = gather_ranges(k_first, n_steps)
    g = grid.times(g_step)
    i = _search(rows, starts, t_last - t_first, g, g_track)
    j = np.minimum(i + 1, ends[g_track])
    exact = rows.t[i] == g
    ok = exact | ~brk[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(exact, 0.0, (g - rows.t[i]) / (rows.t[j] - rows.t[i]).astype(np.float64))
    w = np.where(ok, w, 0.0)

    def lerp(f: np.ndarray) -> np.ndarray:
        return f[i] + w * (f[j] - f[i])

    x, y = lerp(rows.x), lerp(rows.y)
    h = wrap_angle(heading[i] + w * wrap_angle(heading[j] - heading[i]))
    gvx, gvy = lerp(vx), lerp(vy)

    # trim each track's run to its first..last valid step (the schema's dense run per agent); runs are
    # contiguous per track, so the k-th valid index of the whole array gives firsts and lasts directly
    run_start = ranges_to_offsets(n_steps)
    valid_idx = np.flatnonzero(ok)
    before = np.searchsorted(valid_idx, run_start)  # valid steps in earlier tracks' runs
    n_ok = np.searchsorted(valid_idx, run_start + n_steps) - before
    has = n_ok > 0
    padded = np.r_[valid_idx, 0]  # a sentinel, so tracks without a valid step index safely
    first_valid = np.where(has, padded[before], 0)
    last_valid = np.where(has, padded[np.maximum(before + n_ok - 1, 0)], -1)
    keep_count = np.where(has, last_valid - first_valid + 1, 0)
    keep = gather_ranges(np.where(has, first_valid, 0), keep_count)
    first_step = np.where(has, k_first + (first_valid - run_start), 0)

    # the scene starts at the first step some track is valid on and ends at the last one
    if has.any():
        lo = int(first_step[has].min())
        hi = int((first_step + keep_count)[has].max())
        timestamps = grid.times(np.arange(lo, hi))
        first_step = np.where(has, first_step - lo, 0)
    else:
        timestamps = np.empty(0, dtype=np.int64)

    valid = ok[keep]
    zero = np.where(valid, 1.0, 0.0)
    return Resampled(
        grid=grid,
        timestamps_ns=timestamps,
        first_step=first_step.astype(np.int32),
        step_count=keep_count.astype(np.int32),
        state_start=ranges_to_offsets(keep_count),
        x=x[keep] * zero,
        y=y[keep] * zero,
        heading=(h[keep] * zero).astype(np.float32),
        vx=(gvx[keep] * zero).astype(np.float32),
        vy=(gvy[keep] * zero).astype(np.float32),
        valid=valid,
        gap_steps=int((~valid).sum()),
    )
