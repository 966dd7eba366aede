"""Perception noise for `emp simulate`: SUMO's perfect tracks made to look like a tracker's output.

Real fleet logs come from detectors and trackers; SUMO's floating car data are exact. `add_noise`
applies, per object track (an object within one log), in this order and from its own seeded stream:

1. **late appearance**: with probability `late_share` a track loses its first U(0, `late_max_s`)
   seconds (the object was occluded when it came into view and is detected when the occlusion ends);
2. **occlusions**: gaps of U(`occlusion_s`) seconds at `occlusions_per_min` per track-minute;
3. **id switches**: at `id_switches_per_min` per track-minute the tracker loses the object and picks
   it up under a new id (`<id>~1`, `<id>~2` ...), so one object becomes several shorter fragments;
4. **dropped frames**: each remaining frame is missing with probability `drop_share`;
5. **position noise**: a smooth error of standard deviation `position_m` per axis, white noise through
   two AR(1) stages of time constant `position_tau_s` (a tracker's filter smooths its detections; white
   noise would jitter far more from step to step than AV2's tracks do). A stopped vehicle, exactly
   still in SUMO, jitters like a parked car seen by a tracker. A small white part, `position_white_m`,
   gives moving objects AV2's step-to-step speed noise measured from positions;
6. **heading noise**: the same smooth noise, `heading_deg`;
7. **speed noise**: white, `speed_mps`, on objects faster than 0.5 m/s (a tracker reports a standing
   object as standing), clipped at 0.

The defaults (`NoiseConfig()`) are calibrated on the real AV2 sample's tracks (docs/simulate.md, which
shows the model's statistics next to AV2's; `benchmarks/calibrate_av2.py` prints both). `measure_tracks`
is the measurement used on both sides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np
import polars as pl
from scipy.signal import lfilter

from emp_data.errors import ConfigError

MOVING_MPS = 0.5  # below it a tracker reports a standing object: no speed noise


@dataclass(frozen=True)
class NoiseConfig:
    position_m: float = 0.13
    position_tau_s: float = 1.0
    position_white_m: float = 0.01
    heading_deg: float = 1.1
    speed_mps: float = 0.08
    drop_share: float = 0.01
    late_share: float = 0.3
    late_max_s: float = 2.0
    occlusions_per_min: float = 0.5
    occlusion_s: tuple[float, float] = (0.3, 1.5)
    id_switches_per_min: float = 0.3

    def check(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if not all(np.isfinite(x) and x >= 0 for x in vals):
                raise ConfigError(f"--noise {f.name}: must be >= 0, got {v}")
        for name in ("drop_share", "late_share"):
            if getattr(self, name) > 0.5:
                raise ConfigError(f"--noise {name}: a share in [0, 0.5], got {getattr(self, name)}")
        lo, hi = self.occlusion_s
        if lo > hi:
            raise ConfigError(f"--noise occlusion_s: low > high ({lo} > {hi})")
        if self.position_tau_s <= 0:
            raise ConfigError("--noise position_tau_s: must be > 0")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["occlusion_s"] = list(self.occlusion_s)
        return d


def parse_noise(text: str) -> NoiseConfig | None:
    """The --noise option: 'off', 'default', or 'default' changed by key=value pairs
    (e.g. 'position_m=0.15,drop_share=0.05'; occlusion_s takes low:high)."""
    text = text.strip()
    if text.lower() in ("off", "none"):
        return None
    cfg = NoiseConfig()
    names = {f.name for f in fields(NoiseConfig)}
    for part in [p.strip() for p in text.split(",") if p.strip()]:
        if part.lower() == "default":
            continue
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or key not in names:
            raise ConfigError(f"--noise: expected off, default or key=value with a key of {', '.join(sorted(names))}; "
                              f"got {part!r}")
        try:
            parsed = tuple(float(v) for v in value.split(":")) if key == "occlusion_s" else float(value)
        except ValueError as err:
            raise ConfigError(f"--noise {key}: not a number: {value!r}") from err
        if key == "occlusion_s" and len(parsed) != 2:
            raise ConfigError(f"--noise occlusion_s: expected low:high seconds, got {value!r}")
        cfg = replace(cfg, **{key: parsed})
    cfg.check()
    return cfg


@dataclass
class NoiseSummary:
    tracks_in: int = 0
    tracks_out: int = 0  # fragments after id switches
    rows_in: int = 0
    rows_out: int = 0
    late_tracks: int = 0
    occlusions: int = 0
    id_switches: int = 0
    dropped_frames: int = 0

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class _Ar1State:
    """Where one AR(1) stage stopped: lfilter's state and its last raw output (what leaks into the next
    run). Carrying it makes a run split into pieces give the bits of one call over the whole."""

    zi: np.ndarray = field(default_factory=lambda: np.zeros(1))
    last: float = 0.0
    started: bool = False


def _ar1(innovation: np.ndarray, starts: np.ndarray, a: float, state: _Ar1State | None = None) -> np.ndarray:
    """e[n] = a e[n-1] + sqrt(1-a^2) x[n] per run (runs begin at `starts`, e starts at x): one lfilter
    over all rows, minus what leaks across each run's start. `state` continues an earlier call."""
    state = state or _Ar1State()
    u = innovation * np.sqrt(1.0 - a * a)
    u[starts] = innovation[starts]
    e, state_zi = lfilter([1.0], [1.0, -a], u, zi=state.zi)
    run = np.repeat(np.arange(len(starts)), np.diff(np.r_[starts, len(u)]))
    offset = np.arange(len(u)) - starts[run]
    carried = state.last if state.started else 0.0  # the previous piece's last raw output
    prev = np.where(starts[run] > 0, e[np.maximum(starts[run] - 1, 0)], carried)
    if len(e):
        state.zi, state.last, state.started = state_zi, float(e[-1]), True
    return e - prev * a ** (offset + 1.0)


