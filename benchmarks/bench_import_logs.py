"""Throughput and peak memory of `emp import logs` on a generated 10-million-row Parquet fleet log.

The log is 20 Hz, in the issue's example conventions (ms timestamps, compass degrees, km/h, string classes),
written the way a fleet logger does: logs one after another, rows in time order with the objects
interleaved (so every log needs sorting). It is resampled to 10 Hz. Each configuration runs in a fresh
process so its peak memory is its own; the peak is the largest sum of VmRSS over the process and its
workers, sampled every 20 ms (and the getrusage high-water marks are printed as an upper bound).

Baseline in the same run: reading the same file with polars alone (pl.read_parquet), and 1 worker.
Targets (issue 4): >= 1,000,000 input rows/s with 2 workers; peak memory <= 4x the Parquet file size.

    python benchmarks/bench_import_logs.py                 # 10M rows, workers 1 and 2
    python benchmarks/bench_import_logs.py --rows 2000000  # quicker
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

MAPPING = """
[tracks]
log_id      = "trip"
timestamp   = { column = "t", unit = "ms" }
track_id    = "obj_id"
x           = "px"
y           = "py"
heading     = { column = "yaw", unit = "deg", convention = "compass" }
speed       = { column = "v", unit = "km/h" }
object_type = { column = "class", values = { car = "vehicle", lorry = "truck", walker = "pedestrian" } }

