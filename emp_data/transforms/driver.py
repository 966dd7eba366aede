"""Stream a source store through a transform into a new, self-contained store with lineage.

Every shaping command (window, filter, normalize) is `run_transform(source, out, ...)` with its own
scene function. The output is written through StoreWriter (hidden partial folder, atomic rename), its
attributes are the source's settings updated by the command, and its lineage names the parent's content
hash, the command and the command's full config (never the output path, so the same command on the
same input gives a byte-identical store wherever it is written). A chain of stages records its root
input and every stage (`stage_lineage`), so one pass and the same stages one by one write equal bytes.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from emp_data.errors import ConfigError
from emp_data.execution import scheduler_address
from emp_data.lineage import make_lineage
from emp_data.paths import check_output_paths
from emp_data.scene import Scene
from emp_data.storage.writer import FlatBlock
from emp_data.store import ScenarioStore, StoreWriter, open_store
from emp_data.validate import require_valid

# Attributes a derived store takes over from its parent (the writer adds schema, code tables, counts).
# precision and compression too: a store cut from a rounded one holds the same rounded values.
INHERITED_ATTRS = ("frame", "hz", "history_steps", "future_steps", "source", "projection", "precision",
                   "compression")
WRITE_BATCH = 512  # scenes handed to the writer at a time (its part size)

Transform = Callable[[Iterable[Scene]], Iterator[Scene]]
# source store -> (the job, its units, the report their tasks' counts are added to): emp_data.transforms.units
UnitPlanner = Callable[[ScenarioStore], tuple[Any, list, Any]]


def stage_lineage(parent: Any, command: str, config: dict[str, Any]) -> dict[str, Any]:
    """Lineage of a shaping stage. A chain of stages (window, filter, normalize) is rooted at the first
    store that no stage wrote (the imported log) and lists every stage's command and config in order, so
    the one-pass `emp shape` and the three commands in a row record the same lineage, byte for byte:
    an intermediate store's path and hash never enter it."""
    own = make_lineage([parent], f"emp {command}", config)
    previous = parent.attrs.get("lineage", {})
    if "stages" in previous:
        parents, stages = previous["parents"], list(previous["stages"])
    else:
        parents, stages = own["parents"], []
    stages.append({"command": own["command"], "config": own["config"]})
    return {"parents": parents, "command": own["command"], "config": own["config"], "stages": stages}


def derived_attrs(parent: Any, updates: dict[str, Any], command: str, config: dict[str, Any]) -> dict[str, Any]:
    attrs = {k: parent.attrs[k] for k in INHERITED_ATTRS if k in parent.attrs}
    for k in ("history_steps", "future_steps"):
        attrs.setdefault(k, None)
    attrs.setdefault("frame", "global")
    attrs.setdefault("source", "")
    attrs.setdefault("hz", None)
    # Earlier shaping steps stay visible next to the lineage chain (e.g. the filter radius).
    shaping = dict(parent.attrs.get("shaping", {}))
    shaping[command] = config
    attrs["shaping"] = shaping
    attrs.update(updates)
    attrs["lineage"] = stage_lineage(parent, command, config)
    return attrs


@dataclass(frozen=True)
class Stage:
    """One shaping step as the lineage records it: command name, its full config, attribute updates."""

    command: str
    config: dict[str, Any]
    attrs: dict[str, Any] = field(default_factory=dict)


@dataclass
class _Parent:  # what derived_attrs reads of a parent: the attrs a stage's store would have had
    attrs: dict[str, Any]
    path: str


def chained_attrs(source: Any, stages: Sequence[Stage]) -> dict[str, Any]:
    """The attributes the last of `stages` would write, had each stage written its own store."""
    parent: Any = source
    attrs: dict[str, Any] = {}
    for st in stages:
        attrs = derived_attrs(parent, st.attrs, st.command, st.config)
        parent = _Parent(attrs, "")
    return attrs


