"""Loader throughput and bytes on disk per scenario, on copies of the real AV2 sample.

    python benchmarks/bench_loader.py                    # 2048 copies, batches of 32, 0/1/2 workers
    python benchmarks/bench_loader.py --copies 4096 --batches 96
    python benchmarks/bench_loader.py --checksum-cost    # only: loader with vs without chunk checksums

Prints, measured in this run:
- scenarios/s into collated batches of 32 (random order) with 0, 1 and 2 DataLoader workers, and per
  worker process; next to it the published loader's core, one `torch.load` of a per-scenario .pt file
  (no collate), on the same machine;
- where a batch's time goes (store read, features, collate) in the main process;
- bytes on disk of the filtered, normalized store of the sample (whole store, and its chunk data
  without the fixed per-store metadata) against the published per-scenario .pt file (71 kB) and a
  .pt written here with torch.save of this toolkit's features dict for the same scenario.
The machine is shared: figures are noisy; compare the ratios within one run.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO.parent / "shared" / "data" / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
PUBLISHED_PT_BYTES = 71_000  # the published extractor's scenario_<id>.pt for this scenario


def normalized_sample():
    """The real sample through the toolkit's own pipeline: AV2 adapter -> filter (published rules) -> normalize."""
    from emp_adapters.argoverse.av2_map import read_av2_map
    from emp_adapters.argoverse.av2_scenario import read_av2_scenario
    from emp_data.transforms.filter import FilterConfig, filter_scene
    from emp_data.transforms.normalize import normalize_scene

    map_data, _ = read_av2_map(next(SAMPLE.glob("log_map_archive_*.json")))
    scene = read_av2_scenario(next(SAMPLE.glob("scenario_*.parquet")), map_data)
    return normalize_scene(filter_scene(scene, FilterConfig()))


def write_store(path: Path, scene, copies: int, extra_attrs: dict | None = None):
    from emp_data.store import StoreWriter

    attrs = {"frame": "focal", "hz": 10.0, "history_steps": 50, "future_steps": 60, "source": "av2", "lineage": {},
             **(extra_attrs or {})}
    with StoreWriter(path, attrs, overwrite=True) as w:
        for start in range(0, copies, 512):
            batch = []
            for i in range(start, min(start + 512, copies)):
                s = _copy(scene)
                s.scene_id = f"{scene.scene_id}-{i:06d}" if copies > 1 else scene.scene_id
                batch.append(s)
            w.append(batch)
    from emp_data.store import open_store

    return open_store(path)


def _copy(scene):
    import copy

    s = copy.copy(scene)
    s.map = copy.copy(scene.map)  # its own map object: a normalized store holds one map per scene
    return s


def dir_bytes(path: Path, data_only: bool = False) -> int:
    files = [f for f in path.rglob("*") if f.is_file()]
    if data_only:
        files = [f for f in files if f.name != "zarr.json"]
    return sum(f.stat().st_size for f in files)


def to_torch(sample: dict) -> dict:
    return {k: torch.from_numpy(v) if isinstance(v, np.ndarray) and v.dtype != object else v for k, v in sample.items()}


def _cpu_seconds() -> tuple[float, float]:
    """CPU seconds of (this process, its finished children: DataLoader workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of a live process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def loader_rate(store, workers: int, batches: int, seed: int = 0) -> tuple[float, float]:
    """(scenarios per wall second, scenarios per CPU second of the process(es) that build batches).

    Two epochs over a random subset of `batches` x 32 scenes with persistent workers; the second is
    timed, so worker start-up is excluded. CPU seconds are the workers' (read from /proc), or the main
    process's without workers. `store` is a path or an open store (kept by the main process only)."""
    from emp_model.dataset import EMPDataset, make_dataloader

    probe = EMPDataset(store)
    subset = np.random.default_rng(seed).permutation(len(probe))[: batches * 32]
    ds = EMPDataset(store, indices=subset)
    loader = make_dataloader(
        ds, batch_size=32, shuffle=True, seed=seed, num_workers=workers, persistent_workers=workers > 0
    )
    for _ in loader:  # warm-up epoch: workers start, stores open
        pass
    pids = [w.pid for w in loader._iterator._workers] if workers else []

    def cpu() -> float:
        return sum(_proc_cpu(p) for p in pids) if workers else time.process_time()

    c0, t0 = cpu(), time.perf_counter()
    it = iter(loader)
    count = 0
    for _ in range(len(loader)):
        count += len(next(it)["scenario_id"])
    wall, used = time.perf_counter() - t0, cpu() - c0
    del it, loader
    return count / wall, count / used


