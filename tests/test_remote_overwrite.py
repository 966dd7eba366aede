"""`--overwrite` of a store on object storage switches atomically (a real S3-protocol server, moto, on
127.0.0.1): the new store goes up whole under a fresh generation, then one pointer object names it.
A reader that opens the URL at any moment gets the old store or the new one, whole; a reader that
opened the old store before the switch goes on reading it (so does a copy of it sent to another
process); the generation before that is removed."""

from __future__ import annotations

import json
import pickle
import threading

import numpy as np
from conftest import make_scene, store_attrs
from s3_fixtures import s3_server  # noqa: F401 - the fixture

from emp_data.objstore import POINTER, RemoteDir
from emp_data.store import StoreWriter, open_store


def _write(url: str, seeds: range, overwrite: bool = False) -> str:
    """A store of the scenes `seeds` at `url`; returns its content hash."""
    w = StoreWriter(url, store_attrs(), overwrite=overwrite)
    w.append([make_scene(s) for s in seeds])
    return w.commit().attrs["lineage"]["content_hash"]


def _keys(fs, root: str) -> list[str]:
    fs.invalidate_cache()
    return [k[len(root) + 1:] for k in fs.find(root)]


def test_an_s3_overwrite_switches_atomically_and_old_readers_read_the_old_store(s3_server, tmp_path):  # noqa: F811
    url = s3_server.url("fleet/scenes.zarr")
    root = f"{s3_server.bucket}/fleet/scenes.zarr"
    fs = s3_server.filesystem()
    first = _write(url, range(0, 30))
    assert "zarr.json" in _keys(fs, root) and POINTER not in _keys(fs, root)  # a first write: a plain zarr group
    old = open_store(url)  # opened before the overwrite; its states not read yet

    seen: list[str] = []
    errors: list[BaseException] = []
    done = threading.Event()

    def keep_opening() -> None:  # a reader opening the URL again and again while the overwrite runs
        while not done.is_set():
            try:
                seen.append(open_store(url).attrs["lineage"]["content_hash"])
            except BaseException as err:  # noqa: BLE001 - any failure to open is what the test looks for
                errors.append(err)
                return

    reader = threading.Thread(target=keep_opening, daemon=True)
    reader.start()
    try:
        second = _write(url, range(100, 140), overwrite=True)
    finally:
        done.set()
        reader.join(timeout=60)
    assert not errors, errors[0]
    assert seen and set(seen) <= {first, second}, set(seen)
    assert second != first and open_store(url).attrs["lineage"]["content_hash"] == second
    keys = _keys(fs, root)
    assert POINTER in keys and "zarr.json" not in keys  # a tool that knows no pointer finds no (stale) store

    # the reader of the old store reads it whole: its own states, not the new store's
    x = old.column("states", "x")
    assert len(old) == 30 and len(x) == sum(len(make_scene(s).states["x"]) for s in range(30))
    np.testing.assert_array_equal(old[29].states["x"], make_scene(29).states["x"])
    new = open_store(url)
    assert len(new) == 40 and new[0].scene_id == make_scene(100).scene_id
    directory = RemoteDir(url)  # what travels to a DataLoader worker or a cluster task with an open reader

    # a second overwrite keeps the generation it replaces and removes the one before (the first store)
    third = _write(url, range(200, 210), overwrite=True)
    assert open_store(url).attrs["lineage"]["content_hash"] == third
    np.testing.assert_array_equal(new[39].states["x"], make_scene(139).states["x"])  # still whole
    keys = _keys(fs, root)
    generations = {k.split("/")[1] for k in keys if k.startswith("generations/")}
    assert len(generations) == 2 and all(k.startswith("generations/") or k == POINTER for k in keys), keys
    # a copy of an open reader (pickled to another process) reads the generation it was opened on
    again = pickle.loads(pickle.dumps(directory))
    assert again.generation == directory.generation != RemoteDir(url).generation
    assert json.loads(again.read_bytes("zarr.json"))["attributes"]["lineage"]["content_hash"] == second


def _store_bytes(path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def test_an_overwrite_killed_mid_upload_leaves_the_old_store_readable_and_unchanged(s3_server, tmp_path):  # noqa: F811
    from s3_cutoff import run_killed_at_cutoff

    url = s3_server.url("fleet/scenes.zarr")
    root = f"{s3_server.bucket}/fleet/scenes.zarr"
    fs = s3_server.filesystem()
    first = _write(url, range(0, 20))
    before = {k: fs.cat_file(f"{root}/{k}") for k in _keys(fs, root)}
    # the new store's size, to cut the child's link about halfway through its upload
    w = StoreWriter(tmp_path / "new.zarr", store_attrs())
    w.append([make_scene(s) for s in range(100, 160)])
    w.commit()
    size = _store_bytes(tmp_path / "new.zarr")
    child = ("from conftest import make_scene, store_attrs\n"
             "from emp_data.store import StoreWriter\n"
             f"w = StoreWriter({url!r}, store_attrs(), overwrite=True)\n"
             "w.append([make_scene(s) for s in range(100, 160)])\n"
             "w.commit()\n")
    proxy = run_killed_at_cutoff(child, s3_server.endpoint, allow=size // 2)
    assert proxy.sent == size // 2  # it was killed with half its bytes sent: mid-upload

    # the old store: every object as it was (no pointer written), and it opens and reads whole
    keys = _keys(fs, root)
    assert POINTER not in keys
    assert {k: fs.cat_file(f"{root}/{k}") for k in keys if not k.startswith("generations/")} == before
    store = open_store(url)
    assert store.attrs["lineage"]["content_hash"] == first and len(store) == 20
    np.testing.assert_array_equal(store[19].states["x"], make_scene(19).states["x"])
    # the half generation the child left is no store: the next overwrite switches and removes it
    half = {k.split("/")[1] for k in keys if k.startswith("generations/")}
    second = _write(url, range(100, 160), overwrite=True)
    assert open_store(url).attrs["lineage"]["content_hash"] == second != first
    now = {k.split("/")[1] for k in _keys(fs, root) if k.startswith("generations/")}
    assert len(now) == 1 and not (now & half), (now, half)


def test_a_listing_cached_mid_upload_does_not_hide_an_object_of_the_new_generation(s3_server, tmp_path):  # noqa: F811
    # s3fs checks a whole-object GET against its cached listing of the parent folder, shared by every store
    # of the process. A reader that listed the new generation while it was still uploading (its zarr.json
    # goes up last) leaves such a listing behind; the writer's own open of the committed store then read
    # "no scenario store here" (seen once in CI, with a reader thread beside an overwrite).
    url = s3_server.url("fleet/cached.zarr")
    _write(url, range(0, 5))
    expected = _write(url, range(10, 16), overwrite=True)
    opened = RemoteDir(url)
    generation_root = opened._key("")
    fs = opened.fs
    listing = fs.ls(generation_root, detail=True)
    assert any(e["name"].endswith("/zarr.json") for e in listing)
    fs.dircache[generation_root] = [e for e in listing if not e["name"].endswith("/zarr.json")]  # as mid-upload
    opened._small.pop("zarr.json")  # as if the opening prefetch had met the stale listing too
    meta = json.loads(opened.read_bytes("zarr.json"))
    assert meta["attributes"]["lineage"]["content_hash"] == expected
