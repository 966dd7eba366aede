"""Jobs whose every task writes a complete shard store, committed as one dataset manifest.

For data too large for one commit pass on one machine: unit `k`'s task converts its unit and writes the
shard store `shards/shard-0000k.zarr` under the dataset's folder (a `StoreWriter` of its own: atomic on
a local or shared disk; for an object store staged on the task's machine and uploaded, zarr.json last).
It hands back the shard's manifest entry. The client checks the shards agree and writes
the manifest: no pass over the data on any single machine. A retried task writes the same shard again
(same units, same bytes); on --resume the shards already complete are kept and their tasks not run.

`start_dataset` is the client's first step: it records the job's plan (a digest) in the dataset's folder
and, on --resume of the same plan, returns the complete shards; anything else there is refused, or
replaced under --overwrite. A task may also leave a note beside its shard (`write_note`, written before
the shard, so a complete shard always has its note): what the unit found that is not data, e.g. an
import's problems and counters, read back on --resume (`read_note`).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from emp_data.errors import StoreError
from emp_data.manifest import check_same, shard_entry, write_manifest
from emp_data.objstore import filesystem, is_url, put_object
from emp_data.scene import Scene
from emp_data.storage.reader import ScenarioStore
from emp_data.storage.writer import StoreWriter


def shard_rel(index: int) -> str:
    return f"shards/shard-{index:05d}.zarr"


def shard_location(dataset: str, index: int) -> str:
    return f"{dataset.rstrip('/')}/{shard_rel(index)}" if is_url(dataset) else str(Path(dataset) / shard_rel(index))


def _at(dataset: str, rel: str) -> str:
    return f"{dataset.rstrip('/')}/{rel}" if is_url(dataset) else str(Path(dataset) / rel)


def _read_text(location: str) -> str | None:
    try:
        if is_url(location):
            fs, key = filesystem(location)
            fs.invalidate_cache(key)
            return fs.cat_file(key).decode()
        return Path(location).read_text(encoding="utf-8")
    except (FileNotFoundError, OSError):
        return None


def _write_text(location: str, text: str) -> None:
    if is_url(location):
        put_object(location, text.encode())  # one PUT: whole or absent
        return
    target = Path(location)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, target)


def start_dataset(dataset: str, digest: str, n_units: int, *, overwrite: bool, resume: bool) -> dict[int, dict]:
    """Record the plan `digest` in `dataset`'s folder; the manifest entries of the shards kept (--resume of
    the same plan: the complete ones), else {}. A finished dataset or another job's folder there is
    refused without --overwrite and removed with it."""
    plan_was = _read_text(_at(dataset, ".plan"))
    if resume and plan_was == digest:
        return complete_shards(dataset, n_units)
    if _exists(dataset):
        if not overwrite:
            raise StoreError(f"{dataset}: already exists (pass --overwrite to replace it, or --resume to finish it)")
        remove_dataset(dataset)
    _write_text(_at(dataset, ".plan"), digest)
    return {}


def _exists(dataset: str) -> bool:
    """Anything there (an empty local folder does not count)."""
    if is_url(dataset):
        fs, key = filesystem(dataset)
        fs.invalidate_cache(key)
        return fs.exists(key)
    path = Path(dataset)
    return path.exists() and (not path.is_dir() or any(path.iterdir()))


def note_rel(index: int) -> str:
    return f"shards/shard-{index:05d}.note.json"


def write_note(dataset: str, index: int, note: Any) -> None:
    """Shard `index`'s note (plain JSON data), written by its task before the shard itself."""
    _write_text(_at(dataset, note_rel(index)), json.dumps(note, sort_keys=True))


def read_note(dataset: str, index: int) -> Any | None:
    """Shard `index`'s note, or None when it is missing or torn (the shard is then written again)."""
    text = _read_text(_at(dataset, note_rel(index)))
    try:
        return None if text is None else json.loads(text)
    except ValueError:
        return None


def write_shard(dataset: str, index: int, scenes: list[Scene], attrs: dict[str, Any]) -> dict[str, Any]:
    """Write unit `index`'s scenes as a complete shard store of `dataset`; run by the unit's task.

    (At a URL the writer stages the shard in this machine's staging folder and uploads it.)"""
    target = shard_location(dataset, index)
    with StoreWriter(target, attrs, overwrite=True) as w:  # (a retry replaces its own attempt's shard)
        w.append(scenes)
        store = w.commit()  # the store it opens is the entry's source: a remote shard is not opened twice
    return shard_entry(store, shard_rel(index))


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
