"""Durable parts written by the units of a job, wherever they ran, committed in unit order.

A job (an import, a shaping pass) is planned as numbered units. Each unit's task converts its unit and
writes the result straight into the destination's partial folder as one part file named by the unit's
index (`unit-00000042.npz`), written to a temporary name and renamed, so it is there whole or not at all.
A task that dies leaves nothing; a task retried on another worker writes the same part again, under the
same name. What the client receives is only a `UnitResult` (counts, problems): the scenes never travel
through it.

The part also records the unit's problems and counters (`_meta`), so after the client itself is killed,
`--resume` reads what each durable unit found and runs only the units without a part.

A job whose scenes all use one map (fleet logs with one lanes file) writes that map once, as the map part
(`write_map_part`, committed first), and its units' parts refer to it instead of holding a copy. A job
with one map per log (the windows of `emp window`) writes one keyed map part per log
(`write_map_part(..., key=)`); each unit's scenes use one of them (its `map_key`), and the commit puts a
map part just before the first unit whose scenes use it, where a local run writes that map: a map no
scene uses is not stored.

The commit streams the parts in unit order into the store (`StoreWriter`'s one pass); their row
references start at 0 in each part and are placed there, so the bytes of the store depend only on the
units' contents: not on which process, machine or attempt wrote each part, nor on how many ran at once.
"""

from __future__ import annotations

import io
import json
import os
import re
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from emp_data.errors import StoreError
from emp_data.execution import map_ordered, scheduler_address
from emp_data.objstore import filesystem, is_url, put_object, remove_tree
from emp_data.scene import MapData, Scene
from emp_data.storage.reader import ScenarioStore
from emp_data.storage.writer import StoreWriter, map_part_arrays, part_arrays

_NAME = re.compile(r"^unit-(\d{8})\.npz$")
_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
MAP_PART = "shared-map.npz"


def unit_part_name(index: int) -> str:
    return f"unit-{index:08d}.npz"


@dataclass(frozen=True)
class UnitResult:
    """What a unit's task hands back: its index, scenes written, problems and counters, and `entries`:
    whatever else the job reports per input (plain JSON data, e.g. the import loop's journal entries)."""

    index: int
    scenes: int
    problems: list[tuple[str, str, str]] = field(default_factory=list)  # (scene id, file, reason)
    counters: dict[str, int] = field(default_factory=dict)
    entries: list = field(default_factory=list)
    map_key: str | None = None  # the keyed map part its scenes use (None: none, or the job's one map)
    more: list = field(default_factory=list)  # [map key or None] of each further run (`write_unit_runs`)

    def to_json(self) -> str:
        return json.dumps({"index": self.index, "scenes": self.scenes, "problems": self.problems,
                           "counters": self.counters, "entries": self.entries, "map_key": self.map_key,
                           "more": self.more}, sort_keys=True)

    @staticmethod
    def from_json(text: str) -> UnitResult:
        d = json.loads(text)
        return UnitResult(int(d["index"]), int(d["scenes"]), [tuple(p) for p in d["problems"]], dict(d["counters"]),
                          list(d.get("entries", [])), d.get("map_key"), list(d.get("more", [])))


def write_unit_part(
    parts_dir: str | os.PathLike,
    index: int,
    scenes: list[Scene],
    problems: list[tuple[str, str, str]] | None = None,
    counters: dict[str, int] | None = None,
    shared_map: MapData | None = None,
    entries: list | None = None,
    map_key: str | None = None,
) -> UnitResult:
    """Write unit `index`'s scenes (and what it found) as one durable part; run by the unit's task.

    `parts_dir`: the writer's `unit_parts` (a folder, or a URL for a store on object storage).
    `shared_map`: the map every scene of the unit uses, stored in a map part (`write_map_part`): the
    job's one map, or with `map_key` the map part of that key."""
    if map_key is not None and shared_map is None:
        raise StoreError(f"unit {index}: a map key ({map_key!r}) without its shared map")
    result = UnitResult(index, len(scenes), list(problems or []), dict(counters or {}), list(entries or []),
                        map_key if scenes else None)
    if map_key is not None and not scenes:
        shared_map = map_key = None  # a unit without scenes uses no map: its map part may not be committed
    arrays = part_arrays(scenes, shared_map=shared_map, map_key=map_key or "")
    arrays["_meta"] = np.frombuffer(result.to_json().encode(), dtype=np.uint8)
    _write_part(parts_dir, unit_part_name(index), arrays, f"unit {index}'s part")
    return result


