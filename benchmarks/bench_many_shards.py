"""Opening a dataset of many tiny shard stores: the manifest (lazy) against opening every shard (eager).

Makes one tiny store (4 scenes), links it as N shard folders (a symbolic link each: the same bytes, no
disk), commits them as one manifest, then measures in fresh processes: the time and the memory (resident
set growth, from /proc) to open the dataset and read one scene, for the manifest with N shards and for
`MultiStore` over the first `--eager` shards (every shard opened, the way a registered list opens).

    python benchmarks/bench_many_shards.py --shards 10000 --eager 500
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def make_dataset(work: Path, n: int) -> Path:
    from conftest import make_scene, store_attrs

    from emp_data.manifest import shard_entry, write_manifest
    from emp_data.store import ScenarioStore, StoreWriter

    seed_store = work / "seed.zarr"
    with StoreWriter(seed_store, store_attrs()) as w:
        w.append([make_scene(s, n_agents=4, n_steps=20, n_lanes=3) for s in range(4)])
    one = ScenarioStore(seed_store)
    folder = work / "ds"
    (folder / "shards").mkdir(parents=True)
    entries = []
    entry = shard_entry(one, "")
    for k in range(n):
        rel = f"shards/shard-{k:05d}.zarr"
        os.symlink(seed_store, folder / rel)
        entries.append({**entry, "path": rel})
    write_manifest(folder, entries, one.attrs)
    return folder


PROBE = r"""
import json, os, sys, time
def rss_mb():
    return int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
t0 = time.perf_counter(); r0 = rss_mb()
mode, folder, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
if mode == "manifest":
    from emp_data.datasets import ManifestStore
    ds = ManifestStore(folder)
else:
    from emp_data.datasets import MultiStore
    from emp_data.store import ScenarioStore
    ds = MultiStore([ScenarioStore(f"{folder}/shards/shard-{k:05d}.zarr") for k in range(n)])
t_open = time.perf_counter() - t0
scene = ds[len(ds) // 2]
t_scene = time.perf_counter() - t0 - t_open
t1 = time.perf_counter()
scene = ds[len(ds) // 3]  # another shard: what each further shard costs once the code is warm
t_next = time.perf_counter() - t1
print(json.dumps({"scenes": len(ds), "open_s": t_open, "scene_s": t_scene, "next_s": t_next,
                  "rss_mb": rss_mb() - r0}))
"""


def probe(mode: str, folder: Path, n: int) -> dict:
    # the imports are timed apart: a fresh process pays them once whatever it opens
    pre = "import emp_data.store, emp_data.datasets, emp_data.manifest, numpy, pyarrow\n"
    out = subprocess.run([sys.executable, "-c", pre + PROBE, mode, str(folder), str(n)], check=True,
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=10_000)
    ap.add_argument("--eager", type=int, default=500, help="shards opened eagerly for the comparison")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores")
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-shards-"))
    try:
        t0 = time.perf_counter()
        folder = make_dataset(work, args.shards)
        size = (folder / "dataset.json").stat().st_size
        took = time.perf_counter() - t0
        print(f"{args.shards} shards linked and committed in {took:.1f} s; manifest {size / 1e6:.2f} MB")
        print("(memory: the resident set's growth in a fresh process, code imported before)")
        lazy = probe("manifest", folder, args.shards)
        print(f"manifest, {args.shards} shards: open {lazy['open_s'] * 1e3:.0f} ms, "
              f"first scene {lazy['scene_s'] * 1e3:.0f} ms, a scene of another shard {lazy['next_s'] * 1e3:.0f} ms, "
              f"memory +{lazy['rss_mb']:.0f} MB")
        eager = probe("eager", folder, args.eager)
        per = eager["rss_mb"] / args.eager
        print(f"MultiStore, {args.eager} shards opened: open {eager['open_s']:.1f} s, memory +{eager['rss_mb']:.0f} MB "
              f"({per:.2f} MB and {eager['open_s']/args.eager*1e3:.1f} ms per shard; {args.shards} shards would take "
              f"~{per*args.shards/1024:.1f} GB and ~{eager['open_s']/args.eager*args.shards:.0f} s)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
