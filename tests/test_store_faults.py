"""Store faults that really happen: a full disk, a read-only location, a reader racing a replacement."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from conftest import REPO, make_scene, store_attrs

from emp_data.errors import StoreError
from emp_data.store import ScenarioStore, StoreWriter


@pytest.fixture
def small_disk(tmp_path):
    """A 3 MB tmpfs: writes really fail with ENOSPC (needs root, as in CI; skipped otherwise)."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {res.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.fixture
def read_only_dir(tmp_path):
    mnt = tmp_path / "ro"
    mnt.mkdir()
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", str(mnt)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a read-only tmpfs here: {res.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_full_is_a_clear_error_and_leaves_no_store(small_disk):
    big = [make_scene(i, n_agents=80, n_steps=110, n_lanes=40) for i in range(60)]
    with pytest.raises(StoreError) as info:
        with StoreWriter(small_disk / "s", store_attrs()) as w:
            for k in range(0, len(big), 10):
                w.append(big[k : k + 10])
    message = str(info.value)
    assert "No space left on device" in message and str(small_disk / "s") in message
    assert "\n" not in message
    assert not (small_disk / "s").exists()


def test_disk_full_keeps_an_existing_store(small_disk):
    with StoreWriter(small_disk / "s", store_attrs()) as w:
        w.append([make_scene(1)])
    before = ScenarioStore(small_disk / "s").attrs["lineage"]["content_hash"]
    big = [make_scene(i, n_agents=80, n_steps=110, n_lanes=40) for i in range(60)]
    with pytest.raises(StoreError, match="No space left"):
        with StoreWriter(small_disk / "s", store_attrs(), overwrite=True) as w:
            w.append(big)
    assert ScenarioStore(small_disk / "s").attrs["lineage"]["content_hash"] == before


def test_read_only_location_is_a_clear_error(read_only_dir):
    with pytest.raises(StoreError, match="Read-only file system") as info:
        StoreWriter(read_only_dir / "s", store_attrs())
    assert str(read_only_dir / "s") in str(info.value)


READER = textwrap.dedent(
    """
    import sys
    from emp_data.errors import StoreError
    from emp_data.store import ScenarioStore
    seen = set()
    for _ in range({n}):
        try:
            s = ScenarioStore({path!r})
            h = s.attrs["lineage"]["content_hash"]
            ids = [s[i].scene_id for i in range(len(s))]
        except StoreError as err:
            print("ERR", err, flush=True)
            continue
        except FileNotFoundError as err:  # the old folder vanished under an open reader: never a mix
            print("GONE", flush=True)
            continue
        print(h, ",".join(ids), flush=True)
    """
)


def test_reader_sees_old_or_new_never_a_mix(tmp_path):
    path = tmp_path / "s"
    old_scenes = [make_scene(i) for i in range(4)]
    new_scenes = [make_scene(i) for i in range(10, 16)]
    with StoreWriter(path, store_attrs()) as w:
        w.append(old_scenes)
    old_hash = ScenarioStore(path).attrs["lineage"]["content_hash"]
    reader = subprocess.Popen([sys.executable, "-c", READER.format(n=300, path=str(path))], cwd=REPO,
                              stdout=subprocess.PIPE, text=True)
    for _ in range(6):  # replace the store back and forth while the reader reads
        for scenes in (new_scenes, old_scenes):
            with StoreWriter(path, store_attrs(), overwrite=True) as w:
                w.append(scenes)
    out, _ = reader.communicate(timeout=300)
    new_hash = None
    with StoreWriter(tmp_path / "n", store_attrs()) as w:
        w.append(new_scenes)
    new_hash = ScenarioStore(tmp_path / "n").attrs["lineage"]["content_hash"]
    expected = {old_hash: ",".join(s.scene_id for s in old_scenes), new_hash: ",".join(s.scene_id for s in new_scenes)}
    lines = [line for line in out.splitlines() if line and not line.startswith(("ERR", "GONE"))]
    assert lines, out
    for line in lines:
        h, ids = line.split(" ", 1)
        assert expected.get(h) == ids, f"mixed store seen: {line}"
