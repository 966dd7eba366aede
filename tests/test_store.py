"""ScenarioStore round trips, atomicity under SIGKILL, resume, locking and zarr compatibility."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import zarr
from conftest import REPO, make_scene, store_attrs

from emp_data.errors import StoreError
from emp_data.scene import MapData, Scene
from emp_data.store import PART_SCENES, ScenarioStore, StoreWriter


def assert_scene_equal(a: Scene, b: Scene) -> None:
    for field in ("scene_id", "num_steps", "hz", "log_id", "city", "split", "current_step", "focal_agent",
                  "has_future", "origin"):
        assert getattr(a, field) == getattr(b, field), field
    np.testing.assert_array_equal(a.timestamps_ns, b.timestamps_ns)
    for table in ("agents", "states"):
        for name, col in getattr(a, table).items():
            np.testing.assert_array_equal(col, getattr(b, table)[name], err_msg=f"{table}.{name}")
    for table in ("lanes", "lane_points", "lane_links", "polygons", "polygon_points"):
        for name, col in getattr(a.map, table).items():
            np.testing.assert_array_equal(col, getattr(b.map, table)[name], err_msg=f"{table}.{name}")


def write(path, scenes, **kw):
    with StoreWriter(path, store_attrs(), **kw) as w:
        w.append(scenes)
    return ScenarioStore(path)


def test_round_trip_varied_scenes(tmp_path):
    from emp_data.schema import PolygonKind

    polys = [("da-1", int(PolygonKind.DRIVABLE_AREA), np.array([[0, 0], [10, 0], [10, 10.0]])),
             ("pc-1", int(PolygonKind.PEDESTRIAN_CROSSING), np.array([[1, 1, 0.5], [2, 2, 0.5]]))]
    with_polys = make_scene(7, map=MapData.from_lanes(["a", "b"], [np.zeros((3, 2)), np.ones((4, 3))], [0, 1],
                                                      [False, True], polygons=polys))
    one_agent = make_scene(1, n_agents=1, n_lanes=0)
    many = make_scene(2, n_agents=300, n_steps=110, n_lanes=150)
    no_lanes = make_scene(3, n_lanes=0)
    empty = Scene.from_dense("empty", [], np.zeros(0), np.zeros(0), np.zeros((0, 5, 2)), np.zeros((0, 5)),
                             np.zeros((0, 5, 2)), np.zeros((0, 5), bool), np.arange(5), 10.0)
    unicode = make_scene(5, log_id="Fahrt-ÄÖÜ-日本", city="Zürich")
    unicode.agents["track_id"][1] = "ü" * 300
    scenes = [with_polys, one_agent, many, no_lanes, empty, unicode]
    store = write(tmp_path / "s", scenes)
    assert len(store) == len(scenes)
    for i, s in enumerate(scenes):
        assert_scene_equal(store[i], s)
    assert store.attrs["counts"]["agents"] == sum(s.num_agents for s in scenes)
    # batch read equals single reads
    for got, want in zip(store.scenes([5, 0, 2]), [unicode, with_polys, many], strict=True):
        assert_scene_equal(got, want)
    # iteration
    assert [s.scene_id for s in store.iter_scenes(batch_size=2)] == [s.scene_id for s in scenes]


def test_shared_map_written_once(tmp_path):
    log_map = make_scene(9).map
    windows = [make_scene(i, map=log_map) for i in range(5)]
    store = write(tmp_path / "s", windows)
    assert store.num_rows("lanes") == log_map.num_lanes
    assert len(set(store.scene_table["lane_start"])) == 1
    assert_scene_equal(store[3], windows[3])


def test_tables_as_arrow_and_polars_without_full_copy(tmp_path):
    scenes = [make_scene(i) for i in range(20)]
    store = write(tmp_path / "s", scenes)
    agents = store.polars("agents")
    assert agents.height == sum(s.num_agents for s in scenes)
    assert agents["track_id"].to_list()[: scenes[0].num_agents] == list(scenes[0].agents["track_id"])
    batches = list(store.iter_record_batches("states", ["x", "valid"], rows_per_batch=1000))
    assert sum(b.num_rows for b in batches) == store.num_rows("states")
    assert max(b.num_rows for b in batches) <= 1000


def test_zarr_api_reads_the_same_bytes(tmp_path):
    """The shards are written by our own encoder; zarr-python must read them as standard zarr v3."""
    scenes = [make_scene(i, n_agents=40, n_steps=110) for i in range(30)]
    store = write(tmp_path / "s", scenes)
    group = zarr.open_group(str(tmp_path / "s"), mode="r")
    for path in ("states/x", "states/valid", "agents/track_id/offsets", "lanes/lane_type", "lane_points/z"):
        np.testing.assert_array_equal(np.asarray(group[path][:]), store._reader(path).read(0, group[path].shape[0]))
    assert dict(group.attrs)["schema"] == "emp-scenario"


def test_same_input_gives_byte_identical_store(tmp_path):
    scenes = [make_scene(i) for i in range(PART_SCENES + 10)]
    a = write(tmp_path / "a", scenes)
    with StoreWriter(tmp_path / "b", store_attrs()) as w:  # different batching, same content
        for k in range(0, len(scenes), 7):
            w.append(scenes[k : k + 7])
    b = ScenarioStore(tmp_path / "b")
    assert a.attrs["lineage"]["content_hash"] == b.attrs["lineage"]["content_hash"]
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b
    for f in files_a:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_a_commit_in_worker_processes_writes_the_same_bytes(tmp_path, monkeypatch):
    from emp_data.storage import writer as writer_module

    monkeypatch.setattr(writer_module, "PARALLEL_COMMIT_BYTES", 0)  # this small store goes to the pool too
    scenes = [make_scene(i) for i in range(PART_SCENES + 10)]
    a = write(tmp_path / "a", scenes)
    w = StoreWriter(tmp_path / "b", store_attrs())
    w.append(scenes)
    assert writer_module._commit_pool(2, sorted(w.parts_dir.glob("part-*.npz"))) is not None
    b = w.commit(workers=2)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    assert a.attrs["lineage"]["content_hash"] == b.attrs["lineage"]["content_hash"]
    # the hash covers every array's bytes: one changed value changes it
    scenes[3].states["x"][0] += 1.0
    c = write(tmp_path / "c", scenes)
    assert c.attrs["lineage"]["content_hash"] != a.attrs["lineage"]["content_hash"]


def test_flat_blocks_write_the_same_bytes_as_their_scenes(tmp_path):
    """What a shaping worker hands back (`flat_block`: flattened, strings encoded, references from 0)
    gives the store its scenes give, mixed with plain scenes in any order, across part boundaries."""
    from emp_data.storage.writer import flat_block

    scenes = [make_scene(i, n_lanes=3 + i % 5) for i in range(PART_SCENES + 40)]
    scenes[7].map = scenes[6].map  # a map shared inside a block is flattened once, as the writer does
    a = write(tmp_path / "a", scenes)
    with StoreWriter(tmp_path / "b", store_attrs()) as w:
        w.append([flat_block(scenes[:5]), *scenes[5:6], flat_block(scenes[6:300])])
        w.append([flat_block(scenes[300:301]), flat_block(scenes[301:])])
    b = ScenarioStore(tmp_path / "b")
    assert a.attrs["lineage"]["content_hash"] == b.attrs["lineage"]["content_hash"]
    assert a.num_rows("lanes") == b.num_rows("lanes") < sum(s.map.num_lanes for s in scenes)
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_changed_attrs_change_the_hash(tmp_path):
    scenes = [make_scene(i) for i in range(3)]
    a = write(tmp_path / "a", scenes)
    with StoreWriter(tmp_path / "b", store_attrs(lineage={"config": {"radius": 100}})) as w:
        w.append(scenes)
    assert ScenarioStore(tmp_path / "b").attrs["lineage"]["content_hash"] != a.attrs["lineage"]["content_hash"]


def test_existing_store_is_not_overwritten_without_permission(tmp_path):
    write(tmp_path / "s", [make_scene(1)])
    with pytest.raises(StoreError, match="already exists"):
        StoreWriter(tmp_path / "s", store_attrs())
    store = write(tmp_path / "s", [make_scene(2), make_scene(3)], overwrite=True)
    assert len(store) == 2


def test_second_writer_on_same_path_is_locked_out(tmp_path):
    w = StoreWriter(tmp_path / "s", store_attrs())
    with pytest.raises(StoreError, match="another process is writing"):
        StoreWriter(tmp_path / "s", store_attrs())
    w.append([make_scene(1)])
    w.commit()
    assert len(ScenarioStore(tmp_path / "s")) == 1


def test_newer_major_version_is_refused(tmp_path):
    write(tmp_path / "s", [make_scene(1)])
    group = zarr.open_group(str(tmp_path / "s"), mode="r+")
    group.attrs["schema_version"] = "2.0"
    with pytest.raises(StoreError, match="newer than this toolkit"):
        ScenarioStore(tmp_path / "s")


KILL_WRITER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {tests!r})
    from conftest import make_scene, store_attrs
    from emp_data.store import StoreWriter
    w = StoreWriter({path!r}, store_attrs(), overwrite=True, resume=True)
    done = w.scenes_written
    print("resumed", done, flush=True)
    for i in range(done, {n}):
        w.append([make_scene(i)])
        if i == {slow_after}:
            print("slow", flush=True)
            time.sleep(60)
    w.commit()
    print("committed", flush=True)
    """
)


