"""Benchmark `emp stats` and a GROUP BY object_type query on a generated store of 100,000 scenarios.

    python benchmarks/bench_stats.py [--scenes 100000] [--workdir /tmp/emp-bench-stats]

The store is generated once (synthetic AV2-like scenarios: 110 steps at 10 Hz, ~50 agents each with
short state runs so the store stays a few GB, one 40-lane map shared by the 10 scenarios of a log)
and reused by later runs. Printed: wall time of the stats document and of the query in-process (open
store, register views, run) and through the CLI in a fresh process (what a user waits for, Python
start-up and imports included), with polars on the same agents column as the baseline.
Targets (issue 5): stats <= 3 s, query <= 0.5 s. The machine is shared: figures are noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from emp_data.scene import MapData, Scene, agent_summaries, as_string_array, ranges_to_offsets
from emp_data.schema import TABLES, LinkKind

QUERY = "SELECT object_type, count(*) AS n FROM agents GROUP BY object_type ORDER BY object_type"


def log_map(rng: np.random.Generator, log: int, n_lanes: int = 40, points: int = 10) -> MapData:
    ids = [f"m{log}-{k}" for k in range(n_lanes)]
    base = rng.uniform(-100, 100, size=(n_lanes, 1, 2))
    step = rng.normal(0, 3, size=(n_lanes, 1, 2))
    centers = base + np.arange(points)[None, :, None] * step
    succ = [[ids[(k + 1) % n_lanes]] for k in range(n_lanes)]
    return MapData.from_lanes(
        ids, list(centers), rng.choice([0, 0, 0, 1, 2], n_lanes), rng.random(n_lanes) < 0.2,
        list(centers + [0, 1.8]), list(centers - [0, 1.8]), {LinkKind.SUCCESSOR: succ},
    )


def make_scene(rng: np.random.Generator, i: int, m: MapData, log: int) -> Scene:
    n = int(rng.integers(20, 80))
    first = rng.integers(0, 100, n)
    first[0] = 0
    count = np.minimum(rng.integers(3, 18, n), 110 - first)
    count[0] = 110  # the focal agent is seen throughout
    rows = int(count.sum())
    owner = np.repeat(np.arange(n), count)
    speed = rng.uniform(0, 15, n)
    yaw = rng.uniform(-np.pi, np.pi, n)
    t = (np.arange(rows) - np.repeat(ranges_to_offsets(count), count)) / 10.0
    turn = rng.uniform(-0.15, 0.15, n)
    h = np.angle(np.exp(1j * (yaw[owner] + turn[owner] * t)))
    states = {
        "x": rng.uniform(-50, 50, n)[owner] + speed[owner] * np.cos(h) * t,
        "y": rng.uniform(-50, 50, n)[owner] + speed[owner] * np.sin(h) * t,
        "heading": h.astype(np.float32),
        "vx": (speed[owner] * np.cos(h)).astype(np.float32),
        "vy": (speed[owner] * np.sin(h)).astype(np.float32),
        "valid": np.ones(rows, dtype=bool),
    }
    types = rng.choice([0, 0, 0, 0, 1, 1, 2, 3, 4, 5, 6, 9], n).astype(np.int8)
    types[0] = 0
    cats = rng.choice([0, 1, 2], n).astype(np.int8)
    cats[0] = 3
    agents = {
        "track_id": as_string_array([f"{i}-{a}" for a in range(n)]),
        "object_type": types,
        "category": cats,
        "first_step": first.astype(np.int32),
        "step_count": count.astype(np.int32),
        "state_start": ranges_to_offsets(count),
        "length": np.full(n, 4.5, np.float32),
        "width": np.full(n, 1.9, np.float32),
    }
    agents.update(agent_summaries(agents, states))
    agents = {k: agents[k] for k in TABLES["agents"]}
    return Scene(
        scene_id=f"scenario-{i:06d}", num_steps=110, hz=10.0, agents=agents, states=states,
        timestamps_ns=1_700_000_000_000_000_000 + i * 20_000_000_000 + np.arange(110) * 100_000_000,
        map=m, log_id=f"log-{log:05d}", city=("PIT", "MIA", "ATX", "WDC", "PAO", "DTW")[log % 6],
        split=("train", "train", "train", "val", "test")[log % 5], current_step=49, focal_agent=0,
    )


def generate(path: Path, n_scenes: int, seed: int = 0) -> None:
    from emp_data.lineage import make_lineage
    from emp_data.store import StoreWriter

    rng = np.random.default_rng(seed)
    attrs = {"frame": "global", "hz": 10.0, "history_steps": 50, "future_steps": 60, "source": "bench",
             "lineage": make_lineage([], "bench_stats", {"scenes": n_scenes, "seed": seed})}
    t0 = time.perf_counter()
    with StoreWriter(path, attrs, overwrite=True) as w:
        for log in range((n_scenes + 9) // 10):
            m = log_map(rng, log)
            w.append([make_scene(rng, log * 10 + k, m, log) for k in range(min(10, n_scenes - log * 10))])
            if log % 1000 == 0:
                print(f"  generated {log * 10:,} scenes ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"  generated {n_scenes:,} scenes in {time.perf_counter() - t0:.0f} s", flush=True)


CPU: dict[str, float] = {}


def timed(fn, repeat: int = 3, key: str | None = None) -> tuple[float, object]:
    """Best wall time of `repeat` runs; the CPU time of that run goes to CPU[key]."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if wall < best:
            best = wall
            if key:
                CPU[key] = cpu
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=100_000)
    ap.add_argument("--workdir", type=Path, default=Path("/tmp/emp-bench-stats"))
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    path = args.workdir / f"store-{args.scenes}"
    from emp_data.store import ScenarioStore

    if not (path / "zarr.json").exists():
        print(f"generating {path} ...", flush=True)
        generate(path, args.scenes)
    store = ScenarioStore(path)
    print(f"store: {len(store):,} scenarios, {store.num_rows('agents'):,} agents, "
          f"{store.num_rows('states'):,} states, {store.num_rows('lanes'):,} lanes, "
          f"{store.size_on_disk() / 1e9:.2f} GB on disk")

    from emp_data.sql import StoreSQL
    from emp_data.stats import stats_document

    t_stats, doc = timed(lambda: stats_document([ScenarioStore(path)]), key="stats")
    t_query, table = timed(lambda: StoreSQL(ScenarioStore(path)).arrow(QUERY), key="query")
    st = ScenarioStore(path)
    db = StoreSQL(st)
    t_query_warm, _ = timed(lambda: db.arrow(QUERY), key="warm")
    t_polars, pl_out = timed(lambda: ScenarioStore(path).polars("agents", ["object_type"]).group_by(
        "object_type").len().sort("object_type"), key="polars")
    t_open, _ = timed(lambda: ScenarioStore(path), key="open")
    assert table.column("n").to_pylist() == pl_out["len"].to_list()

    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    t_cli_stats, _ = timed(lambda: subprocess.run(
        ["emp", "stats", str(path), "--json"], check=True, capture_output=True, env=env), repeat=2)
    t_cli_query, _ = timed(lambda: subprocess.run(
        ["emp", "query", str(path), QUERY, "--format", "csv"], check=True, capture_output=True, env=env), repeat=2)
    t_cli_start, _ = timed(lambda: subprocess.run(["emp", "--version"], check=True, capture_output=True), repeat=2)

    s = doc["stores"][0]
    print(f"stats document: scenes {s['scenes']['count']:,}, agents {s['agents']['count']:,}, "
          f"focal motion {json.dumps({k: s['focal_motion'][k] for k in ('stationary', 'straight', 'turning')})}")
    print()
    print(f"{'measure':58s} {'wall s':>8s} {'CPU s':>7s} {'target':>7s}")
    rows = [
        ("emp stats, in-process (open + views + all queries)", t_stats, "stats", "3.0"),
        ("emp stats --json, CLI wall time (fresh process)", t_cli_stats, "", "3.0"),
        ("GROUP BY object_type, in-process (open + views + query)", t_query, "query", "0.5"),
        ("GROUP BY object_type, warm connection", t_query_warm, "warm", "0.5"),
        ("emp query ... --format csv, CLI wall time (fresh process)", t_cli_query, "", ""),
        ("  of which CLI start-up alone (emp --version)", t_cli_start, "", ""),
        ("opening the store alone (ScenarioStore(path))", t_open, "open", ""),
        ("baseline: polars group_by on store.polars('agents')", t_polars, "polars", ""),
    ]
    for name, sec, key, target in rows:
        cpu = f"{CPU[key]:7.3f}" if key else f"{'':7s}"
        print(f"{name:58s} {sec:8.3f} {cpu} {target:>7s}")
    print(f"\nquery / polars baseline: {t_query / t_polars:.2f}x; stats / query: {t_stats / t_query:.1f}x")
    print("best of 3 (CLI: best of 2); shared 2-core machine, numbers are noisy", file=sys.stderr)


if __name__ == "__main__":
    main()
