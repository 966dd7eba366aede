"""Benchmark shaping a simulated city log into training scenarios: `emp shape` (one pass, cropped windows,
block-wise, --workers) against today's three-command path (uncropped `emp window`, `emp filter`,
`emp normalize`, each through a store), measured in the same run.

    python benchmarks/bench_transforms.py [--network berlin] [--minutes 60] [--window-seconds 60]
        [--baseline-scenarios 500] [--rss-logs 15,60] [--log STORE] [--rss-stores 15min=STORE,60min=STORE]

The log: `emp simulate --network NETWORK --minutes M --log-minutes M` (one long log) imported with
`emp import logs`, cached under --cache (re-used across runs; delete it to re-simulate). Shaping: 5 s +
6 s windows at 10 Hz, stride 1 s, every moving focal agent, the published filter (150 m agents, 150 m
lane box, 5 m off-lane), normalize with exact values.

Disk is bounded: a 1-hour city at stride 1 s is ~10^6 scenarios, so both paths shape only a prefix of
the windows: the first --window-seconds of window starts for `emp shape` (with 2 workers and with 1),
and the first --baseline-scenarios scenarios of the same stream for the three commands (their
uncropped window store is ~1 MB a scenario). Rates are scenarios per wall second, the log's reading
and planning included. Peak RSS is measured in a fresh process per log of --rss-logs minutes (the
same number of windows each), so its growth with the log's length shows.
--log shapes an already imported log instead; --rss-stores measures the peak RSS of shaping each whole
given log with one focal agent per window (every window traversed, the output small).
The machine is shared (2 cores, several jobs): compare the ratios, not the seconds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np


def city_log(cache: Path, network: str, minutes: float, seed: int, density: float = 1.0) -> Path:
    tag = f"{network}-{minutes:g}" + ("" if density == 1.0 else f"-d{density:g}")
    sim, store = cache / f"sim-{tag}", cache / f"log-{tag}"
    if not (store / "zarr.json").exists():
        t = time.perf_counter()
        subprocess.run(["emp", "simulate", "--out", str(sim), "--network", network, "--minutes", str(minutes),
                        "--log-minutes", str(minutes), "--seed", str(seed), "--density", str(density),
                        "--overwrite"], check=True)
        subprocess.run(["emp", "import", "logs", "--tracks", str(sim / "tracks.parquet"), "--mapping",
                        str(sim / "mapping.toml"), "--map", str(sim / "lanes.geojson"), "--out", str(store),
                        "--overwrite"], check=True)
        shutil.rmtree(sim, ignore_errors=True)  # the store holds everything the benchmark needs
        print(f"simulated and imported {minutes:g} min of {network} in {time.perf_counter() - t:.0f} s")
    return store


def alive_at_once(store) -> int:
    first = store.column("agents", "first_step").astype(np.int64)
    count = store.column("agents", "step_count").astype(np.int64)
    events = np.zeros(int((first + count).max()) + 1, np.int64)
    np.add.at(events, first, 1)
    np.add.at(events, first + count, -1)
    return int(np.cumsum(events).max())


class FolderPeak:
    """The largest size a folder reaches while a block runs (polled): a writer's partial parts."""

    def __init__(self, path: Path) -> None:
        self.path, self.peak, self._stop = path, 0, threading.Event()
        self._t = threading.Thread(target=self._poll, daemon=True)

    def _poll(self) -> None:
        while not self._stop.wait(0.2):
            try:
                size = sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())
            except OSError:
                continue
            self.peak = max(self.peak, size)

    def __enter__(self) -> FolderPeak:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()


def shape_stages(log: str, precision: str = "exact", max_focal: int | None = None):
    from emp_data.transforms.driver import Stage
    from emp_data.transforms.filter import FilterConfig
    from emp_data.transforms.shape import ShapeConfig
    from emp_data.transforms.window import WindowConfig

    w, f = WindowConfig(max_focal_per_window=max_focal), FilterConfig()
    h, fut, _ = w.steps(10.0)
    from emp_data.transforms.quantize import COMPRESSION

    ncfg, nattrs = {"frame": "focal"}, {"frame": "focal"}
    if precision != "exact":  # as emp shape / emp normalize record it
        ncfg["precision"] = precision
        nattrs.update(precision=precision, compression=COMPRESSION[precision])
    stages = [Stage("window", w.as_dict(), {"hz": 10.0, "history_steps": h, "future_steps": fut}),
              Stage("filter", f.as_dict(), {}), Stage("normalize", ncfg, nattrs)]
    return ShapeConfig(w, f, normalize=True, precision=precision), stages


