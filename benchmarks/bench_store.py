"""ScenarioStore write / random-read throughput and bytes per scene on synthetic AV2-sized scenes.

Usage: python benchmarks/bench_store.py [--scenes 2000] [--cache-mb 64] [--rounds 5] [--shared-maps] [--compare]

--compare adds, on the same store: what the per-chunk crc32c checksum costs (the same scenes written
without chunk checksums, read in the same run), and the hand-written reader against zarr-python and
tensorstore's zarr3 driver (where tensorstore is installed) for random row ranges and a full scan.

Besides the rates it prints the floor of a random pass: the same preads and blosc decodes replayed with
nothing else, so that what the reader itself costs above them can be read off.
Single process, single thread for numpy work (OMP/MKL threads = 1). The read cache is set smaller than
the store so random reads really decode chunks (the figure is not a cache-hit rate).
"""

from __future__ import annotations

import argparse
import copy
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from synthetic import av2_sized_scene  # noqa: E402

from emp_data.store import ScenarioStore, StoreWriter  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=2000)
    ap.add_argument("--cache-mb", type=int, default=64)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=5, help="random-order read passes (the median is printed)")
    ap.add_argument("--compare", action="store_true",
                    help="also: checksum cost, and the reader against zarr-python and tensorstore on this store")
    ap.add_argument("--shared-maps", action="store_true",
                    help="50 maps shared by all scenes (fleet-log-like) instead of one map per scene (AV2-like)")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    import numpy as np

    tmp = Path(tempfile.mkdtemp(prefix="bench-store-"))
    try:
        t0 = time.perf_counter()
        template = [av2_sized_scene(i) for i in range(50)]
        gen = time.perf_counter() - t0
        scenes = [template[i % 50] for i in range(args.scenes)]
        for i, s in enumerate(scenes):  # distinct ids, shared arrays: generation is not what we time
            # AV2 stores one map per scenario: by default every scene gets its own map object, so the
            # writer stores 2,000 maps (it stores a map object once, however many scenes share it).
            # --shared-maps: the 50 templates' maps shared, as windowed fleet logs share one log's map.
            m = s.map if args.shared_maps else copy.copy(s.map)
            scenes[i] = type(s)(**{**s.__dict__, "scene_id": f"{i:08d}", "map": m})
        attrs = {"frame": "global", "hz": 10.0, "history_steps": 50, "future_steps": 60, "source": "bench",
                 "lineage": {}}
        t0, c0 = time.perf_counter(), time.process_time()
        with StoreWriter(tmp / "s", attrs) as w:
            for k in range(0, len(scenes), 256):
                w.append(scenes[k : k + 256])
        write_s, write_cpu = time.perf_counter() - t0, time.process_time() - c0
        store = ScenarioStore(tmp / "s", cache_bytes=args.cache_mb << 20)
        size = store.size_on_disk()
        store.scenes(np.arange(64))  # warm-up: imports, file handles
        # Several passes, each over a new random order: this VM's speed drifts by +-15 % from one second
        # to the next, so one pass is not a figure; the median of the passes is.
        walls, cpus = [], []
        decodes_before = _decode_count(store)
        for r in range(args.rounds):
            order = np.random.default_rng(r).permutation(len(store))
            t0, c0 = time.perf_counter(), time.process_time()
            n = 0
            for k in range(0, len(order), args.batch):
                n += len(store.scenes(order[k : k + args.batch]))
            walls.append(n / (time.perf_counter() - t0))
            cpus.append(n / (time.process_time() - c0))
        per_scene_decodes = (_decode_count(store) - decodes_before) / (args.rounds * len(store))
        # Where a random read's time goes: the same passes with every chunk already decoded in the cache
        # (a cache larger than the store, warmed) leave only the assembly (slicing the batch's rows out of
        # decoded chunks, strings, Scene and map objects); the rest of a cold pass is reading and decoding.
        hot = ScenarioStore(tmp / "s", cache_bytes=1 << 40)
        for k in range(0, len(hot), args.batch):
            hot.scenes(np.arange(k, min(k + args.batch, len(hot))))
        warm = _decode_count(hot)
        hot_rates = []
        for r in range(args.rounds):
            order = np.random.default_rng(100 + r).permutation(len(hot))
            c0 = time.process_time()
            for k in range(0, len(order), args.batch):
                hot.scenes(order[k : k + args.batch])
            hot_rates.append(len(order) / (time.process_time() - c0))
        if _decode_count(hot) != warm:
            raise SystemExit("the warmed cache decoded chunks again: the assembly figure would be wrong")
        floor_read, floor_decode, reads_per_scene = _io_floor(tmp / "s", args)
        s0 = scenes[0]
        raw = sum(v.nbytes for v in s0.states.values()) + sum(v.nbytes for v in s0.map.lane_points.values())
        maps = "50 maps shared by all scenes" if args.shared_maps else "one map per scene, as in AV2"
        print(f"scenes: {args.scenes} (60 agents x 110 steps, 120 lanes x 20 pts + 2x10 boundary pts; {maps}); "
              f"generated 50 templates in {gen:.1f} s")
        print(f"write:        {args.scenes / write_s:8.0f} scenes/s wall, "
              f"{args.scenes / write_cpu:8.0f} per CPU-second "
              "(parts + commit)")
        print(f"random read:  {statistics.median(walls):8.0f} scenes/s wall, {statistics.median(cpus):8.0f} per "
              f"CPU-second, median of {args.rounds} passes (wall {min(walls):.0f}-{max(walls):.0f}); batches of "
              f"{args.batch}, one process, cache {args.cache_mb} MB vs store {size / 1e6:.0f} MB")
        cpu_us, hot_us = 1e6 / statistics.median(cpus), 1e6 / statistics.median(hot_rates)
        print(f"  per scene:  {cpu_us:.0f} us CPU = {hot_us:.0f} us assembly (all chunks cached: "
              f"{statistics.median(hot_rates):.0f} scenes/s) + {cpu_us - hot_us:.0f} us reading and decoding "
              f"{per_scene_decodes:.1f} chunks ({(cpu_us - hot_us) / per_scene_decodes:.1f} us per chunk)")
        print(f"  floor:      the same pass's {reads_per_scene:.1f} preads per scene replayed alone: "
              f"{floor_read:.0f} us; with their blosc decodes: {floor_decode:.0f} us "
              "(no cache, no slicing, no Scene objects)")
        print(f"load average during the run: {os.getloadavg()[0]:.1f} (CPU-seconds are the figure on a busy machine)")
        print(f"on disk:      {size / args.scenes / 1e3:8.1f} kB/scene  (raw states+points {raw / 1e3:.0f} kB)")
        if args.compare:
            compare(tmp, scenes, attrs, args)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _io_floor(path: Path, args: argparse.Namespace) -> tuple[float, float, float]:
    """CPU us per scene of only the reads and decodes a random pass makes, replayed without the reader.

    The preads of one cold pass are recorded (the store module's `os` is wrapped for that pass only),
    then replayed: once reading only, once reading and decoding every blosc chunk. What the real pass
    costs above the second figure is the reader's own work (cache, slicing, copying, Scene objects).
    """
    import numpy as np
    from numcodecs import blosc

    import emp_data.storage.reader as store_module
    from emp_data.schema import CHUNKS_PER_SHARD

    reads: list[tuple[int, int, int]] = []

    class RecordingOs:
        def __getattr__(self, name):
            return getattr(os, name)

        @staticmethod
        def pread(fd: int, n: int, offset: int) -> bytes:
            reads.append((fd, n, offset))
            return os.pread(fd, n, offset)

    store = ScenarioStore(path, cache_bytes=args.cache_mb << 20)
    store.scenes(np.arange(64))
    order = np.random.default_rng(1000).permutation(len(store))
    reads.clear()
    store_module.os = RecordingOs()
    try:
        for k in range(0, len(order), args.batch):
            store.scenes(order[k : k + args.batch])
    finally:
        store_module.os = os
    index_bytes = CHUNKS_PER_SHARD * 16 + 4  # a shard's chunk index (read once per shard, not a blosc chunk)

    def replay(decode: bool) -> float:
        c0 = time.process_time()
        for fd, n, offset in reads:
            raw = os.pread(fd, n, offset)
            if decode and n != index_bytes:
                blosc.decompress(raw)
        return (time.process_time() - c0) / len(order) * 1e6

    read_only = statistics.median(replay(False) for _ in range(3))
    with_decode = statistics.median(replay(True) for _ in range(3))
    return read_only, with_decode, len(reads) / len(order)