[resample]
hz      = 10
max_gap = 0.5
"""


def generate(path: Path, rows: int, rows_per_log: int = 100_000, tracks_per_log: int = 80, seed: int = 0) -> None:
    """Logs of `tracks_per_log` objects at 20 Hz, each object driving an arc, rows in time order."""
    import polars as pl
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed)
    n_logs = max(1, rows // rows_per_log)
    steps = rows_per_log // tracks_per_log
    classes = np.array(["car", "lorry", "cyclist", "walker", "tram"])
    writer = None
    for log in range(n_logs):
        k = np.tile(np.arange(tracks_per_log), steps)  # time-major: every object at each time
        step = np.repeat(np.arange(steps), tracks_per_log)
        tau = step / 20.0
        v0 = rng.uniform(2, 15, tracks_per_log)[k]
        curv = rng.uniform(-0.02, 0.02, tracks_per_log)[k]
        h0 = rng.uniform(-np.pi, np.pi, tracks_per_log)[k]
        s = v0 * tau
        h = h0 + curv * s
        x = rng.uniform(-2000, 2000, tracks_per_log)[k] + (np.sin(h) - np.sin(h0)) / curv
        y = rng.uniform(-2000, 2000, tracks_per_log)[k] - (np.cos(h) - np.cos(h0)) / curv
        df = pl.DataFrame(
            {
                "trip": np.full(len(k), f"trip-{log:05d}"),
                "t": 1_700_000_000_000 + log * 10_000_000 + step * 50,
                "obj_id": (log * 1000 + k).astype(np.int64),
                "px": x + rng.normal(0, 0.02, len(k)),
                "py": y + rng.normal(0, 0.02, len(k)),
                "yaw": ((90 - np.degrees(h)) % 360).astype(np.float32),
                "v": (v0 * 3.6).astype(np.float32),
                "class": classes[k % len(classes)],
            }
        )
        table = df.to_arrow()
        if writer is None:
            writer = pq.ParquetWriter(path, table.schema, compression="zstd")
        writer.write_table(table, row_group_size=100_000)
    writer.close()


class TreeRss:
    """Peak of the summed VmRSS of this process and all its descendants, sampled in a thread."""

    def __init__(self, interval: float = 0.02) -> None:
        self.peak = 0
        self.interval = interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _rss(self, pid: int) -> int:
        try:
            with open(f"/proc/{pid}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1]) * 1024
        except OSError:
            pass
        return 0

    def _children(self, pid: int) -> list[int]:
        out = []
        try:
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/children") as f:
                    out.extend(int(c) for c in f.read().split())
        except OSError:
            pass
        return out

    def _run(self) -> None:
        while not self._stop.is_set():
            todo, total = [os.getpid()], 0
            while todo:
                pid = todo.pop()
                total += self._rss(pid)
                todo.extend(self._children(pid))
            self.peak = max(self.peak, total)
            time.sleep(self.interval)

    def __enter__(self) -> TreeRss:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def run_one(mode: str, parquet: Path, mapping: Path, out: Path, workers: int) -> dict:
    """One measurement in this (fresh) process."""
    import polars as pl

    with TreeRss() as rss:
        t0 = time.perf_counter()
        if mode == "read":
            df = pl.read_parquet(parquet)
            rows = df.height
            del df
        else:
            from emp_adapters.logs.importer import import_logs

            _, report = import_logs(str(parquet), mapping, out, workers=workers, overwrite=True)
            rows = report.counters["input rows"]
        seconds = time.perf_counter() - t0
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    self_peak, child_peak = me.ru_maxrss * 1024, kids.ru_maxrss * 1024
    return {
        "cpu": me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime,
        "mode": mode,
        "workers": workers,
        "rows": rows,
        "seconds": seconds,
        "tree_peak": rss.peak,
        "upper_bound": self_peak + workers * child_peak if workers > 1 and mode == "import" else self_peak,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=10_000_000)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--dir", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--run", nargs=4, metavar=("MODE", "PARQUET", "OUT", "WORKERS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.run:
        mode, parquet, out, workers = args.run
        parquet = Path(parquet)
        print(json.dumps(run_one(mode, parquet, parquet.parent / "mapping.toml", Path(out), int(workers))))
        return
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from

    work = args.dir or Path(tempfile.mkdtemp(prefix="bench_logs_"))
    work.mkdir(parents=True, exist_ok=True)
    parquet = work / "fleet.parquet"
    (work / "mapping.toml").write_text(MAPPING)
    t0 = time.perf_counter()
    generate(parquet, args.rows)
    size = parquet.stat().st_size
    print(f"generated {args.rows:,} rows at 20 Hz in {time.perf_counter() - t0:.1f} s: {size / 1e6:,.1f} MB Parquet")
    print(f"machine: {os.cpu_count()} CPUs (shared with other work: figures are noisy)")

    results = []
    for mode, workers in [("read", 1)] + [("import", w) for w in args.workers]:
        out = work / f"store-w{workers}.emp"
        cmd = [sys.executable, __file__, "--run", mode, str(parquet), str(out), str(workers)]
        res = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
        if res.returncode != 0:
            print(res.stdout, res.stderr)
            raise SystemExit(f"{mode} with {workers} workers failed")
        r = json.loads(res.stdout.strip().splitlines()[-1])
        results.append(r)
        shutil.rmtree(out, ignore_errors=True)

    base = results[0]
    print(
        f"\n{'run':<22}{'rows/s':>12}{'seconds':>9}{'CPU s':>8}{'rows/CPU-s':>12}"
        f"{'peak RSS MB':>13}{'x Parquet':>11}{'bound MB':>10}"
    )
    for r in results:
        name = "polars read_parquet" if r["mode"] == "read" else f"import, {r['workers']} worker(s)"
        rate = r["rows"] / r["seconds"]
        print(
            f"{name:<22}{rate:>12,.0f}{r['seconds']:>9.2f}{r['cpu']:>8.1f}{r['rows'] / r['cpu']:>12,.0f}"
            f"{r['tree_peak'] / 1e6:>13,.0f}{r['tree_peak'] / size:>11.2f}{r['upper_bound'] / 1e6:>10,.0f}"
        )
    load = os.getloadavg()[0]
    print(f"load average at the end: {load:.1f} on {os.cpu_count()} CPUs (rows/CPU-s does not depend on it)")
    imports = {r["workers"]: r for r in results if r["mode"] == "import"}
    if 1 in imports and 2 in imports:
        print(f"\nspeed-up 2 workers vs 1: {imports[1]['seconds'] / imports[2]['seconds']:.2f}x")
    for w, r in imports.items():
        print(f"import with {w} worker(s) takes {r['seconds'] / base['seconds']:.1f}x the time of reading the file")
    if 2 in imports:
        r = imports[2]
        rate = r["rows"] / r["seconds"]
        print(
            f"targets (2 workers): rows/s {rate:,.0f} vs 1,000,000 -> {'met' if rate >= 1e6 else 'NOT met'}; "
            f"peak {r['tree_peak'] / size:.2f}x Parquet vs 4x -> {'met' if r['tree_peak'] <= 4 * size else 'NOT met'}"
        )
    if args.dir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
