"""Shaping as units of work whose tasks write durable parts straight into the destination.

What `emp window`, `emp shape` and `emp normalize` run on a Dask cluster (`--scheduler`), and for an
output on object storage: the client plans units and commits; each unit's task opens the source store
itself (by its path or URL, once per worker process: `_open`), shapes its unit and writes one part
(`emp_data.unit_parts`). No scene travels through the client.

- Window and shape: a unit is a run of consecutive window blocks of one source scene (`blocks.py`),
  as many as keep its output to about `UNIT_STATE_ROWS` state rows.
- Normalize: a unit is a run of consecutive scenes of about `UNIT_STATE_ROWS` states.

The bytes equal the local run's. The windows of `emp window` share their log's map, which a local run
stores once per log (`MapShare`: per log id, one map object for equal maps): here each unit's scenes
use a keyed map part (`write_map_part(..., key)`), written by the first unit of that map, and the commit
puts it where the local run writes the map. Every other stage gives each scenario a map of its own,
stored in the scenario's part as a local run stores it.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from emp_data.datasets import ManifestStore, MultiStore, scene_home
from emp_data.errors import EmpError, StoreError
from emp_data.execution import scheduler_address
from emp_data.objstore import is_url
from emp_data.scene import Scene
from emp_data.transforms.blocks import LogMeta, WindowBlock, plan_blocks
from emp_data.transforms.filter import FilterConfig, FilterReport, filter_scene
from emp_data.transforms.shape import ShapeConfig, ShapeReport, _Worker, log_map
from emp_data.transforms.window import WindowReport, _maps_equal
from emp_data.unit_parts import (
    UnitResult,
    UnitStoreWriter,
    run_unit_job,
    write_map_part,
    write_unit_part,
    write_unit_runs,
)

UNIT_STATE_ROWS = 1 << 21  # ~2 M state rows (~60 MB of scenes) per unit: a task's memory, a part's size
MAX_BLOCKS_PER_UNIT = 64
MAX_SCENES_PER_UNIT = 512


@dataclass(frozen=True)
class BlockUnit:
    """Consecutive window blocks of one source scene; `map_key`: window-only jobs, the key of the map
    part its scenes use, which the unit writes when `writes_map` (the first unit of that map)."""

    blocks: tuple[WindowBlock, ...]
    map_key: str | None = None
    writes_map: bool = False


@dataclass(frozen=True)
class SceneUnit:
    """Scenes [start, stop) of the source store, each through a per-scene stage. `epochs`: per scene,
    which of a local run's map objects it reads (see `local_map_epochs`); empty where no stage can keep a
    source map whole (normalize). `shard_epochs`: the task works the epochs out itself, from the scenes
    table of each shard it opens (a unit planned from a dataset's manifest: the client opened no shard)."""

    start: int
    stop: int
    epochs: tuple[int, ...] = ()
    shard_epochs: bool = False


@dataclass(frozen=True)
class NormalizeStep:
    """normalize (then round to `precision`) one scene: what `emp normalize` does to each."""

    precision: str = "exact"

    def __call__(self, scene: Scene, report: ShapeReport) -> Scene:
        from emp_data.transforms.normalize import normalize_scene
        from emp_data.transforms.quantize import quantize_scene

        return quantize_scene(normalize_scene(scene), self.precision)


@dataclass(frozen=True)
class FilterStep:
    """`emp filter`'s rules on one scene; its counts go to the unit's report."""

    config: FilterConfig

    def __call__(self, scene: Scene, report: ShapeReport) -> Scene:
        return filter_scene(scene, self.config, report.filter)


@dataclass(frozen=True)
class Job:
    """What every task of one shaping job needs: the source and what to do (small, sent with each task)."""

    source: str
    config: ShapeConfig | None = None  # block jobs (window, shape)
    source_hash: str = ""  # the source's content hash: a worker never reuses a store replaced since
    step: Callable[[Scene, ShapeReport], Scene] | None = None  # scene jobs (filter, normalize)
    command: str = ""  # for the message of a shard that fails validation (see `tasks_validate`)


# --- worker side ----------------------------------------------------------------------------------
_local = threading.local()  # per worker thread: a worker's threads must not share a _Worker's current log


def _open(job: Job):
    """This thread's open source store (and block state) for `job`: opened once per worker, not per task."""
    key = (job.source, job.source_hash, repr(job.config))
    cache = getattr(_local, "jobs", None)
    if cache is None or cache[0] != key:
        if job.config is not None:
            cache = (key, _Worker(job.source, job.config))
        else:
            from emp_data.store import open_store

            cache = (key, open_store(job.source))
        store = cache[1].store if job.config is not None else cache[1]
        if job.source_hash and _content_hash(store) != job.source_hash:
            # (e.g. an --overwrite of the source switched its generation after the client planned the job)
            raise StoreError(f"{job.source}: the source store was replaced while this job ran (content hash "
                             f"{_content_hash(store)}, planned on {job.source_hash}); run the command again")
        _local.jobs = cache
    return cache[1]


def _check_shards(job: Job, store, unit: BlockUnit | SceneUnit) -> None:
    """Validate the shards of a manifest dataset this unit reads, each once per worker thread.

    The client of a job on a manifest dataset does not validate it (`tasks_validate`: that would read
    every shard on one machine), so each task checks what it reads, with `require_valid`'s message."""
    if not isinstance(store, ManifestStore):
        return
    from emp_data.validate import validate_store

    done = getattr(_local, "validated", None)
    if done is None or done[0] != job.source_hash:
        done = _local.validated = (job.source_hash, set())
    scenes = range(unit.start, unit.stop) if isinstance(unit, SceneUnit) else sorted({b.scene for b in unit.blocks})
    for k in _shard_indices(store, scenes):
        path = store.shards.path(k)
        if path in done[1]:
            continue
        report = validate_store(path)
        if not report.ok:
            more = len(report.violations) - 1
            extra = f" (and {more} more problem(s): run emp validate {report.path})" if more else ""
            raise EmpError(f"{report.path}: not a valid store, emp {job.command or 'shaping'} refuses it: "
                           f"{report.violations[0]}{extra}")
        done[1].add(path)


def _shard_indices(store: ManifestStore, scenes) -> list[int]:
    """The shards (indices in the manifest) that hold `scenes` (ascending scene indices)."""
    offsets = _manifest_offsets(store)
    return sorted({int(np.searchsorted(offsets, i, side="right")) - 1 for i in scenes})


def _manifest_offsets(store: ManifestStore) -> np.ndarray:
    return np.cumsum([0] + [int(e["scenes"]) for e in store.manifest["shards"]])


def run_shape_unit(task: tuple[str, int, tuple[Job, BlockUnit | SceneUnit]]) -> UnitResult:
    """A unit's task: shape it and write its part into `parts` (a top-level function: it pickles by name)."""
    parts, index, (job, unit) = task
    if isinstance(unit, SceneUnit):
        return _scene_unit(parts, index, job, unit)
    worker = _open(job)
    _check_shards(job, worker.store, unit)
    report = ShapeReport()
    scenes: list[Scene] = []
    for block in unit.blocks:
        out, rep = worker.run(block)
        report.add(rep)
        scenes.extend(out)
    entries = [_report_json(report)]
    if unit.map_key is None:
        return write_unit_part(parts, index, scenes, entries=entries)
    shared = worker.map  # the log's map, read once per log by the worker (window-only: scenes come back bare)
    if unit.writes_map:
        write_map_part(parts, shared, unit.map_key)
    for s in scenes:
        s.map = shared
    return write_unit_part(parts, index, scenes, entries=entries, shared_map=shared, map_key=unit.map_key)


def _scene_unit(parts: str, index: int, job: Job, unit: SceneUnit) -> UnitResult:
    """Each scene through the job's step; a scene the step left with its source map (a filter that cut
    nothing) keeps sharing that map, as in a local run: such scenes go in runs that use the map's keyed
    part, the others hold their own maps."""
    store = _open(job)
    _check_shards(job, store, unit)
    assert job.step is not None
    report = ShapeReport()
    runs: list[tuple[list[Scene], Any, str | None]] = []
    written: set[str] = set()
    keys = _MapKeys(store, unit)
    for k, scene in enumerate(store.scenes(range(unit.start, unit.stop))):
        out = job.step(scene, report)
        key = None
        if out.map is scene.map and (unit.epochs or unit.shard_epochs):
            key = keys(unit.start + k, k)
            if key not in written:  # (other units may write it too: the same bytes under the same name)
                write_map_part(parts, out.map, key)
                written.add(key)
        if not runs or (key is not None and runs[-1][2] != key):
            # a run uses at most one keyed map, and starts with its first scene that uses it: the commit puts
            # the map part just before the run, where a local run writes the map (the other scenes of the
            # run hold maps of their own)
            runs.append(([], out.map if key is not None else None, key))
        runs[-1][0].append(out)
    return write_unit_runs(parts, index, runs, entries=[_report_json(report)])


class _MapKeys:
    """The key of the stored map (and map epoch) a scene of a unit reads: equal keys, one shared map.

    From the client's epochs (`unit.epochs`) and the store's scenes table; for a unit planned from a
    manifest (`unit.shard_epochs`), from the scenes table of the scene's own shard, whose epochs this
    task works out (`_store_map_epochs`: a local run's stream starts every shard with an epoch of its
    own, so the shard's index and its own epoch name the same epochs as the client's global count)."""

    def __init__(self, store, unit: SceneUnit) -> None:
        self.store, self.unit = store, unit
        self.epochs: dict[int, np.ndarray] = {}
        self.offsets = _manifest_offsets(store) if unit.shard_epochs else None

    def __call__(self, i: int, k: int) -> str:
        if not self.unit.shard_epochs:
            s, j, prefix, epoch = self.store.scene_table, i, "", self.unit.epochs[k]
        else:
            shard = int(np.searchsorted(self.offsets, i, side="right")) - 1
            home, j = scene_home(self.store, i)
            s = home.scene_table
            if shard not in self.epochs:
                self.epochs[shard] = _store_map_epochs(s, len(home))
            prefix, epoch = f"q{shard}-", int(self.epochs[shard][j])
        return (f"{prefix}m{int(s['lane_start'][j])}-{int(s['lane_count'][j])}-{int(s['polygon_start'][j])}-"
                f"{int(s['polygon_count'][j])}-e{epoch}")


def _report_json(report: ShapeReport) -> dict[str, Any]:
    return {"window": asdict(report.window), "filter": asdict(report.filter), "blocks": report.blocks}


def _report_from(d: dict[str, Any]) -> ShapeReport:
    return ShapeReport(WindowReport(**d["window"]), FilterReport(**d["filter"]), int(d["blocks"]))


# --- the client's plan ----------------------------------------------------------------------------
def _estimated_rows(meta: LogMeta, block: WindowBlock) -> int:
    """An upper bound of a block's output state rows: every overlapping agent a focal, each scenario
    holding every overlapping agent over the block's steps."""
    first = meta.agents["first_step"].astype(np.int64)
    last = first + meta.agents["step_count"].astype(np.int64)
    n = int(np.count_nonzero((last > block.src_start) & (first < block.src_stop)))
    return max(1, n * n * (block.src_stop - block.src_start) // max(1, block.n_windows))


def plan_block_units(store, config: ShapeConfig, report: ShapeReport, window_only: bool) -> list[BlockUnit]:
    """The units of a window or shape job, in output order; segment counts go to `report` (as locally)."""
    blocks = list(plan_blocks(store, config.window, report.window))
    keys = _map_keys(store) if window_only else {}
    units: list[BlockUnit] = []
    seen: set[str] = set()
    run: list[WindowBlock] = []
    rows = 0
    meta: LogMeta | None = None

    def close() -> None:
        nonlocal run, rows
        if run:
            key = keys.get(run[0].scene) if window_only else None
            units.append(BlockUnit(tuple(run), key, key is not None and key not in seen))
            if key is not None:
                seen.add(key)
        run, rows = [], 0

    for b in blocks:
        if meta is None or meta.index != b.scene:
            close()
            meta = LogMeta(store, b.scene)
        est = _estimated_rows(meta, b)
        if run and (rows + est > UNIT_STATE_ROWS or len(run) >= MAX_BLOCKS_PER_UNIT):
            close()
        run.append(b)
        rows += est
    close()
    return units


def _map_keys(store) -> dict[int, str]:
    """Per source scene, the key of the map its windows use: scenes of one log id with equal maps share
    one, as `MapShare` makes them share one object in a local run."""
    s = store.scene_table
    by_log: dict[str, list[int]] = {}
    keys: dict[int, str] = {}
    for i in range(len(store)):
        firsts = by_log.setdefault(str(s["log_id"][i]), [])
        for j in firsts:  # (a log id seen before: rare, then its maps are compared)
            if _same_map(store, i, j):
                keys[i] = keys[j]
                break
        else:
            firsts.append(i)
            keys[i] = f"s{i:09d}"
    return keys


def _same_map(store, i: int, j: int) -> bool:
    (a, ia), (b, jb) = scene_home(store, i), scene_home(store, j)
    cols = ("lane_start", "lane_count", "polygon_start", "polygon_count")
    # equal row ranges are one stored map only within one store (a dataset's shards count rows apart)
    if a.path == b.path and all(a.scene_table[c][ia] == b.scene_table[c][jb] for c in cols):
        return True
    return _maps_equal(log_map(store, i), log_map(store, j))


def plan_scene_units(store, keeps_maps: bool = False) -> list[SceneUnit]:
    """Runs of consecutive scenes of about UNIT_STATE_ROWS states (at most MAX_SCENES_PER_UNIT);
    `keeps_maps`: the step may leave a scene its source map (filter), so the units carry map epochs.
    A dataset of shards committed as a manifest is planned from the manifest alone (`plan_manifest_units`)."""
    if isinstance(store, ManifestStore):
        return plan_manifest_units(store, keeps_maps)
    s = store.scene_table
    rows = s["agent_count"].astype(np.int64) * s["num_steps"].astype(np.int64)
    epochs = local_map_epochs(store) if keeps_maps else None
    units, start, acc = [], 0, 0

    def unit(a: int, b: int) -> SceneUnit:
        return SceneUnit(a, b, () if epochs is None else tuple(int(e) for e in epochs[a:b]))

    for i, r in enumerate(rows.tolist()):
        if i > start and (acc + r > UNIT_STATE_ROWS or i - start >= MAX_SCENES_PER_UNIT):
            units.append(unit(start, i))
            start, acc = i, 0
        acc += r
    if start < len(rows):
        units.append(unit(start, len(rows)))
    return units


def plan_manifest_units(store: ManifestStore, keeps_maps: bool = False) -> list[SceneUnit]:
    """The units of a scene job on a manifest dataset, from the manifest's entries only: no shard is
    opened on the client (each task opens the shards of its unit).

    A unit never splits a shard it could hold whole: consecutive whole shards join one unit while it stays
    within UNIT_STATE_ROWS stored states (the entry's `counts["states"]`) and MAX_SCENES_PER_UNIT scenes;
    a larger shard is cut into as few near-equal runs of scenes as keep both bounds on average. With
    `keeps_maps` each task works out its scenes' map epochs from their shard (`SceneUnit.shard_epochs`)."""
    units: list[SceneUnit] = []
    start = acc_rows = acc_scenes = 0
    offset = 0

    def close() -> None:
        nonlocal start, acc_rows, acc_scenes
        if acc_scenes:
            units.append(SceneUnit(start, start + acc_scenes, shard_epochs=keeps_maps))
        start, acc_rows, acc_scenes = offset, 0, 0

    for entry in store.manifest["shards"]:
        n, rows = int(entry["scenes"]), int(entry.get("counts", {}).get("states", 0))
        pieces = max(1, -(-n // MAX_SCENES_PER_UNIT), -(-rows // UNIT_STATE_ROWS))
        if pieces == 1 and acc_scenes and (acc_rows + rows > UNIT_STATE_ROWS or acc_scenes + n > MAX_SCENES_PER_UNIT):
            close()
        if pieces == 1:
            acc_rows, acc_scenes = acc_rows + rows, acc_scenes + n
        elif n:
            close()
            cuts = [offset + n * p // pieces for p in range(pieces + 1)]
            units.extend(SceneUnit(a, b, shard_epochs=keeps_maps) for a, b in zip(cuts, cuts[1:], strict=False)
                         if b > a)
        offset += n
        if pieces > 1:
            start = offset
    close()
    return units


def runs_as_units(*, planned: bool, shards: bool, scheduler: str | None, out, workers: int, streaming: bool) -> bool:
    """Whether a shaping job runs as planned units (`planned`: the command can plan them) with durable
    parts: a dataset of shards, a cluster (`scheduler`, or $EMP_SCHEDULER), an object-store output, or
    a streaming transform (no pool of its own) with `workers` > 1. Otherwise it streams in this process."""
    return shards or (planned and (scheduler_address(scheduler) is not None or is_url(out)
                                   or (workers > 1 and streaming)))


def tasks_validate(store, as_units: bool) -> bool:
    """Whether the tasks, not the client, validate `store`: a manifest dataset worked as units, whose
    client must not read every shard (`_check_shards`). Otherwise the client runs `require_valid`."""
    return as_units and isinstance(store, ManifestStore)


def source_paths(store) -> list[str]:
    """What `store` reads, for `check_output_paths`: its path, or its shards' paths (none opened).

    A manifest dataset's shards lie inside its folder (the manifest allows no other path): the folder
    stands for them, with, on a local disk, the folders they lie in and the targets of those that are
    symbolic links (which may lead elsewhere), each once: a few paths to check, not 10,000."""
    if isinstance(store, ManifestStore):
        if is_url(store.folder):
            return [store.folder]
        paths = {store.folder}
        for k in range(len(store.shards)):
            shard = store.shards.path(k)
            paths.add(os.path.dirname(shard))
            if os.path.islink(shard):
                paths.add(os.path.realpath(shard))
        return sorted(paths)
    if isinstance(store, MultiStore):
        return [str(s.path) for s in store.shards]
    return [str(store.path)]


# What `run_transform`'s local stream reads with (`iter_scenes(batch_size=64)`), and when the reader's map
# cache starts over (more than 64 maps after a batch): see ScenarioStore.iter_scenes.
STREAM_BATCH = 64
STREAM_MAP_CACHE = 64


def local_map_epochs(store) -> np.ndarray:
    """Per scene, which generation of the reader's map cache a local run's stream reads it in.

    A local run shares one map object among the scenes of one stored map while the reader's cache holds
    it, and the writer stores a map object once: scenes of one map and one epoch share one stored map, a
    later epoch stores it again. The units reproduce exactly that from this plan.

    A dataset of shards streams each shard with a cache of its own (`MultiStore.iter_scenes`): every
    shard starts a new epoch, so no two shards share an epoch (their row ranges, which name a map
    within one epoch, count rows of different stores)."""
    if not isinstance(store, MultiStore):
        return _store_map_epochs(store.scene_table, len(store))
    parts, base = [], 0
    for shard in store.shards:
        epochs = _store_map_epochs(shard.scene_table, len(shard)) + base
        base = int(epochs[-1]) + 1 if len(epochs) else base
        parts.append(epochs)
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def _store_map_epochs(s: dict[str, np.ndarray], n: int) -> np.ndarray:
    """`local_map_epochs` of one store, from its scenes table (`n` scenes), starting at epoch 0."""
    bound = np.cumsum(s["agent_count"].astype(np.int64) * s["num_steps"].astype(np.int64))
    keys = list(zip(s["lane_start"].tolist(), s["lane_count"].tolist(), s["polygon_start"].tolist(),
                    s["polygon_count"].tolist(), strict=True))
    epochs = np.zeros(n, dtype=np.int64)
    epoch, cached = 0, set()
    start = 0
    while start < n:  # the batching of iter_scenes, step by step
        before = bound[start - 1] if start else 0
        stop = min(start + STREAM_BATCH, int(np.searchsorted(bound, before + (1 << 22), side="right")), n)
        stop = max(stop, start + 1)
        epochs[start:stop] = epoch
        cached.update(keys[start:stop])
        if len(cached) > STREAM_MAP_CACHE:
            epoch, cached = epoch + 1, set()
        start = stop
    return epochs


def run_shaping_units(
    store, out: str | os.PathLike, attrs: dict[str, Any], *, job: Job, units: Sequence[BlockUnit | SceneUnit],
    report: ShapeReport | None = None, scheduler: str | None = None, workers: int = 1, overwrite: bool = False,
    resume: bool = False, on_done: Callable[[int, int], None] | None = None,
    on_written: Callable[[int], None] | None = None,
):
    """Run `units` of `job` (tasks write the parts), then commit `out`; returns the store."""
    kind = "blocks" if job.config is not None else "scenes"
    digest = hashlib.blake2b(json.dumps([_describe(u) for u in units]).encode(), digest_size=16).hexdigest()
    plan = {"kind": kind, "units_digest": digest}
    writer = UnitStoreWriter(out, attrs, plan=plan, n_units=len(units), overwrite=overwrite, resume=resume)
    written = 0

    def on_unit(result: UnitResult) -> None:
        nonlocal written
        written += result.scenes
        if report is not None:
            for e in result.entries:
                report.add(_report_from(e))
        if on_written is not None:
            on_written(written)

    try:
        return run_unit_job([(job, u) for u in units], run_shape_unit, writer, workers=workers,
                            scheduler=scheduler, on_unit=on_unit, on_done=on_done)
    except BaseException as err:
        writer.__exit__(type(err), err, err.__traceback__)  # keeps the parts for a resume, unlocks
        raise


def _describe(u: BlockUnit | SceneUnit) -> list:
    """A unit as plain data for the resume fingerprint (a changed plan never resumes)."""
    if isinstance(u, SceneUnit):
        return [u.start, u.stop, "shard-epochs"] if u.shard_epochs else [u.start, u.stop]
    return [u.map_key, [[b.scene, b.src_start, b.src_stop, b.n_windows, b.policy] for b in u.blocks]]


def block_planner(config: ShapeConfig, report: ShapeReport) -> Callable:
    """The `units` of `run_transform` for a window (no filter, no normalize) or shape job."""
    window_only = config.filter is None and not config.normalize

    def plan(store) -> tuple[Job, list[BlockUnit], ShapeReport]:
        job = Job(_source(store), config=config, source_hash=_content_hash(store),
                  command="window" if window_only else "shape")
        return job, plan_block_units(store, config, report, window_only), report

    return plan


def scene_planner(precision: str = "exact") -> Callable:
    """The `units` of `run_transform` for `emp normalize` (its scenes, each normalized then rounded)."""

    def plan(store) -> tuple[Job, list[SceneUnit], None]:
        job = Job(_source(store), step=NormalizeStep(precision), source_hash=_content_hash(store),
                  command="normalize")
        return job, plan_scene_units(store), None

    return plan


def filter_planner(config: FilterConfig, report: FilterReport) -> Callable:
    """The `units` of `run_transform` for `emp filter`; the units' counts are added to `report`."""
    shape_report = _FilterOnly(report)

    def plan(store) -> tuple[Job, list[SceneUnit], Any]:
        job = Job(_source(store), step=FilterStep(config), source_hash=_content_hash(store), command="filter")
        return job, plan_scene_units(store, keeps_maps=True), shape_report

    return plan


class _FilterOnly:
    """A report sink that keeps only the filter's counts (what `emp filter` prints)."""

    def __init__(self, report: FilterReport) -> None:
        self.report = report

    def add(self, other: ShapeReport) -> None:
        self.report.add(other.filter)


def _content_hash(store) -> str:
    return str(store.attrs.get("lineage", {}).get("content_hash") or "")


def _source(store) -> str:
    """How a worker opens the source: its URL, or its absolute path (workers may run in another folder)."""
    path = os.fspath(store.path)
    return path if "://" in path else os.path.abspath(path)


# --- jobs of shard stores: each unit's task writes a complete store, the client commits a manifest ----
def run_shape_shard(task: tuple[str, int, tuple[Job, BlockUnit | SceneUnit, dict[str, Any]]]) -> tuple[dict, dict]:
    """A unit's task in a job of shard stores: shape the unit and write it as shard `index` of the dataset
    (`emp_data.shard_jobs.write_shard`); hands back the shard's manifest entry and the unit's counts."""
    from emp_data.shard_jobs import write_shard

    dataset, index, (job, unit, attrs) = task
    report = ShapeReport()
    if isinstance(unit, SceneUnit):
        store = _open(job)
        _check_shards(job, store, unit)
        assert job.step is not None
        scenes = [job.step(s, report) for s in store.scenes(range(unit.start, unit.stop))]
    else:
        worker = _open(job)
        _check_shards(job, worker.store, unit)
        scenes = []
        for block in unit.blocks:
            out, rep = worker.run(block)
            report.add(rep)
            scenes.extend(out)
        if unit.map_key is not None:  # window-only: the scenes come back bare, the log's map is the worker's
            for s in scenes:
                s.map = worker.map
    return write_shard(dataset, index, scenes, attrs), _report_json(report)


def run_shaping_shards(
    out: str, attrs: dict[str, Any], *, job: Job, units: Sequence[BlockUnit | SceneUnit],
    report: ShapeReport | None = None, scheduler: str | None = None, workers: int = 1, overwrite: bool = False,
    resume: bool = False, on_done: Callable[[int, int], None] | None = None,
    on_written: Callable[[int], None] | None = None,
):
    """Run `units` of `job`, each task writing one complete shard store under `out/shards/`, then commit
    `out/dataset.json` (one small write: no pass over the data on any one machine); returns the dataset.

    `--resume` keeps the complete shards of the same plan (their tasks do not run again)."""
    from emp_data.execution import map_ordered
    from emp_data.shard_jobs import commit_dataset, start_dataset
    from emp_data.store import open_store

    plan = json.dumps({"units": [_describe(u) for u in units], "attrs": attrs}, sort_keys=True, default=str)
    digest = hashlib.blake2b(plan.encode(), digest_size=16).hexdigest()
    complete = start_dataset(out, digest, len(units), overwrite=overwrite, resume=resume)
    todo = [(out, i, (job, u, attrs)) for i, u in enumerate(units) if i not in complete]
    base = len(complete)
    if on_done is not None and base:
        on_done(base, len(units))
    entries = dict(complete)
    scenes = sum(int(e.get("scenes", 0)) for e in complete.values())
    for k, (entry, counts) in enumerate(map_ordered(
            run_shape_shard, todo, workers=workers, scheduler=scheduler,
            on_done=None if on_done is None else (lambda d, _t: on_done(base + d, len(units))))):
        entries[todo[k][1]] = entry
        scenes += int(entry.get("scenes", 0))
        if report is not None:
            report.add(_report_from(counts))
        if on_written is not None:
            on_written(scenes)
    commit_dataset(out, entries, len(units))
    return open_store(out)