@dataclass
class _SmoothState:
    first: _Ar1State = field(default_factory=_Ar1State)
    second: _Ar1State = field(default_factory=_Ar1State)


def _burn_steps(tau_steps: float) -> int:
    return int(np.ceil(5 * tau_steps))


def smooth_noise(
    starts: np.ndarray, n: int, tau_steps: float, rng: np.random.Generator, state: _SmoothState | None = None
) -> np.ndarray:
    """Unit-variance smooth noise per run: white noise through two AR(1) stages of time constant
    `tau_steps`. One stage (white noise smoothed once) moves too much from step to step for its size:
    AV2's parked vehicles wander 0.15 m but only 0.023 m per step, a ratio that the second stage gives
    (docs/simulate.md). Each run gets a burn-in of 5 time constants, so it starts stationary.
    `state` continues an earlier call on the runs before these (NoiseStream)."""
    state = state or _SmoothState()
    a = float(np.exp(-1.0 / tau_steps))
    burn = _burn_steps(tau_steps)
    lengths = np.diff(np.r_[starts, n])
    ext_starts = np.r_[0, np.cumsum(lengths + burn)[:-1]]
    total = int((lengths + burn).sum())
    e = _ar1(_ar1(rng.standard_normal(total), ext_starts, a, state.first), ext_starts, a, state.second)
    e /= np.sqrt((1.0 + a * a) / (1.0 - a * a))  # the two stages' stationary standard deviation
    run = np.repeat(np.arange(len(starts)), lengths)
    return e[ext_starts[run] + burn + (np.arange(n) - starts[run])]


# The noise's random draws, in the order add_noise has always made them over the whole recording:
# (name, distribution, size) with size "tracks", "rows" or "burned" (rows plus a burn-in per track).
_DRAWS = (
    ("late", "uniform", "tracks"),
    ("late_steps", "uniform", "tracks"),
    ("occl_start", "uniform", "rows"),
    ("occl_len", "uniform", "rows"),
    ("switch", "uniform", "rows"),
    ("dropped", "uniform", "rows"),
    ("smooth_x", "normal", "burned"),
    ("white_x", "normal", "rows"),
    ("smooth_y", "normal", "burned"),
    ("white_y", "normal", "rows"),
    ("smooth_h", "normal", "burned"),
    ("speed", "normal", "rows"),
)
_SKIP_CHUNK = 1 << 20  # normals drawn (and discarded) at a time to move a stream past earlier draws


