"""Datasets: a store, or several shard stores read as one, by path, URL or registered name.

`open_store` resolves a name through the registry (a pure name table, `emp_data.registry`) and opens
what it names; `MultiStore` reads ordered shards as one dataset; `check_compatible` is the rule that
shards of one dataset share their settings and shaping; `register_dataset` enters a name only for
stores that open and agree.
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa

from emp_data import registry
from emp_data.columnar import REFERENCES
from emp_data.errors import StoreError
from emp_data.scene import Scene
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
        return ScenarioStore(paths[0])
    return MultiStore([ScenarioStore(p) for p in paths])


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

    def _locate(self, i: int) -> tuple[ScenarioStore, int]:
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"scene {i} out of range for a dataset of {n} scenes")
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return self.shards[k], i - int(self._offsets[k])

    def __getitem__(self, i: int) -> Scene:
        store, j = self._locate(int(i))
        return store[j]

    def scenes(self, indices: Sequence[int]) -> list[Scene]:
        return [self[int(i)] for i in indices]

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
