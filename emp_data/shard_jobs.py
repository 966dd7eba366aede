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

`--overwrite` of a dataset is atomic, on a local disk as on an object store (there as a single store's
is, `emp_data.objstore`): the new shards (and notes) go under a fresh generation,
`DATASET/generations/<token>/shards/`, the old dataset untouched; the commit's write of
`DATASET/dataset.json` (one PUT; locally a rename, `os.replace`), which names the new shards, is the
switch. A job killed before it leaves the old dataset as it was. A reader that opened the old manifest
goes on reading the old shards: the generation just replaced stays until the next overwrite, which
removes it (and any generation a killed job left). Which folder a job writes its shards in (the
dataset's own, or a generation) is recorded in the plan file, so the tasks, on whatever machine, find it
there.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

from emp_data.errors import StoreError
from emp_data.manifest import check_same, has_manifest, read_manifest, shard_entry, write_manifest
from emp_data.objstore import GENERATIONS, filesystem, is_url, new_generation, put_object
from emp_data.scene import Scene
from emp_data.storage.reader import ScenarioStore
from emp_data.storage.writer import StoreWriter

PLAN = ".plan"


def shard_rel(index: int, root: str = "") -> str:
    """Shard `index`'s path inside the dataset's folder (under `root`, a generation, when one is given)."""
    return _rooted(f"shards/shard-{index:05d}.zarr", root)


def shard_location(dataset: str, index: int) -> str:
    """Where the current job of `dataset` writes (or wrote) shard `index`."""
    return _at(dataset, shard_rel(index, _write_root(dataset)))


def _at(dataset: str, rel: str) -> str:
    return f"{dataset.rstrip('/')}/{rel}" if is_url(dataset) else str(Path(dataset) / rel)


def _read_plan(dataset: str) -> tuple[str, str] | None:
    """(digest, root) of the job recorded in `dataset`'s folder, or None: `root` is the generation its
    shards go to ("" for the dataset's own folder). (A plan written before generations is the bare digest.)"""
    text = _read_text(_at(dataset, PLAN), strict=True)
    if text is None:
        return None
    try:
        doc = json.loads(text)
    except ValueError:
        return text, ""
    if not isinstance(doc, dict):
        return text, ""
    root = str(doc.get("root") or "")
    if root and not (root.startswith(GENERATIONS + "/") and root.count("/") == 1):
        raise StoreError(f"{_at(dataset, PLAN)}: names {root!r}, not a generation of this dataset")
    return str(doc.get("digest", "")), root


def _write_root(dataset: str) -> str:
    """The generation the dataset's current job writes its shards in ("" for the folder itself).

    Read from the plan file by every task, so a task on another machine writes where the client planned;
    a plan that cannot be read (other than: there is none) stops the task rather than let it write into
    the live dataset."""
    plan = _read_plan(dataset)
    return "" if plan is None else plan[1]


def _read_text(location: str, strict: bool = False) -> str | None:
    """The file's text; None when it is missing (or, unless `strict`, cannot be read)."""
    try:
        if is_url(location):
            fs, key = filesystem(location)
            fs.invalidate_cache(key)
            return fs.cat_file(key).decode()
        return Path(location).read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as err:
        if strict:
            raise StoreError(f"{location}: cannot read ({err})") from err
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
    refused without --overwrite. With it, a committed dataset (on a local disk or an object store) stays
    whole and readable while the new shards go to a fresh generation (the commit switches); anything else
    there (another job's leftovers, a store) is removed first."""
    plan_was = _read_plan(dataset)
    if resume and plan_was is not None and plan_was[0] == digest:
        return complete_shards(dataset, n_units)
    root = ""
    if _exists(dataset):
        if not overwrite:
            raise StoreError(f"{dataset}: already exists (pass --overwrite to replace it, or --resume to finish it)")
        if has_manifest(dataset):
            root = new_generation()  # the live dataset is not touched until the commit's switch
        else:
            remove_dataset(dataset)  # no dataset there (another job's leftovers, a store): nothing to keep
    _write_text(_at(dataset, PLAN), json.dumps({"digest": digest, "root": root}, sort_keys=True))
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
    _write_text(_at(dataset, _rooted(note_rel(index), _write_root(dataset))), json.dumps(note, sort_keys=True))


def _rooted(rel: str, root: str) -> str:
    return f"{root}/{rel}" if root else rel


def read_note(dataset: str, index: int) -> Any | None:
    """Shard `index`'s note, or None when it is missing or torn (the shard is then written again)."""
    text = _read_text(_at(dataset, _rooted(note_rel(index), _write_root(dataset))))
    try:
        return None if text is None else json.loads(text)
    except ValueError:
        return None


def write_shard(dataset: str, index: int, scenes: list[Scene], attrs: dict[str, Any]) -> dict[str, Any]:
    """Write unit `index`'s scenes as a complete shard store of `dataset`; run by the unit's task.

    (At a URL the writer stages the shard in this machine's staging folder and uploads it, into the
    generation the client planned when it replaces a dataset.)"""
    rel = shard_rel(index, _write_root(dataset))
    with StoreWriter(_at(dataset, rel), attrs, overwrite=True) as w:  # (a retry replaces its own attempt's shard)
        w.append(scenes)
        store = w.commit()  # the store it opens is the entry's source: a remote shard is not opened twice
    return shard_entry(store, rel)


def complete_shards(dataset: str, n_units: int) -> dict[int, dict[str, Any]]:
    """Manifest entries of the shards already complete (a root zarr.json is the last thing written)."""
    out = {}
    root = _write_root(dataset)
    for k in range(n_units):
        target = _at(dataset, shard_rel(k, root))
        if is_url(target):
            fs, key = filesystem(target)  # (not `root`: that is the generation the shards lie in)
            fs.invalidate_cache(key)
            if not fs.exists(f"{key}/zarr.json"):
                continue
        elif not (Path(target) / "zarr.json").is_file():
            continue
        try:
            out[k] = shard_entry(ScenarioStore(target), shard_rel(k, root))
        except StoreError:
            continue  # damaged: its task runs again and replaces it
    return out


def commit_dataset(dataset: str, entries: dict[int, dict[str, Any]], n_units: int) -> str:
    """Write the manifest of a dataset whose `n_units` shards are all complete; returns its path.

    When the shards went to a generation (an overwrite on an object store), writing the manifest is the
    switch; then the shards of neither the new dataset nor the one it replaced are removed."""
    missing = [k for k in range(n_units) if k not in entries]
    if missing:
        raise StoreError(f"{dataset}: cannot commit, {len(missing)} of {n_units} shards are not written (first: "
                         f"{shard_rel(missing[0])}); re-run with --resume to finish them")
    for k in range(1, n_units):  # from the entries the tasks handed back: no shard is opened for this
        check_same(entries[0]["settings"], entries[k]["settings"], _at(dataset, entries[k]["path"]))
    first = ScenarioStore(_at(dataset, entries[0]["path"])).attrs
    if not is_url(dataset):
        os.makedirs(dataset, exist_ok=True)
    root = _root_of(entries[0]["path"])
    previous = _root_of(read_manifest(dataset)["shards"][0]["path"]) if has_manifest(dataset) else None
    target = write_manifest(dataset, [entries[k] for k in range(n_units)], _shared_attrs(first))
    if previous is not None and previous != root:
        _remove_replaced_shards(dataset, keep=(root, previous))
    return target


def _root_of(rel: str) -> str:
    """The generation a manifest's shard path lies in ("" for the dataset's own `shards/` folder)."""
    parts = rel.split("/")
    return "/".join(parts[:2]) if parts[0] == GENERATIONS and len(parts) > 2 else ""


def _remove_replaced_shards(dataset: str, keep: tuple[str, str]) -> None:
    """After a switch: remove the shards and notes of every generation (and of the dataset's own `shards/`
    folder) but the new one and the one it replaced, which readers that opened it before still read.
    Nothing else in the folder is touched (the manifest, the plan).

    Only the generation level is listed (the dataset's folder and `generations/`, one delimited listing
    each on an object store), never the live or kept shards: the objects listed are those removed."""
    doomed = [] if "" in keep else ["shards"]
    names = _children(dataset, GENERATIONS)
    doomed += [f"{GENERATIONS}/{g}" for g in names if f"{GENERATIONS}/{g}" not in keep]
    for rel in doomed:
        target = _at(dataset, rel)
        if is_url(dataset):
            fs, key = filesystem(target)
            try:
                fs.rm(key, recursive=True)  # (lists and deletes that generation's objects only)
            except FileNotFoundError:
                pass
        else:
            shutil.rmtree(target, ignore_errors=True)


def _children(dataset: str, rel: str) -> list[str]:
    """The names directly under `dataset/rel` (one delimited listing on an object store); [] if none."""
    target = _at(dataset, rel)
    if not is_url(dataset):
        path = Path(target)
        return sorted(p.name for p in path.iterdir()) if path.is_dir() else []
    fs, key = filesystem(target)
    fs.invalidate_cache(key)
    try:
        return sorted(k.rstrip("/").rsplit("/", 1)[-1] for k in fs.ls(key, detail=False))
    except FileNotFoundError:
        return []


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
