"""Cut long scenes (fleet logs, simulations) into fixed-length scenarios: `emp window`.

A window is `history + future` seconds on the target rate's grid; its current step is the last
history step (AV2: 5 s + 6 s at 10 Hz is 110 steps, current step 49). Windows start every `stride`
seconds inside each gap-free segment of a scene's timeline, so a window never spans a gap and never
mixes two scenes (hence two logs). Each (window, focal agent) pair is one scenario; a window without an
eligible focal agent is counted in the report and not written.

Focal policies:
- `given`: the source's focal agent (AV2 / AV1), when it is valid over the whole window.
- `moving`: agents of `focal_types` valid over the whole window whose displacement between the
  window's first and last step is at least `min_motion` metres; at most `max_focal_per_window`
  of them, the ones that moved most first (ties: lower agent index first).
- `auto` (default): `given` for scenes that have a focal agent, `moving` for the others (logs).

Categories in the output: the window's focal agent is FOCAL. With `scored`, other agents of
`focal_types` valid over the whole window are SCORED. Under `given` every other agent keeps its source
category (AV2's scored tracks stay scored); under `moving` a source FOCAL / SCORED that is not the
focal / scored of this window becomes UNSCORED, the rest keep theirs.

All windows of one log share one MapData object (the store writes the map once per log).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict, dataclass, field

import numpy as np

from emp_data.errors import ConfigError, InputError
from emp_data.scene import MapData, Scene, agent_summaries, ranges_to_offsets
from emp_data.schema import ObjectType, TrackCategory
from emp_data.transforms.resample import (
    Runs,
    RunWindows,
    resample_runs,
    scene_runs,
    split_segments,
    trim_invalid,
)
from emp_data.transforms.select import take_agents

FOCAL_POLICIES = ("auto", "given", "moving")

# The types the published EMP supervises (its ignore_type list is static, background, construction,
# riderless_bicycle, unknown); trucks are vehicles for the model.
DYNAMIC_TYPES: tuple[int, ...] = tuple(
    int(t)
    for t in (
        ObjectType.VEHICLE,
        ObjectType.PEDESTRIAN,
        ObjectType.MOTORCYCLIST,
        ObjectType.CYCLIST,
        ObjectType.BUS,
        ObjectType.TRUCK,
    )
)


@dataclass(frozen=True)
class WindowConfig:
    history_s: float = 5.0
    future_s: float = 6.0
    stride_s: float = 1.0
    hz: float | None = 10.0  # None: keep each scene's own rate
    focal: str = "auto"
    focal_types: tuple[int, ...] = DYNAMIC_TYPES
    min_motion: float = 2.0
    max_focal_per_window: int | None = None
    scored: bool = False
    # Crop around the focal agent (see crop_keep): metres at the current step; None keeps every agent.
    radius: float | None = 150.0

    def steps(self, hz: float) -> tuple[int, int, int]:
        """(history, future, stride) in steps at `hz`; each must be a whole number of steps."""
        out = []
        for name, seconds in (("history", self.history_s), ("future", self.future_s), ("stride", self.stride_s)):
            n = seconds * hz
            if abs(n - round(n)) > 1e-6:
                raise ConfigError(f"--{name} {seconds} s is not a whole number of steps at {hz:g} Hz")
            out.append(int(round(n)))
        h, f, s = out
        if h < 1 or f < 0 or s < 1:
            raise ConfigError(
                f"window needs at least one history step and a stride of at least one step "
                f"(got {h} history, {f} future, {s} stride steps at {hz:g} Hz)"
            )
        return h, f, s

    def check(self) -> None:
        if self.focal not in FOCAL_POLICIES:
            raise ConfigError(f"unknown focal policy {self.focal!r}; choose one of {', '.join(FOCAL_POLICIES)}")
        if self.max_focal_per_window is not None and self.max_focal_per_window < 1:
            raise ConfigError("--max-focal-per-window must be at least 1")
        if self.min_motion < 0:
            raise ConfigError("--min-motion must be >= 0")
        if self.radius is not None and not self.radius > 0:
            raise ConfigError(f"--radius must be > 0 metres (0 on the command line: no crop), got {self.radius}")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["focal_types"] = [ObjectType(t).name.lower() for t in self.focal_types]
        return d


@dataclass
class WindowReport:
    scenes_in: int = 0
    segments: int = 0
    gaps: int = 0
    short_segments: int = 0  # gap-free segments shorter than one window
    windows: int = 0
    windows_without_focal: int = 0
    scenarios: int = 0
    per_policy: dict[str, int] = field(default_factory=dict)
    # the crop, summed over scenarios: agents seen in the window, and those each rule dropped
    agents_in: int = 0
    agents_out: int = 0
    dropped_not_observed_at_current: int = 0
    dropped_radius: int = 0

    def add(self, other: WindowReport) -> None:
        for k in ("scenes_in", "segments", "gaps", "short_segments", "windows", "windows_without_focal", "scenarios",
                  "agents_in", "agents_out", "dropped_not_observed_at_current", "dropped_radius"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        for k, v in other.per_policy.items():
            self.per_policy[k] = self.per_policy.get(k, 0) + v

    def as_dict(self) -> dict:
        return asdict(self)


class MapShare:
    """Reuse one MapData object for all scenes of a log whose maps are equal, so windows of a log
    cut from several source scenes still share one stored map."""

    def __init__(self) -> None:
        self._by_log: dict[str, list[MapData]] = {}

    def get(self, log_id: str, m: MapData) -> MapData:
        known = self._by_log.setdefault(log_id, [])
        for k in known:
            if k is m or _maps_equal(k, m):
                return k
        known.append(m)
        return m


def _maps_equal(a: MapData, b: MapData) -> bool:
    for table in ("lanes", "lane_points", "lane_links", "polygons", "polygon_points"):
        ca, cb = getattr(a, table), getattr(b, table)
        if ca.keys() != cb.keys():
            return False
        for name in ca:
            if len(ca[name]) != len(cb[name]) or not np.array_equal(ca[name], cb[name]):
                return False
    return True


def resolve_policy(scene: Scene, config: WindowConfig) -> str:
    policy = config.focal
    if policy == "auto":
        policy = "given" if scene.focal_agent >= 0 else "moving"
    if policy == "given" and scene.focal_agent < 0:
        raise InputError(
            f"scene {scene.scene_id}: --focal given but the scene has no focal agent; use --focal moving"
        )
    return policy


def window_scene(
    scene: Scene, config: WindowConfig, report: WindowReport | None = None, map_share: MapShare | None = None
) -> Iterator[Scene]:
    """Yield the scenarios of one scene, in order: segment, window start, focal rank."""
    config.check()
    report = report if report is not None else WindowReport()
    report.scenes_in += 1
    hz = float(config.hz) if config.hz else float(scene.hz)
    n_hist, n_fut, stride = config.steps(hz)
    n_win = n_hist + n_fut
    policy = resolve_policy(scene, config)
    log_id = scene.log_id or scene.scene_id
    shared_map = map_share.get(log_id, scene.map) if map_share is not None else scene.map
    segments = split_segments(scene)
    report.segments += len(segments)
    report.gaps += max(len(segments) - 1, 0)

    for a, b in segments:
        runs = resample_runs(scene_runs(scene, a, b), float(scene.hz), hz)
        if runs.num_steps < n_win:
            report.short_segments += 1
            continue
        starts = range(0, runs.num_steps - n_win + 1, stride)
        yield from window_runs(scene, runs, starts, policy, config, report, shared_map)


def window_runs(
    scene: Scene, runs: Runs, starts: range, policy: str, config: WindowConfig, report: WindowReport,
    shared_map: MapData,
) -> Iterator[Scene]:
    """The scenarios of the windows starting at `starts` (steps of `runs`' grid), in order: window
    start, focal rank. `runs` is one gap-free segment of `scene` on the target grid."""
    hz = float(config.hz) if config.hz else float(scene.hz)
    n_hist, n_fut, _ = config.steps(hz)
    n_win = n_hist + n_fut
    log_id = scene.log_id or scene.scene_id
    focal_types = np.asarray(config.focal_types, dtype=np.int8)
    object_type = scene.agents["object_type"]
    index = RunWindows(runs, n_win)
    for start in starts:
        report.windows += 1
        win = trim_invalid(index.clip(start, start + n_win))
        focals, full = _eligible(win, policy, scene, n_win, focal_types, object_type, config)
        if len(focals) == 0:
            report.windows_without_focal += 1
            continue
        base = _window_agents(scene, win)  # shared by the window's scenarios
        keep = crop_keep(win, focals, n_hist - 1, config.radius, report)
        for k, local in enumerate(focals):
            report.scenarios += 1
            report.per_policy[policy] = report.per_policy.get(policy, 0) + 1
            yield _make_scene(
                scene, win, base, int(local), policy, full, focal_types, config.scored, shared_map, hz,
                n_win, n_hist, log_id, None if keep is None else keep[k],
            )


def crop_keep(
    win: Runs, focals: np.ndarray, current: int, radius: float | None, report: WindowReport
) -> list[np.ndarray] | None:
    """Per focal agent, the window's runs its scenario keeps (indices, in run order); None: all.

    The crop keeps exactly the agents that `emp filter`'s first radius rules could keep: those with a
    valid state at the current step (rule 2, on in the published filter) whose position there is at
    most `radius` metres (L2) from the focal agent's (rule 3), computed with the same float64
    expression, plus the focal agent. A later `emp filter --radius R` with the same or a smaller R
    therefore keeps the same agents, lanes and bytes as on the uncropped window (tested). The lanes
    are not cropped: every window of a log keeps sharing the log's one stored map.
    """
    n = len(win.count)
    report.agents_in += n * len(focals)
    if radius is None:
        report.agents_out += n * len(focals)
        return None
    offsets = win.offsets()
    at = current - win.first
    seen = (at >= 0) & (at < win.count)
    rows = np.where(seen, offsets + at, 0)
    seen &= win.states["valid"][rows] if n else seen
    px = np.where(seen, win.states["x"][rows], np.nan)
    py = np.where(seen, win.states["y"][rows], np.nan)
    cx, cy = px[focals], py[focals]
    with np.errstate(invalid="ignore"):
        near = ~(((px[None, :] - cx[:, None]) ** 2 + (py[None, :] - cy[:, None]) ** 2) > radius**2)
    near &= seen[None, :]
    near[np.arange(len(focals)), focals] = True
    # the focal agent is valid over the whole window, so it is always seen: every unseen run is dropped
    unseen = int((~seen).sum()) * len(focals)
    kept = int(near.sum())
    report.agents_out += kept
    report.dropped_not_observed_at_current += unseen
    report.dropped_radius += n * len(focals) - kept - unseen
    return [np.flatnonzero(row) for row in near]


def window_scenes(
    scenes: Iterator[Scene] | list[Scene], config: WindowConfig, report: WindowReport | None = None
) -> Iterator[Scene]:
    """Window a stream of scenes; maps are shared per log across the whole stream."""
    share = MapShare()
    for scene in scenes:
        yield from window_scene(scene, config, report, share)


def _eligible(
    win: Runs,
    policy: str,
    scene: Scene,
    n_win: int,
    focal_types: np.ndarray,
    object_type: np.ndarray,
    config: WindowConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """(focal candidates as indices into the window's runs, in rank order; mask of runs valid at
    every step of the window)."""
    offsets = win.offsets()
    # trim_invalid leaves no empty run, so reduceat sees no empty slice
    valid_count = (
        np.add.reduceat(win.states["valid"].astype(np.int64), offsets) if len(offsets) else offsets
    )
    full = (win.first == 0) & (win.count == n_win) & (valid_count == n_win)
    if policy == "given":
        cand = np.flatnonzero(full & (win.agent == scene.focal_agent))
        return cand, full
    typed = np.isin(object_type[win.agent], focal_types)
    cand = np.flatnonzero(full & typed)
    if len(cand) == 0:
        return cand, full
    first_row = offsets[cand]
    last_row = first_row + win.count[cand] - 1
    x, y = win.states["x"], win.states["y"]
    motion = np.hypot(x[last_row] - x[first_row], y[last_row] - y[first_row])
    ok = motion >= config.min_motion
    cand, motion = cand[ok], motion[ok]
    order = np.lexsort((cand, -motion))  # most motion first, then lower agent index
    cand = cand[order]
    if config.max_focal_per_window is not None:
        cand = cand[: config.max_focal_per_window]
    return cand, full


def _window_agents(src: Scene, win: Runs) -> dict[str, np.ndarray]:
    agent = win.agent
    agents = {
        "track_id": src.agents["track_id"][agent],
        "object_type": src.agents["object_type"][agent],
        "category": src.agents["category"][agent],
        "first_step": win.first.astype(np.int32),
        "step_count": win.count.astype(np.int32),
        "state_start": ranges_to_offsets(win.count),
        "length": src.agents["length"][agent],
        "width": src.agents["width"][agent],
    }
    agents.update(agent_summaries(agents, win.states))
    return {name: agents[name] for name in src.agents}  # keep the schema's column order


def _make_scene(
    src: Scene,
    win: Runs,
    base: dict[str, np.ndarray],
    focal: int,
    policy: str,
    full: np.ndarray,
    focal_types: np.ndarray,
    scored: bool,
    shared_map: MapData,
    hz: float,
    n_win: int,
    n_hist: int,
    log_id: str,
    keep: np.ndarray | None = None,
) -> Scene:
    agent = win.agent
    category = base["category"].astype(np.int8).copy()
    if policy != "given":  # the source's focal / scored choice does not carry over to a new focal
        demote = (category == int(TrackCategory.FOCAL)) | (category == int(TrackCategory.SCORED))
        category[demote] = int(TrackCategory.UNSCORED)
    if scored:
        score = full & np.isin(src.agents["object_type"][agent], focal_types)
        category[score] = int(TrackCategory.SCORED)
    category[focal] = int(TrackCategory.FOCAL)
    agents = dict(base)
    agents["category"] = category
    ts = win.timestamps_ns
    track = str(src.agents["track_id"][agent[focal]])
    scene = Scene(
        scene_id=f"{src.scene_id}/{int(ts[0])}/{track}",
        num_steps=n_win,
        hz=hz,
        agents=agents,
        states=win.states,
        timestamps_ns=ts,
        map=shared_map,
        log_id=log_id,
        city=src.city,
        split=src.split,
        current_step=n_hist - 1,
        focal_agent=focal,
        has_future=True,
        origin=src.origin,
    )
    if keep is None or len(keep) == len(agent):
        return scene
    return take_agents(scene, keep)