def _copy(rng: np.random.Generator) -> np.random.Generator:
    twin = np.random.Generator(type(rng.bit_generator)())
    twin.bit_generator.state = rng.bit_generator.state
    return twin


class NoiseStream:
    """add_noise over a recording given as consecutive pieces (logs, in order): each piece gets exactly
    the rows that one add_noise call over the whole recording gives it, while only one piece is in memory.

    add_noise draws each random vector (_DRAWS) for all tracks or rows at once, one after the other, from
    one stream. A piece's part of a vector lies after the earlier pieces' parts, so this keeps one
    generator per vector, moved at the start to where that vector begins (PCG64.advance for uniforms,
    which take one 64-bit draw each; normals, whose draws vary, are drawn and discarded in chunks), and
    carries the smooth noise's filter state from piece to piece. It needs the recording's totals of
    tracks (log, object) and rows up front."""

    def __init__(self, cfg: NoiseConfig, seed: int, hz: float, tracks: int, rows: int) -> None:
        cfg.check()
        self.cfg, self.hz = cfg, hz
        self.tau = cfg.position_tau_s * hz
        sizes = {"tracks": tracks, "rows": rows, "burned": rows + _burn_steps(self.tau) * tracks}
        walker = np.random.default_rng([seed, 0x6E6F697365])  # the noise's own stream ("noise")
        self.rngs: dict[str, np.random.Generator] = {}
        for name, dist, size in _DRAWS:
            self.rngs[name] = _copy(walker)
            count = sizes[size]
            if dist == "uniform":
                walker.bit_generator.advance(count)
            else:
                while count > 0:
                    walker.standard_normal(min(count, _SKIP_CHUNK))
                    count -= _SKIP_CHUNK
        self.smooth = {axis: _SmoothState() for axis in ("x", "y", "h")}

    def apply(self, tracks: pl.DataFrame) -> tuple[pl.DataFrame, NoiseSummary]:
        """The next piece (whole tracks: every row of a (log, object) pair, e.g. one or more whole logs)
        with perception errors, sorted (log, t_ms, object_id), and what was done to it."""
        cfg, hz, r = self.cfg, self.hz, self.rngs
        t = tracks.sort("log", "object_id", "t_ms")
        n = t.height
        summary = NoiseSummary(rows_in=n)
        if n == 0:
            return tracks, summary
        key = (t.get_column("log") + "\x00" + t.get_column("object_id")).to_numpy()
        new_track = np.r_[True, key[1:] != key[:-1]]
        starts = np.flatnonzero(new_track)
        run = np.cumsum(new_track) - 1
        offset = np.arange(n) - starts[run]
        dt = 1.0 / hz
        summary.tracks_in = len(starts)
        keep = np.ones(n, dtype=bool)

        # 1. late appearance: drop each chosen track's first frames
        late = r["late"].random(len(starts)) < cfg.late_share
        late_steps = np.floor(r["late_steps"].random(len(starts)) * cfg.late_max_s * hz).astype(np.int64) * late
        keep &= offset >= late_steps[run]
        summary.late_tracks = int((late_steps > 0).sum())

        # 2. occlusions and 3. id switches: events drawn per frame at the given rate per minute
        per_frame = dt / 60.0
        occl_start = r["occl_start"].random(n) < cfg.occlusions_per_min * per_frame
        lo, hi = cfg.occlusion_s
        occl_len = np.round((lo + r["occl_len"].random(n) * (hi - lo)) * hz).astype(np.int64) * occl_start
        summary.occlusions = int(occl_start.sum())
        # a frame is occluded from its occlusion's first row for occl_len rows, never into the next track
        track_end = np.r_[starts[1:], n][run]
        cover = np.zeros(n + 1, dtype=np.int64)
        begin = np.flatnonzero(occl_start)
        np.add.at(cover, begin, 1)
        np.add.at(cover, np.minimum(begin + occl_len[begin], track_end[begin]), -1)
        keep &= np.cumsum(cover)[:n] == 0
        switch = (r["switch"].random(n) < cfg.id_switches_per_min * per_frame) & ~new_track
        summary.id_switches = int(switch.sum())
        switches = np.cumsum(switch)
        fragment = switches - switches[starts][run]

        # 4. dropped frames
        dropped = r["dropped"].random(n) < cfg.drop_share
        summary.dropped_frames = int((dropped & keep).sum())
        keep &= ~dropped

        # 5.-7. position, heading and speed noise (drawn for every row, so the stream does not depend on keep)
        ex = (smooth_noise(starts, n, self.tau, r["smooth_x"], self.smooth["x"]) * cfg.position_m
              + r["white_x"].standard_normal(n) * cfg.position_white_m)
        ey = (smooth_noise(starts, n, self.tau, r["smooth_y"], self.smooth["y"]) * cfg.position_m
              + r["white_y"].standard_normal(n) * cfg.position_white_m)
        eh = smooth_noise(starts, n, self.tau, r["smooth_h"], self.smooth["h"]) * cfg.heading_deg
        ev = r["speed"].standard_normal(n) * cfg.speed_mps
        speed = t.get_column("speed").to_numpy().astype(np.float64)
        noisy_speed = np.where(speed > MOVING_MPS, np.maximum(speed + ev, 0.0), speed)
        ids = t.get_column("object_id").to_numpy().astype(str)
        suffix = np.char.add("~", fragment.astype(str))
        ids = np.where(fragment > 0, np.char.add(ids, suffix), ids)
        out = t.with_columns(
            object_id=pl.Series(ids, dtype=pl.String),
            x=pl.Series((t.get_column("x").to_numpy() + ex).round(3)),
            y=pl.Series((t.get_column("y").to_numpy() + ey).round(3)),
            angle=pl.Series(np.mod(t.get_column("angle").to_numpy() + eh, 360.0).round(2), dtype=pl.Float32),
            speed=pl.Series(noisy_speed.round(3), dtype=pl.Float32),
        ).filter(pl.Series(keep)).sort("log", "t_ms", "object_id")
        summary.rows_out = out.height
        summary.tracks_out = out.select("log", "object_id").unique().height
        return out, summary


