"""A dataset of many shard stores, committed as one manifest file beside them and opened lazily.

For data too large for one store (or one machine), each task of a job writes a complete shard store of
its own, and the client commits the dataset by writing `dataset.json` in the dataset's folder: the
shards in order, with what a reader needs to know before opening any of them (scenes and rows per
table, content hash, settings). The manifest is written to a temporary name and renamed (one PUT on an
object store), so the dataset appears whole or not at all; shards that no manifest names are never read.

Opening the dataset reads only the manifest. A shard store is opened when one of its scenes or tables is
read, and at most `open_shards` stay open (least recently used closed first), so memory does not grow
with the number of shards, and a dataset of 10,000 shards opens in the time of one JSON file.
"""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from emp_data.errors import StoreError
from emp_data.multistore import MultiStore
from emp_data.objstore import filesystem, is_url, put_object
from emp_data.store import ScenarioStore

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
    others agree, see `check_same_settings`). Returns the manifest's path."""
    if not shards:
        raise StoreError(f"{folder}: a dataset needs at least one shard")
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "attrs": attrs,
        "counts": _total_counts(shards),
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


def check_same_settings(first: dict[str, Any], other: dict[str, Any], where: str) -> None:
    """Two shards' root attributes agree on the settings and shaping one dataset must share."""
    check_same(_settings(first), _settings(other), where)


def check_same(a: dict[str, Any], b: dict[str, Any], where: str) -> None:
    """The same check on two shards' recorded settings (`shard_entry(...)["settings"]`)."""
    if a != b:
        key = next(k for k in a if a[k] != b[k])
        raise StoreError(f"{where}: {key} is {b[key]!r} but the dataset's first shard has {a[key]!r}; shards of "
                         "one dataset must share their settings and shaping")


def _total_counts(shards: Sequence[dict[str, Any]]) -> dict[str, int]:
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


class LazyShards(Sequence):
    """The dataset's shard stores, opened on first use, at most `limit` open at once (LRU)."""

    def __init__(self, folder: str, entries: list[dict[str, Any]], limit: int) -> None:
        self.folder, self.entries, self.limit = folder.rstrip("/"), entries, max(1, limit)
        self._open: OrderedDict[int, ScenarioStore] = OrderedDict()

    def __len__(self) -> int:
        return len(self.entries)

    def path(self, k: int) -> str:
        rel = self.entries[k]["path"]
        return f"{self.folder}/{rel}" if is_url(self.folder) else str(Path(self.folder) / rel)

    def __getitem__(self, k):  # type: ignore[override]
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        if k < 0:
            k += len(self)
        store = self._open.get(k)
        if store is not None:
            self._open.move_to_end(k)
            return store
        store = ScenarioStore(self.path(k))
        entry = self.entries[k]
        if len(store) != entry["scenes"] or (
            entry.get("content_hash") and store.attrs.get("lineage", {}).get("content_hash") != entry["content_hash"]
        ):
            raise StoreError(f"{self.path(k)}: this shard is not the one the dataset's manifest names "
                             f"({len(store)} scenes, manifest: {entry['scenes']}; or another content hash)")
        self._open[k] = store
        while len(self._open) > self.limit:
            self._open.popitem(last=False)
        return store

    def __iter__(self) -> Iterator[ScenarioStore]:
        for k in range(len(self)):
            yield self[k]

    @property
    def opened(self) -> int:
        return len(self._open)


class ManifestStore(MultiStore):
    """A dataset of many shards read as one (`MultiStore`'s API), from its manifest, opening shards lazily.

    `scene_table` is assembled on first use from the shards' scene tables (opened one at a time); the
    number of scenes, their offsets, the settings and the row counts come from the manifest alone."""

    def __init__(self, folder: str | os.PathLike, open_shards: int = 64) -> None:
        self.folder = str(folder) if is_url(folder) else str(Path(folder).absolute())
        doc = read_manifest(self.folder)
        self.manifest = doc
        self.shards = LazyShards(self.folder, doc["shards"], open_shards)
        self.path = self.folder
        self._offsets = np.cumsum([0] + [int(s["scenes"]) for s in doc["shards"]])
        self.attrs = dict(doc["attrs"])
        self.attrs["counts"] = dict(doc.get("counts") or _total_counts(doc["shards"]))
        self.attrs["shards"] = [self.shards.path(k) for k in range(len(self.shards))]
        self._scene_table: dict[str, np.ndarray] | None = None

    def __reduce__(self):
        return (ManifestStore, (self.folder, self.shards.limit))

    @property
    def scene_table(self) -> dict[str, np.ndarray]:
        if self._scene_table is None:
            tables = [self.shards[k].scene_table for k in range(len(self.shards))]
            self._scene_table = {key: np.concatenate([t[key] for t in tables]) for key in tables[0]}
        return self._scene_table

    def num_rows(self, table: str) -> int:
        return int(self.attrs["counts"].get(table, 0))

    def code_table(self, name: str) -> dict[str, int]:
        return dict(self.attrs.get("code_tables", {}).get(name, {}))

    def __repr__(self) -> str:
        return f"ManifestStore({self.folder!r}, scenes={len(self)}, shards={len(self.shards)})"