def _run_writer(path, n, slow_after):
    code = KILL_WRITER.format(tests=str(REPO / "tests"), path=str(path), n=n, slow_after=slow_after)
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=REPO)


def _wait_for(proc, word, timeout=120):
    deadline = time.time() + timeout
    lines = []
    while time.time() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if line.startswith(word):
            return lines
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"writer never printed {word!r}: {lines}")


def test_sigkill_leaves_no_half_store_and_old_store_untouched(tmp_path):
    final = tmp_path / "s"
    old = write(final, [make_scene(100), make_scene(101)])
    old_hash = old.attrs["lineage"]["content_hash"]
    n = PART_SCENES + 40
    proc = _run_writer(final, n, slow_after=PART_SCENES + 20)  # one whole part is durable when it sleeps
    _wait_for(proc, "slow")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # the final path still holds the earlier store, intact
    again = ScenarioStore(final)
    assert again.attrs["lineage"]["content_hash"] == old_hash and len(again) == 2
    # resume: the whole part is kept, the rest is redone; result equals an uninterrupted write
    proc = _run_writer(final, n, slow_after=-1)
    lines = _wait_for(proc, "committed")
    proc.wait()
    assert f"resumed {PART_SCENES}" in "".join(lines)
    resumed = ScenarioStore(final)
    reference = write(tmp_path / "ref", [make_scene(i) for i in range(n)])
    assert resumed.attrs["counts"] == reference.attrs["counts"]
    for i in (0, PART_SCENES - 1, PART_SCENES, n - 1):
        assert_scene_equal(resumed[i], reference[i])
    # byte-identical data arrays (attrs differ only in nothing: same attrs were used)
    assert resumed.attrs["lineage"]["content_hash"] == reference.attrs["lineage"]["content_hash"]
    assert not any(p.name.startswith(".s.partial") for p in tmp_path.iterdir())


