"""Imports on a Dask cluster against local worker processes, in one run, on the same inputs.

For the 500-copy AV2 set and for a simulated fleet log, runs `--workers 2` and then a `LocalCluster` of 2
worker processes (1 thread each, on 127.0.0.1) through `--scheduler`, and prints each one's wall time,
the ratio cluster / local throughput (target >= 0.9x), and whether the two stores are byte-identical.
The order alternates over `--rounds` so a slow phase of the shared machine does not favour either side.

    python benchmarks/bench_scaleout.py --copies 500 --log-rows 2000000 --rounds 2

Before timing, the cluster's workers are warmed (`--no-warm`: not): each imports the importers' modules
(`Client.run`) and runs one trivial task. A long-lived cluster pays that once, not per job; `--workers 2`
forks its pool per job from a parent that has the modules imported, so without the warm-up the first
cluster round also pays the workers' imports. The script prints what the warm-up cost (imports, the
first task's round trip) and a warm task's round trip and a client's connection, the per-job costs a
job on a long-lived cluster still pays.

`--profiler both` (the default) runs the comparisons on two clusters, one after the other: workers with
Dask's statistical profiler on (Dask's default: it samples the task thread's stack every 10 ms, taking
the GIL from it) and off (`distributed.worker.profile.enabled: false`, what docs/scaling.md recommends
for an import cluster); each against its own `--workers 2` rounds.

`--map-lanes N` adds the shared-map measurement: a job of `--map-units` trivial units whose initializer
gets a map of N straight lanes (a fleet job's one lanes file), run on the cluster with the job scattered
once to every worker (today's `map_ordered`) and sent inside every task (before), in one run.
"""


from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.machine()


def store_bytes(path: Path) -> dict[str, bytes]:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


_COMMITS: list[float] = []  # seconds of each StoreWriter.commit in this process (the client's commit)


def _time_commits() -> None:
    import emp_data.storage.writer as writer

    real = writer.StoreWriter.commit

    def commit(self, *args, **kwargs):
        t0 = time.perf_counter()
        try:
            return real(self, *args, **kwargs)
        finally:
            _COMMITS.append(time.perf_counter() - t0)

    writer.StoreWriter.commit = commit


def compare(name: str, units: int, unit_name: str, run, work: Path, scheduler: str, rounds: int) -> None:
    """`run(out, workers=..., scheduler=...)` imports into `out`; both ways, alternating, `rounds` times.
    Also prints each side's commit time (the rest of a run is planning and the units)."""
    local_s, cluster_s = [], []
    commits: dict[str, list[float]] = {"local": [], "cluster": []}
    for r in range(rounds):
        order = [("local", {"workers": 2, "scheduler": ""}), ("cluster", {"workers": 1, "scheduler": scheduler})]
        for side, kw in order if r % 2 == 0 else order[::-1]:
            out = work / f"{name}-{side}.zarr"
            shutil.rmtree(out, ignore_errors=True)
            _COMMITS.clear()
            (local_s if side == "local" else cluster_s).append(timed(lambda out=out, kw=kw: run(out, **kw)))
            commits[side].append(sum(_COMMITS))
    same = store_bytes(work / f"{name}-local.zarr") == store_bytes(work / f"{name}-cluster.zarr")
    lo, cl = min(local_s), min(cluster_s)
    print(f"{name}: {units} {unit_name}; --workers 2: {lo:.1f} s ({units / lo:.0f} {unit_name}/s), LocalCluster 2 "
          f"processes: {cl:.1f} s ({units / cl:.0f} {unit_name}/s); cluster/local throughput {lo / cl:.2f}x "
          f"(target >= 0.9); byte-identical: {same}  [best of {rounds}; all: local "
          f"{', '.join(f'{s:.1f}' for s in local_s)}, cluster {', '.join(f'{s:.1f}' for s in cluster_s)}; of which "
          f"the commit: local {', '.join(f'{s:.1f}' for s in commits['local'])}, cluster "
          f"{', '.join(f'{s:.1f}' for s in commits['cluster'])}]; load average {os.getloadavg()[0]:.1f}")


def _keep_map(shared_map) -> None:
    """The job's initializer: the worker keeps the map, as a fleet import's workers do. (These functions
    are pickled by value, from __main__, so they share no module globals: the map is kept on `sys`.)"""
    sys.emp_bench_map = shared_map


def _lanes_of(unit: int) -> int:  # a unit that reads the shared map
    return unit + sys.emp_bench_map.num_lanes


def compare_scatter(scheduler: str, lanes: int, units: int, rounds: int) -> None:
    """The same job with its map scattered once per worker vs inside every task, alternating."""
    import pickle

    import emp_data.execution as execution
    from emp_data.transforms.testing import straight_lanes

    shared_map = straight_lanes(n_lanes=lanes, points=201)
    size = len(pickle.dumps(shared_map))
    times: dict[bool, list[float]] = {True: [], False: []}
    for r in range(rounds):
        for scatter in (True, False) if r % 2 == 0 else (False, True):
            execution._SCATTER_JOB = scatter
            t = timed(lambda: list(execution.map_ordered(_lanes_of, range(units), scheduler=scheduler,
                                                         initializer=_keep_map, initargs=(shared_map,))))
            times[scatter].append(t)
    execution._SCATTER_JOB = True
    on, off = min(times[True]), min(times[False])
    print(f"shared map: {lanes} lanes ({size / 1e6:.1f} MB pickled), {units} units; scattered once per worker: "
          f"{on:.2f} s ({units / on:.0f} units/s), inside every task: {off:.2f} s ({units / off:.0f} units/s): "
          f"{off / on:.1f}x; {size * units / 1e6:.0f} MB less sent  [best of {rounds}; all: scattered "
          f"{', '.join(f'{t:.2f}' for t in times[True])}, per task {', '.join(f'{t:.2f}' for t in times[False])}]")


