"""A dataset of many shard stores, committed as one manifest file beside them and opened lazily.

For data too large for one store (or one machine), each task of a job writes a complete shard store of
its own, and the client commits the dataset by writing `dataset.json` in the dataset's folder: the
shards in order, with what a reader needs to know before opening any of them (scenes and rows per
table, content hash, settings). The manifest is written to a temporary name and renamed (one PUT on an
object store), so the dataset appears whole or not at all; shards that no manifest names are never read.

Opening the dataset (`emp_data.datasets.ManifestStore`) reads only the manifest; a shard store is opened
when one of its scenes or tables is read.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from emp_data.errors import StoreError
from emp_data.objstore import filesystem, is_url, put_object
from emp_data.storage.reader import ScenarioStore

MANIFEST = "dataset.json"
FORMAT = "emp-dataset"
VERSION = 1
SETTINGS_KEYS = ("schema_version", "frame", "hz", "history_steps", "future_steps")


def shard_entry(store: ScenarioStore, rel: str) -> dict[str, Any]:
    """What the manifest records of one shard (from its root attributes: no data is read)."""
    return {
        "path": rel,
        "scenes": len(store),
        "counts": {k: int(v) for k, v in store.attrs.get("counts", {}).items()},
        "content_hash": store.attrs.get("lineage", {}).get("content_hash"),
        "settings": _settings(store.attrs),  # so the commit checks the shards agree without opening them
    }


def _settings(attrs: dict[str, Any]) -> dict[str, Any]:
    return {k: attrs.get(k) for k in SETTINGS_KEYS} | {"shaping": attrs.get("shaping", {})}


def write_manifest(folder: str | os.PathLike, shards: Sequence[dict[str, Any]], attrs: dict[str, Any]) -> str:
    """Commit a dataset: `shards` (entries of `shard_entry`, in dataset order) under `folder`, one file.

    `attrs`: the root attributes every shard shares (those of the first shard; the caller has checked the
    others agree, see `check_same_settings`); their lineage's content hash becomes the dataset's
    (`dataset_hash`). Returns the manifest's path."""
    if not shards:
        raise StoreError(f"{folder}: a dataset needs at least one shard")
    attrs = dict(attrs)
    attrs["lineage"] = {**(attrs.get("lineage") or {}), "content_hash": dataset_hash(shards)}
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "attrs": attrs,
        "counts": total_counts(shards),
        "shards": list(shards),
    }
    data = json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()
    if is_url(folder):
        target = f"{str(folder).rstrip('/')}/{MANIFEST}"
        put_object(target, data)
        return target
    target = Path(folder) / MANIFEST
    tmp = target.with_name(f".{MANIFEST}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, target)
    return str(target)


def dataset_hash(shards: Sequence[dict[str, Any]]) -> str:
    """The dataset's content hash: of its shards' content hashes and scene counts, in order (not of their
    paths: the same shards rewritten in another generation are the same data). A shaping job records its
    source's hash when it plans and its tasks compare it, so a dataset replaced while the job runs stops
    the job instead of mixing two datasets."""
    ids = [[s.get("content_hash"), int(s["scenes"])] for s in shards]
    return hashlib.blake2b(json.dumps(ids).encode(), digest_size=16).hexdigest()


def check_same_settings(first: dict[str, Any], other: dict[str, Any], where: str) -> None:
    """Two shards' root attributes agree on the settings and shaping one dataset must share."""
    check_same(_settings(first), _settings(other), where)


def check_same(a: dict[str, Any], b: dict[str, Any], where: str) -> None:
    """The same check on two shards' recorded settings (`shard_entry(...)["settings"]`)."""
    if a != b:
        key = next(k for k in a if a[k] != b[k])
        raise StoreError(f"{where}: {key} is {b[key]!r} but the dataset's first shard has {a[key]!r}; shards of "
                         "one dataset must share their settings and shaping")


def total_counts(shards: Sequence[dict[str, Any]]) -> dict[str, int]:
    total: dict[str, int] = {}
    for s in shards:
        for k, v in s["counts"].items():
            total[k] = total.get(k, 0) + int(v)
    return total


def has_manifest(folder: str | os.PathLike) -> bool:
    if is_url(folder):
        fs, root = filesystem(str(folder))
        return fs.exists(f"{root}/{MANIFEST}")
    return (Path(folder) / MANIFEST).is_file()


def read_manifest(folder: str | os.PathLike) -> dict[str, Any]:
    where = f"{str(folder).rstrip('/')}/{MANIFEST}"
    try:
        if is_url(folder):
            fs, root = filesystem(str(folder))
            raw = fs.cat_file(f"{root}/{MANIFEST}")
        else:
            raw = (Path(folder) / MANIFEST).read_bytes()
        doc = json.loads(raw)
    except FileNotFoundError as err:
        raise StoreError(f"{where}: no dataset manifest here") from err
    except (OSError, ValueError) as err:
        raise StoreError(f"{where}: the dataset manifest cannot be read ({err})") from err
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("shards"), list):
        raise StoreError(f"{where}: not an EMP dataset manifest")
    if doc.get("version") != VERSION:
        raise StoreError(f"{where}: manifest version {doc.get('version')!r}; this toolkit reads version {VERSION}")
    for k, s in enumerate(doc["shards"]):
        if not isinstance(s, dict) or not isinstance(s.get("path"), str) or not isinstance(s.get("scenes"), int):
            raise StoreError(f"{where}: shard entry {k} is damaged (needs 'path' and 'scenes')")
        if s["path"].startswith("/") or ".." in s["path"].split("/") or "://" in s["path"]:
            raise StoreError(f"{where}: shard entry {k} ({s['path']!r}) must be a path inside the dataset's folder")
    return doc


def store_paths(path: str) -> list[str]:
    """The shard stores of a manifest dataset at `path`, in order; `[path]` for a store."""
    local_store = not is_url(path) and (Path(path) / "zarr.json").is_file()
    if local_store or not has_manifest(path):
        return [path]
    return [f"{path.rstrip('/')}/{s['path']}" for s in read_manifest(path)["shards"]]