def unit_run_name(index: int, run: int) -> str:
    return unit_part_name(index) if run == 0 else f"unit-{index:08d}.{run}.npz"


def write_unit_runs(
    parts_dir: str | os.PathLike,
    index: int,
    runs: Sequence[tuple[list[Scene], MapData | None, str | None]],
    entries: list | None = None,
) -> UnitResult:
    """Unit `index`'s scenes as consecutive runs, each (scenes, shared map or None, its map key): scenes
    that share a keyed map (`write_map_part(..., key)`) and scenes with maps of their own, in any order,
    e.g. the scenes a filter left with their whole (shared) map between those it cut. Run k > 0 is the
    part `unit-<index>.<k>.npz`, written first; run 0 is the unit's part, written last: when it is there,
    the unit is durable."""
    runs = [r for r in runs if r[0]] or [([], None, None)]
    for k in range(len(runs) - 1, -1, -1):
        scenes, shared, key = runs[k]
        if (shared is None) != (key is None):
            raise StoreError(f"unit {index}: run {k} needs both a shared map and its key, or neither")
        arrays = part_arrays(scenes, shared_map=shared, map_key=key or "")
        if k == 0:
            result = UnitResult(index, sum(len(r[0]) for r in runs), entries=list(entries or []), map_key=key,
                                more=[r[2] for r in runs[1:]])
            arrays["_meta"] = np.frombuffer(result.to_json().encode(), dtype=np.uint8)
        _write_part(parts_dir, unit_run_name(index, k), arrays, f"unit {index}'s part {k}")
    return result


def map_part_name(key: str | None) -> str:
    if key and not _KEY.match(key):
        raise StoreError(f"map key {key!r}: use letters, digits, '-' and '_' only")
    return f"map-{key}.npz" if key else MAP_PART


def write_map_part(parts_dir: str | os.PathLike, shared_map: MapData, key: str | None = None) -> None:
    """The job's shared map, once, as the part the commit puts first; with `key`, one of the job's
    keyed maps (put before the first unit whose scenes use it)."""
    _write_part(parts_dir, map_part_name(key), map_part_arrays(shared_map, key or ""),
                f"the map part {key or 'of the job'}")


def _write_part(parts_dir: str | os.PathLike, name: str, arrays: dict[str, np.ndarray], what: str) -> None:
    if is_url(parts_dir):
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        put_object(f"{str(parts_dir).rstrip('/')}/{name}", buf.getvalue())  # one PUT: whole or absent
        return
    target = Path(parts_dir) / name
    # unique per attempt: two attempts of one unit (a worker thought dead that was only slow) never share
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise StoreError(f"{target}: cannot write {what}: {err.strerror or err}") from err


def read_unit_result(part: Path | io.BytesIO) -> UnitResult:
    with np.load(part, allow_pickle=False) as z:
        return UnitResult.from_json(z["_meta"].tobytes().decode())


