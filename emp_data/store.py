"""The scenario store's public names in one place: `ScenarioStore` (reader), `StoreWriter` (writer),
`open_store` (by path, URL or registered name). The code lives in `emp_data.storage` (codec, files,
writer, reader) and `emp_data.datasets`; this module keeps the import path that callers use.
"""

from emp_data.datasets import MultiStore, open_store
from emp_data.storage.codec import BLOSC, COMPRESSORS
from emp_data.storage.files import OpenFiles, raise_open_file_limit, shared_open_files
from emp_data.storage.reader import ChunkCache, ChunkReader, RangePlan, Rows, ScenarioStore, is_url
from emp_data.storage.writer import PART_SCENES, PART_STATES, StoreWriter, default_attrs, partial_dir

_partial_dir = partial_dir  # the name emp_adapters.import_loop imports

__all__ = [
    "BLOSC", "COMPRESSORS", "ChunkCache", "ChunkReader", "MultiStore", "OpenFiles", "PART_SCENES", "PART_STATES",
    "RangePlan", "Rows", "ScenarioStore", "StoreWriter", "default_attrs", "is_url", "open_store", "partial_dir",
    "raise_open_file_limit", "shared_open_files",
]
