"""Arrow-style string columns: one uint8 byte array plus int64 offsets (n + 1 entries, first 0)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def encode_strings(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # an object array goes to arrow as it is (7x faster than through a list: ~1 ms of a city scenario)
    direct = isinstance(values, np.ndarray) and values.dtype == object
    arr = pa.array(values if direct else list(values), type=pa.large_string())
    if arr.null_count:
        raise ValueError("string columns may not hold None")
    offsets = np.frombuffer(arr.buffers()[1], dtype=np.int64)[arr.offset : arr.offset + len(arr) + 1]
    data_buf = arr.buffers()[2]
    data = np.frombuffer(data_buf, dtype=np.uint8) if data_buf is not None else np.empty(0, np.uint8)
    offsets = offsets - offsets[0]
    return data[: int(offsets[-1])].copy() if len(offsets) else data[:0].copy(), offsets.copy()


def decode_strings(data: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Object array of str from bytes and offsets (offsets may start at any value)."""
    arrow = strings_to_arrow(data, offsets)
    # to_pylist, not to_numpy: pyarrow's to_numpy of strings imports pandas (0.25 s on the first call of
    # every CLI command that opens a store) for ~1.4x less time per string than this
    out = np.empty(len(arrow), dtype=object)
    out[:] = arrow.to_pylist()
    return out


def strings_to_arrow(data: np.ndarray, offsets: np.ndarray) -> pa.LargeStringArray:
    offsets = np.asarray(offsets, dtype=np.int64)
    n = max(len(offsets) - 1, 0)
    if n == 0:
        return pa.array([], type=pa.large_string())
    rel = offsets - offsets[0]
    return pa.LargeStringArray.from_buffers(
        n, pa.py_buffer(rel.tobytes()), pa.py_buffer(np.ascontiguousarray(data, dtype=np.uint8).tobytes())
    )
