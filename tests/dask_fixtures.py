"""A real Dask cluster for tests: one `dask scheduler` and worker processes, all on 127.0.0.1.

Each is a subprocess of the test, started with `python -m distributed.cli.dask_*` from this interpreter,
so the workers import the same toolkit. They are bounded in time twice over: the scheduler shuts itself
down after `IDLE_TIMEOUT_S` without work, a worker after `DEATH_TIMEOUT_S` without its scheduler; and the
fixture stops every process by its id when the test ends. Workers run without a nanny, so a worker is one
process: killing it (the fault tests do, with SIGKILL) loses the worker, as a crashed machine would.
The tests folder and the toolkit's root are on the workers' PYTHONPATH: test modules' functions run there.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

HOST = "127.0.0.1"
IDLE_TIMEOUT_S = 300
DEATH_TIMEOUT_S = 60
START_TIMEOUT_S = 90
TESTS = Path(__file__).resolve().parent


@dataclass
class DaskCluster:
    """A running scheduler and its worker processes (each a Popen, killed by id at the end)."""

    address: str
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)
    logs: Path | None = None

    def worker_pids(self) -> list[int]:
        return [w.pid for w in self.workers if w.poll() is None]

    def kill_worker(self, pid: int) -> None:
        """SIGKILL one worker process: no goodbye to the scheduler, its running tasks are lost."""
        os.kill(pid, signal.SIGKILL)
        for w in self.workers:
            if w.pid == pid:
                w.wait(timeout=10)

    def stop(self) -> None:
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 10
        for p in [*self.workers, self.scheduler]:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    # the toolkit's root too: the workers import it even where it is not installed (a bare checkout)
    env["PYTHONPATH"] = os.pathsep.join(p for p in [str(TESTS), str(TESTS.parent), env.get("PYTHONPATH", "")] if p)
    # one core's worth of threads per worker: this machine runs several test processes at once
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    return env


def start_cluster(tmp: Path, n_workers: int = 2) -> DaskCluster:
    """Start a scheduler and `n_workers` single-threaded workers; wait until all are connected."""
    tmp.mkdir(parents=True, exist_ok=True)
    info = tmp / "scheduler.json"
    env = _env()
    sched_log = open(tmp / "scheduler.log", "wb")  # noqa: SIM115 - lives as long as the process
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", HOST, "--port", "0",
         "--no-dashboard", "--scheduler-file", str(info), "--idle-timeout", f"{IDLE_TIMEOUT_S}s"],
        stdout=sched_log, stderr=subprocess.STDOUT, env=env, cwd=tmp,
    )
    cluster = DaskCluster(address="", scheduler=scheduler, logs=tmp)
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while not info.exists() or not info.read_text().strip():
            if scheduler.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the Dask scheduler did not start: {(tmp / 'scheduler.log').read_text()}")
            time.sleep(0.1)
        time.sleep(0.1)  # the file is written in one go, but give a torn read a second chance
        cluster.address = json.loads(info.read_text())["address"]
        for k in range(n_workers):
            log = open(tmp / f"worker{k}.log", "wb")  # noqa: SIM115
            cluster.workers.append(
                subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_worker", cluster.address, "--host", HOST,
                     "--nthreads", "1", "--no-nanny", "--no-dashboard", "--memory-limit", "3GB",
                     "--death-timeout", f"{DEATH_TIMEOUT_S}s", "--name", f"w{k}"],
                    stdout=log, stderr=subprocess.STDOUT, env=env, cwd=tmp,
                )
            )
        _wait_for_workers(cluster, n_workers, deadline)
    except BaseException:
        cluster.stop()
        raise
    return cluster


def _wait_for_workers(cluster: DaskCluster, n: int, deadline: float) -> None:
    from distributed import Client

    with Client(cluster.address, timeout=30, set_as_default=False) as client:
        while len(client.scheduler_info(n_workers=-1)["workers"]) < n:
            dead = [w for w in cluster.workers if w.poll() is not None]
            if dead or time.monotonic() > deadline:
                logs = "\n".join(p.read_text()[-2000:] for p in sorted(cluster.logs.glob("worker*.log")))
                raise RuntimeError(f"Dask workers did not connect: {logs}")
            time.sleep(0.2)


@pytest.fixture
def dask_cluster(tmp_path):
    """A scheduler and 2 worker processes on 127.0.0.1 for one test, stopped when it ends."""
    cluster = start_cluster(tmp_path / "dask")
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture(scope="module")
def shared_dask_cluster(tmp_path_factory):
    """One cluster for the tests of a module that leave it as they found it (no worker killed)."""
    cluster = start_cluster(tmp_path_factory.mktemp("dask"))
    try:
        yield cluster
    finally:
        cluster.stop()
