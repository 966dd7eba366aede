"""Durable unit parts: written by any process (or cluster worker), in any order, any number of times,
committed in unit order into the same bytes as one writer appending the same scenes."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from conftest import make_scene, store_attrs
from dask_fixtures import dask_cluster  # noqa: F401 - the fixture
from s3_fixtures import s3_server  # noqa: F401 - the fixture

from emp_data.errors import StoreError
from emp_data.execution import map_ordered
from emp_data.store import StoreWriter
from emp_data.unit_parts import UnitStoreWriter, write_unit_part

UNITS = [list(range(k * 5, k * 5 + 5)) for k in range(8)]  # 8 units of 5 scenes (seeds)


def store_bytes(path: Path) -> dict[str, bytes]:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def reference_store(path: Path) -> dict[str, bytes]:
    """The same scenes appended in order by one StoreWriter (parts with absolute row references)."""
    with StoreWriter(path, store_attrs()) as w:
        for seeds in UNITS:
            w.append([make_scene(s, n_agents=4 + s % 5) for s in seeds])
    return store_bytes(path)


def _write_unit(job: tuple[str, int, list[int]]) -> tuple[int, int]:
    """A unit's task: make its scenes (slow ones first, so later units finish first) and write its part."""
    parts_dir, index, seeds = job
    time.sleep(0.03 * (index % 3))
    r = write_unit_part(parts_dir, index, [make_scene(s, n_agents=4 + s % 5) for s in seeds],
                        problems=[(f"bad-{index}", "f.parquet", "no focal agent")], counters={"seen": len(seeds)})
    return r.scenes, os.getpid()


def _unit_writer(path: Path, resume: bool = False) -> UnitStoreWriter:
    return UnitStoreWriter(path, store_attrs(), plan={"test": 1}, n_units=len(UNITS), resume=resume)


def _run(path: Path, **where) -> list[tuple[int, int]]:
    w = _unit_writer(path)
    jobs = [(str(w.parts_dir), i, seeds) for i, seeds in enumerate(UNITS)]
    out = list(map_ordered(_write_unit, jobs, **where))
    w.commit()
    return out


def test_units_written_by_two_processes_commit_to_the_bytes_of_one_writer(tmp_path):
    expected = reference_store(tmp_path / "ref")
    out = _run(tmp_path / "two", workers=2)
    assert len({pid for _, pid in out}) == 2
    assert store_bytes(tmp_path / "two") == expected
    _run(tmp_path / "one", workers=1)
    assert store_bytes(tmp_path / "one") == expected


def test_a_retried_unit_changes_nothing_and_resume_skips_durable_units(tmp_path):
    expected = reference_store(tmp_path / "ref")
    out = tmp_path / "s"
    w = _unit_writer(out)
    for i in (0, 3, 5):
        _write_unit((str(w.parts_dir), i, UNITS[i]))
    _write_unit((str(w.parts_dir), 3, UNITS[3]))  # a retry of unit 3, on "another worker"
    w._release()  # the client is killed here: nothing committed, the parts stay
    assert not out.exists()

    again = _unit_writer(out, resume=True)
    done = again.durable()
    assert sorted(done) == [0, 3, 5]
    assert done[3].problems == [("bad-3", "f.parquet", "no focal agent")] and done[3].counters == {"seen": 5}
    before = {i: (again.parts_dir / f"unit-{i:08d}.npz").stat().st_mtime_ns for i in done}
    for i in range(len(UNITS)):
        if i not in done:
            _write_unit((str(again.parts_dir), i, UNITS[i]))
    # the durable parts were not written again
    assert {i: (again.parts_dir / f"unit-{i:08d}.npz").stat().st_mtime_ns for i in done} == before
    again.commit()
    assert store_bytes(out) == expected


def test_a_commit_with_missing_units_is_refused_and_keeps_the_parts(tmp_path):
    w = _unit_writer(tmp_path / "s")
    _write_unit((str(w.parts_dir), 0, UNITS[0]))
    with pytest.raises(StoreError, match=r"7 of 8 units have no part \(first: unit 1\).*--resume"), w:
        w.commit()
    assert not (tmp_path / "s").exists()
    assert sorted(_unit_writer(tmp_path / "s", resume=True).durable()) == [0]


