"""Window a long log block by block: memory bounded by a window, not by the log, and every block a unit
of work for `emp_data.execution.map_ordered`.

`plan_blocks` walks each source scene's timestamps (8 bytes a step) and cuts every gap-free segment into
blocks of consecutive window starts. `read_block` reads only the state rows of the source steps a block
needs (the agents overlapping them, each clipped to that span), so a 1-hour city log is never loaded
whole. The block's windows are then cut by `window_runs`, the same code `window_scene` runs on a whole
scene, on the same target grid: a block's first window start is a multiple of the stride and of the
rate ratio's denominator, so every target step falls on the same source position as in the whole
segment, and the scenarios (bytes included) do not depend on how the log was cut into blocks or how many
processes ran them.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from emp_data.datasets import scene_home
from emp_data.scene import MapData, Scene, ranges_to_offsets
from emp_data.schema import TABLES
from emp_data.transforms.resample import rate_fraction, resample_runs, scene_runs, segment_bounds
from emp_data.transforms.select import STATE_COLUMNS
from emp_data.transforms.window import WindowConfig, WindowReport, resolve_policy, window_runs

AGENT_COLUMNS = tuple(TABLES["agents"])  # all of them, in the schema's order (as a whole-scene read has them)
BLOCK_WINDOWS = 1  # window starts per block (rounded up to what the rate ratio needs): a city window is
# ~500 scenarios, ~50 MB in memory, and a block is what each worker holds and sends back


@dataclass(frozen=True)
class WindowBlock:
    scene: int  # index of the source scene in its store
    src_start: int  # source steps [src_start, src_stop) this block reads
    src_stop: int
    n_windows: int  # windows starting at 0, stride, ... on the block's target grid
    policy: str


class LogMeta:
    """What a worker keeps of one source scene: its row in the scenes table, its agents (small:
    one row per track) and its timestamps; its states stay on disk until a block needs them.

    `index` numbers the scene in `store` (a dataset of shards too); `home` is the store that holds its
    rows (the scene's shard, where the row ranges of its scenes-table row point), `home_index` its
    index there."""

    def __init__(self, store, i: int) -> None:
        self.index = i
        home, i = scene_home(store, i)
        self.home, self.home_index = home, i
        s = home.scene_table
        self.scene_id = str(s["scene_id"][i])
        self.log_id = str(s["log_id"][i])
        self.city, self.split = str(s["city"][i]), str(s["split"][i])
        self.hz = float(s["hz"][i])
        self.focal_agent = int(s["focal_agent"][i])
        self.current_step = int(s["current_step"][i])
        self.origin = (float(s["origin_x"][i]), float(s["origin_y"][i]), float(s["origin_heading"][i]))
        a0, na = int(s["agent_start"][i]), int(s["agent_count"][i])
        self.agents = home.read_columns("agents", list(AGENT_COLUMNS), np.array([a0]), np.array([na]))
        t0, nt = int(s["step_start"][i]), int(s["num_steps"][i])
        self.timestamps = home.column("timestamps", "timestamp_ns", t0, t0 + nt)

    def stub(self) -> Scene:
        """A scene with this log's identity and agents but no states (for the focal policy)."""
        return Scene(scene_id=self.scene_id, num_steps=len(self.timestamps), hz=self.hz, agents=self.agents,
                     states={}, timestamps_ns=self.timestamps, log_id=self.log_id, city=self.city,
                     split=self.split, current_step=self.current_step, focal_agent=self.focal_agent,
                     origin=self.origin)


def plan_blocks(store, config: WindowConfig, report: WindowReport) -> Iterator[WindowBlock]:
    """The blocks of every scene of `store`, in scene then time order; segment counts go to `report`."""
    config.check()
    for i in range(len(store)):
        meta = LogMeta(store, i)
        yield from plan_scene(meta, config, report)


def plan_scene(meta: LogMeta, config: WindowConfig, report: WindowReport) -> Iterator[WindowBlock]:
    report.scenes_in += 1
    hz = float(config.hz) if config.hz else meta.hz
    n_hist, n_fut, stride = config.steps(hz)
    n_win = n_hist + n_fut
    policy = resolve_policy(meta.stub(), config)
    ratio = rate_fraction(meta.hz) / rate_fraction(hz)  # source steps per target step
    p, q = ratio.numerator, ratio.denominator
    # a block starts where a target step is a whole source step and a window may start
    unit = math.lcm(stride, q)
    block_starts = max(1, -(-BLOCK_WINDOWS * stride // unit)) * unit  # target steps between block starts
    segments = segment_bounds(meta.timestamps, meta.hz, meta.scene_id)
    report.segments += len(segments)
    report.gaps += max(len(segments) - 1, 0)
    for a, b in segments:
        n_dst = ((b - a - 1) * q) // p + 1 if b > a else 0
        if n_dst < n_win:
            report.short_segments += 1
            continue
        last_start = n_dst - n_win  # window starts 0, stride, ... <= last_start
        for j0 in range(0, last_start + 1, block_starts):
            n_windows = (min(j0 + block_starts - 1, last_start) - j0) // stride + 1
            last_step = j0 + (n_windows - 1) * stride + n_win - 1  # target step
            src_start = a + j0 * p // q
            src_stop = min(b, a + (last_step * p) // q + 2)  # +1: the interpolation's upper row
            yield WindowBlock(meta.index, src_start, src_stop, n_windows, policy)


def read_block(store, meta: LogMeta, block: WindowBlock) -> Scene:
    """The source scene clipped to the block's steps: the overlapping agents (source order) with the
    state rows of those steps, read as ranges from the scene's own store (`meta.home`: for a dataset
    of shards, the shard; `store` is the dataset)."""
    ag = meta.agents
    first = ag["first_step"].astype(np.int64)
    count = ag["step_count"].astype(np.int64)
    lo = np.maximum(first, block.src_start)
    hi = np.minimum(first + count, block.src_stop)
    idx = np.flatnonzero(hi > lo)
    n = hi[idx] - lo[idx]
    starts = ag["state_start"].astype(np.int64)[idx] + lo[idx] - first[idx]
    states = meta.home.read_columns("states", list(STATE_COLUMNS), starts, n)
    agents = {name: ag[name][idx] for name in AGENT_COLUMNS}
    agents["first_step"] = (lo[idx] - block.src_start).astype(np.int32)
    agents["step_count"] = n.astype(np.int32)
    agents["state_start"] = ranges_to_offsets(n)
    focal = meta.focal_agent
    if focal >= 0:
        where = np.flatnonzero(idx == focal)
        focal = int(where[0]) if len(where) else -2  # -2: the given focal is not in this block
    return Scene(
        scene_id=meta.scene_id, num_steps=block.src_stop - block.src_start, hz=meta.hz, agents=agents,
        states=states, timestamps_ns=meta.timestamps[block.src_start : block.src_stop], log_id=meta.log_id,
        city=meta.city, split=meta.split, current_step=meta.current_step, focal_agent=focal, origin=meta.origin,
    )


def window_block(
    store, meta: LogMeta, block: WindowBlock, config: WindowConfig, shared_map: MapData, report: WindowReport
) -> Iterator[Scene]:
    """The scenarios of one block: exactly those `window_scene` yields for these windows."""
    sub = read_block(store, meta, block)  # (a given focal outside the block: its windows have no focal)
    hz = float(config.hz) if config.hz else meta.hz
    _, _, stride = config.steps(hz)
    runs = resample_runs(scene_runs(sub, 0, sub.num_steps), meta.hz, hz)
    yield from window_runs(sub, runs, range(0, block.n_windows * stride, stride), block.policy, config, report,
                           shared_map)