def compare(tmp: Path, scenes: list, attrs: dict, args: argparse.Namespace) -> None:
    """Checksum cost and library comparison on the store just written (and its no-checksum twin)."""
    import numpy as np

    import emp_data.storage.writer as writer

    writer.CHUNK_CHECKSUMS = False
    try:
        with StoreWriter(tmp / "plain", attrs) as w:
            for k in range(0, len(scenes), 256):
                w.append(scenes[k : k + 256])
    finally:
        writer.CHUNK_CHECKSUMS = True
    paths = {"crc32c": tmp / "s", "no checksum": tmp / "plain"}

    def scene_pass(path: Path, seed: int) -> float:
        store = ScenarioStore(path, cache_bytes=args.cache_mb << 20)
        order = np.random.default_rng(seed).permutation(len(store))
        c0 = time.process_time()
        for k in range(0, len(order), args.batch):
            store.scenes(order[k : k + args.batch])
        return len(order) / (time.process_time() - c0)

    rates: dict[str, list[float]] = {k: [] for k in paths}
    for r in range(args.rounds):  # interleaved: the machine's drift hits both alike
        for name, path in paths.items():
            rates[name].append(scene_pass(path, 200 + r))
    with_crc, without = statistics.median(rates["crc32c"]), statistics.median(rates["no checksum"])
    print(f"checksum cost, random scene reads (cache {args.cache_mb} MB, median of {args.rounds} interleaved "
          f"passes, per CPU-second): crc32c {with_crc:.0f} /s, without {without:.0f} /s: "
          f"{(without / with_crc - 1) * 100:+.1f} % time (target <= +10 %)")
    _libraries(tmp / "s", args)


