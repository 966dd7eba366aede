"""Reading a part's .npy entries: the commit's own header parser for the 1-D arrays the writers store
gives what numpy's reader gives, hands anything else to numpy, and names a damaged entry."""

from __future__ import annotations

import io

import numpy as np
import pytest

from emp_data.errors import StoreError
from emp_data.storage.writer import _plain_npy


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


@pytest.mark.parametrize("dtype", ["<f4", "<f8", "<i8", "<i4", "<u4", "|u1", "|i1", "|b1", "<i2"])
@pytest.mark.parametrize("n", [0, 1, 1000])
def test_a_one_dimensional_entry_reads_as_numpy_reads_it(dtype, n):
    a = (np.arange(n) % 7).astype(dtype)
    got = _plain_npy(npy(a))
    assert got.dtype == a.dtype and got.shape == a.shape
    np.testing.assert_array_equal(got, a)


@pytest.mark.parametrize("a", [np.zeros((3, 4), "<f4"), np.asfortranarray(np.ones((2, 3))), np.array(["ab", "c"]),
                               np.arange(4, dtype=">i4")])
def test_any_other_entry_goes_to_numpy(a):
    got = _plain_npy(npy(a))
    assert got.dtype == a.dtype and got.shape == a.shape
    np.testing.assert_array_equal(got, a)


def test_a_truncated_entry_is_named_as_damage():
    raw = npy(np.arange(100, dtype="<i8"))
    with pytest.raises(StoreError, match="part-000001.npz: entry states/x holds 792 bytes where its header gives "
                                         "100 x int64; the part is damaged"):
        _plain_npy(raw[:-8], "part-000001.npz: entry states/x")
