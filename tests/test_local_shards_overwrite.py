"""`--overwrite` of a dataset of shard stores on a local disk switches atomically, as on an object store
(tests/test_remote_shards_overwrite.py): the new shards go under `generations/<g>/`, the old dataset
untouched, and the commit's rename of `dataset.json` over the old one is the switch. A job SIGKILLed in
the middle leaves the old dataset byte-identical and readable; a completed one reads the new data and
leaves only the new generation and the one it replaced (which a reader that opened it still reads).
The jobs run the functions every `--shards` command runs (`emp_data.shard_jobs`)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

from conftest import make_scene, store_attrs

from emp_data.store import open_store

TESTS = Path(__file__).resolve().parent

# a job that replaces the dataset, killed by the test once its first new shard is written
KILLED_JOB = r"""
import sys, time
from conftest import make_scene, store_attrs
from emp_data.shard_jobs import start_dataset, write_shard
folder = sys.argv[1]
start_dataset(folder, "plan-killed", 2, overwrite=True, resume=False)
write_shard(folder, 0, [make_scene(s) for s in range(100, 104)], store_attrs())
print("one shard written", flush=True)
time.sleep(120)
"""


def write_dataset(folder: Path, first_seed: int, overwrite: bool = False) -> None:
    """A job of 2 shard stores of 4 scenes each, committed as one dataset (what `--shards` runs)."""
    from emp_data.shard_jobs import commit_dataset, start_dataset, write_shard

    groups = [range(first_seed + 4 * k, first_seed + 4 * k + 4) for k in range(2)]
    start_dataset(str(folder), f"plan-{first_seed}", 2, overwrite=overwrite, resume=False)
    entries = {k: write_shard(str(folder), k, [make_scene(s) for s in g], store_attrs()) for k, g in enumerate(groups)}
    commit_dataset(str(folder), entries, 2)


def dataset_files(folder: Path) -> dict[str, bytes]:
    """Every file of the dataset a reader can reach, by path (the plan file is the job's, not data)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != ".plan"}


def scene_ids(store) -> list[str]:
    return [str(store[i].scene_id) for i in range(len(store))]


def generations(folder: Path) -> list[str]:
    g = folder / "generations"
    return sorted(p.name for p in g.iterdir()) if g.is_dir() else []


def test_a_local_overwrite_killed_in_the_middle_keeps_the_old_dataset_and_a_finished_one_switches(tmp_path):
    folder = tmp_path / "fleet"
    write_dataset(folder, 0)
    want_old = scene_ids(open_store(folder))
    before = dataset_files(folder)
    old_reader = open_store(folder)  # opened before the overwrites, no shard opened yet

    job = subprocess.Popen([sys.executable, "-c", KILLED_JOB, str(folder)], stdout=subprocess.PIPE, text=True,
                           env={**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), str(TESTS.parent)])})
    try:
        line = job.stdout.readline()
        assert line.strip() == "one shard written", line
        os.kill(job.pid, signal.SIGKILL)
    finally:
        job.kill()
        job.wait(timeout=30)
    after_kill = {k: v for k, v in dataset_files(folder).items() if not k.startswith("generations/")}
    assert after_kill == before  # the old dataset's every file, byte for byte
    assert scene_ids(open_store(folder)) == want_old
    assert generations(folder), "the killed job wrote its shard under a generation"

    write_dataset(folder, 200, overwrite=True)  # completed: the switch
    new = open_store(folder)
    assert scene_ids(new) == [f"scene-{s}" for s in range(200, 208)] != want_old
    live = generations(folder)
    assert len(live) == 1
    assert all(e["path"].startswith(f"generations/{live[0]}/") for e in new.manifest["shards"])
    assert (folder / "shards").is_dir()  # the replaced dataset stays for readers that opened it
    assert scene_ids(old_reader) == want_old

    write_dataset(folder, 300, overwrite=True)  # the next switch removes all but the last two
    assert not (folder / "shards").exists()
    assert len(generations(folder)) == 2 and live[0] in generations(folder)
    assert scene_ids(open_store(folder)) == [f"scene-{s}" for s in range(300, 308)]
