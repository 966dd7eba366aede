"""Benchmark `emp window` + `emp filter` + `emp normalize` throughput on a simulated 1-hour fleet log.

    python benchmarks/bench_transforms.py [--source sumo|synthetic] [--minutes 60] [--max-focal 2]

The log: by default an Eclipse SUMO simulation (`emp simulate --network grid`, imported with
`emp import logs`, i.e. the user path); `--source synthetic` (or SUMO missing) uses
emp_data.transforms.testing.fleet_log (constant-velocity tracks on straight lanes) instead; the output
says which. Each stage streams one store into the next through run_transform (what the CLI runs, minus
the progress bar): window 5 s + 6 s at stride 1 s, the default filter (published EMP rules), normalize.

Baseline, measured in the same run: copying the windowed store through the same driver with an
identity transform (store read + write only), so each stage's ratio says what the transform itself
costs on top of the I/O. The pure in-memory transform rates (no store) are printed too.
The machine is shared (2 cores, several jobs): figures are noisy; compare ratios, not seconds.
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import subprocess
import sys
import time
from pathlib import Path


def sumo_log(work: Path, minutes: float, seed: int) -> tuple[Path, str]:
    sim = work / "sim"
    store = work / "log"
    if not (store / "zarr.json").exists():
        shutil.rmtree(sim, ignore_errors=True)
        subprocess.run(["emp", "simulate", "--out", str(sim), "--network", "grid", "--minutes", str(minutes),
                        "--seed", str(seed)], check=True)
        subprocess.run(["emp", "import", "logs", "--tracks", str(sim / "tracks.parquet"), "--mapping",
                        str(sim / "mapping.toml"), "--map", str(sim / "lanes.geojson"), "--out", str(store),
                        "--overwrite"], check=True)
    return store, f"SUMO grid network, {minutes:g} simulated minutes, seed {seed} (emp simulate + emp import logs)"


def synthetic_log(work: Path, minutes: float, seed: int) -> tuple[Path, str]:
    from emp_data.lineage import make_lineage
    from emp_data.store import StoreWriter
    from emp_data.transforms.testing import fleet_log

    store = work / "log-synthetic"
    if not (store / "zarr.json").exists():
        attrs = {"frame": "global", "hz": 10.0, "history_steps": None, "future_steps": None,
                 "source": "synthetic", "lineage": make_lineage([], "bench", {"minutes": minutes})}
        with StoreWriter(store, attrs, overwrite=True) as w:
            w.append([fleet_log("fleet-0", minutes, seed=seed)])
    return store, f"synthetic constant-velocity fleet log, {minutes:g} minutes (transforms.testing.fleet_log)"


def stage(name: str, src: Path, dst: Path, config: dict, transform) -> tuple[str, int, float]:
    from emp_data.transforms.driver import run_transform

    t0 = time.perf_counter()
    out = run_transform(src, dst, command=name, config=config, transform=transform, overwrite=True)
    return name, len(out), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--source", choices=("sumo", "synthetic"), default="sumo")
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--max-focal", type=int, default=2, help="--max-focal-per-window for the window stage")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/emp-bench-transforms"))
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    work = args.workdir / f"{args.source}-{args.minutes:g}min"
    work.mkdir(parents=True, exist_ok=True)

    source = args.source
    if source == "sumo" and shutil.which("sumo") is None:
        try:
            import sumo  # noqa: F401  (the eclipse-sumo wheel)
        except ImportError:
            print("SUMO is not installed (pip install 'emp-toolkit[sim]'): using the synthetic log", file=sys.stderr)
            source = "synthetic"
    t0 = time.perf_counter()
    log, what = (sumo_log if source == "sumo" else synthetic_log)(work, args.minutes, args.seed)
    print(f"log: {what}; ready in {time.perf_counter() - t0:.0f} s")

    from emp_data.store import ScenarioStore
    from emp_data.transforms.filter import FilterConfig, filter_scene
    from emp_data.transforms.normalize import normalize_scene
    from emp_data.transforms.window import WindowConfig, WindowReport, window_scenes

    log_store = ScenarioStore(log)
    print(f"     {log_store.num_rows('agents'):,} tracks, {log_store.num_rows('states'):,} states, "
          f"{log_store.num_rows('lanes'):,} lanes")
    wcfg = WindowConfig(max_focal_per_window=args.max_focal)
    fcfg = FilterConfig()
    report = WindowReport()
    rows = [
        stage("window", log, work / "w", wcfg.as_dict(), lambda s: window_scenes(s, wcfg, report)),
        stage("filter", work / "w", work / "f", fcfg.as_dict(), lambda s: (filter_scene(x, fcfg) for x in s)),
        stage("normalize", work / "f", work / "n", {"frame": "focal"}, lambda s: (normalize_scene(x) for x in s)),
    ]
    base = stage("copy (baseline)", work / "w", work / "copy", {}, lambda s: iter(s))

    # pure transform rates on the first scenes of each input, no store involved
    sample = list(itertools.islice(ScenarioStore(work / "w").iter_scenes(), 1000))
    t = time.perf_counter()
    filtered = [filter_scene(s, fcfg) for s in sample]
    pure_filter = len(sample) / (time.perf_counter() - t)
    t = time.perf_counter()
    for s in filtered:
        normalize_scene(s)
    pure_norm = len(sample) / (time.perf_counter() - t)
    big = log_store[0]
    t = time.perf_counter()
    n_pure = sum(1 for _ in itertools.islice(window_scenes([big], wcfg), 2000))
    pure_window = n_pure / (time.perf_counter() - t)

    print(f"windows {report.windows:,}, without focal {report.windows_without_focal:,}, "
          f"scenarios {report.scenarios:,} (max {args.max_focal} focal per window)")
    print()
    print(f"{'stage':18s} {'scenarios':>10s} {'seconds':>8s} {'scen/s':>8s} {'vs copy':>8s} {'pure scen/s':>12s}")
    pure = {"window": pure_window, "filter": pure_filter, "normalize": pure_norm}
    copy_rate = base[1] / base[2]
    for name, n, sec in [*rows, base]:
        rate = n / sec
        print(f"{name:18s} {n:10,d} {sec:8.1f} {rate:8.0f} {rate / copy_rate:8.2f} "
              f"{pure.get(name, float('nan')):12.0f}")
    total = sum(sec for _, _, sec in rows)
    print(f"{'window+filter+normalize':18s} {rows[-1][1]:10,d} {total:8.1f} {rows[-1][1] / total:8.0f}")
    print("shared 2-core machine: noisy; the ratio to the copy baseline is the comparable figure", file=sys.stderr)


if __name__ == "__main__":
    main()