def one_pass(log: Path, out: Path, workers: int, max_blocks: int | None, precision: str = "exact",
             max_focal: int | None = None) -> dict:
    from emp_data.transforms.driver import run_transform
    from emp_data.transforms.shape import ShapeReport, shape_scenes

    config, stages = shape_stages(str(log), precision, max_focal)
    report = ShapeReport()
    t, cpu = time.perf_counter(), cpu_seconds()
    partial = out.parent / f".{out.name}.partial"
    with FolderPeak(partial / "parts") as parts, FolderPeak(partial) as folder:
        store = run_transform(log, out, command="shape", config={}, stages=stages, overwrite=True, workers=workers,
                              produce=lambda s: shape_scenes(s, config, report, workers=workers,
                                                             max_blocks=max_blocks, flat=True))
    sec = time.perf_counter() - t
    cpu_parent, cpu_workers = (b - a for a, b in zip(cpu, cpu_seconds(), strict=True))
    return {"scenarios": len(store), "seconds": sec, "cpu_parent": cpu_parent, "cpu_workers": cpu_workers,
            "bytes": store.size_on_disk(), "parts_peak": parts.peak,
            "partial_peak": folder.peak, "arrays": array_bytes(out), "report": report}


def cpu_seconds() -> tuple[float, float]:
    """CPU seconds of this process and of its finished children (the workers, once their pool is shut)."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def array_bytes(store: Path) -> dict[str, int]:
    """Bytes on disk of each array of a store (its shard files), largest first."""
    sizes = {}
    for c in store.rglob("c"):
        if c.is_dir():
            sizes[str(c.parent.relative_to(store))] = sum(f.stat().st_size for f in c.iterdir() if f.is_file())
    return dict(sorted(sizes.items(), key=lambda kv: -kv[1]))


def three_commands(log: Path, work: Path, n: int) -> dict:
    """Today's path: the uncropped window (whole log in memory), filter and normalize, each a store."""
    from emp_data.transforms.driver import run_transform
    from emp_data.transforms.filter import FilterConfig, filter_scene
    from emp_data.transforms.normalize import normalize_scene
    from emp_data.transforms.window import WindowConfig, window_scenes

    w, f = WindowConfig(radius=None), FilterConfig()
    t = time.perf_counter()
    ws = run_transform(log, work / "w", command="window", config=w.as_dict(), overwrite=True,
                       transform=lambda s: itertools.islice(window_scenes(s, w), n))
    fs = run_transform(ws, work / "f", command="filter", config=f.as_dict(), overwrite=True,
                       transform=lambda s: (filter_scene(x, f) for x in s))
    ns = run_transform(fs, work / "n", command="normalize", config={"frame": "focal"}, overwrite=True,
                       attrs={"frame": "focal"}, transform=lambda s: (normalize_scene(x) for x in s))
    sec = time.perf_counter() - t
    out = {"scenarios": len(ns), "seconds": sec, "bytes": ns.size_on_disk(), "window_bytes": ws.size_on_disk(),
           "filter_bytes": fs.size_on_disk()}
    for name in ("w", "f", "n"):
        shutil.rmtree(work / name, ignore_errors=True)
    return out