WARM_MODULES = ("emp_adapters.argoverse.av2", "emp_adapters.logs.importer", "emp_data.unit_parts", "emp_data.store",
                "pyarrow.parquet", "numpy")


def _import_all(names: tuple[str, ...]) -> None:
    import importlib

    for n in names:
        importlib.import_module(n)


def _nothing(x: int) -> int:
    return x


def warm_workers(address: str) -> None:
    """Import the importers' modules in every worker and run a trivial task; print what each step cost."""
    from emp_data.execution import connect

    t0 = time.perf_counter()
    client = connect(address)
    t_connect = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        client.submit(_nothing, 0, pure=False).result()
        t_first = time.perf_counter() - t0
        t0 = time.perf_counter()
        client.run(_import_all, WARM_MODULES)
        t_imports = time.perf_counter() - t0
        t0 = time.perf_counter()
        for k in range(20):
            client.submit(_nothing, k, pure=False).result()
        t_task = (time.perf_counter() - t0) / 20
    finally:
        client.close()
    print(f"warm-up: a client's connection {t_connect * 1e3:.0f} ms, the first trivial task {t_first * 1e3:.0f} ms, "
          f"the workers' imports {t_imports:.1f} s, then a task's round trip {t_task * 1e3:.1f} ms "
          f"(one at a time); load average {os.getloadavg()[0]:.1f}")


PROFILER_CHOICES = {"on": [True], "off": [False], "both": [True, False]}


def _profiling(address: str) -> bool:
    """Whether the cluster's workers run Dask's statistical profiler (what they were started with)."""
    import dask

    from emp_data.execution import connect

    client = connect(address)
    try:
        seen = set(client.run(lambda: bool(dask.config.get("distributed.worker.profile.enabled"))).values())
    finally:
        client.close()
    return seen == {True}


def run_cluster(args, work: Path, profiler: bool, first: bool) -> None:
    """One LocalCluster (2 processes, 1 thread each, 127.0.0.1), its workers started with Dask's profiler
    on (Dask's default) or off; the comparisons against `--workers 2` on it (the shared-map one, which
    does not compare against --workers 2, on the `first` cluster only)."""
    import dask
    from distributed import LocalCluster

    with dask.config.set({"distributed.worker.profile.enabled": profiler}), \
            LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                         dashboard_address=None) as cluster:
        label = "Dask's profiler on (default)" if _profiling(cluster.scheduler_address) else "Dask's profiler off"
        print(f"--- LocalCluster, workers with {label}")
        if not args.no_warm:
            warm_workers(cluster.scheduler_address)
        if args.map_lanes and first:
            compare_scatter(cluster.scheduler_address, args.map_lanes, args.map_units, args.rounds)
        if args.copies:
            from emp_adapters.argoverse.av2 import import_av2

            src = work / "av2" / "val"

            def run_av2(out, workers, scheduler):
                store, report = import_av2(src.parent, out, workers=workers, scheduler=scheduler,
                                           log=lambda m: None)
                assert len(store) == args.copies and report.skipped == 0, report.problems[:3]

            compare("av2", args.copies, "scenes", run_av2, work, cluster.scheduler_address, args.rounds)
        if args.log_rows:
            from emp_adapters.logs.importer import import_logs

            parquet, mapping = work / "fleet.parquet", work / "mapping.toml"

            def run_logs(out, workers, scheduler):
                import_logs(str(parquet), mapping, out, workers=workers, scheduler=scheduler)

            compare("fleet log", args.log_rows, "rows", run_logs, work, cluster.scheduler_address, args.rounds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=500, help="AV2 copies (0: skip AV2)")
    ap.add_argument("--log-rows", type=int, default=2_000_000, help="fleet-log rows at 20 Hz (0: skip)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--map-lanes", type=int, default=0, help="lanes of the shared-map measurement (0: skip)")
    ap.add_argument("--map-units", type=int, default=200)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--no-warm", action="store_true", help="time the cluster's first job with fresh workers")
    ap.add_argument("--profiler", choices=sorted(PROFILER_CHOICES), default="both",
                    help="the cluster's workers with Dask's statistical profiler on (Dask's default), off, or "
                         "both, one cluster after the other, each against its own --workers 2 rounds")
    args = ap.parse_args()

    _time_commits()
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-scaleout-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        if args.copies:
            from av2_fixtures import SAMPLE_PARQUET, make_copies

            if not SAMPLE_PARQUET.exists():
                sys.exit(f"real AV2 sample not found at {SAMPLE_PARQUET.parent}")
            make_copies(work / "av2" / "val", args.copies)
        if args.log_rows:
            from bench_import_logs import MAPPING, generate

            generate(work / "fleet.parquet", args.log_rows)
            (work / "mapping.toml").write_text(MAPPING)
        for k, profiler in enumerate(PROFILER_CHOICES[args.profiler]):
            run_cluster(args, work, profiler, first=k == 0)
        print(f"load average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