def test_a_cluster_with_a_worker_killed_mid_job_commits_the_same_bytes(dask_cluster, tmp_path):  # noqa: F811
    expected = reference_store(tmp_path / "ref")
    w = _unit_writer(tmp_path / "s")
    jobs = [(str(w.parts_dir), i, seeds) for i, seeds in enumerate(UNITS)]
    pids = []
    for i, (_, pid) in enumerate(map_ordered(_write_unit, jobs, scheduler=dask_cluster.address, prefetch=1)):
        pids.append(pid)
        if i == 1:
            dask_cluster.kill_worker(pid)  # it may be writing a later unit's part right now
    w.commit()
    assert store_bytes(tmp_path / "s") == expected
    assert os.getpid() not in pids


def _shared_map_scenes():
    import dataclasses

    shared = make_scene(999, n_lanes=9).map
    return shared, [[dataclasses.replace(make_scene(s), map=shared) for s in seeds] for seeds in UNITS]


def test_units_of_one_shared_map_store_it_once_as_one_writer_does(tmp_path):
    shared, units = _shared_map_scenes()
    with StoreWriter(tmp_path / "ref", store_attrs()) as w:
        for scenes in units:
            w.append(scenes)  # one process: the writer stores the map once, with the first scene
    w = UnitStoreWriter(tmp_path / "s", store_attrs(), plan={}, n_units=len(units), shared_map=True)
    from emp_data.unit_parts import write_map_part

    for i in reversed(range(len(units))):  # any order
        write_unit_part(w.parts_dir, i, units[i], shared_map=shared)
    with pytest.raises(StoreError, match="shared map's part was never written"), w:
        w.commit()
    w = UnitStoreWriter(tmp_path / "s", store_attrs(), plan={}, n_units=len(units), shared_map=True, resume=True)
    assert sorted(w.durable()) == list(range(len(units)))
    write_map_part(w.parts_dir, shared)
    store = w.commit()
    assert store.num_rows("lanes") == shared.num_lanes
    assert store_bytes(tmp_path / "s") == store_bytes(tmp_path / "ref")


def test_units_written_to_object_storage_commit_there_to_the_same_bytes(s3_server, tmp_path):  # noqa: F811
    expected = reference_store(tmp_path / "ref")
    url = s3_server.url("imports/s.zarr")
    w = UnitStoreWriter(url, store_attrs(), plan={"test": 1}, n_units=len(UNITS))
    assert w.unit_parts == s3_server.url("imports/.s.zarr.partial/units")
    jobs = [(w.unit_parts, i, seeds) for i, seeds in enumerate(UNITS)]
    for _ in map_ordered(_write_unit, jobs[:5], workers=2):  # then the client is killed
        pass
    w._release()
    fs = s3_server.filesystem()
    assert not fs.exists(f"{s3_server.bucket}/imports/s.zarr/zarr.json")

    again = UnitStoreWriter(url, store_attrs(), plan={"test": 1}, n_units=len(UNITS), resume=True)
    assert sorted(again.durable()) == [0, 1, 2, 3, 4]
    list(map_ordered(_write_unit, [(again.unit_parts, i, UNITS[i]) for i in range(5, 8)], workers=2))
    store = again.commit()
    assert len(store) == 40 and store.path == url
    fs.get(f"{s3_server.bucket}/imports/s.zarr", str(tmp_path / "down"), recursive=True)
    assert store_bytes(tmp_path / "down") == expected
    assert not fs.exists(f"{s3_server.bucket}/imports/.s.zarr.partial")  # the parts are gone after the commit


def _task(job: tuple[str, int, list[int]]):
    parts_dir, index, seeds = job
    return write_unit_part(parts_dir, index, [make_scene(s, n_agents=4 + s % 5) for s in seeds],
                           problems=[(f"bad-{index}", "f.parquet", "no focal agent")])


def test_a_unit_job_resumed_reports_every_unit_once_and_runs_only_the_missing_ones(tmp_path):
    from emp_data.unit_parts import run_unit_job

    expected = reference_store(tmp_path / "ref")
    w = _unit_writer(tmp_path / "s")
    for i in (1, 4):
        _task((w.unit_parts, i, UNITS[i]))
    w._release()  # a killed client
    seen, progress = [], []
    w = _unit_writer(tmp_path / "s", resume=True)
    store = run_unit_job(UNITS, _task, w, workers=2, on_unit=lambda r: seen.append(r.index),
                         on_done=lambda d, t: progress.append((d, t)))
    assert seen == list(range(8))
    assert progress[0] == (2, 8) and progress[-1] == (8, 8)
    assert len(store) == 40 and store_bytes(tmp_path / "s") == expected


