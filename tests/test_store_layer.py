"""The storage layer's edges: stores written before chunk checksums, pickling by path, the open-file
limit, writer locks that leave no litter, registry edges, and the remote (fsspec, S3) reader."""

from __future__ import annotations

import json
import os
import pickle
import socket
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest
from conftest import REPO, make_scene, store_attrs

from emp_data.errors import ConfigError, EmpError, StoreError
from emp_data.store import ScenarioStore, StoreWriter, open_store


def _write(path, seeds=range(6), **kw):
    with StoreWriter(path, store_attrs(), **kw) as w:
        w.append([make_scene(i) for i in seeds])
    return ScenarioStore(path)


def _same_scenes(a, b) -> None:
    assert len(a) == len(b)
    for sa, sb in zip(a.iter_scenes(), b.iter_scenes(), strict=True):
        assert sa.scene_id == sb.scene_id
        for name, col in sa.states.items():
            np.testing.assert_array_equal(col, sb.states[name])
        np.testing.assert_array_equal(sa.map.lane_points["x"], sb.map.lane_points["x"])


# --- checksums and old stores -----------------------------------------------------------------
def test_every_chunk_carries_a_crc32c_that_zarr_reads(tmp_path) -> None:
    import zarr

    store = _write(tmp_path / "s")
    inner = json.loads((tmp_path / "s/states/x/zarr.json").read_text())["codecs"][0]["configuration"]["codecs"]
    assert [c["name"] for c in inner] == ["bytes", "blosc", "crc32c"]
    z = zarr.open_array(str(tmp_path / "s/states/x"), mode="r")
    np.testing.assert_array_equal(z[:], store.column("states", "x"))


def test_a_store_written_before_chunk_checksums_opens_and_reads(tmp_path, monkeypatch) -> None:
    import emp_data.storage.writer as writer

    new = _write(tmp_path / "new")
    monkeypatch.setattr(writer, "CHUNK_CHECKSUMS", False)
    old = _write(tmp_path / "old")
    inner = json.loads((tmp_path / "old/states/x/zarr.json").read_text())["codecs"][0]["configuration"]["codecs"]
    assert [c["name"] for c in inner] == ["bytes", "blosc"]
    _same_scenes(old, new)
    assert old.attrs["lineage"]["content_hash"] == new.attrs["lineage"]["content_hash"]  # same content
    from emp_data.validate import validate_store

    assert validate_store(str(tmp_path / "old")).ok


# --- pickling and process state -------------------------------------------------------------
def test_a_store_pickles_as_its_path_and_reopens(tmp_path) -> None:
    store = _write(tmp_path / "s")
    store.column("states", "x")  # warm cache and open files: none of it may travel
    blob = pickle.dumps(store)
    assert len(blob) < 1000 and str(tmp_path / "s").encode() in blob
    again = pickle.loads(blob)
    _same_scenes(again, store)


def test_a_multistore_pickles_by_its_shard_paths(tmp_path) -> None:
    from emp_data.datasets import MultiStore

    multi = MultiStore([_write(tmp_path / "a", range(3)), _write(tmp_path / "b", range(3, 5))])
    again = pickle.loads(pickle.dumps(multi))
    assert len(again) == 5 and again[4].scene_id == multi[4].scene_id


def test_opening_and_reading_a_store_leaves_the_open_file_limit_alone(tmp_path) -> None:
    """Opening a store raised the process's soft limit on open files as a side effect."""
    _write(tmp_path / "s")
    script = textwrap.dedent(f"""
        import resource
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))
        from emp_data.store import ScenarioStore
        s = ScenarioStore({str(tmp_path / "s")!r})
        list(s.iter_scenes())
        print(resource.getrlimit(resource.RLIMIT_NOFILE)[0])
        from emp_data.store import raise_open_file_limit
        print(raise_open_file_limit(512))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    after_open, after_raise = proc.stdout.split()
    assert after_open == "256"
    assert int(after_raise) >= 256  # raised only when asked (up to the hard limit)


# --- locks -----------------------------------------------------------------------------------
def test_writers_leave_no_lock_file_beside_the_store(tmp_path) -> None:
    from emp_data.registry import emp_home

    _write(tmp_path / "s")
    with StoreWriter(tmp_path / "t", store_attrs()) as w:
        w.append([make_scene(1)])
    w2 = StoreWriter(tmp_path / "u", store_attrs())
    w2.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s", "t"]
    assert list((emp_home() / "locks").iterdir()) == []  # and none left in the lock folder


HOLD = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, {tests!r})
    from conftest import make_scene, store_attrs
    from emp_data.store import StoreWriter
    from emp_data.errors import StoreError
    try:
        w = StoreWriter({path!r}, store_attrs())
    except StoreError as err:
        print("refused", err, flush=True)
        sys.exit(3)
    print("writing", flush=True)
    w.append([make_scene(i) for i in range({n})])
    time.sleep({hold})
    w.commit()
    print("committed", flush=True)
""")


