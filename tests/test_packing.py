"""Worker batches travel as one shared-memory buffer and arrive equal to in-process batches."""

from __future__ import annotations

import pickle
from pathlib import Path

import pytest
import torch
from conftest import make_scene, store_attrs

from emp_data.store import StoreWriter
from emp_data.transforms.normalize import normalize_scene
from emp_model.dataset import EMPDataset, collate, make_dataloader
from emp_model.packing import PackedBatch, pack, unpack


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("packing") / "norm"
    scenes = [normalize_scene(make_scene(i, n_agents=3 + i % 7, n_lanes=1 + i % 5)) for i in range(40)]
    with StoreWriter(path, store_attrs(frame="focal")) as w:
        w.append(scenes)
    return path


def assert_same_batch(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        if torch.is_tensor(a[k]):
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert torch.equal(a[k], b[k]), k
        else:
            assert pickle.dumps(a[k]) == pickle.dumps(b[k]), k


def test_pack_round_trips_every_dtype_shape_and_key_order(store: Path) -> None:
    ds = EMPDataset(store)
    batch = collate(ds.__getitems__(list(range(9))))
    batch["empty"] = torch.zeros((0, 3), dtype=torch.float64)
    batch["flag"] = torch.tensor([True, False, True])
    dtypes = {v.dtype for v in batch.values() if torch.is_tensor(v)}
    assert {torch.bool, torch.float32, torch.int64} <= dtypes
    packed = pack(batch)
    assert isinstance(packed, PackedBatch) and packed.buffer.dtype == torch.uint8
    back = unpack(pickle.loads(pickle.dumps(packed)))
    assert_same_batch(batch, back)
    # every tensor is a view of the one buffer
    base = packed.buffer.untyped_storage().data_ptr()
    unpacked = unpack(packed)
    assert all(v.untyped_storage().data_ptr() == base for v in unpacked.values() if torch.is_tensor(v))
    assert unpack(batch) is batch  # not packed: unchanged


def test_two_workers_give_the_in_process_batches_through_one_shared_segment(store: Path) -> None:
    inproc = list(make_dataloader(store, batch_size=8, shuffle=True, seed=5, num_workers=0))
    workers = list(make_dataloader(store, batch_size=8, shuffle=True, seed=5, num_workers=2))
    assert len(inproc) == len(workers) == 5
    for a, b in zip(inproc, workers, strict=True):
        assert_same_batch(a, b)
        storages = {v.untyped_storage().data_ptr() for v in b.values() if torch.is_tensor(v) and v.numel()}
        assert len(storages) == 1
        assert b["x"].untyped_storage().is_shared()


def test_every_epoch_has_the_in_process_order_with_workers_even_after_an_epoch_cut_short(store: Path) -> None:
    """The order comes from its own generator: torch draws worker seeds from the loader's generator a
    different number of times with and without workers, which used to change epoch 2's order."""
    inproc = make_dataloader(store, batch_size=4, shuffle=True, seed=9, num_workers=0)
    workers = make_dataloader(store, batch_size=4, shuffle=True, seed=9, num_workers=2)
    orders = []
    for epoch in range(3):
        if epoch == 1:  # cut short (persistent workers discard the rest of the epoch)
            for loader in (inproc, workers):
                for k, _batch in enumerate(loader):
                    if k == 1:
                        break
            continue
        expected, got = list(inproc), list(workers)
        for a, b in zip(expected, got, strict=True):
            assert_same_batch(a, b)
        orders += [[b["scenario_id"] for b in expected], [b["scenario_id"] for b in got]]
    assert orders[0] == orders[1] and orders[2] == orders[3]
    assert orders[0] != orders[2]  # a new order each epoch
