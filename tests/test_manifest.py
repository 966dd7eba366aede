"""Datasets of many shard stores committed as one manifest, opened lazily, read as one."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import make_scene, store_attrs

from emp_data.datasets import ManifestStore
from emp_data.errors import StoreError
from emp_data.manifest import check_same_settings, shard_entry, write_manifest
from emp_data.multistore import MultiStore
from emp_data.store import ScenarioStore, StoreWriter


def _shards(folder, n_shards=4, per_shard=6):
    stores = []
    for k in range(n_shards):
        with StoreWriter(folder / "shards" / f"shard-{k:05d}.zarr", store_attrs()) as w:
            w.append([make_scene(k * 100 + j, n_agents=3 + j) for j in range(per_shard)])
        stores.append(ScenarioStore(folder / "shards" / f"shard-{k:05d}.zarr"))
    return stores


def _commit(folder, stores):
    for s in stores[1:]:
        check_same_settings(stores[0].attrs, s.attrs, s.path)
    entries = [shard_entry(s, f"shards/{s.path.rsplit('/', 1)[1]}") for s in stores]
    return write_manifest(folder, entries, stores[0].attrs)


def test_a_manifest_dataset_reads_as_its_shards_do_and_opens_only_what_it_reads(tmp_path):
    stores = _shards(tmp_path)
    _commit(tmp_path, stores)
    eager = MultiStore(stores)
    lazy = ManifestStore(tmp_path, open_shards=2)
    assert lazy.shards.opened == 0  # opening read the manifest only
    assert len(lazy) == len(eager) == 24
    assert lazy.num_rows("states") == eager.num_rows("states")
    assert lazy[13].scene_id == eager[13].scene_id
    np.testing.assert_array_equal(lazy[13].states["x"], eager[13].states["x"])
    assert lazy.shards.opened == 1
    for name in ("scenes", "agents", "lanes"):
        a, b = lazy.table(name), eager.table(name)
        assert a.column_names == b.column_names
        for c in ("scene_id", "agent_start", "lane_start", "state_start", "track_id", "lane_id"):
            if c in a.column_names:
                assert a[c].to_pylist() == b[c].to_pylist(), (name, c)
    assert lazy.shards.opened == 2  # never more than open_shards at once
    np.testing.assert_array_equal(lazy.scene_table["agent_count"], eager.scene_table["agent_count"])


def test_a_shard_that_is_not_the_one_committed_is_refused(tmp_path):
    stores = _shards(tmp_path, n_shards=2)
    _commit(tmp_path, stores)
    other = tmp_path / "other.zarr"
    with StoreWriter(other, store_attrs()) as w:
        w.append([make_scene(7)])
    import shutil

    shutil.rmtree(stores[1].path)
    shutil.move(other, stores[1].path)
    lazy = ManifestStore(tmp_path)
    assert lazy[0].scene_id == stores[0][0].scene_id
    with pytest.raises(StoreError, match="shard-00001.zarr: this shard is not the one the dataset's manifest names"):
        lazy[7]


def test_a_damaged_or_escaping_manifest_is_refused_with_its_path(tmp_path):
    stores = _shards(tmp_path, n_shards=1)
    path = _commit(tmp_path, stores)
    doc = json.loads(open(path).read())
    doc["shards"][0]["path"] = "../elsewhere.zarr"
    open(path, "w").write(json.dumps(doc))
    with pytest.raises(StoreError, match=r"dataset.json: shard entry 0 \('../elsewhere.zarr'\) must be a path inside"):
        ManifestStore(tmp_path)
    open(path, "w").write("{not json")
    with pytest.raises(StoreError, match="dataset.json: the dataset manifest cannot be read"):
        ManifestStore(tmp_path)


def test_shards_with_other_settings_are_refused_before_the_commit(tmp_path):
    a = store_attrs()
    b = store_attrs(hz=20.0)
    with pytest.raises(StoreError, match="hz is 20.0 but the dataset's first shard has 10.0"):
        check_same_settings(a, b, "shard-1")


def _shard_task(job):
    from emp_data.shard_jobs import write_shard

    dataset, index, seeds = job
    return write_shard(dataset, index, [make_scene(s) for s in seeds], store_attrs())


def test_tasks_writing_whole_shards_commit_one_dataset_and_resume_keeps_finished_shards(tmp_path):
    from emp_data.execution import map_ordered
    from emp_data.shard_jobs import commit_dataset, complete_shards, shard_location

    ds = str(tmp_path / "ds")
    units = [list(range(k * 3, k * 3 + 3)) for k in range(5)]
    entries = {k: e for k, e in enumerate(map_ordered(_shard_task, [(ds, k, u) for k, u in enumerate(units[:3])],
                                                      workers=2))}
    # the client is killed before the commit: no dataset yet, the 3 shards are complete
    with pytest.raises(StoreError, match="no dataset manifest here"):
        ManifestStore(ds)
    done = complete_shards(ds, len(units))
    assert sorted(done) == [0, 1, 2] and done == entries
    mtimes = {k: (tmp_path / "ds" / "shards" / f"shard-{k:05d}.zarr" / "zarr.json").stat().st_mtime_ns for k in done}
    for k in range(3, 5):
        done[k] = _shard_task((ds, k, units[k]))
    commit_dataset(ds, done, len(units))
    lazy = ManifestStore(ds)
    assert [lazy[i].scene_id for i in range(len(lazy))] == [make_scene(s).scene_id for u in units for s in u]
    assert {k: (tmp_path / "ds" / "shards" / f"shard-{k:05d}.zarr" / "zarr.json").stat().st_mtime_ns
            for k in range(3)} == mtimes  # not rewritten
    assert ScenarioStore(shard_location(ds, 4)).attrs["lineage"]["content_hash"] == lazy.manifest["shards"][4][
        "content_hash"]