def count_tracks(tracks: pl.DataFrame) -> int:
    """Tracks as the noise sees them: distinct (log, object) pairs."""
    return tracks.select("log", "object_id").unique().height


def add_noise(tracks: pl.DataFrame, cfg: NoiseConfig, seed: int, hz: float) -> tuple[pl.DataFrame, NoiseSummary]:
    """`tracks` (emp simulate's columns: log, t_ms, object_id, x, y, angle in compass degrees, speed, ...)
    with perception errors; the same seed gives the same rows. Returns rows sorted as the input's
    (log, t_ms, object_id) and what was done. The whole recording as one piece of a NoiseStream."""
    return NoiseStream(cfg, seed, hz, count_tracks(tracks), tracks.height).apply(tracks)


def add_summaries(total: NoiseSummary, part: NoiseSummary) -> None:
    """Add a piece's counts to the recording's."""
    for f in fields(NoiseSummary):
        setattr(total, f.name, getattr(total, f.name) + getattr(part, f.name))


# --- the measurement the defaults are calibrated against ------------------------------------------


@dataclass
class TrackStats:
    """What the noise model is calibrated against, measured on a store's scenes at 10 Hz."""

    parked_vehicles: int = 0
    parked_jitter_m: float = float("nan")  # median over parked vehicles of the RMS distance from their median
    parked_step_m: float = float("nan")  # median over parked vehicles of the RMS step-to-step displacement
    parked_heading_step_deg: float = float("nan")  # ... of the RMS step-to-step heading change
    moving_vehicles: int = 0
    speed_step_mps: float = float("nan")  # moving vehicles: RMS step-to-step change of the reported speed
    position_speed_step_mps: float = float("nan")  # ... of the speed from positions (|dp| / dt)
    tracks: int = 0
    track_median_s: float = float("nan")  # median observed track duration
    gaps_per_track_min: float = float("nan")  # missing runs inside tracks, per track-minute

    def as_dict(self) -> dict:
        return asdict(self)