def test_a_unit_commit_in_worker_processes_points_each_scene_at_its_own_or_the_shared_map(tmp_path, monkeypatch):
    """The commit's arrays written in processes (`_commit_pool`) shift the lane and polygon references
    of the scenes that use the job's map part by that part's rows, and the others' by their own part's,
    scene by scene: the same bytes as a commit in this process, and every scene reads back its map."""
    import dataclasses

    import numpy as np

    from emp_data.storage import writer as writer_module
    from emp_data.store import ScenarioStore
    from emp_data.unit_parts import write_map_part

    monkeypatch.setattr(writer_module, "PARALLEL_COMMIT_BYTES", 0)  # this small store goes to the pool too
    shared = make_scene(999, n_lanes=9).map
    units = [[dataclasses.replace(make_scene(s), map=shared) if s % 2 else make_scene(s, n_lanes=3 + s % 4)
              for s in seeds] for seeds in UNITS]
    w = UnitStoreWriter(tmp_path / "s", store_attrs(), plan={}, n_units=len(units), shared_map=True)
    write_map_part(w.parts_dir, shared)
    for i in reversed(range(len(units))):
        write_unit_part(w.parts_dir, i, units[i], shared_map=shared)
    parts, relative = w._parts_to_commit()
    assert relative and writer_module._commit_pool(2, parts) is not None
    in_pool = writer_module._write_zarr(tmp_path / "pool", parts, w.attrs, relative=True, workers=2)
    in_process = writer_module._write_zarr(tmp_path / "one", parts, w.attrs, relative=True, workers=1)
    assert in_pool == in_process
    assert store_bytes(tmp_path / "pool") == store_bytes(tmp_path / "one")
    store = ScenarioStore(tmp_path / "pool")
    expected = [s for scenes in units for s in scenes]
    assert len(store) == len(expected)
    for i, scene in enumerate(expected):
        got = store[i].map
        np.testing.assert_array_equal(got.lanes["lane_id"], scene.map.lanes["lane_id"], err_msg=f"scene {i}")
        np.testing.assert_array_equal(got.lane_points["x"], scene.map.lane_points["x"], err_msg=f"scene {i}")


def test_a_job_of_many_small_unit_parts_commits_in_processes_into_the_same_bytes(tmp_path):
    """Parts below the commit's byte threshold still go to the pool when there are many of them (the
    commit reads every array of every part: a cluster job's 125 small AV2 parts spent 2.4 s on that in
    one process), and a cluster job's commit uses this machine's cores: the bytes stay the same."""
    from emp_data.storage import writer as writer_module
    from emp_data.unit_parts import commit_processes, run_unit_job

    units = [[k] for k in range(writer_module.PARALLEL_COMMIT_PARTS)]  # one small scene each

    def job(path: Path) -> UnitStoreWriter:
        return UnitStoreWriter(path, store_attrs(), plan={"test": 2}, n_units=len(units))

    w = job(tmp_path / "one")
    for i, seeds in enumerate(units):
        write_unit_part(w.parts_dir, i, [make_scene(s) for s in seeds])
    parts, _ = w._parts_to_commit()
    assert sum(p.stat().st_size for p in parts) < writer_module.PARALLEL_COMMIT_BYTES
    assert writer_module._commit_pool(2, parts) is not None
    assert writer_module._commit_pool(2, parts[:-1]) is None  # one part fewer: in this process
    one = w.commit(workers=1)
    assert commit_processes(1, "tcp://127.0.0.1:1") == min(4, os.cpu_count() or 1)  # (not contacted)
    assert commit_processes(3, "") == 3
    pooled = run_unit_job([(None, u) for u in units], _write_scenes, job(tmp_path / "pool"), workers=2)
    assert len(one) == len(pooled) == len(units)
    assert store_bytes(tmp_path / "one") == store_bytes(tmp_path / "pool")


def _write_scenes(job: tuple[str, int, tuple[None, list[int]]]):
    parts_dir, index, (_, seeds) = job
    return write_unit_part(parts_dir, index, [make_scene(s) for s in seeds])