class UnitStoreWriter(StoreWriter):
    """A store written by the units of a job: tasks write the parts, this client lists and commits them.

    `plan` (e.g. the hash of the input list and the unit size) joins the resume fingerprint: a partial
    folder made for another plan is not resumed. `shared_map`: the job writes a map part (`write_map_part`)
    that its units refer to. Tasks write into `unit_parts`: the partial folder beside a local store (seen
    by local workers, or cluster workers on a shared file system), or for a store at a URL a prefix beside
    it on the object store, which every cluster worker can reach. A store at a URL is committed in a
    local staging folder (`staging_for`) and uploaded, its root zarr.json last.
    """

    def __init__(
        self, path: str | os.PathLike, attrs: dict[str, Any], *, plan: dict[str, Any], n_units: int,
        shared_map: bool = False, overwrite: bool = False, resume: bool = False,
    ) -> None:
        self.plan = {**plan, "units": n_units, "shared_map": shared_map}
        self.n_units = n_units
        self.shared_map = shared_map
        self.unit_maps: dict[int, list] = {}  # unit -> [map key or None] of its runs (set by run_unit_job)
        super().__init__(path, attrs, overwrite=overwrite, resume=resume)
        if self.url is not None:
            parent, _, name = self.url.rpartition("/")
            self.unit_parts = f"{parent}/.{name}.partial/units"
            self._start_remote(resume)
        else:
            self.unit_parts = str(self.parts_dir)

    # --- the remote prefix of the parts ------------------------------------------------------
    def _start_remote(self, resume: bool) -> None:
        fs, root = filesystem(self.unit_parts)
        plan_key = f"{root}/plan.json"
        fs.invalidate_cache(root)
        mine = json.dumps(self._fingerprint(), sort_keys=True)
        if resume and fs.exists(plan_key) and fs.cat_file(plan_key).decode() == mine:
            return
        if fs.exists(root):
            fs.rm(root, recursive=True)  # another plan's parts, or a fresh start: none of them count
        put_object(f"{self.unit_parts}/plan.json", mine.encode())

    def _remote_names(self) -> list[str]:
        fs, root = filesystem(self.unit_parts)
        fs.invalidate_cache(root)  # other processes (the units' tasks) wrote here since the last listing
        try:
            return [e.rstrip("/").rpartition("/")[2] for e in fs.ls(root, detail=False)]
        except FileNotFoundError:
            return []

    def _fetch(self, name: str) -> Path:
        """A remote part, copied into the local partial folder for the commit (once)."""
        local = self.parts_dir / name
        if not local.exists():
            fs, root = filesystem(self.unit_parts)
            tmp = local.with_name(f".{name}.tmp-{os.getpid()}")
            fs.get_file(f"{root}/{name}", str(tmp))
            os.replace(tmp, local)
        return local

    # --- what the client does ----------------------------------------------------------------
    def _fingerprint(self) -> dict[str, Any]:
        return {**super()._fingerprint(), "plan": self.plan}

    def append(self, scenes) -> None:  # the units write the parts; scenes never pass through here
        raise StoreError(f"{self.where}: a unit store is written by its units (write_unit_part), not append")

    def durable(self) -> dict[int, UnitResult]:
        """The units whose part is already written (after a crash or a kill: what --resume skips)."""
        out: dict[int, UnitResult] = {}
        names = self._remote_names() if self.url else [p.name for p in self.parts_dir.iterdir()]
        for name in names:
            m = _NAME.match(name)
            if m is None:
                if name.startswith(".unit-"):
                    (self.parts_dir / name).unlink(missing_ok=True)  # a dead attempt's temporary file
                continue
            index = int(m.group(1))
            if index >= self.n_units:
                raise StoreError(f"{self.unit_parts}/{name}: unit {index} is beyond this job's {self.n_units} units")
            try:
                out[index] = read_unit_result(self._fetch(name) if self.url else self.parts_dir / name)
            except (OSError, ValueError, KeyError):
                # parts appear only when whole, so this is damage: redo the unit
                self._forget(name)
        return out

    def _forget(self, name: str) -> None:
        (self.parts_dir / name).unlink(missing_ok=True)
        if self.url:
            fs, root = filesystem(self.unit_parts)
            fs.rm_file(f"{root}/{name}")

    def _parts_to_commit(self) -> tuple[list[Path], bool]:
        present = set(self._remote_names()) if self.url else {p.name for p in self.parts_dir.iterdir()}
        missing = [i for i in range(self.n_units) if unit_part_name(i) not in present]
        if missing:
            raise StoreError(f"{self.where}: cannot commit, {len(missing)} of {self.n_units} units have no part "
                             f"(first: unit {missing[0]}); re-run with --resume to finish them")
        names: list[str] = []
        placed: set[str] = set()
        for i in range(self.n_units):
            for run, key in enumerate(self.unit_maps.get(i, [None])):
                if key is not None and key not in placed:  # where a local run writes the map: at its first use
                    if map_part_name(key) not in present:
                        raise StoreError(f"{self.where}: cannot commit, unit {i}'s map part {key} was never written")
                    placed.add(key)
                    names.append(map_part_name(key))
                if unit_run_name(i, run) not in present:
                    raise StoreError(f"{self.where}: cannot commit, unit {i}'s part {run} is missing")
                names.append(unit_run_name(i, run))
        if self.shared_map:
            if MAP_PART not in present:
                raise StoreError(f"{self.where}: cannot commit, the shared map's part was never written")
            names.insert(0, MAP_PART)
        parts = [self._fetch(n) for n in names] if self.url else [self.parts_dir / n for n in names]
        return parts, True

    def commit(self, workers: int = 1) -> ScenarioStore:
        store = super().commit(workers=workers)
        if self.url is not None:
            remove_tree(self.unit_parts.rpartition("/")[0])  # the parts on the object store
        return store