def test_sigkill_before_any_store_leaves_nothing_at_final_path(tmp_path):
    final = tmp_path / "fresh"
    proc = _run_writer(final, 5, slow_after=2)
    _wait_for(proc, "slow")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not final.exists()


def test_read_ranges_across_chunk_borders_equals_numpy(tmp_path):
    """Ranges in random order, empty, inside one chunk and across several chunk borders: the batched read
    equals slicing the whole column, for every states column (they share one range plan per batch)."""
    scenes = [make_scene(i, n_agents=3 + i % 5, n_steps=40 + i) for i in range(60)]
    store = write(tmp_path / "s", scenes)
    n = store.num_rows("states")
    assert n > 2 * 8192
    whole = {c: store.column("states", c) for c in ("x", "heading", "valid")}
    rng = np.random.default_rng(3)
    starts = rng.integers(0, n - 9000, 40)
    counts = rng.integers(0, 9000, 40)  # states chunks hold 8,192 rows: many ranges cross one or two borders
    counts[::7] = 0
    for col, full in whole.items():
        want = np.concatenate([full[a : a + c] for a, c in zip(starts, counts, strict=True)])
        np.testing.assert_array_equal(store.read_ranges("states", col, starts, counts), want)
    # the scene reader (one plan shared by the table's columns) agrees with single-scene reads
    for got, i in zip(store.scenes([59, 3, 31, 3]), [59, 3, 31, 3], strict=True):
        assert_scene_equal(got, scenes[i])
    with pytest.raises(StoreError, match="outside the array"):
        store.read_ranges("states", "x", np.array([n - 5]), np.array([6]))


