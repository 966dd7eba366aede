"""Datasets: a store, several shard stores read as one, or many committed as one manifest, by path, URL
or registered name.

`open_store` resolves a name through the registry (a pure name table, `emp_data.registry`) and opens
what it names; `MultiStore` reads ordered shards as one dataset; `check_compatible` is the rule that
shards of one dataset share their settings and shaping; `register_dataset` enters a name only for
stores that open and agree.
"""

from __future__ import annotations

import json
import os
import warnings
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from emp_data import registry
from emp_data.columnar import REFERENCES
from emp_data.errors import StoreError
from emp_data.manifest import has_manifest, read_manifest, total_counts
from emp_data.objstore import is_url
from emp_data.scene import MapData, Scene
from emp_data.storage.reader import ScenarioStore

if TYPE_CHECKING:
    import polars as pl


class ShadowWarning(UserWarning):
    """A local folder has the name of a registered dataset and was used instead of it."""


def open_store(path_or_name: str | os.PathLike) -> ScenarioStore | MultiStore:
    """Open a store by path, fsspec URL, or registered dataset name (several shards read as one).

    A bare name that is both a local folder and a registered dataset opens the folder (paths always
    win) and warns (`ShadowWarning`); if the folder is no store, the error names the dataset too."""
    given = str(path_or_name)
    shadowed = None
    if "://" not in given and os.sep not in given and not given.startswith(".") and os.path.exists(given):
        shadowed = registry.registered_paths(given)
    paths = registry.resolve_paths(given)
    if shadowed is not None:
        note = (f"{given}: the local folder {paths[0]} was used; a dataset named {given!r} is also registered "
                f"({', '.join(shadowed)}): write ./{given} for the folder, or run from another folder for the dataset")
        try:
            store = ScenarioStore(paths[0])
        except StoreError as err:
            raise StoreError(f"{err} (note: {note})") from err
        warnings.warn(note, ShadowWarning, stacklevel=2)
        return store
    if len(paths) == 1:
        return _open_one(paths[0])
    return MultiStore([ScenarioStore(p) for p in paths])


def _open_one(path: str):
    """A store, or a dataset of many shards committed as one manifest (`emp_data.manifest`, opened lazily)."""
    local_store = "://" not in path and os.path.isfile(os.path.join(path, "zarr.json"))
    if not local_store:
        if has_manifest(path):
            return ManifestStore(path)
    return ScenarioStore(path)


def scene_home(store: ScenarioStore | MultiStore, i: int) -> tuple[ScenarioStore, int]:
    """The store that holds scene i of `store` (itself, or a dataset's shard) and the scene's index there.

    Code that reads a scene's rows by their ranges in `scene_table` (window blocks) reads them from here:
    a dataset's row ranges count rows of each scene's own shard."""
    if isinstance(store, MultiStore):
        return store.locate(i)
    return store, i


def register_dataset(name: str, paths: list[str], *, replace: bool = False) -> dict[str, Any]:
    """Register `name` for one store or several shard stores; checks they open and agree on settings."""
    registry.check_name(name)
    norm = registry.distinct_paths(paths)
    stores = [ScenarioStore(p) for p in norm]
    check_compatible(stores)
    return registry.register_dataset(name, norm, replace=replace)


SETTINGS_KEYS = ("schema_version", "frame", "hz", "history_steps", "future_steps")


def check_compatible(stores: list) -> None:
    first = stores[0]
    for other in stores[1:]:
        for key in SETTINGS_KEYS:
            if first.attrs.get(key) != other.attrs.get(key):
                raise StoreError(
                    f"{other.path}: {key} is {other.attrs.get(key)!r} but {first.path} has "
                    f"{first.attrs.get(key)!r}; shards of one dataset must share their settings"
                )
        # the shaping steps (window, filter, normalize and their settings) too: a filtered shard next to
        # an unfiltered one would make one dataset of two kinds of scene
        mine, theirs = first.attrs.get("shaping", {}), other.attrs.get("shaping", {})
        if mine != theirs:
            raise StoreError(
                f"{other.path}: shaped by {_shaping_text(theirs)} but {first.path} by {_shaping_text(mine)}; "
                "shards of one dataset must have been shaped alike"
            )


def _shaping_text(shaping: dict) -> str:
    if not shaping:
        return "nothing (as imported)"
    return ", then ".join(f"emp {command} {json.dumps(config, sort_keys=True)}" for command, config in shaping.items())


