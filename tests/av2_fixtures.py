"""Folders of AV2 scenarios made from the one real sample: copies with their own ids, and broken ones.

Each copy is the real parquet with its `scenario_id` column rewritten (pyarrow, same rows and values)
and the real map JSON under the new id's name, laid out as the dataset ships:
`<split>/<id>/scenario_<id>.parquet` + `<split>/<id>/log_map_archive_<id>.json`.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
SAMPLE_DIR = SHARED / "data" / "av2" / SAMPLE_ID
SAMPLE_PARQUET = SAMPLE_DIR / f"scenario_{SAMPLE_ID}.parquet"
SAMPLE_MAP = SAMPLE_DIR / f"log_map_archive_{SAMPLE_ID}.json"


def copy_id(k: int) -> str:
    return f"{k:08x}-0000-4000-8000-{k:012x}"


def sample_table() -> pa.Table:
    return pq.read_table(SAMPLE_PARQUET)


def write_scenario(dest: Path, sid: str, table: pa.Table, map_json: Path | None = SAMPLE_MAP) -> Path:
    """Write `table` as scenario `sid` (its scenario_id column rewritten) with a copy of the map."""
    folder = Path(dest) / sid
    folder.mkdir(parents=True, exist_ok=True)
    if "scenario_id" in table.column_names:
        i = table.column_names.index("scenario_id")
        table = table.set_column(i, "scenario_id", pa.array([sid] * table.num_rows, pa.string()))
    path = folder / f"scenario_{sid}.parquet"
    pq.write_table(table, path)
    if map_json is not None:
        shutil.copyfile(map_json, folder / f"log_map_archive_{sid}.json")
    return path


def make_copies(dest: Path, n: int, start: int = 0) -> list[str]:
    """`n` copies of the sample under `dest`, ids copy_id(start..start+n-1)."""
    table = sample_table()
    ids = [copy_id(k) for k in range(start, start + n)]
    for sid in ids:
        write_scenario(dest, sid, table)
    return ids


def with_column(table: pa.Table, name: str, values) -> pa.Table:
    i = table.column_names.index(name)
    return table.set_column(i, name, pa.array(values, table.schema.field(name).type))


def nan_at(table: pa.Table, column: str, row: int) -> pa.Table:
    values = table.column(column).to_numpy().copy()
    values[row] = np.nan
    return with_column(table, column, values)
