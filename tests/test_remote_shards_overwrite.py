"""`--overwrite` of a dataset of many shard stores on object storage switches atomically (a real
S3-protocol server, moto, on 127.0.0.1): the new shards go up under a fresh generation while the old
dataset stays whole, and the commit's one PUT of `dataset.json` (which names the new shards) is the
switch. A reader opening the dataset at any moment gets the old one or the new one, never a mix and
never an error; a reader that opened the old one keeps reading it (a pickled copy too); a job killed
mid-upload leaves the old dataset as it was. The jobs here run the functions every `--shards` command
runs (`emp_data.shard_jobs`: plan, one shard store per unit, commit)."""

from __future__ import annotations

import pickle
import threading

import numpy as np
from conftest import make_scene, store_attrs
from s3_fixtures import s3_server  # noqa: F401 - the fixture

from emp_data.manifest import MANIFEST
from emp_data.store import open_store


def write_dataset(url: str, first_seed: int, overwrite: bool = False, units: int = 2) -> str:
    """A job of `units` shard stores of 4 scenes each at `url` (seeds from `first_seed`), committed as one
    dataset, as `emp ... --shards` does it; returns the dataset's content hash."""
    from emp_data.shard_jobs import commit_dataset, start_dataset, write_shard

    groups = [range(first_seed + 4 * k, first_seed + 4 * k + 4) for k in range(units)]
    start_dataset(url, f"plan-{first_seed}", len(groups), overwrite=overwrite, resume=False)
    entries = {k: write_shard(url, k, [make_scene(s) for s in g], store_attrs()) for k, g in enumerate(groups)}
    commit_dataset(url, entries, len(groups))
    return open_store(url).attrs["lineage"]["content_hash"]


def _keys(fs, root: str) -> list[str]:
    fs.invalidate_cache()
    return [k[len(root) + 1:] for k in fs.find(root)]


def _scene_ids(store) -> list[str]:
    return [str(i) for i in store.scene_table["scene_id"]]


def _dataset_bytes(fs, root: str) -> dict[str, bytes]:
    return {k: fs.cat_file(f"{root}/{k}") for k in _keys(fs, root) if k != ".plan"}