def stage_profile(log: Path, work: Path, n_blocks: int) -> tuple[int, dict[str, float]]:
    """CPU seconds of each stage of `emp shape` on the first `n_blocks` blocks, in one process
    (`time.process_time` around each), each replaced part next to its replacement on the same data:
    the filter one scenario at a time and `filter_block`; parts as one blosc frame per array, committed
    by decompressing and recompressing (the layout before), and parts cut on the store's chunk grid,
    whose chunks the commit copies. Both commits must give the same content hash."""
    from emp_data.schema import TABLES
    from emp_data.storage import writer as W
    from emp_data.storage.codec import array_codec, chunk_for, store_arrays
    from emp_data.store import open_store
    from emp_data.transforms.blocks import LogMeta, plan_blocks, window_block
    from emp_data.transforms.filter import FilterReport, filter_block, filter_scene
    from emp_data.transforms.normalize import normalize_scene
    from emp_data.transforms.shape import ShapeReport, conform, log_map

    config, stages = shape_stages(str(log))
    store = open_store(log)
    rep = ShapeReport()
    blocks = list(plan_blocks(store, config.window, rep.window))[:n_blocks]
    cpu: dict[str, float] = {}
    clock = time.process_time

    def timed(name, fn, *args):
        t = clock()
        out = fn(*args)
        cpu[name] = cpu.get(name, 0.0) + clock() - t
        return out

    meta = LogMeta(store, blocks[0].scene)
    m = log_map(store, blocks[0].scene)
    def window(block):
        return list(window_block(store, meta, block, config.window, m, rep.window))

    def each_filtered(scenes):
        return [filter_scene(s, config.filter, FilterReport()) for s in scenes]

    def normalized(scenes):
        return [conform(normalize_scene(conform(s))) for s in scenes]

    flats, n = [], 0
    for block in blocks:
        windows = timed("window", window, block)
        windows = timed("dtype conform", lambda scenes: [conform(s) for s in scenes], windows)
        one = timed("filter, one scenario at a time (before)", each_filtered, windows)
        for start in range(0, len(windows), 128):  # as emp shape batches them
            many = timed("filter, filter_block (now)", filter_block, windows[start : start + 128], config.filter,
                         FilterReport())
            assert all(np.array_equal(x.agents["track_id"], y.agents["track_id"]) and x.map.num_lanes == y.map.num_lanes
                       for x, y in zip(one[start:], many, strict=False))
        normed = timed("normalize", normalized, one)
        flats.append(timed("worker flattening", W.flat_block, normed))
        n += len(normed)
    from emp_data.transforms.driver import chained_attrs

    attrs = {**W.default_attrs(), **chained_attrs(store, stages)}
    hashes = {}
    for layout in ("before", "now"):
        parts_dir = work / f"parts-{layout}"
        shutil.rmtree(parts_dir, ignore_errors=True)
        parts_dir.mkdir(parents=True)
        base = {t: 0 for t in TABLES}
        cursor = {path: 0 for _t, _n, path, _d in store_arrays()}
        ends = dict.fromkeys(cursor, 0)
        hashers = {path: __import__("hashlib").blake2b(path.encode(), digest_size=16) for path in cursor}
        t = clock()
        for k in range(0, len(flats), max(1, W.PART_SCENES // max(flats[0].num_scenes, 1))):
            group = flats[k : k + max(1, W.PART_SCENES // max(flats[0].num_scenes, 1))]
            raw, rows = W._raw_part(group, base, {})
            arrays = {"_rows": np.array(rows, dtype=np.int64)}
            for table, _n, path, dtype in store_arrays():
                v = raw[path].astype(dtype, copy=False)
                if layout == "before":
                    arrays.update(W.part_entry(path, v))
                    continue
                if path.endswith("/offsets") and cursor[path]:
                    v = v[1:] + ends[path]
                codec, clevel = array_codec(path, "lz4")
                arrays.update(W._chunked_entries(path, v, cursor[path], chunk_for(table, path), codec, clevel, True))
                hashers[path].update(np.ascontiguousarray(v).data)
                cursor[path] += len(v)
                if path.endswith("/offsets") and len(v):
                    ends[path] = int(v[-1])
            if layout == "now":
                arrays[W._LAYOUT] = np.array([1], dtype=np.int64)
            with open(parts_dir / f"part-{k:06d}.npz", "wb") as f:
                np.savez(f, **arrays)
        cpu[f"parent parts ({layout})"] = clock() - t
        parts = sorted(parts_dir.glob("part-*.npz"))
        digests = None if layout == "before" else {p: h.digest() for p, h in hashers.items()}
        target = work / f"store-{layout}"
        shutil.rmtree(target, ignore_errors=True)
        hashes[layout] = timed(f"commit ({layout})", W._write_zarr, target, parts, attrs, False, 1, digests)
        shutil.rmtree(target)
        shutil.rmtree(parts_dir)
    assert hashes["before"] == hashes["now"], hashes
    return n, cpu


RSS_CHILD = """
import json, resource, sys, time
from pathlib import Path
sys.path.insert(0, {bench!r})
from bench_transforms import one_pass
r = one_pass(Path({log!r}), Path({out!r}), {workers}, {blocks}, max_focal={max_focal})
# VmHWM, not RUSAGE_SELF: Linux carries the forking process's peak across exec into ru_maxrss, so a child
# of a benchmark that already holds a big log would report the benchmark's peak, not its own
me = int(next(l.split()[1] for l in open("/proc/self/status") if l.startswith("VmHWM:")))
kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
print(json.dumps({{"scenarios": r["scenarios"], "seconds": r["seconds"], "rss_parent_kb": me, "rss_worker_kb": kids}}))
"""


def peak_rss(log: Path, out: Path, workers: int, blocks: int | None, max_focal: int | None = None) -> dict:
    code = RSS_CHILD.format(bench=str(Path(__file__).parent), log=str(log), out=str(out), workers=workers,
                            blocks=blocks, max_focal=max_focal)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    shutil.rmtree(out, ignore_errors=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def rss_rows(args, blocks: int) -> None:
    """Peak RSS of `emp shape` (input check, plan, the first `blocks` blocks, commit) per --rss-logs log."""
    from emp_data.store import open_store

    work = args.cache / "work"
    work.mkdir(exist_ok=True)
    for minutes in [float(m) for m in args.rss_logs.split(",") if m]:
        rlog = city_log(args.cache, args.network, minutes, args.seed, args.rss_density)
        rst = open_store(rlog)
        r = peak_rss(rlog, work / "rss", 2, blocks)
        print(f"peak RSS, {minutes:g}-minute log (density {args.rss_density:g}: {rst.num_rows('agents'):,} tracks, "
              f"{rst.num_rows('states'):,} states, {alive_at_once(rst):,} alive at once), {r['scenarios']:,} "
              "scenarios, 2 workers: parent "
              f"{r['rss_parent_kb'] / 1024:,.0f} MiB, largest worker {r['rss_worker_kb'] / 1024:,.0f} MiB "
              f"({r['seconds']:.0f} s, input check and plan included)")


def rss_traverse_rows(args) -> None:
    """Peak RSS of `emp shape --workers 2 --max-focal-per-window 1` over the WHOLE of each --rss-stores
    log: every window of the log is planned, cropped, filtered and normalized, while the output stays
    small (one focal agent per window), so the peak shows what memory grows with."""
    from emp_data.store import open_store

    work = args.cache / "work"
    work.mkdir(exist_ok=True)
    for item in [x for x in args.rss_stores.split(",") if x]:
        name, _, path = item.rpartition("=")
        rst = open_store(Path(path))
        r = peak_rss(Path(path), work / "rss-traverse", 2, None, max_focal=1)
        print(f"peak RSS, whole {name or path} log ({rst.num_rows('agents'):,} tracks, {rst.num_rows('states'):,} "
              f"states, {alive_at_once(rst):,} alive at once), --max-focal-per-window 1: {r['scenarios']:,} "
              f"scenarios in {r['seconds']:.0f} s, 2 workers: parent {r['rss_parent_kb'] / 1024:,.0f} MiB, "
              f"largest worker {r['rss_worker_kb'] / 1024:,.0f} MiB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--network", default="berlin")
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--window-seconds", type=float, default=60.0, help="window starts shaped by emp shape")
    ap.add_argument("--baseline-scenarios", type=int, default=500)
    ap.add_argument("--rss-logs", default="15,60", help="log lengths (minutes) for the peak-RSS comparison")
    ap.add_argument("--density", type=float, default=1.0, help="emp simulate --density of the throughput log")
    ap.add_argument("--rss-density", type=float, default=1.0, help="emp simulate --density of the --rss-logs")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/shaping/bench"))
    ap.add_argument("--stages", type=int, default=0, metavar="BLOCKS",
                    help="only the CPU per scenario of each stage, on the first BLOCKS blocks, in one process")
    ap.add_argument("--rss-only", action="store_true", help="only the peak-RSS comparison of --rss-logs")
    ap.add_argument("--log", type=Path, default=None,
                    help="an imported log store to shape (instead of simulating --network --minutes)")
    ap.add_argument("--rss-stores", default="",
                    help="NAME=STORE,...: peak RSS of shaping each whole store with one focal agent per window "
                    "(with --rss-only: instead of --rss-logs)")
    args = ap.parse_args()
    args.cache.mkdir(parents=True, exist_ok=True)
    from machine import describe  # benchmarks/machine.py

    from emp_data.store import open_store
    from emp_data.transforms.blocks import BLOCK_WINDOWS

    print(describe())  # the CPU these figures come from
    if args.rss_only:
        if args.rss_stores:
            rss_traverse_rows(args)
        else:
            rss_rows(args, max(1, round(args.window_seconds / BLOCK_WINDOWS)))
        return
    log = args.log or city_log(args.cache, args.network, args.minutes, args.seed, args.density)
    st = open_store(log)
    what = str(args.log) if args.log else f"{args.minutes:g} simulated minutes of {args.network} (seed {args.seed})"
    print(f"log: {what}, {len(st)} log(s), "
          f"{st.num_rows('agents'):,} tracks, {st.num_rows('states'):,} states, {st.num_rows('lanes'):,} lanes, "
          f"{alive_at_once(st):,} objects alive at once at most")
    blocks = max(1, round(args.window_seconds / BLOCK_WINDOWS))  # stride 1 s: BLOCK_WINDOWS s per block
    work = args.cache / "work"
    work.mkdir(exist_ok=True)
    if args.stages:
        n, cpu = stage_profile(log, work, args.stages)
        print(f"CPU ms per scenario by stage, one process, {n:,} scenarios of the first {args.stages} blocks:")
        for name, sec in cpu.items():
            print(f"  {name:44s} {sec / n * 1e3:6.3f}")
        for layout in ("before", "now"):
            total = sum(v for k, v in cpu.items() if not k.startswith(("filter", "parent", "commit")))
            total += cpu[f"filter, {'one scenario at a time (before)' if layout == 'before' else 'filter_block (now)'}"]
            total += cpu[f"parent parts ({layout})"] + cpu[f"commit ({layout})"]
            print(f"  {'total (' + layout + ')':44s} {total / n * 1e3:6.3f}")
        print("(the same content hash from both commits)")
        return
    rows = {}
    for workers in (2, 1):
        rows[workers] = one_pass(log, work / f"shape{workers}", workers, blocks)
        shutil.rmtree(work / f"shape{workers}", ignore_errors=True)
    f32 = one_pass(log, work / "shape-f32", 2, blocks, precision="float32")
    shutil.rmtree(work / "shape-f32", ignore_errors=True)
    base = three_commands(log, work, min(args.baseline_scenarios, rows[2]["scenarios"]))
    rep = rows[2]["report"]
    print(f"windows {rep.window.windows:,} (first {args.window_seconds:g} s of starts), scenarios "
          f"{rep.window.scenarios:,}; crop kept {rep.window.agents_out:,} of {rep.window.agents_in:,} window agents; "
          f"filter kept {rep.filter.agents_out:,} agents, {rep.filter.lanes_out:,} of {rep.filter.lanes_in:,} lanes")
    print()
    print(f"{'path':38s} {'scenarios':>9s} {'s':>7s} {'scen/s':>7s} {'vs 3 cmds':>9s} {'kB/scen':>8s}")
    base_rate = base["scenarios"] / base["seconds"]
    for name, r in [("emp shape --workers 2", rows[2]), ("emp shape --workers 1", rows[1]),
                    ("window + filter + normalize (today)", base)]:
        rate = r["scenarios"] / r["seconds"]
        print(f"{name:38s} {r['scenarios']:9,d} {r['seconds']:7.1f} {rate:7.0f} {rate / base_rate:9.1f} "
              f"{r['bytes'] / r['scenarios'] / 1000:8.1f}")
    for workers in (2, 1):
        r = rows[workers]
        n, parent, kids = r["scenarios"], r["cpu_parent"], r["cpu_workers"]
        print(f"CPU, emp shape --workers {workers}: parent {parent / n * 1e3:.2f} ms/scenario, worker processes "
              f"{kids / n * 1e3:.2f} ms/scenario, total {(parent + kids) / n * 1e3:.2f} ms/scenario")
    n2 = rows[2]
    print(f"\ndisk, emp shape: {n2['bytes']:,} B for {n2['scenarios']:,} scenarios = "
          f"{n2['bytes'] / n2['scenarios']:,.0f} B/scenario (target <= 71,000, exact values); "
          f"peak of its part files {n2['parts_peak']:,} B = {n2['parts_peak'] / n2['bytes']:.2f}x the final store "
          f"(partial folder, parts and the store being committed: {n2['partial_peak'] / n2['bytes']:.2f}x)")
    print(f"disk, emp shape --precision float32 (the published .pt's precision): "
          f"{f32['bytes'] / f32['scenarios']:,.0f} B/scenario ({f32['bytes'] / n2['bytes']:.2f}x exact), "
          f"{f32['scenarios'] / f32['seconds']:.0f} scenarios/s with 2 workers")
    per = {k: v / n2["scenarios"] for k, v in n2["arrays"].items()}
    print("bytes per scenario by array: " + ", ".join(f"{k} {v:,.0f}" for k, v in list(per.items())[:12])
          + f", the other {len(per) - 12} {sum(list(per.values())[12:]):,.0f}")
    print(f"disk, today's path: window store {base['window_bytes'] / base['scenarios'] / 1000:,.1f} kB/scenario "
          f"({base['window_bytes'] / base['bytes']:.1f}x the final), filter store "
          f"{base['filter_bytes'] / base['bytes']:.2f}x the final")
    if args.rss_stores:
        rss_traverse_rows(args)
    else:
        rss_rows(args, blocks)
    print("shared 2-core machine: noisy; the ratios are the comparable figures", file=sys.stderr)


if __name__ == "__main__":
    main()