def test_two_concurrent_writers_one_is_refused_and_the_store_is_whole(tmp_path) -> None:
    env = dict(os.environ)
    out = str(tmp_path / "s")
    first = subprocess.Popen([sys.executable, "-c", HOLD.format(tests=str(REPO / "tests"), path=out, n=5, hold=3)],
                             cwd=REPO, env=env, stdout=subprocess.PIPE, text=True)
    assert first.stdout.readline().strip() == "writing"
    second = subprocess.run([sys.executable, "-c", HOLD.format(tests=str(REPO / "tests"), path=out, n=2, hold=0)],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert second.returncode == 3 and "another process is writing this store" in second.stdout
    assert first.wait(timeout=120) == 0
    assert len(ScenarioStore(out)) == 5
    # the lock is free again: a third writer succeeds
    third = subprocess.run([sys.executable, "-c", HOLD.format(tests=str(REPO / "tests"), path=out, n=2, hold=0)],
                           cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert "another process" not in third.stdout and "already exists" in third.stderr + third.stdout


def test_many_racing_writers_exactly_one_wins_each_round(tmp_path) -> None:
    """Lock files are removed on release; a writer that opened the old file must not win beside the new
    holder. Six processes race for one path; each winner holds it while it checks nobody else does."""
    script = textwrap.dedent(f"""
        import os, sys, time
        from pathlib import Path
        from emp_data.store import StoreWriter
        from emp_data.errors import StoreError
        sys.path.insert(0, {str(REPO / "tests")!r})
        from conftest import store_attrs
        flag = Path({str(tmp_path / "holder")!r})
        wins = 0
        deadline = time.time() + 4
        while time.time() < deadline:
            try:
                w = StoreWriter({str(tmp_path / "s")!r}, store_attrs(), resume=True)
            except StoreError:
                continue
            fd = os.open(flag, os.O_CREAT | os.O_EXCL | os.O_WRONLY)  # fails if another holder exists
            time.sleep(0.002)
            os.close(fd); os.unlink(flag)
            w.abort(); wins += 1
        print(wins)
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(6)]
    results = [p.communicate(timeout=120) for p in procs]
    for (_out, err), p in zip(results, procs, strict=True):
        assert p.returncode == 0, err[-2000:]
    assert sum(int(out) for out, _ in results) > 0


# --- registry edges --------------------------------------------------------------------------
def test_a_local_folder_that_shadows_a_registered_name_is_reported(tmp_path, monkeypatch) -> None:
    from emp_data.datasets import ShadowWarning, register_dataset

    _write(tmp_path / "elsewhere" / "ds", range(2))
    register_dataset("ds", [str(tmp_path / "elsewhere" / "ds")])
    _write(tmp_path / "here" / "ds", range(4))
    monkeypatch.chdir(tmp_path / "here")
    with pytest.warns(ShadowWarning, match=r"local folder .*here/ds was used; a dataset named 'ds' is also"):
        store = open_store("ds")
    assert len(store) == 4
    (tmp_path / "there" / "ds").mkdir(parents=True)  # a folder of that name that is no store
    monkeypatch.chdir(tmp_path / "there")
    with pytest.raises(StoreError, match=r"no scenario store here.*dataset named 'ds' is also registered"):
        open_store("ds")
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert len(open_store("ds")) == 2  # no folder of that name: the dataset, without a word


@pytest.mark.parametrize("paths", [[123], [], "one", [""]], ids=["number", "empty", "not-a-list", "empty-path"])
def test_a_corrupt_registry_entry_gives_a_clear_line(paths) -> None:
    from emp_data.registry import registry_file, resolve_paths

    registry_file().parent.mkdir(parents=True, exist_ok=True)
    registry_file().write_text(json.dumps({"datasets": {"bad": {"paths": paths}}}))
    with pytest.raises(ConfigError, match=r"registry entry 'bad' is corrupted \('paths' must be a non-empty list"):
        resolve_paths("bad")


def test_a_name_with_a_trailing_newline_is_refused() -> None:
    from emp_data.registry import check_name

    assert check_name("ok-name") == "ok-name"
    with pytest.raises(ConfigError, match="invalid dataset name"):
        check_name("ds\n")


def test_emp_home_that_is_a_file_gives_a_clear_line(tmp_path, monkeypatch) -> None:
    from emp_data.datasets import register_dataset
    from emp_data.registry import list_datasets

    _write(tmp_path / "s", range(1))
    (tmp_path / "home").write_text("not a folder")
    monkeypatch.setenv("EMP_HOME", str(tmp_path / "home"))
    with pytest.raises(ConfigError, match="EMP_HOME .* is a file, not a folder"):
        register_dataset("x", [str(tmp_path / "s")])
    with pytest.raises(ConfigError, match="is a file, not a folder"):
        list_datasets()


def test_the_registry_is_fsynced_before_it_replaces_the_old_one(tmp_path, monkeypatch) -> None:
    """Recorded with the real calls (os.fsync and os.replace run as usual): the new file's data must be
    on disk before the rename makes it the registry."""
    import emp_data.registry as registry

    _write(tmp_path / "s", range(1))  # (before recording: the writer fsyncs its own files)
    calls = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(registry.os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(registry.os, "replace", lambda a, b: (calls.append("replace"), real_replace(a, b))[1])
    registry.register_dataset("x", [str(tmp_path / "s")])
    assert calls[:2] == ["fsync", "replace"]
    assert registry.list_datasets()["x"]["paths"] == [str(tmp_path / "s")]


# --- the remote reader -----------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_remote_reader_reads_a_store_from_s3(tmp_path, monkeypatch) -> None:
    """A real S3 API (moto's server on 127.0.0.1, started and stopped here) and the real s3fs/zarr path."""
    from moto.server import ThreadedMotoServer

    local = _write(tmp_path / "s")
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port)
    server.start()
    try:
        endpoint = f"http://127.0.0.1:{port}"
        for key, value in {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test",
                           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": endpoint}.items():
            monkeypatch.setenv(key, value)
        import s3fs

        fs = s3fs.S3FileSystem(client_kwargs={"endpoint_url": endpoint}, skip_instance_cache=True)
        fs.mkdir("bucket")
        fs.put(str(tmp_path / "s"), "bucket/s", recursive=True)
        deadline = time.time() + 30
        while not fs.exists("bucket/s/zarr.json") and time.time() < deadline:
            time.sleep(0.1)
        remote = open_store("s3://bucket/s")
        assert remote.path == "s3://bucket/s"
        _same_scenes(remote, local)
        np.testing.assert_array_equal(remote.read_ranges("states", "x", np.array([5, 100]), np.array([3, 4])),
                                      local.read_ranges("states", "x", np.array([5, 100]), np.array([3, 4])))
        # damage on the remote side is caught by zarr's crc32c codec, one line naming the store
        key = "bucket/s/states/x/c/0"
        buf = bytearray(fs.cat(key))
        buf[40] ^= 0xFF
        fs.pipe(key, bytes(buf))
        with pytest.raises(EmpError):
            open_store("s3://bucket/s").column("states", "x")
    finally:
        server.stop()


def test_iter_scenes_bounds_its_batches_by_states_and_keeps_shared_maps_shared(tmp_path) -> None:
    """Scenes come in order in batches bounded by states (long fleet logs must not be read 256 at a
    time), and scenes of one map share one MapData object across batches (the writer stores it once)."""
    from emp_data.scene import MapData

    shared = MapData.from_lanes(["a", "b"], [np.zeros((3, 2)), np.ones((4, 2))], [0, 1], [False, False])
    scenes = [make_scene(i, n_agents=5, n_steps=20, map=shared) for i in range(9)]
    with StoreWriter(tmp_path / "s", store_attrs()) as w:
        w.append(scenes)
    store = ScenarioStore(tmp_path / "s")
    got = list(store.iter_scenes(batch_states=250))  # 100 states a scene: two or three per batch
    assert [s.scene_id for s in got] == [s.scene_id for s in scenes]
    assert len({id(s.map) for s in got}) == 1
    with StoreWriter(tmp_path / "copy", store_attrs()) as w:
        w.append(got)
    assert ScenarioStore(tmp_path / "copy").num_rows("lanes") == 2