def _libraries(path: Path, args: argparse.Namespace) -> None:
    """states.x of 32 random scenes per batch (their row ranges), and the whole column, by each reader."""
    import numpy as np
    import zarr

    store = ScenarioStore(path, cache_bytes=1 << 20)  # a tiny cache: every batch decodes its chunks
    s = store.scene_table
    a0, na = s["agent_start"].astype(np.int64), s["agent_count"].astype(np.int64)
    st0 = store.column("agents", "state_start").astype(np.int64)
    cnt = store.column("agents", "step_count").astype(np.int64)
    first = st0[a0]
    last = st0[a0 + na - 1] + cnt[a0 + na - 1]
    rng = np.random.default_rng(7)
    batches = [np.sort(rng.choice(len(store), args.batch, replace=False)) for _ in range(40)]
    from emp_data.scene import gather_ranges

    z = zarr.open_array(str(path / "states/x"), mode="r")
    readers = {
        "hand-written reader (read_ranges)": lambda b: store.read_ranges("states", "x", first[b], last[b] - first[b]),
        "zarr-python (one slice per scene)": lambda b: np.concatenate([z[int(a):int(e)] for a, e in
                                                                       zip(first[b], last[b], strict=True)]),
        "zarr-python (coordinate selection)": lambda b: z.get_coordinate_selection(
            gather_ranges(first[b], last[b] - first[b])),
    }
    scans = {"hand-written reader (column)": lambda: ScenarioStore(path, cache_bytes=1 << 20).column("states", "x"),
             "zarr-python (z[:])": lambda: z[:]}
    try:
        import tensorstore as ts

        t = ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": str(path / "states/x")},
                     "context": {"cache_pool": {"total_bytes_limit": 0}}}, read=True).result()
        readers["tensorstore zarr3 (index array)"] = lambda b: t[gather_ranges(first[b], last[b] - first[b])].read(
            ).result()
        scans["tensorstore zarr3 (read all)"] = lambda: t.read().result()
    except ImportError:
        print("tensorstore is not installed (pip install tensorstore): not compared")
    want = readers["hand-written reader (read_ranges)"](batches[0])
    for name, fn in readers.items():
        np.testing.assert_array_equal(np.asarray(fn(batches[0])), want, err_msg=name)
    base = None
    print(f"random row ranges: states.x of {args.batch} random scenes per batch ({len(batches)} batches), "
          "CPU ms per batch, median of rounds:")
    for name, fn in readers.items():
        times = []
        for _ in range(args.rounds):
            c0 = time.process_time()
            for b in batches:
                fn(b)
            times.append((time.process_time() - c0) / len(batches) * 1e3)
        ms = statistics.median(times)
        base = base or ms
        print(f"  {name:38s} {ms:8.2f} ms  ({ms / base:5.1f} x the hand-written reader)")
    base = None
    print(f"full scan of states.x ({store.num_rows('states'):,} rows), CPU ms, median of rounds:")
    for name, fn in scans.items():
        times = []
        for _ in range(args.rounds):
            c0 = time.process_time()
            fn()
            times.append((time.process_time() - c0) * 1e3)
        ms = statistics.median(times)
        base = base or ms
        print(f"  {name:38s} {ms:8.1f} ms  ({ms / base:5.1f} x the hand-written reader)")


def _decode_count(store) -> int:
    """Chunks decoded so far: every decode adds one entry to the store's chunk cache, evicted or not."""
    return store._cache.puts


if __name__ == "__main__":
    main()