def test_an_s3_overwrite_of_a_sharded_dataset_is_atomic_killed_or_not_and_old_readers_read_the_old_one(
        s3_server):  # noqa: F811
    from s3_cutoff import run_killed_at_cutoff

    url = s3_server.url("datasets/fleet")
    root = f"{s3_server.bucket}/datasets/fleet"
    fs = s3_server.filesystem()
    first = write_dataset(url, 0)
    old = open_store(url)  # opened before the overwrites, no shard opened yet
    assert old.shards.opened == 0 and len(old) == 8
    old_copy = pickle.dumps(old)  # what a loader worker or a cluster task gets

    # an overwrite whose client is killed with about a third of its new shards' bytes sent
    before = _dataset_bytes(fs, root)
    child = f"from test_remote_shards_overwrite import write_dataset\nwrite_dataset({url!r}, 100, overwrite=True)\n"
    proxy = run_killed_at_cutoff(child, s3_server.endpoint, allow=sum(len(v) for v in before.values()) // 3)
    keys = _keys(fs, root)
    assert proxy.sent > 0 and any(k.startswith("generations/") for k in keys), keys  # it was mid-way
    assert {k: v for k, v in _dataset_bytes(fs, root).items() if not k.startswith("generations/")} == before
    assert open_store(url).attrs["lineage"]["content_hash"] == first
    assert _scene_ids(open_store(url)) == [make_scene(s).scene_id for s in range(8)]

    # an overwrite that runs through, with a reader opening the dataset and reading its last scene meanwhile
    seen: list[str] = []
    errors: list[BaseException] = []
    done = threading.Event()

    def keep_reading() -> None:
        while not done.is_set():
            try:
                store = open_store(url)
                last = store[len(store) - 1]
                seen.append(store.attrs["lineage"]["content_hash"])
                expected = make_scene(7 if store.attrs["lineage"]["content_hash"] == first else 107)
                np.testing.assert_array_equal(last.states["x"], expected.states["x"])
            except BaseException as err:  # noqa: BLE001 - any failure to read is what the test looks for
                errors.append(err)
                return
            done.wait(0.5)  # (a reader, not a load test: moto shares the test's CPU)

    reader = threading.Thread(target=keep_reading, daemon=True)
    reader.start()
    try:
        second = write_dataset(url, 100, overwrite=True)
    finally:
        done.set()
        reader.join(timeout=60)
    assert not errors, repr(errors[0])
    assert seen and set(seen) <= {first, second}, set(seen)
    new = open_store(url)
    assert second != first and new.attrs["lineage"]["content_hash"] == second
    assert _scene_ids(new) == [make_scene(s).scene_id for s in range(100, 108)]
    assert all(s["path"].startswith("generations/") for s in new.manifest["shards"])
    assert len({k.split("/")[1] for k in _keys(fs, root) if k.startswith("generations/")}) == 1  # half one gone

    # the readers of the old dataset read it whole: its own shards, which the switch left in place
    assert _scene_ids(old) == [make_scene(s).scene_id for s in range(8)]
    np.testing.assert_array_equal(pickle.loads(old_copy)[5].states["x"], make_scene(5).states["x"])

    # the next overwrite keeps the shards it replaces and removes those before (the first dataset's)
    third = write_dataset(url, 200, overwrite=True, units=1)
    assert open_store(url).attrs["lineage"]["content_hash"] == third
    np.testing.assert_array_equal(new[7].states["x"], make_scene(107).states["x"])  # still whole
    keys = _keys(fs, root)
    generations = {k.split("/")[1] for k in keys if k.startswith("generations/")}
    assert len(generations) == 2 and not any(k.startswith("shards/") for k in keys), keys
    assert MANIFEST in keys


def test_resume_on_s3_finds_the_written_shards_where_they_are_first_write_and_overwrite(s3_server):  # noqa: F811
    """`--resume` of a `--shards` job at a URL hands back the shards already written with the paths their
    tasks recorded, in the dataset's own `shards/` and in an overwrite's generation alike, and the job
    then commits whole."""
    from emp_data.shard_jobs import commit_dataset, start_dataset, write_shard

    url = s3_server.url("datasets/resumed")
    for first_seed, overwrite in ((0, False), (100, True)):
        groups = [range(first_seed + 4 * k, first_seed + 4 * k + 4) for k in range(2)]
        digest = f"plan-{first_seed}"
        start_dataset(url, digest, 2, overwrite=overwrite, resume=False)
        written = {0: write_shard(url, 0, [make_scene(s) for s in groups[0]], store_attrs())}
        kept = start_dataset(url, digest, 2, overwrite=overwrite, resume=True)  # the client died, re-run
        assert {k: e["path"] for k, e in kept.items()} == {k: e["path"] for k, e in written.items()}
        kept[1] = write_shard(url, 1, [make_scene(s) for s in groups[1]], store_attrs())
        commit_dataset(url, kept, 2)
        store = open_store(url)
        assert len(store) == 8
        assert _scene_ids(store) == [str(make_scene(s).scene_id) for g in groups for s in g]


def test_the_cleanup_after_a_switch_lists_only_the_generations_it_removes(s3_server, monkeypatch):  # noqa: F811
    """The commit of an overwrite lists the generation level (one delimited listing of `generations/`)
    and the objects of the generations it removes, never those of the new dataset or the one replaced:
    its requests do not grow with the size of the live data."""
    import s3fs

    from emp_data.shard_jobs import commit_dataset, start_dataset, write_shard

    url = s3_server.url("datasets/listed")
    base = "datasets/listed"
    fs = s3_server.filesystem()
    write_dataset(url, 0)  # shards/
    write_dataset(url, 100, overwrite=True)  # generations/<a>/

    start_dataset(url, "plan-200", 2, overwrite=True, resume=False)
    entries = {k: write_shard(url, k, [make_scene(s) for s in range(200 + 4 * k, 204 + 4 * k)], store_attrs())
               for k in range(2)}
    calls: list[tuple[str, dict]] = []
    real = s3fs.S3FileSystem._call_s3

    async def counted(self, method, *args, **kwargs):  # the real request, recorded
        calls.append((method, {k: v for k, v in kwargs.items() if k in ("Prefix", "Delimiter", "Key")}))
        return await real(self, method, *args, **kwargs)

    monkeypatch.setattr(s3fs.S3FileSystem, "_call_s3", counted)
    commit_dataset(url, entries, 2)
    monkeypatch.setattr(s3fs.S3FileSystem, "_call_s3", real)  # (not undo: that would drop the server's settings)

    first_shard = f"{base}/{open_store(url).manifest['shards'][0]['path']}"
    lists = [kw for m, kw in calls if m.startswith("list_objects")]
    assert any(kw.get("Delimiter") == "/" and kw["Prefix"] == f"{base}/generations/" for kw in lists), lists
    for kw in lists:
        # a listing without a delimiter covers only what is removed (the first dataset's shards), or the new
        # first shard, whose root attributes the commit reads: never the rest of the live or replaced data
        assert kw.get("Delimiter") == "/" or kw["Prefix"].startswith((f"{base}/shards", first_shard)), kw
    keys = _keys(fs, f"{s3_server.bucket}/{base}")
    assert not any(k.startswith("shards/") for k in keys)
    assert len({k.split("/")[1] for k in keys if k.startswith("generations/")}) == 2
    assert _scene_ids(open_store(url)) == [make_scene(s).scene_id for s in range(200, 208)]
    by_method: dict[str, int] = {}
    for m, _ in calls:
        by_method[m] = by_method.get(m, 0) + 1
    print("commit requests:", dict(sorted(by_method.items())))  # (docs/scaling.md, the commit's cost)