def run_unit_job(
    units: Sequence[Any],
    task: Callable[[tuple[str, int, Any]], UnitResult],
    writer: UnitStoreWriter,
    *,
    workers: int = 1,
    scheduler: str | None = None,
    initializer: Callable[..., None] | None = None,
    initargs: tuple = (),
    on_unit: Callable[[UnitResult], None] | None = None,
    on_done: Callable[[int, int], None] | None = None,
    start_method: str | None = None,
    before_commit: Callable[[], None] | None = None,
) -> ScenarioStore:
    """Run the units without a durable part (`task((writer.unit_parts, index, unit))` writes it), then
    commit. `on_unit` sees every unit's result in unit order, those found durable on --resume included,
    so a report counts each problem once whichever run found it. The commit runs in
    `commit_processes(workers, scheduler)` processes."""
    if len(units) != writer.n_units:
        raise StoreError(f"{writer.where}: {len(units)} units planned for a writer of {writer.n_units}")
    durable = writer.durable()
    todo = [(writer.unit_parts, i, u) for i, u in enumerate(units) if i not in durable]
    base = len(durable)
    if on_done is not None and base:
        on_done(base, len(units))
    fresh = map_ordered(task, todo, workers=workers, scheduler=scheduler, initializer=initializer,
                        initargs=initargs, start_method=start_method,
                        on_done=None if on_done is None else (lambda d, _t: on_done(base + d, len(units))))
    pending = iter(fresh)
    for i in range(len(units)):
        result = durable.get(i) or next(pending)
        if result.index != i:
            raise StoreError(f"{writer.where}: unit {i}'s task handed back the result of unit {result.index}")
        if result.map_key is not None or result.more:
            writer.unit_maps[i] = [result.map_key, *result.more]
        if on_unit is not None:
            on_unit(result)
    if before_commit is not None:
        before_commit()
    return writer.commit(workers=commit_processes(workers, scheduler))


MAX_COMMIT_PROCESSES = 4


def commit_processes(workers: int, scheduler: str | None) -> int:
    """How many processes of this (the client's) machine encode a job's store at its commit.

    The units' parts are raw arrays (their rows' place in the store's chunks is only known at the
    commit), so the commit compresses and hashes every array. Locally it gets the job's `workers`. After
    a cluster job this machine's cores are otherwise idle while the commit runs, so it uses them, up to
    MAX_COMMIT_PROCESSES: on 2 cores a one-process commit left one core idle for ~2 s per 2,000 AV2
    scenes (docs/scaling.md). The bytes do not depend on the count."""
    if scheduler_address(scheduler) is None:
        return max(1, workers)
    return max(1, min(MAX_COMMIT_PROCESSES, os.cpu_count() or 1))
