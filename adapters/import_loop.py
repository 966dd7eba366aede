"""The one import loop every adapter runs: units of work in worker processes, a journal, resume.

An import is a list of inputs in canonical order (AV scenario files sorted by scene id, fleet logs in
plan order), cut into units of work: a batch of source files, one log, or several logs scattered over
one file. A `Unit` carries its inputs and its converter; both are picklable, so a unit runs the same in
this process, in a worker (`emp_data.execution.map_ordered`) or on a cluster. Converting a unit gives
one `Outcome` per input: its scene, or none, with the problems and counters that input produced. The
parent appends the scenes to one `StoreWriter` in input order, unit by unit, so the store is the same
bytes for any worker count; at most two units per worker are in flight, so a slow writer throttles
the workers instead of piling converted scenes up in memory.

Journal and resume. Every outcome is journalled (index, id, scene or not, problems, counters, weight)
in the writer's partial folder, and fsynced before its scene is appended: a journalled scene may be
lost in a crash, an unjournalled one is never kept. On resume the writer's durable scene count and the
journal give the exact input to restart from, and the journal's problems and counters go back into the
report. The lineage config holds a hash of the inputs, so a changed SRC (or option) does not resume:
the writer starts over and the run says why.

On a Dask cluster (`scheduler`, or EMP_SCHEDULER), or for a store at a URL (s3://...), the units are
planned over all the inputs and each unit's task writes its scenes as one durable part straight into the
destination (`emp_data.unit_parts`), with its journal entries inside; the client replays the entries in
unit order and commits. A worker that dies loses only its unit's task, which runs again elsewhere; a
killed client re-run with --resume runs only the units without a part. The bytes equal the local run's.

`shards=True` (`emp import ... --shards`) writes the dataset as many shard stores instead of one: each
unit's task (locally in worker processes, or on the cluster) writes a complete shard store under
`OUT/shards/`, with its journal entries in a note beside it, and the client commits `OUT/dataset.json`
(`emp_data.shard_jobs`), the manifest `emp shape --shards` writes. The shards together hold the scenes of
the single-store import, in the same order; --resume keeps the complete shards of the same plan.

`--shard K/N` (parse_shard, select_shard) keeps the K-th of N contiguous blocks of the canonical order,
so the N shard stores concatenated equal the full import.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from emp_adapters.base import ImportReport, Problem, ProgressCallback
from emp_adapters.map_checks import map_coordinate_problem
from emp_data.errors import ConfigError, EmpError, InputError
from emp_data.execution import map_ordered, scheduler_address
from emp_data.objstore import is_url
from emp_data.paths import check_output_paths
from emp_data.scene import MapData, Scene
from emp_data.store import ScenarioStore, StoreWriter, _partial_dir

JOURNAL = "import-journal.jsonl"
BATCH = 16  # source files per unit of work: amortises inter-process overhead, keeps latency low


@dataclass(frozen=True)
class Outcome:
    """What converting one input gave: its scene (None when it could not be converted) and its report."""

    input_id: str  # the scene (or log) id the status table names
    scene: Scene | None
    problems: tuple[Problem, ...] = ()
    counts: dict[str, int] = field(default_factory=dict)
    weight: int = 1  # progress units this input stands for (1 input, or its rows)
    file: str = ""  # the input's file, for a problem found after conversion


@dataclass(frozen=True)
class Unit:
    """One unit of work: some inputs and the picklable converter that gives one Outcome per input."""

    convert: Callable[[Sequence[Any]], list[Outcome]]
    inputs: tuple
    summary: Callable[[Scene], Any] | None = None  # run on each scene where it was made (see run_units)


def run_unit(unit: Unit) -> list[Outcome]:
    """What a worker runs (a top-level function, so it pickles by name)."""
    outcomes = unit.convert(unit.inputs)
    if len(outcomes) != len(unit.inputs):
        raise RuntimeError(f"a converter gave {len(outcomes)} outcomes for {len(unit.inputs)} inputs")
    return outcomes


@dataclass(frozen=True)
class Item:
    """One source file: the scene id it should give, the file the status table names, converter arguments."""

    scene_id: str
    file: str
    args: tuple = ()


ItemConverter = Callable[[Item], tuple[Scene, dict[str, int]]]


@dataclass(frozen=True)
class PerItem:
    """A unit converter from a per-file one: each item's InputError becomes that item's problem."""

    convert: ItemConverter

    def __call__(self, items: Sequence[Item]) -> list[Outcome]:
        return [self._one(item) for item in items]

    def _one(self, item: Item) -> Outcome:
        try:
            scene, counters = self.convert(item)
            return Outcome(item.scene_id, scene, (), dict(counters), file=item.file)
        except InputError as err:
            reason = _strip_file(str(err), item.file)
        except EmpError as err:
            reason = str(err)
        except Exception as err:  # an input our checks did not anticipate: report it, never crash the run
            reason = f"unexpected error ({type(err).__name__}: {err}); please report"
        return Outcome(item.scene_id, None, (Problem(item.scene_id, item.file, reason),))


def _strip_file(message: str, file: str) -> str:
    """The status table has a file column: drop a leading 'FILE: ' from the message."""
    prefix = f"{file}: "
    return message[len(prefix) :] if message.startswith(prefix) else message


def parse_shard(spec: str | None) -> tuple[int, int] | None:
    """'K/N' (1 <= K <= N) -> (K, N)."""
    if not spec:
        return None
    try:
        k, n = (int(p) for p in spec.split("/"))
    except ValueError as err:
        raise ConfigError(f"--shard {spec!r}: expected K/N with integers, e.g. 2/8") from err
    if n < 1 or not 1 <= k <= n:
        raise ConfigError(f"--shard {spec!r}: K must be between 1 and N (shards are numbered 1..N)")
    return k, n


def select_shard(items: Sequence[Item], shard: tuple[int, int] | None) -> list[Item]:
    """The K-th of N contiguous, disjoint blocks of `items` (already in their canonical order)."""
    if shard is None:
        return list(items)
    k, n = shard
    lo = (k - 1) * len(items) // n
    hi = k * len(items) // n
    return list(items[lo:hi])


def dedupe(items: Sequence[Item], report: ImportReport) -> list[Item]:
    """Sort by (scene id, file); later items repeating a scene id are reported, not imported."""
    out: list[Item] = []
    seen: dict[str, str] = {}
    for item in sorted(items, key=lambda it: (it.scene_id, it.file)):
        if item.scene_id in seen:
            report.add_problem(item.scene_id, item.file, f"duplicate scene id (also in {seen[item.scene_id]})")
            continue
        seen[item.scene_id] = item.file
        out.append(item)
    return out


def inputs_digest(items: Sequence[Item]) -> str:
    """A hash of the input list (ids and files), recorded in the lineage so a changed SRC never resumes."""
    h = hashlib.blake2b(digest_size=16)
    for it in items:
        h.update(f"{it.scene_id}\0{it.file}\n".encode())
    return h.hexdigest()


# --- worker side --------------------------------------------------------------------------------


def batches(inputs: Sequence[Any], size: int = BATCH) -> list[list[Any]]:
    return [list(inputs[k : k + size]) for k in range(0, len(inputs), size)]


# --- the journal --------------------------------------------------------------------------------
def _entry(index: int, o: Outcome, summary: Callable[[Scene], Any] | None = None) -> dict:
    entry = {
        "index": index,
        "id": o.input_id,
        "scene": o.scene is not None,
        "problems": [[p.scene_id, p.file, p.reason] for p in o.problems],
        "counts": o.counts,
        "weight": o.weight,
    }
    if summary is not None and o.scene is not None:
        entry["summary"] = summary(o.scene)
    return entry


def _summarised(entry: dict, on_summary: Callable[[Any], None] | None) -> None:
    if on_summary is not None and "summary" in entry:
        on_summary(entry["summary"])


def _replay(report: ImportReport, entry: dict) -> None:
    for scene_id, file, reason in entry["problems"]:
        report.add_problem(scene_id, file, reason)
    for key, n in entry["counts"].items():
        report.count(key, n)
    report.scenes_written += int(entry["scene"])


def _load_journal(path: Path) -> list[dict]:
    entries: list[dict] = []
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                entries.append(json.loads(line))
            except ValueError:
                break  # a torn last line after a crash: everything before it is whole
    return entries


def resume_point(entries: list[dict], durable: int) -> tuple[int, list[dict]] | None:
    """(first input to convert, the journal entries before it) given `durable` written scenes; None
    when the journal cannot account for them (the partial store is not this import's)."""
    kept: list[dict] = []
    scenes = 0
    for k, e in enumerate(entries):
        if e.get("index") != k:
            break
        if e["scene"] and scenes == durable:
            break  # its scene was only buffered: convert it again
        scenes += int(e["scene"])
        kept.append(e)
    if scenes != durable:
        return None
    return len(kept), kept


# --- the loop -----------------------------------------------------------------------------------
def run_units(
    inputs: Sequence[Any],
    convert: Callable[[Sequence[Any]], list[Outcome]],
    *,
    out: Path,
    attrs: dict[str, Any],
    report: ImportReport,
    group: Callable[[Sequence[Any]], list[list[Any]]] = batches,
    weights: Sequence[int] | None = None,
    workers: int = 1,
    start_method: str | None = None,
    scheduler: str | None = None,
    shared_map: MapData | None = None,
    resume: bool = True,
    overwrite: bool = False,
    init: Callable[..., None] | None = None,
    initargs: tuple = (),
    on_scene: Callable[[Scene], Scene] | None = None,
    on_progress: ProgressCallback | None = None,
    log: Callable[[str], None] = print,
    noun: str = "inputs",
    empty_error: str | None = None,
    sources: Sequence[str | os.PathLike] = (),
    scene_summary: Callable[[Scene], Any] | None = None,
    on_summary: Callable[[Any], None] | None = None,
    shards: bool = False,
) -> ScenarioStore:
    """Convert `inputs` (canonical order) into the store at `out`; problems and counters go to `report`.

    `group` cuts the inputs still to do into units of work; `convert` (picklable) turns a unit's inputs
    into one Outcome each. `init(*initargs)` runs once per worker process (state shared by every unit,
    e.g. parsed city maps); `on_scene` finishes each scene in this process before it is written (e.g.
    attaching a shared map); `empty_error`, when given, is raised (InputError) if no scene was written.
    `scheduler` (or EMP_SCHEDULER) runs the units on that Dask cluster with durable parts (see the module
    doc), as does a URL `out`; `shared_map` is then the one map every scene uses (what `on_scene` attaches
    in the local run), stored once; `on_scene` does not run.
    `sources` are the folders and files read: the output may not be one, lie inside one or contain one
    (an `--overwrite` there would delete the very data being imported). `scene_summary(scene)` (picklable,
    plain JSON data back) runs on every scene where it was converted, also on a cluster, and
    `on_summary` gets each result in this process, those of a resumed run's earlier scenes too (e.g. the
    tracks' extent, for the logs importer's map check). `shards`: one shard store per unit and a
    dataset manifest at `out` (see the module doc); the dataset is returned.
    """
    if workers < 1:
        raise ConfigError(f"--workers {workers}: must be at least 1")
    address = scheduler_address(scheduler)
    check_output_paths(sources, out)
    if shards:
        return _run_shards(
            inputs, convert, out=str(out), attrs=attrs, report=report, group=group, weights=weights,
            workers=workers, start_method=start_method, scheduler=address or "", shared_map=shared_map,
            resume=resume, overwrite=overwrite, init=init, initargs=initargs, on_progress=on_progress, log=log,
            noun=noun, empty_error=empty_error, scene_summary=scene_summary, on_summary=on_summary,
        )
    if address is not None or is_url(out):
        return _run_durable(
            inputs, convert, out=str(out), attrs=attrs, report=report, group=group, weights=weights,
            workers=workers, start_method=start_method, scheduler=address or "", shared_map=shared_map,
            resume=resume, overwrite=overwrite, init=init, initargs=initargs, on_progress=on_progress, log=log,
            noun=noun, empty_error=empty_error, scene_summary=scene_summary, on_summary=on_summary,
        )
    out = Path(out)
    partial_existed = _partial_dir(out.absolute()).exists()
    writer = StoreWriter(out, attrs, overwrite=overwrite, resume=resume)
    journal_path = writer.partial / JOURNAL
    start, kept = 0, []
    if resume and partial_existed:
        point = resume_point(_load_journal(journal_path), writer.scenes_written)
        if point is None:
            log(f"restarting: the interrupted import at {out} does not match these inputs")
            writer.abort()
            writer = StoreWriter(out, attrs, overwrite=overwrite, resume=False)
            journal_path = writer.partial / JOURNAL
        else:
            start, kept = point
            if start:
                log(f"resuming: {writer.scenes_written} scenes already written, {start} of {len(inputs)} {noun} done")
    for entry in kept:
        _replay(report, entry)
        _summarised(entry, on_summary)
    total = sum(weights) if weights is not None else len(inputs)
    done = sum(e["weight"] for e in kept)
    if on_progress is not None:
        on_progress(done, total)
    units = [Unit(convert, tuple(u)) for u in group(inputs[start:])]
    index = start
    checked = _MapCheck()
    try:
        with open(journal_path, "w", encoding="utf-8") as journal:
            journal.writelines(json.dumps(e) + "\n" for e in kept)
            for outcomes in _outcomes(units, workers, start_method, init, initargs):
                outcomes = [checked(o, on_scene) for o in outcomes]
                entries = [_entry(index + k, o, scene_summary) for k, o in enumerate(outcomes)]
                index += len(outcomes)
                # journalled (and durable) before the append: a journalled scene may be lost, never an
                # unjournalled one kept
                journal.writelines(json.dumps(e) + "\n" for e in entries)
                journal.flush()
                os.fsync(journal.fileno())
                scenes = []
                for o, e in zip(outcomes, entries, strict=True):
                    _replay(report, e)  # under --strict the first problem raises here
                    _summarised(e, on_summary)
                    if o.scene is not None:
                        scenes.append(o.scene)
                    done += o.weight
                writer.append(scenes)
                if on_progress is not None:
                    on_progress(done, total)
        if empty_error is not None and report.scenes_written == 0:
            raise InputError(empty_error)
        store = writer.commit()
        report.scenes_written = len(store)
        return store
    except BaseException as err:
        writer.__exit__(type(err), err, err.__traceback__)  # keeps whole parts for a resume, unlocks
        raise


# --- durable parts: each unit's task writes its part into the destination -----------------------
_shared_map: MapData | None = None  # the job's shared map in a worker process (set by its initializer)


def _init_durable_worker(init, initargs: tuple, in_pool: bool, shared_map: MapData | None) -> None:
    global _shared_map
    _shared_map = shared_map
    _init_worker(init, initargs, in_pool)


def _attach_shared_map(scene: Scene) -> Scene:
    scene.map = _shared_map  # one MapData object for every scene: stored once, in the job's map part
    return scene


def _durable_unit(job: tuple[str, int, tuple[Unit, int]]):
    """A unit's task: convert, check the maps, write the scenes and the journal entries as one part."""
    from emp_data.unit_parts import write_unit_part

    parts, index, (unit, first) = job
    checked = _MapCheck()
    on_scene = _attach_shared_map if _shared_map is not None else None
    outcomes = [checked(o, on_scene) for o in run_unit(unit)]
    entries = [_entry(first + k, o, unit.summary) for k, o in enumerate(outcomes)]
    scenes = [o.scene for o in outcomes if o.scene is not None]
    return write_unit_part(parts, index, scenes, shared_map=_shared_map, entries=entries)


def _run_durable(inputs, convert, *, out: str, attrs, report, group, weights, workers, start_method, scheduler,
                 shared_map, resume, overwrite, init, initargs, on_progress, log, noun, empty_error,
                 scene_summary=None, on_summary=None):
    from emp_data.unit_parts import UnitStoreWriter, run_unit_job, write_map_part

    # planned over all the inputs, so that unit k is the same unit in every run of this import
    units = _plan_units(inputs, convert, group, scene_summary)
    plan = {"inputs": len(inputs), "unit_sizes": [len(u.inputs) for u, _ in units]}
    writer = UnitStoreWriter(out, attrs, plan=plan, n_units=len(units), shared_map=shared_map is not None,
                             overwrite=overwrite, resume=resume)
    total = sum(weights) if weights is not None else len(inputs)
    done = 0

    def on_unit(result) -> None:
        nonlocal done
        for e in result.entries:
            _replay(report, e)  # under --strict the first problem raises here
            _summarised(e, on_summary)
            done += e["weight"]
        if on_progress is not None:
            on_progress(done, total)

    try:
        if resume:
            durable = len(writer.durable())
            if durable:
                log(f"resuming: {durable} of {len(units)} units of {noun} already written")
        if shared_map is not None:
            write_map_part(writer.unit_parts, shared_map)
        if on_progress is not None:
            on_progress(0, total)
        pool = min(workers, max(1, len(units)))
        store = run_unit_job(
            units, _durable_unit, writer, workers=pool, scheduler=scheduler, start_method=start_method,
            initializer=_init_durable_worker, initargs=(init, initargs, pool > 1 or bool(scheduler), shared_map),
            on_unit=on_unit, before_commit=_refuse_empty(report, empty_error),
        )
        report.scenes_written = len(store)
        return store
    except BaseException as err:
        writer.__exit__(type(err), err, err.__traceback__)  # keeps the parts for a resume, unlocks
        raise


def _plan_units(inputs, convert, group, scene_summary) -> list[tuple[Unit, int]]:
    """(unit, index of its first input), planned over all the inputs: unit k is the same in every run."""
    groups = group(inputs)
    firsts = [0]
    for g in groups[:-1]:
        firsts.append(firsts[-1] + len(g))
    return [(Unit(convert, tuple(g), scene_summary), first) for g, first in zip(groups, firsts, strict=True)]


def _shard_unit(job: tuple[str, int, tuple[Unit, int, dict]]):
    """A unit's task in a sharded import: convert, check the maps, write its note, then its shard store."""
    from emp_data.shard_jobs import write_note, write_shard

    dataset, index, (unit, first, attrs) = job
    checked = _MapCheck()
    on_scene = _attach_shared_map if _shared_map is not None else None  # each shard holds the map it uses
    outcomes = [checked(o, on_scene) for o in run_unit(unit)]
    entries = [_entry(first + k, o, unit.summary) for k, o in enumerate(outcomes)]
    write_note(dataset, index, entries)  # before the shard: a complete shard always has its entries
    return write_shard(dataset, index, [o.scene for o in outcomes if o.scene is not None], attrs), entries


def _run_shards(inputs, convert, *, out: str, attrs, report, group, weights, workers, start_method, scheduler,
                shared_map, resume, overwrite, init, initargs, on_progress, log, noun, empty_error,
                scene_summary=None, on_summary=None):
    from emp_data.execution import map_ordered
    from emp_data.shard_jobs import commit_dataset, read_note, start_dataset
    from emp_data.store import open_store

    units = _plan_units(inputs, convert, group, scene_summary)
    plan = json.dumps({"attrs": attrs, "unit_sizes": [len(u.inputs) for u, _ in units],
                       "shared_map": shared_map is not None}, sort_keys=True, default=str)
    digest = hashlib.blake2b(plan.encode(), digest_size=16).hexdigest()
    complete = start_dataset(out, digest, len(units), overwrite=overwrite, resume=resume)
    notes = {k: read_note(out, k) for k in complete}
    complete = {k: e for k, e in complete.items() if notes[k] is not None}  # no note: write the shard again
    if complete:
        log(f"resuming: {len(complete)} of {len(units)} shards of {noun} already written")
    total = sum(weights) if weights is not None else len(inputs)
    done = 0
    manifest: dict[int, dict] = dict(complete)

    def replay(entries: list[dict]) -> None:
        nonlocal done
        for e in entries:
            _replay(report, e)  # under --strict the first problem raises here
            _summarised(e, on_summary)
            done += e["weight"]
        if on_progress is not None:
            on_progress(done, total)

    if on_progress is not None:
        on_progress(0, total)
    todo = [(out, k, (unit, first, attrs)) for k, (unit, first) in enumerate(units) if k not in complete]
    pool = min(workers, max(1, len(todo)))
    fresh = iter(map_ordered(_shard_unit, todo, workers=pool, scheduler=scheduler, start_method=start_method,
                             initializer=_init_durable_worker,
                             initargs=(init, initargs, pool > 1 or bool(scheduler), shared_map)))
    for k in range(len(units)):  # in unit order, the kept shards' entries among the fresh ones
        if k in complete:
            replay(notes[k])
        else:
            manifest[k], entries = next(fresh)
            replay(entries)
    _refuse_empty(report, empty_error)()
    commit_dataset(out, manifest, len(units))
    dataset = open_store(out)
    report.scenes_written = len(dataset)
    return dataset


def _refuse_empty(report: ImportReport, empty_error: str | None) -> Callable[[], None]:
    def check() -> None:
        if empty_error is not None and report.scenes_written == 0:
            raise InputError(empty_error)

    return check


class _MapCheck:
    """Finishes each scene (`on_scene`) and refuses one whose map `emp validate` would refuse (non-finite
    or absurd lane / polygon points): the input is reported instead. A map shared by consecutive scenes
    (a fleet log's) is checked once."""

    def __init__(self) -> None:
        self._last: object = None
        self._problem: str | None = None

    def __call__(self, o: Outcome, on_scene: Callable[[Scene], Scene] | None) -> Outcome:
        if o.scene is None:
            return o
        scene = on_scene(o.scene) if on_scene is not None else o.scene
        if scene.map is not self._last:
            self._last, self._problem = scene.map, map_coordinate_problem(scene.map)
        if self._problem is None:
            return replace(o, scene=scene)
        problem = Problem(o.input_id, o.file, f"map: {self._problem}")
        return replace(o, scene=None, problems=(*o.problems, problem))


def _outcomes(units: list[Unit], workers: int, start_method, init, initargs) -> Iterator[list[Outcome]]:
    pool_workers = min(workers, max(1, len(units)))  # one unit needs no pool
    yield from map_ordered(
        run_unit,
        units,
        workers=pool_workers,
        start_method=start_method,
        initializer=_init_worker,
        initargs=(init, initargs, pool_workers > 1),
    )


def _init_worker(init: Callable[..., None] | None, initargs: tuple, in_pool: bool) -> None:
    if init is not None:
        init(*initargs)
    if in_pool:  # worker processes must not oversubscribe the cores with arrow threads
        import pyarrow as pa

        pa.set_cpu_count(1)


def run_import(
    items: Sequence[Item],
    convert: ItemConverter,
    *,
    batch: int = BATCH,
    **options: Any,
) -> ScenarioStore:
    """`run_units` over source files, `batch` per unit, each converted by `convert(item)` (picklable)."""
    return run_units(items, PerItem(convert), group=lambda todo: batches(todo, batch), **options)
