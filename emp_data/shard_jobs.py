"""Jobs whose every task writes a complete shard store, committed as one dataset manifest.

For data too large for one commit pass on one machine: unit `k`'s task converts its unit and writes the
shard store `shards/shard-0000k.zarr` under the dataset's folder (a `StoreWriter` of its own: atomic on
a local or shared disk; for an object store staged on the task's machine and uploaded, zarr.json last).
It hands back the shard's manifest entry. The client checks the shards agree and writes
the manifest: no pass over the data on any single machine. A retried task writes the same shard again
(same units, same bytes); on --resume the shards already complete are kept and their tasks not run.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from emp_data.errors import StoreError
from emp_data.manifest import check_same, shard_entry, write_manifest
from emp_data.objstore import filesystem, is_url
from emp_data.scene import Scene
from emp_data.storage.reader import ScenarioStore
from emp_data.storage.writer import StoreWriter


def shard_rel(index: int) -> str:
    return f"shards/shard-{index:05d}.zarr"


def shard_location(dataset: str, index: int) -> str:
    return f"{dataset.rstrip('/')}/{shard_rel(index)}" if is_url(dataset) else str(Path(dataset) / shard_rel(index))


def write_shard(dataset: str, index: int, scenes: list[Scene], attrs: dict[str, Any]) -> dict[str, Any]:
    """Write unit `index`'s scenes as a complete shard store of `dataset`; run by the unit's task.

    (At a URL the writer stages the shard in this machine's staging folder and uploads it.)"""
    target = shard_location(dataset, index)
    with StoreWriter(target, attrs, overwrite=True) as w:  # (committed on leaving; a retry replaces its own)
        w.append(scenes)
    return shard_entry(ScenarioStore(target), shard_rel(index))


def complete_shards(dataset: str, n_units: int) -> dict[int, dict[str, Any]]:
    """Manifest entries of the shards already complete (a root zarr.json is the last thing written)."""
    out = {}
    for k in range(n_units):
        target = shard_location(dataset, k)
        if is_url(target):
            fs, root = filesystem(target)
            fs.invalidate_cache(root)
            if not fs.exists(f"{root}/zarr.json"):
                continue
        elif not (Path(target) / "zarr.json").is_file():
            continue
        try:
            out[k] = shard_entry(ScenarioStore(target), shard_rel(k))
        except StoreError:
            continue  # damaged: its task runs again and replaces it
    return out


def commit_dataset(dataset: str, entries: dict[int, dict[str, Any]], n_units: int) -> str:
    """Write the manifest of a dataset whose `n_units` shards are all complete; returns its path."""
    missing = [k for k in range(n_units) if k not in entries]
    if missing:
        raise StoreError(f"{dataset}: cannot commit, {len(missing)} of {n_units} shards are not written (first: "
                         f"{shard_rel(missing[0])}); re-run with --resume to finish them")
    for k in range(1, n_units):  # from the entries the tasks handed back: no shard is opened for this
        check_same(entries[0]["settings"], entries[k]["settings"], shard_location(dataset, k))
    first = ScenarioStore(shard_location(dataset, 0)).attrs
    if not is_url(dataset):
        os.makedirs(dataset, exist_ok=True)
    return write_manifest(dataset, [entries[k] for k in range(n_units)], _shared_attrs(first))


def _shared_attrs(attrs: dict[str, Any]) -> dict[str, Any]:
    # what is per shard (its counts and content hash) is in the shard's entry, not the dataset's attrs
    out = {k: v for k, v in attrs.items() if k != "counts"}
    lineage = dict(out.get("lineage") or {})
    lineage.pop("content_hash", None)
    out["lineage"] = lineage
    return out


def remove_dataset(dataset: str) -> None:
    if is_url(dataset):
        from emp_data.objstore import remove_tree

        remove_tree(dataset)
    else:
        shutil.rmtree(dataset, ignore_errors=True)