class MultiStore:
    """The same reading API as ScenarioStore over an ordered list of shards."""

    def __init__(self, shards: list[ScenarioStore]) -> None:
        check_compatible(shards)
        self.shards = shards
        # for messages: a dataset of 700 shards must not make a 20 kB "one-line" error
        paths = [s.path for s in shards]
        self.path = ",".join(paths) if len(paths) <= 3 else f"{paths[0]}, ... {paths[-1]} ({len(paths)} shards)"
        self._offsets = np.cumsum([0] + [len(s) for s in shards])
        first = dict(shards[0].attrs)
        counts: dict[str, int] = {}
        for s in shards:
            for k, v in s.attrs.get("counts", {}).items():
                counts[k] = counts.get(k, 0) + int(v)
        first["counts"] = counts
        first["shards"] = [s.path for s in shards]
        self.attrs = first
        self.scene_table = {
            k: np.concatenate([s.scene_table[k] for s in shards]) for k in shards[0].scene_table
        }

    def __reduce__(self):
        # by its shards, which pickle by path
        return (MultiStore, (self.shards,))

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def locate(self, i: int) -> tuple[ScenarioStore, int]:
        """The shard that holds scene i of the dataset, and the scene's index in that shard: its row
        ranges (agent_start, lane_start, ...) in `scene_table` count rows of that shard, not of the dataset."""
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"scene {i} out of range for a dataset of {n} scenes")
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return self.shards[k], i - int(self._offsets[k])

    def __getitem__(self, i: int) -> Scene:
        store, j = self.locate(int(i))
        return store[j]

    def scene_map(self, i: int, maps: dict | None = None) -> MapData:
        """Scene i's map alone (`ScenarioStore.scene_map`, read from its shard). `maps` is keyed by the
        shard's row ranges: pass one dict per shard, or none."""
        store, j = self.locate(int(i))
        return store.scene_map(j, maps)

    def scenes(self, indices: Sequence[int]) -> list[Scene]:
        """Several scenes, each run of consecutive indices in one shard read in one pass (`ScenarioStore.
        scenes`): as there, scenes of one stored map share one MapData object (a map is stored in one
        shard only, so scenes of different shards never share one)."""
        out: list[Scene] = []
        run: list[int] = []
        home: ScenarioStore | None = None
        for i in indices:
            store, j = self.locate(int(i))
            if home is not None and store is not home:
                out.extend(home.scenes(run))
                run = []
            home = store
            run.append(j)
        if home is not None:
            out.extend(home.scenes(run))
        return out

    def iter_scenes(self, batch_size: int = 256) -> Iterator[Scene]:
        for s in self.shards:
            yield from s.iter_scenes(batch_size)

    def num_rows(self, table: str) -> int:
        return sum(s.num_rows(table) for s in self.shards)

    def table(self, name: str, columns: Sequence[str] | None = None) -> pa.Table:
        parts = []
        base = {t: 0 for t in {t for t in REFERENCES.values()}}
        for s in self.shards:
            t = s.table(name, columns)
            for (tab, col), target in REFERENCES.items():
                if tab == name and col in t.column_names and base[target]:
                    shifted = pa.array(t[col].to_numpy() + base[target])
                    t = t.set_column(t.column_names.index(col), col, shifted)
            parts.append(t)
            for target in base:
                base[target] += s.num_rows(target)
        return pa.concat_tables(parts)

    def iter_record_batches(self, name: str, columns: Sequence[str] | None = None, rows_per_batch: int = 1 << 20):
        for s in self.shards:
            yield from s.iter_record_batches(name, columns, rows_per_batch)

    def polars(self, name: str, columns: Sequence[str] | None = None) -> pl.DataFrame:
        import polars as pl  # (imported here, as the store does: most commands never need it)

        return pl.from_arrow(self.table(name, columns))

    def column(self, table: str, column: str) -> np.ndarray:
        return self.table(table, [column])[column].to_numpy()

    def size_on_disk(self) -> int:
        return sum(s.size_on_disk() for s in self.shards)

    def code_table(self, name: str) -> dict[str, int]:
        return self.shards[0].code_table(name)


class LazyShards(Sequence):
    """The dataset's shard stores, opened on first use, at most `limit` open at once (LRU)."""

    def __init__(self, folder: str, entries: list[dict[str, Any]], limit: int) -> None:
        self.folder, self.entries, self.limit = folder.rstrip("/"), entries, max(1, limit)
        self._open: OrderedDict[int, ScenarioStore] = OrderedDict()

    def __len__(self) -> int:
        return len(self.entries)

    def path(self, k: int) -> str:
        return f"{self.folder}/{self.entries[k]['path']}"  # (checked relative, without '..', on reading)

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
    """A dataset of many shards read as one (`MultiStore`'s API), from its manifest (`emp_data.manifest`),
    opening shards lazily: at most `open_shards` stay open (least recently used closed first), so memory
    does not grow with the number of shards, and a dataset of 10,000 shards opens in the time of one file.

    `scene_table` is assembled on first use from the shards' scene tables (opened one at a time); the
    number of scenes, their offsets, the settings and the row counts come from the manifest alone."""

    def __init__(self, folder: str | os.PathLike, open_shards: int = 64, manifest: dict | None = None) -> None:
        self.folder = str(folder) if is_url(folder) else str(Path(folder).absolute())
        doc = read_manifest(self.folder) if manifest is None else manifest
        self.manifest = doc
        self.shards = LazyShards(self.folder, doc["shards"], open_shards)
        self.path = self.folder
        self._offsets = np.cumsum([0] + [int(s["scenes"]) for s in doc["shards"]])
        self.attrs = dict(doc["attrs"])
        self.attrs["counts"] = dict(doc.get("counts") or total_counts(doc["shards"]))
        self.attrs["shards"] = [self.shards.path(k) for k in range(len(self.shards))]
        self._scene_table: dict[str, np.ndarray] | None = None

    def __reduce__(self):
        # with the manifest read: a copy in another process (a loader worker, a cluster task) reads the
        # shards this one opened, even after the dataset was replaced (an overwrite keeps them a while)
        return (ManifestStore, (self.folder, self.shards.limit, self.manifest))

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
