"""Opening a dataset of many tiny shard stores: the manifest (lazy) against opening every shard (eager);
and what a client spends before the first task of a filter job on it.

Makes one tiny store (4 scenes), links it as N shard folders (a symbolic link each: the same bytes, no
disk), commits them as one manifest, then measures in fresh processes: the time and the memory (resident
set growth, from /proc) to open the dataset and read one scene, for the manifest with N shards and for
`MultiStore` over the first `--eager` shards (every shard opened, the way a registered list opens).

Planning (`--plan`): the client's work before a filter job's first task (`emp filter DATASET --workers
2` or `--scheduler`): the output-path check, the input check and the units. On the manifest with N
shards it reads the manifest only (`plan_manifest_units`; the tasks validate their own shards). The
way it was before, measured on `MultiStore` over the first `--eager` shards (the same code the
manifest took: every shard's scenes table read for the units, every shard validated by
`require_valid`), per shard and scaled to N.

    python benchmarks/bench_many_shards.py --shards 10000 --eager 500 --plan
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


PLAN_PROBE = r"""
import json, sys, time
mode, folder, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
from emp_data.paths import check_output_paths
from emp_data.transforms.filter import FilterConfig, FilterReport
from emp_data.transforms.units import filter_planner, plan_scene_units, source_paths, tasks_validate
from emp_data.validate import require_valid
t0 = time.perf_counter()
if mode == "plan":
    from emp_data.datasets import ManifestStore
    ds = ManifestStore(folder)
    check_output_paths(source_paths(ds), folder + "-out")
    t_check = time.perf_counter() - t0
    if not tasks_validate(ds, True):
        require_valid(ds, "filter")
    t_valid = time.perf_counter() - t0 - t_check
    job, units, _ = filter_planner(FilterConfig(), FilterReport())(ds)
    opened = ds.shards.opened
else:  # what the manifest cost before: every shard opened for the units and validated
    from emp_data.datasets import MultiStore
    from emp_data.store import ScenarioStore
    ds = MultiStore([ScenarioStore(f"{folder}/shards/shard-{k:05d}.zarr") for k in range(n)])
    check_output_paths([str(s.path) for s in ds.shards], folder + "-out")
    t_check = time.perf_counter() - t0
    require_valid(ds, "filter")
    t_valid = time.perf_counter() - t0 - t_check
    units = plan_scene_units(ds, keeps_maps=True)
    opened = n
t_all = time.perf_counter() - t0
print(json.dumps({"check_s": t_check, "validate_s": t_valid, "units_s": t_all - t_check - t_valid,
                  "total_s": t_all, "units": len(units), "opened": opened}))
"""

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
    code = PLAN_PROBE if mode.startswith("plan") else PROBE
    out = subprocess.run([sys.executable, "-c", pre + code, mode, str(folder), str(n)], check=True,
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=10_000)
    ap.add_argument("--eager", type=int, default=500, help="shards opened eagerly for the comparison")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--plan", action="store_true", help="also time the planning of a filter job")
    ap.add_argument("--skip-open", action="store_true", help="only the planning figures")
    args = ap.parse_args()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores")
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-shards-"))
    try:
        t0 = time.perf_counter()
        folder = make_dataset(work, args.shards)
        size = (folder / "dataset.json").stat().st_size
        took = time.perf_counter() - t0
        print(f"{args.shards} shards linked and committed in {took:.1f} s; manifest {size / 1e6:.2f} MB")
        if args.plan:
            plan = probe("plan", folder, args.shards)
            print(f"filter job planned on the manifest, {args.shards} shards: {plan['total_s'] * 1e3:.0f} ms "
                  f"(path check {plan['check_s'] * 1e3:.0f} ms, input check {plan['validate_s'] * 1e3:.0f} ms, "
                  f"{plan['units']} units {plan['units_s'] * 1e3:.0f} ms), {plan['opened']} shards opened")
            old = probe("plan-eager", folder, args.eager)
            per = old["total_s"] / args.eager
            print(f"the same, every shard opened ({args.eager} shards): {old['total_s']:.1f} s (opening the shards "
                  f"and the path check {old['check_s']:.1f} s, validation {old['validate_s']:.1f} s, "
                  f"units {old['units_s']:.1f} s): "
                  f"{per * 1e3:.1f} ms per shard, ~{per * args.shards / 60:.1f} min for {args.shards}")
        if args.skip_open:
            return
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