def test_random_reads_keep_a_bounded_number_of_shard_files_open(tmp_path):
    """Every shard file used to stay open: an AV2-sized store read in random order ran out of file
    descriptors at Linux's usual limit of 1,024. Now at most `max_open_files` are open at once, the least
    recently used is closed and reopened when needed, and what is read does not change."""
    scenes = [make_scene(i, n_agents=5 + i % 7, n_lanes=1 + i % 4) for i in range(40)]
    reference = write(tmp_path / "s", scenes)
    shard_files = sum(len(files) for folder, _, files in os.walk(tmp_path / "s") if folder.endswith("/c"))
    assert shard_files > 30
    small = ScenarioStore(tmp_path / "s", max_open_files=3)
    order = np.random.default_rng(0).permutation(len(scenes))
    for k in range(0, len(order), 4):
        for i, got in zip(order[k : k + 4], small.scenes(order[k : k + 4]), strict=True):
            assert_scene_equal(got, scenes[i])
        assert len(small._files) <= 3
    assert small._files.opened > shard_files  # files were closed and opened again, not kept
    for i in range(len(scenes)):
        assert_scene_equal(small[i], reference[i])


def test_a_process_with_a_low_open_file_limit_reads_stores_of_many_files(tmp_path):
    """The real failure: a process whose limit on open files is below the stores' file count, reading
    several stores at once (a dataset imported in shards is one store per shard): the budget is the
    process's, shared by its stores."""
    paths = []
    for k in range(4):
        write(tmp_path / f"s{k}", [make_scene(100 * k + i, n_agents=4, n_lanes=2) for i in range(12)])
        paths.append(str(tmp_path / f"s{k}"))
    shard_files = sum(len(files) for folder, _, files in os.walk(tmp_path / "s0") if folder.endswith("/c"))
    limit = 32
    assert shard_files > limit // 2
    script = textwrap.dedent(f"""
        import resource, numpy as np
        resource.setrlimit(resource.RLIMIT_NOFILE, ({limit}, {limit}))
        from emp_data.store import ScenarioStore, shared_open_files
        stores = [ScenarioStore(p) for p in {paths!r}]
        orders = [np.random.default_rng(j).permutation(len(store)) for j, store in enumerate(stores)]
        ids = []
        for k in range(0, 12, 3):  # the stores in turn, three random scenes at a time
            for store, order in zip(stores, orders):
                ids += [s.scene_id for s in store.scenes(order[k : k + 3])]
        print(len(ids), len(set(ids)), shared_open_files().limit, shared_open_files().opened)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    n, distinct, budget, opened = map(int, proc.stdout.split())
    assert (n, distinct) == (48, 48)
    assert budget < limit  # room is left for the process's other files
    assert opened > budget  # the stores' files did not all fit: some were closed and opened again


def test_a_scene_without_a_map_does_not_hide_the_next_scenes_map(tmp_path):
    """A scene with no lanes and no polygons has an empty map that starts at the row where the next
    scene's map starts. Maps were told apart by their start rows only, so batch reads and iter_scenes gave
    the next scene the empty map and its lanes were silently lost."""
    scenes = [make_scene(0, n_lanes=0), make_scene(1, n_lanes=3), make_scene(2, n_lanes=0), make_scene(3, n_lanes=0),
              make_scene(4, n_lanes=2)]
    store = write(tmp_path / "s", scenes)
    for i, got in enumerate(store.scenes(np.arange(len(scenes)))):
        assert_scene_equal(got, scenes[i])
    for i, got in enumerate(store.iter_scenes()):
        assert_scene_equal(got, scenes[i])
    for i in range(len(scenes)):
        assert_scene_equal(store[i], scenes[i])
    assert [s.map.num_lanes for s in store.scenes([4, 1, 0])] == [2, 3, 0]


def test_a_store_of_more_parts_than_the_open_file_limit_commits(tmp_path):
    """The commit held every part file open at once: a store of more parts than the process's limit on
    open files (~1,000 parts at Linux's usual 1,024: ~500,000 scenes) failed at the very end."""
    script = textwrap.dedent(f"""
        import resource, sys
        sys.path.insert(0, {str(REPO / "tests")!r})
        resource.setrlimit(resource.RLIMIT_NOFILE, (48, 48))
        import emp_data.storage.writer as store_module
        from conftest import make_scene, store_attrs
        store_module.PART_SCENES = 1  # one part file per scene
        scenes = [make_scene(i, n_agents=3, n_lanes=1) for i in range(60)]
        with store_module.StoreWriter({str(tmp_path / "s")!r}, store_attrs()) as w:
            for s in scenes:
                w.append([s])
        print(len(store_module.ScenarioStore({str(tmp_path / "s")!r})))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == ["60"]
    store = ScenarioStore(tmp_path / "s")
    expected = [make_scene(i, n_agents=3, n_lanes=1) for i in range(60)]
    for i in (0, 17, 59):
        assert_scene_equal(store[i], expected[i])


def test_threads_reading_through_a_small_shared_file_pool_read_the_right_bytes(tmp_path):
    """Stores of one process share its pool of open files. With a pool smaller than the files in use, one
    thread's open closes files another thread may be about to read: a descriptor is held under the pool's
    lock from its lookup to the end of its read. (One ScenarioStore per thread, as documented.)"""
    import threading

    from emp_data.store import shared_open_files

    scenes = [make_scene(i, n_agents=3 + i % 5, n_lanes=1 + i % 3) for i in range(24)]
    write(tmp_path / "s", scenes)
    pool = shared_open_files()
    limit, opened = pool.limit, pool.opened
    pool.limit = 2  # the process's own pool, made small: every read reopens files
    errors: list[BaseException] = []

    def read(seed: int) -> None:
        try:
            store = ScenarioStore(tmp_path / "s", cache_bytes=1 << 16)
            for i in np.random.default_rng(seed).permutation(len(scenes)):
                assert_scene_equal(store[int(i)], scenes[int(i)])
        except BaseException as err:  # noqa: BLE001 - handed to the main thread
            errors.append(err)

    try:
        threads = [threading.Thread(target=read, args=(seed,)) for seed in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        pool.limit = limit
    assert not errors, errors[0]
    assert pool.opened - opened > 4 * 24


def test_running_out_of_file_descriptors_is_named_with_the_limit(tmp_path):
    """More stores open at once than the process's limit allows: the error says so and how to raise it,
    instead of calling an array 'missing or unreadable'."""
    paths = []
    for k in range(40):
        write(tmp_path / f"s{k}", [make_scene(k)])
        paths.append(str(tmp_path / f"s{k}"))
    script = textwrap.dedent(f"""
        import resource
        resource.setrlimit(resource.RLIMIT_NOFILE, (32, 32))
        from emp_data.errors import StoreError
        from emp_data.store import ScenarioStore
        try:
            stores = [ScenarioStore(p) for p in {paths!r}]
        except StoreError as err:
            print(err)
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "too many open files (this process may have 32, at most 32)" in proc.stdout
    assert "ulimit -n" in proc.stdout and "missing" not in proc.stdout


def test_parts_hold_the_stores_chunks_and_the_commit_copies_them(tmp_path):
    """Each value is compressed once: a part holds the whole chunks of the store's chunk grid, encoded as
    the store holds them, and the commit copies those bytes into the shard files. The store is the one
    that parts of the layout before (one blosc frame per array, decompressed and encoded again at the
    commit) give, byte for byte, content hash included."""
    import hashlib

    from emp_data.schema import CHUNK_ELEMENTS, CHUNKS_PER_SHARD, TABLES
    from emp_data.storage import writer as W

    scenes = [make_scene(i, n_agents=20, n_steps=60) for i in range(2 * PART_SCENES + 30)]
    w = StoreWriter(tmp_path / "a", store_attrs())
    w.append(scenes[:PART_SCENES])
    w.append(scenes[PART_SCENES:])
    parts = sorted(w.parts_dir.glob("part-*.npz"))
    with np.load(parts[1]) as z:
        start, sizes, chunks = int(z["states/x.start"][0]), z["states/x.sizes"], z["states/x.chunks"]
        assert start > 0 and len(sizes) > 0  # a later part's whole chunks, placed after the first's values
    digests = {path: h.digest() for path, h in w._hashers.items()}  # taken as the parts were written
    a = w.commit()
    chunk = CHUNK_ELEMENTS["states"]
    first_chunk = (start + (-start) % chunk) // chunk  # the part's first whole chunk
    shard = (tmp_path / f"a/states/x/c/{first_chunk // CHUNKS_PER_SHARD}").read_bytes()
    assert chunks.tobytes()[: int(sizes[0])] in shard  # copied verbatim
    x = hashlib.blake2b(b"states/x", digest_size=16)
    x.update(np.ascontiguousarray(a.column("states", "x")).data)
    assert digests["states/x"] == x.digest()  # the digest of the values the store holds

    before = tmp_path / "before-parts"
    before.mkdir()
    base, rows = {t: 0 for t in TABLES}, {}
    for k, group in enumerate((scenes[:PART_SCENES], scenes[PART_SCENES:])):
        with open(before / f"part-{k:06d}.npz", "wb") as f:
            np.savez(f, **W.part_arrays(group, base, rows))
    with np.load(before / "part-000001.npz") as z:
        assert "states/x.blosc" in z.files  # the layout before
    digest = W._write_zarr(tmp_path / "b", sorted(before.glob("*.npz")), w.attrs)
    assert digest == a.attrs["lineage"]["content_hash"]
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