def run_transform(
    source: str | os.PathLike | ScenarioStore,
    out: str | os.PathLike,
    *,
    command: str,
    config: dict[str, Any],
    transform: Transform | None = None,
    attrs: dict[str, Any] | None = None,
    name: str | None = None,
    overwrite: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
    resume: bool = False,
    stages: Sequence[Stage] | None = None,
    produce: Callable[[ScenarioStore], Iterator[Scene]] | None = None,
    input_validated: bool = False,
    scheduler: str | None = None,
    units: UnitPlanner | None = None,
    on_units: Callable[[int, int], None] | None = None,
    workers: int = 1,
    shards: bool = False,
) -> ScenarioStore:
    """Write `transform(source scenes)` (or `produce(source)`) to `out`; returns the committed store.

    `stages` (default: this one command) are the steps the lineage records. `on_progress(inputs_done,
    scenes_written)` is called as the stream advances (with `produce`, inputs_done is 0: the producer
    reports its own progress). `workers`: processes that write the store's arrays at the commit (of a
    streamed run; for units, below, the processes that run them).

    A failure keeps the whole parts already written in the hidden partial folder beside `out`;
    `resume=True` continues from them (the stream is recomputed and the scenes already written are
    skipped: every stage is deterministic, so the result is byte-identical to an uninterrupted run), a
    run without it starts over and removes them.

    `units(source)` plans the same work as units (`emp_data.transforms.units`): given, the units run as
    tasks that write durable parts into `out` when there is a cluster (`scheduler`, or EMP_SCHEDULER) or
    `out` is a URL (then in `workers` local processes), or for a per-scene `transform` when `workers` > 1;
    `on_units(done, total)` then follows the units, and --resume skips durable units. `shards`: each
    unit's task writes a complete shard store under `out/shards/` and `out` becomes a dataset manifest
    (`emp_data.transforms.units.run_shaping_shards`), locally in `workers` processes or on the cluster.
    """
    src = source if not isinstance(source, str | os.PathLike) else open_store(source)
    if name is not None:
        from emp_data.registry import check_name

        check_name(name)
    from emp_data.transforms.units import runs_as_units, source_paths, tasks_validate

    check_output_paths(source_paths(src), out)
    address = scheduler_address(scheduler)
    as_units = runs_as_units(planned=units is not None, shards=shards, scheduler=address or "", out=out,
                             workers=workers, streaming=produce is None)
    # a caller that already ran require_valid (the CLI, before its bar) skips a 2nd pass; the units of a
    # manifest dataset validate the shards they read (the client reads none)
    if not input_validated and not tasks_validate(src, as_units):
        require_valid(src, command)
    stages = list(stages) if stages is not None else [Stage(command, config, attrs or {})]
    store_attrs = chained_attrs(src, stages)
    # (a streaming transform has no pool of its own: with workers > 1 it runs as units in local processes)
    if shards:
        if units is None:
            raise ConfigError(f"{out}: this command cannot write a dataset of shard stores")
        from emp_data.transforms.units import run_shaping_shards

        job, planned, report = units(src)
        store = run_shaping_shards(
            os.fspath(out), store_attrs, job=job, units=planned, report=report, scheduler=address or "",
            workers=workers, overwrite=overwrite, resume=resume, on_done=on_units,
            on_written=None if on_progress is None else (lambda n: on_progress(0, n)),
        )
        _register(name, store, overwrite)
        return store
    if as_units and units is not None:
        from emp_data.transforms.units import run_shaping_units

        job, planned, report = units(src)
        store = run_shaping_units(
            src, out, store_attrs, job=job, units=planned, report=report, scheduler=address or "",
            workers=workers, overwrite=overwrite, resume=resume, on_done=on_units,
            on_written=None if on_progress is None else (lambda n: on_progress(0, n)),
        )
        _register(name, store, overwrite)
        return store
    writer = StoreWriter(out, store_attrs, overwrite=overwrite, resume=resume)
    skip = writer.scenes_written if resume else 0
    done = 0

    def inputs() -> Iterator[Scene]:
        nonlocal done
        for scene in src.iter_scenes(batch_size=64):
            yield scene
            done += 1

    stream = produce(src) if produce is not None else transform(inputs())
    written = skip
    try:
        batch: list[Scene | FlatBlock] = []
        batched = 0
        last_skipped = None
        for scene in stream:
            n = scene.num_scenes if isinstance(scene, FlatBlock) else 1  # (a producer's flattened block)
            if skip:
                if n > skip:
                    raise ConfigError(f"{out}: cannot resume: the partial output ends inside a block of "
                                      "scenarios (written by another version?); re-run without --resume")
                skip -= n
                last_skipped = None if isinstance(scene, FlatBlock) else scene.map
                continue
            if last_skipped is not None:
                if getattr(scene, "map", None) is last_skipped:
                    raise ConfigError(
                        f"{out}: cannot resume here: the scenes before and after the resume point share one "
                        "map (e.g. the windows of one log), which would be stored twice; re-run without --resume"
                    )
                last_skipped = None
            batch.append(scene)
            batched += n
            if batched >= WRITE_BATCH:
                writer.append(batch)
                written += batched
                batch, batched = [], 0
                if on_progress:
                    on_progress(done, written)
        if skip:
            raise ConfigError(f"{out}: cannot resume: the partial output holds more scenes than the command makes "
                              "(a different input?); re-run without --resume")
        if batch:
            writer.append(batch)
            written += batched
        if on_progress:
            on_progress(done, written)
        store = writer.commit(workers=workers)
    except BaseException as err:
        # whole parts stay for --resume (the writer's own failure messages say how many); a later run
        # without --resume removes them
        writer.__exit__(type(err), err, err.__traceback__)
        raise
    _register(name, store, overwrite)
    return store


def _register(name: str | None, store: ScenarioStore, overwrite: bool) -> None:
    if name is not None:
        from emp_data.registry import register_dataset

        register_dataset(name, [store.path], replace=overwrite)
