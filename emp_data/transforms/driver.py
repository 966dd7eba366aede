"""Stream a source store through a transform into a new, self-contained store with lineage.

Every shaping command (window, filter, normalize) is `run_transform(source, out, ...)` with its own
scene function. The output is written through StoreWriter (hidden partial folder, atomic rename), its
attributes are the source's settings updated by the command, and its lineage names the parent's content
hash, the command and the command's full config (never the output path, so the same command on the
same input gives a byte-identical store wherever it is written).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from emp_data.errors import ConfigError
from emp_data.lineage import make_lineage
from emp_data.scene import Scene
from emp_data.store import ScenarioStore, StoreWriter, open_store

# Attributes a derived store takes over from its parent (the writer adds schema, code tables, counts).
# precision and compression too: a store cut from a rounded one holds the same rounded values.
INHERITED_ATTRS = ("frame", "hz", "history_steps", "future_steps", "source", "projection", "precision",
                   "compression")
WRITE_BATCH = 512  # scenes handed to the writer at a time (its part size)

Transform = Callable[[Iterable[Scene]], Iterator[Scene]]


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
    attrs["lineage"] = make_lineage([parent], f"emp {command}", config)
    return attrs


def run_transform(
    source: str | os.PathLike | ScenarioStore,
    out: str | os.PathLike,
    *,
    command: str,
    config: dict[str, Any],
    transform: Transform,
    attrs: dict[str, Any] | None = None,
    name: str | None = None,
    overwrite: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
) -> ScenarioStore:
    """Write `transform(source scenes)` to `out`; returns the committed store.

    `on_progress(inputs_done, scenes_written)` is called as the stream advances. On any error the
    partial output is removed (a transform is cheap to re-run, and a half-written derived store must
    never be mistaken for a whole one).
    """
    src = source if not isinstance(source, str | os.PathLike) else open_store(source)
    if name is not None:
        from emp_data.registry import check_name

        check_name(name)
    out_abs = os.path.abspath(os.fspath(out))
    for p in getattr(src, "shards", [src]):
        if os.path.abspath(str(p.path)) == out_abs:
            raise ConfigError(f"{out}: the output must not be the input store")
    store_attrs = derived_attrs(src, attrs or {}, command, config)
    writer = StoreWriter(out, store_attrs, overwrite=overwrite)
    done = 0

    def inputs() -> Iterator[Scene]:
        nonlocal done
        for scene in src.iter_scenes(batch_size=64):
            yield scene
            done += 1

    written = 0
    try:
        batch: list[Scene] = []
        for scene in transform(inputs()):
            batch.append(scene)
            if len(batch) >= WRITE_BATCH:
                writer.append(batch)
                written += len(batch)
                batch = []
                if on_progress:
                    on_progress(done, written)
        if batch:
            writer.append(batch)
            written += len(batch)
        if on_progress:
            on_progress(done, written)
        store = writer.commit()
    except BaseException:
        writer.abort()
        raise
    if name is not None:
        from emp_data.registry import register_dataset

        register_dataset(name, [store.path], replace=overwrite)
    return store