PARKED_WINDOW = 110  # steps: AV2's scenario length, so long simulated tracks are judged like AV2's


def _parked(x, y, h, sp, v, jitter: list, step: list, hstep: list) -> None:
    """Append the window's jitter statistics when the vehicle is parked in it."""
    idx = np.flatnonzero(v)
    if len(idx) < 20:
        return
    mx, my = np.median(x[idx]), np.median(y[idx])
    far = np.hypot(x[idx] - mx, y[idx] - my)
    if far.max() >= 2.0 or sp[idx].mean() >= 0.5:
        return
    both = v[1:] & v[:-1]
    jitter.append(np.sqrt(np.mean(far**2)))
    step.append(np.sqrt(np.mean((np.hypot(np.diff(x), np.diff(y))[both]) ** 2)))
    hstep.append(np.sqrt(np.mean(np.degrees(np.angle(np.exp(1j * np.diff(h))))[both] ** 2)))


def measure_tracks(scenes: Sequence, vehicle_types: Sequence[int] = (0, 10, 4)) -> TrackStats:
    """Track statistics of vehicles (object types `vehicle_types`: vehicle, truck, bus) over scenes.

    A vehicle is parked in a window of 110 steps (AV2's scenario length) when it has at least 20 valid
    states there, stays within 2 m of its median position and its reported mean speed is under 0.5 m/s
    (counted per window); it is moving where its reported speed exceeds 2 m/s
    on two consecutive valid steps (those steps' differences are measured).
    """
    jitter, step, hstep, dv, dvp, durations = [], [], [], [], [], []
    gaps = minutes = 0.0
    for scene in scenes:
        d = scene.dense()
        dt = 1.0 / float(scene.hz)
        types = scene.agents["object_type"]
        for i in range(scene.num_agents):
            v = d["valid"][i]
            idx = np.flatnonzero(v)
            if len(idx) < 2:
                continue
            durations.append((idx[-1] - idx[0] + 1) * dt)
            runs = np.diff(idx) > 1
            gaps += runs.sum()
            minutes += (idx[-1] - idx[0] + 1) * dt / 60.0
            if int(types[i]) not in vehicle_types:
                continue
            x, y, h = d["x"][i], d["y"][i], d["heading"][i].astype(np.float64)
            sp = np.hypot(d["vx"][i], d["vy"][i]).astype(np.float64)
            both = v[1:] & v[:-1]
            for lo in range(int(idx[0]), int(idx[-1]) + 1, PARKED_WINDOW):
                w = slice(lo, lo + PARKED_WINDOW)
                _parked(x[w], y[w], h[w], sp[w], v[w], jitter, step, hstep)
            moving = both & (sp[1:] > 2.0) & (sp[:-1] > 2.0)
            if moving.sum() >= 2:
                dv.append(np.diff(sp)[moving])
                pspeed = np.hypot(np.diff(x), np.diff(y)) / dt
                ok = moving[1:] & moving[:-1]
                dvp.append(np.diff(pspeed)[ok])

    def rms(chunks: list[np.ndarray]) -> float:
        allv = np.concatenate(chunks) if chunks else np.empty(0)
        return float(np.sqrt(np.mean(allv**2))) if len(allv) else float("nan")

    return TrackStats(
        parked_vehicles=len(jitter),
        parked_jitter_m=float(np.median(jitter)) if jitter else float("nan"),
        parked_step_m=float(np.median(step)) if step else float("nan"),
        parked_heading_step_deg=float(np.median(hstep)) if hstep else float("nan"),
        moving_vehicles=len(dv),
        speed_step_mps=rms(dv),
        position_speed_step_mps=rms(dvp),
        tracks=len(durations),
        track_median_s=float(np.median(durations)) if durations else float("nan"),
        gaps_per_track_min=float(gaps / minutes) if minutes else float("nan"),
    )