def _proc_cpu(pid: int) -> float:
    """CPU seconds (user + system) of a live process, from /proc (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def breakdown(store_path: Path, batches: int, seed: int = 0) -> dict[str, float]:
    """CPU microseconds per scenario of each stage of a batch, in this process."""
    from emp_model.dataset import EMPDataset, collate, read_feature_columns
    from emp_model.features import batch_features

    ds = EMPDataset(store_path)
    order = np.random.default_rng(seed).permutation(len(ds))
    t = {"full store.scenes (not used)": 0.0, "read_feature_columns": 0.0, "batch_features": 0.0, "collate": 0.0}
    for b in range(batches + 2):
        idx = order[(b * 32) % len(ds) :][:32].tolist()
        t0 = time.process_time()
        ds.store.scenes(idx)
        t1 = time.process_time()
        scenes = read_feature_columns(ds.store, idx)
        t2 = time.process_time()
        samples = batch_features(scenes, ds.config)
        t3 = time.process_time()
        collate(samples)
        t4 = time.process_time()
        if b >= 2:
            for key, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
                t[key] += dt
    return {k: v / (batches * 32) * 1e6 for k, v in t.items()}


def column_bytes(scene, cname: str = "lz4") -> dict[str, int]:
    """Each column of the scene compressed alone with the store's codec (blosc `cname`, byte shuffle, no
    shard index): what the scene costs inside a large store, where the fixed per-array metadata is
    amortised away."""
    from numcodecs import Blosc

    from emp_data.store import BLOSC
    from emp_data.strings import encode_strings

    codec = Blosc(cname=cname, clevel=BLOSC["clevel"], shuffle=Blosc.SHUFFLE)
    tables = {"agents": scene.agents, "states": scene.states, **vars(scene.map)}
    out: dict[str, int] = {}
    for name, cols in tables.items():
        total = 0
        for v in cols.values():
            v = np.asarray(v)
            if v.dtype == object:
                data, offsets = encode_strings(v)
                total += len(codec.encode(data)) + len(codec.encode(offsets))
            else:
                total += len(codec.encode(np.ascontiguousarray(v)))
        out[name] = total
    return out


def torch_load_rate(sample: dict, folder: Path, files: int) -> tuple[float, float]:
    """(files per wall second, per CPU second) of torch.load on per-scenario .pt files, random order."""
    data = to_torch(sample)
    paths = [folder / f"scenario_{i:05d}.pt" for i in range(files)]
    for p in paths:
        if not p.exists():
            torch.save(data, p)
    order = np.random.default_rng(0).permutation(files)
    for i in order[:32]:
        torch.load(paths[i], weights_only=False)
    c0, t0 = _cpu_seconds()[0], time.perf_counter()
    for i in order:
        torch.load(paths[i], weights_only=False)
    return files / (time.perf_counter() - t0), files / (_cpu_seconds()[0] - c0)


def checksum_cost(work: Path, args: argparse.Namespace) -> None:
    """The loader (num_workers=0) on the same store written with and without per-chunk crc32c, with the
    4 MB chunk cache (every batch decodes its chunks: the checksum's worst case) and the default cache."""
    import emp_data.storage.writer as writer
    from emp_data.store import ScenarioStore

    scene = normalized_sample()
    with_crc = work / "crc.zarr"
    write_store(with_crc, scene, args.copies)
    writer.CHUNK_CHECKSUMS = False
    try:
        plain = work / "plain.zarr"
        write_store(plain, scene, args.copies)
    finally:
        writer.CHUNK_CHECKSUMS = True
    rates: dict[tuple[str, str], list[float]] = {}
    for _ in range(args.rounds):  # interleaved: the machine's drift hits both alike
        for cache_name, cache in (("4 MB cache", 4 << 20), ("default cache", 256 << 20)):
            for name, path in (("crc32c", with_crc), ("no checksum", plain)):
                rate = loader_rate(ScenarioStore(path, cache_bytes=cache), 0, args.batches)[1]
                rates.setdefault((cache_name, name), []).append(rate)
    print(f"loader, num_workers=0, {args.copies}-scene store of the AV2 sample, batches of 32, per CPU-second, "
          f"median of {args.rounds} interleaved rounds:")
    for cache_name in ("4 MB cache", "default cache"):
        a = float(np.median(rates[(cache_name, "crc32c")]))
        b = float(np.median(rates[(cache_name, "no checksum")]))
        print(f"  {cache_name}: crc32c {a:.0f} /s, without {b:.0f} /s: {(b / a - 1) * 100:+.1f} % time "
              "(target <= +10 %)")
    print(f"  cpu count {os.cpu_count()}; load average {os.getloadavg()[0]:.2f} (shared machine: noisy)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--copies", type=int, default=2048, help="scenes in the throughput store")
    ap.add_argument("--batches", type=int, default=48, help="timed batches of 32 per measurement")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved repetitions (median reported)")
    ap.add_argument("--workdir", type=Path, default=None, help="where to write the stores (default: a temp dir)")
    ap.add_argument("--checksum-cost", action="store_true",
                    help="only measure the loader on the same store written with and without chunk checksums")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    torch.set_num_threads(1)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if not SAMPLE.is_dir():
        raise SystemExit(f"the real AV2 sample is needed at {SAMPLE}")

    from emp_model.features import scene_features

    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_loader_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.checksum_cost:
        try:
            checksum_cost(work, args)
        finally:
            if args.workdir is None:
                shutil.rmtree(work, ignore_errors=True)
        return
    try:
        scene = normalized_sample()
        sample = scene_features(scene)
        print(
            f"sample {scene.scene_id}: {len(sample['x'])} agents, {len(sample['lane_positions'])} lanes, "
            f"H={sample['x'].shape[1]}, F={sample['y'].shape[1]}"
        )

        # --- bytes on disk --------------------------------------------------------------------
        one = work / "one.zarr"
        write_store(one, scene, 1)
        pt = work / "features.pt"
        torch.save(to_torch(sample), pt)
        total, data = dir_bytes(one), dir_bytes(one, data_only=True)
        pt_bytes = pt.stat().st_size
        print("\nbytes on disk for the one scenario (filtered, normalized):")
        print(f"  store, whole folder            {total:>8,d} B   {total / PUBLISHED_PT_BYTES:5.2f} x published .pt")
        print(
            f"  store, chunk data (no zarr.json metadata) {data:>8,d} B   "
            f"{data / PUBLISHED_PT_BYTES:5.2f} x published .pt (71 kB), {data / pt_bytes:5.2f} x our .pt"
        )
        print(f"  torch.save(features dict) .pt  {pt_bytes:>8,d} B   (published extractor's file: 71,000 B)")
        per_table = column_bytes(scene)
        est = sum(per_table.values())
        print(
            f"  inside a large store (columns compressed alone, no per-array index): {est:,d} B = "
            f"{est / PUBLISHED_PT_BYTES:4.2f} x published .pt;  by table: "
            + ", ".join(f"{k} {v:,d}" for k, v in per_table.items() if v > 200)
        )
        from emp_data.transforms.quantize import COMPRESSION, quantize_scene

        mm = quantize_scene(scene, "mm")
        per_mm = column_bytes(mm, COMPRESSION["mm"])
        q = sum(per_mm.values())
        err = max(float(np.abs(mm.states[c].astype(np.float64) - scene.states[c]).max()) for c in ("x", "y"))
        print(
            f"  --precision mm (emp normalize: 1/1024 m grid, zstd), inside a large store: {q:,d} B = "
            f"{q / PUBLISHED_PT_BYTES:4.2f} x published .pt, {q / est:4.2f} x exact; largest position change "
            f"{err * 1e3:.2f} mm;  by table: " + ", ".join(f"{k} {v:,d}" for k, v in per_mm.items() if v > 200)
        )
        one_mm = work / "one-mm.zarr"
        write_store(one_mm, mm, 1, {"precision": "mm", "compression": COMPRESSION["mm"]})
        print(f"  --precision mm, one-scenario store, chunk data: {dir_bytes(one_mm, data_only=True):,d} B")
        many = work / "many.zarr"
        t0 = time.perf_counter()
        store = write_store(many, scene, args.copies)
        per_scene = dir_bytes(many) / args.copies
        print(
            f"  store of {args.copies} identical copies: {per_scene:,.0f} B per scene "
            f"(a lower bound: copies compress against each other), written in {time.perf_counter() - t0:.1f} s"
        )

        # --- throughput -----------------------------------------------------------------------
        print(f"\nloader throughput, {args.copies}-scene store, batches of 32, random order, torch threads 1:")
        # Interleaved rounds, median: the machine is shared and its load drifts during the run. "per
        # CPU-second" = scenarios per CPU second of the process(es) building batches, i.e. what one
        # worker process delivers when it has a core to itself; wall rates are what this machine did.
        rates: dict[object, list[tuple[float, float]]] = {"torch.load": [], 0: [], 1: [], 2: [], "cold": []}
        from emp_data.store import ScenarioStore

        for _ in range(args.rounds):
            rates["torch.load"].append(torch_load_rate(sample, work, min(512, args.copies)))
            for w in (0, 1, 2):
                rates[w].append(loader_rate(many, w, args.batches))
            # a dataset far larger than the chunk cache: every batch decodes its chunks again
            rates["cold"].append(loader_rate(ScenarioStore(many, cache_bytes=4 << 20), 0, args.batches))

        def med(key: object) -> tuple[float, float]:
            arr = np.array(rates[key])
            return float(np.median(arr[:, 0])), float(np.median(arr[:, 1]))

        base_wall, base_cpu = med("torch.load")
        print(
            f"  published core, torch.load per .pt file (no collate): {base_wall:6.0f} /s wall, "
            f"{base_cpu:6.0f} per CPU-second"
        )
        for w in (0, 1, 2, "cold"):
            wall, cpu = med(w)
            label = "num_workers=0, 4 MB chunk cache" if w == "cold" else f"num_workers={w}"
            who = "worker" if w in (1, 2) else "main process"
            print(
                f"  make_dataloader {label}: {wall:6.0f} /s wall; {cpu:6.0f} per {who} CPU-second "
                f"({cpu / base_cpu:4.2f} x torch.load's)"
            )
        parts = breakdown(many, args.batches)
        tot = sum(v for k, v in parts.items() if "not used" not in k)
        print(
            "  CPU time per scenario in one process: "
            + ", ".join(f"{k} {v:.0f} us" for k, v in parts.items())
            + f"  (total {tot:.0f} us = {1e6 / tot:.0f} scenarios/s)"
        )
        print(f"  cpu count {os.cpu_count()}; load average {os.getloadavg()[0]:.2f} (shared machine: noisy)")
        del store
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
