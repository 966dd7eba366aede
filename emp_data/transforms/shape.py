"""One pass from a log to training scenarios: window -> filter -> normalize, one read, one write.

`shape_scenes(store, config, workers)` yields exactly the scenes that `emp window`, `emp filter` and
`emp normalize` in a row would write, in the same order. Two things make that exact rather than close:
between stages every column is cast to its schema dtype (what a store round trip does: e.g. window
summaries become float32 before the filter sees them), and each stage is the same function the
single-stage command runs. The windows of a log are cut in blocks (`blocks.py`), the units of work that
`map_ordered` hands to `workers` processes; results come back in block order, so the output does not
depend on the number of workers.

`emp window` alone runs through here too (no filter, no normalize): its scenarios share the log's map,
which workers do not send back; the parent attaches its own copy, so the map is stored once per log.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from emp_data.execution import map_ordered
from emp_data.scene import MapData, Scene
from emp_data.schema import TABLES
from emp_data.storage.writer import FlatBlock, flat_block
from emp_data.transforms.blocks import LogMeta, WindowBlock, plan_blocks, window_block
from emp_data.transforms.filter import FilterConfig, FilterReport, filter_block
from emp_data.transforms.normalize import normalize_scene
from emp_data.transforms.window import MapShare, WindowConfig, WindowReport

FILTER_BATCH = 128  # windowed scenarios filtered at once (`filter_block`): few numpy calls, bounded memory
_MAP_TABLES = ("lanes", "lane_points", "lane_links", "polygons", "polygon_points")


@dataclass(frozen=True)
class ShapeConfig:
    window: WindowConfig
    filter: FilterConfig | None = None
    normalize: bool = False
    precision: str = "exact"  # normalize's --precision


@dataclass
class ShapeReport:
    window: WindowReport = field(default_factory=WindowReport)
    filter: FilterReport = field(default_factory=FilterReport)
    blocks: int = 0

    def add(self, other: ShapeReport) -> None:
        self.window.add(other.window)
        self.filter.add(other.filter)
        self.blocks += other.blocks


def _cast(cols: dict[str, np.ndarray], table: str) -> dict[str, np.ndarray]:
    """The columns in their schema dtypes; the same dict when they already are (no copy)."""
    spec = TABLES[table]
    if all(k not in spec or spec[k].is_string or v.dtype == spec[k].dtype for k, v in cols.items()):
        return cols
    return {k: (v if k not in spec or spec[k].is_string else v.astype(spec[k].dtype, copy=False))
            for k, v in cols.items()}


def _conform_map(m: MapData) -> MapData:
    tables = {t: _cast(getattr(m, t), t) for t in _MAP_TABLES}
    if all(tables[t] is getattr(m, t) for t in _MAP_TABLES):
        return m  # the same object: maps shared by windows stay shared (and the filter's map index cached)
    return MapData(**tables)


def conform(scene: Scene) -> Scene:
    """The scene with every column in its schema dtype, as reading it back from a store gives it."""
    return Scene(**{**scene.__dict__, "agents": _cast(scene.agents, "agents"),
                    "states": _cast(scene.states, "states"), "map": _conform_map(scene.map)})


def log_map(store, i: int) -> MapData:
    """Scene i's map alone (a 1-hour log's states are not read for it), as a whole-scene read gives it."""
    return store.scene_map(i)


class _Worker:
    """One process's state: the open store, and the log it is working on (its agents and map)."""

    def __init__(self, path: str, config: ShapeConfig) -> None:
        from emp_data.store import open_store

        self.store = open_store(path)
        self.config = config
        self.meta: LogMeta | None = None
        self.map: MapData | None = None

    def run(self, block: WindowBlock) -> tuple[list[Scene], ShapeReport]:
        if self.meta is None or self.meta.index != block.scene:
            self.meta = LogMeta(self.store, block.scene)
            self.map = log_map(self.store, block.scene)
        cfg = self.config
        report = ShapeReport(blocks=1)
        windows = window_block(self.store, self.meta, block, cfg.window, self.map, report.window)
        if cfg.filter is None and not cfg.normalize:
            out = list(windows)
            for s in out:
                s.map = None  # the parent attaches its own copy of the shared map
            return out, report
        out = []
        while batch := list(itertools.islice(windows, FILTER_BATCH)):
            if cfg.filter is not None:  # many scenarios at once: they share the log's map
                batch = filter_block([conform(s) for s in batch], cfg.filter, report.filter)
            for s in batch:
                if cfg.normalize:
                    from emp_data.transforms.quantize import quantize_scene

                    s = quantize_scene(normalize_scene(conform(s)), cfg.precision)
                out.append(conform(s))
        return out, report


_WORKER: _Worker | None = None


def _init(path: str, config: ShapeConfig) -> None:
    global _WORKER
    _WORKER = _Worker(path, config)


def _run(block: WindowBlock) -> tuple[list[Scene], ShapeReport]:
    assert _WORKER is not None
    return _WORKER.run(block)


def _run_flat(block: WindowBlock) -> tuple[list[FlatBlock], ShapeReport]:
    """The block's scenarios flattened in the worker (normalized scenarios have maps of their own):
    what the writer stores, without pickling every scene's string columns to the parent."""
    scenes, report = _run(block)
    return ([flat_block(scenes)] if scenes else []), report


def shape_scenes(
    store, config: ShapeConfig, report: ShapeReport, *, workers: int = 1, on_block=None,
    max_blocks: int | None = None, scheduler: str | None = None, flat: bool = False,
) -> Iterator[Scene | FlatBlock]:
    """The shaped scenarios of every scene of `store`, in order (see the module docstring).

    `max_blocks` keeps only the first blocks of windows (a prefix of the output: benchmarks, previews).
    `scheduler` (or EMP_SCHEDULER): the blocks run on that Dask cluster, whose workers open the store by
    its path (a shared file system, or an s3:// URL); the output is the same. `flat`: where the scenarios
    are normalized, each block comes as one `FlatBlock` (for `StoreWriter.append`: the same bytes,
    without the cost of sending scenes between processes) instead of its scenes."""
    blocks = list(plan_blocks(store, config.window, report.window))  # a few ints per block
    if max_blocks is not None:
        blocks = blocks[:max_blocks]
    share = MapShare()
    current: tuple[int, MapData] | None = None
    path = os.fspath(store.path)
    fn = _run_flat if flat and config.normalize else _run
    for k, (scenes, rep) in enumerate(map_ordered(fn, blocks, workers=workers, initializer=_init,
                                                  initargs=(path, config), scheduler=scheduler)):
        report.add(rep)
        if scenes and isinstance(scenes[0], Scene) and scenes[0].map is None:
            i = blocks[k].scene
            if current is None or current[0] != i:
                current = (i, share.get(scenes[0].log_id, log_map(store, i)))
            for s in scenes:
                s.map = current[1]
        if on_block is not None:
            on_block(k + 1, len(blocks))
        yield from scenes
