"""Several shard stores with the same settings, read as one dataset."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import polars as pl
import pyarrow as pa

from emp_data.columnar import REFERENCES
from emp_data.registry import check_compatible
from emp_data.scene import Scene
from emp_data.store import ScenarioStore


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
        return pl.from_arrow(self.table(name, columns))

    def column(self, table: str, column: str) -> np.ndarray:
        return self.table(table, [column])[column].to_numpy()

    def size_on_disk(self) -> int:
        return sum(s.size_on_disk() for s in self.shards)

    def code_table(self, name: str) -> dict[str, int]:
        return self.shards[0].code_table(name)
