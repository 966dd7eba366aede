"""Shaping on a real Dask cluster (a scheduler and 2 worker processes on 127.0.0.1): `emp window`,
`emp shape` and `emp normalize --scheduler` run their units as tasks that write durable parts into the
destination; the client plans and commits. The bytes equal the local run's, with a worker killed
mid-run too, and a client killed mid-run finishes with --resume without redoing the durable units."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from dask_fixtures import dask_cluster, shared_dask_cluster  # noqa: F401 - the fixtures
from s3_fixtures import s3_server  # noqa: F401 - the fixture

import emp_data.transforms.units as units_module
from emp_data.transforms.testing import fleet_log
from tests.test_manifest_shaping import log_dataset, window_dataset  # noqa: F401 - the fixtures
from tests.test_window import files_bytes, run_emp, write_logs

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def logs(tmp_path) -> Path:
    # two logs (two maps); the short one's windows have no eligible focal in places: units without scenes
    write_logs(tmp_path / "logs", [fleet_log("fleet", 0.4, agents_alive=20, seed=7),
                                   fleet_log("quiet", 0.25, agents_alive=6, seed=8)])
    return tmp_path / "logs"


def emp_ok(args, capsys) -> str:
    code, out, err = run_emp(args, capsys)
    assert code == 0, out + err
    return out


def test_window_and_normalize_on_a_cluster_write_the_local_bytes(logs, tmp_path, capsys,
                                                                 shared_dask_cluster):  # noqa: F811
    addr = shared_dask_cluster.address
    emp_ok(["window", logs, "--out", tmp_path / "w-local", "--radius", "40"], capsys)
    emp_ok(["window", logs, "--out", tmp_path / "w-cluster", "--radius", "40", "--scheduler", addr], capsys)
    local = files_bytes(tmp_path / "w-local")
    assert files_bytes(tmp_path / "w-cluster") == local and len(local) > 10
    from emp_data.store import open_store

    # the windows of each log share its one stored map (a local run's layout): 2 maps of 4 lanes
    assert open_store(tmp_path / "w-cluster").attrs["counts"]["lanes"] == 8

    emp_ok(["normalize", tmp_path / "w-local", "--out", tmp_path / "n-local"], capsys)
    emp_ok(["normalize", tmp_path / "w-local", "--out", tmp_path / "n-cluster", "--scheduler", addr], capsys)
    assert files_bytes(tmp_path / "n-cluster") == files_bytes(tmp_path / "n-local")
    assert not (tmp_path / ".n-cluster.partial").exists()

    from distributed import Client

    with Client(addr, set_as_default=False) as client:  # the units really ran there, as run_shape_unit
        prefixes = client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.task_prefixes))
    assert any(p.startswith("emp-run_shape_unit") or p == "emp" for p in prefixes), prefixes


def _kill_a_worker_after_the_first_part(cluster, parts: Path, killed: list) -> threading.Thread:
    def watch() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            if parts.exists() and any(parts.glob("unit-*.npz")):
                pid = cluster.worker_pids()[0]
                cluster.kill_worker(pid)  # its running unit is lost; the scheduler gives it to the other
                killed.append(pid)
            time.sleep(0.005)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


def test_emp_shape_with_a_worker_killed_mid_run_writes_the_local_bytes(logs, tmp_path, capsys, monkeypatch,
                                                                       dask_cluster):  # noqa: F811
    monkeypatch.setattr(units_module, "MAX_BLOCKS_PER_UNIT", 1)  # many small units (planned by the client)
    opts = ["--radius", "40"]
    emp_ok(["shape", logs, "--out", tmp_path / "local", *opts], capsys)
    killed: list = []
    watcher = _kill_a_worker_after_the_first_part(dask_cluster, tmp_path / ".cluster.partial" / "parts", killed)
    out = emp_ok(["shape", logs, "--out", tmp_path / "cluster", *opts, "--scheduler", dask_cluster.address],
                 capsys)
    watcher.join(timeout=5)
    assert killed, "no worker was killed (the job ended before its first part?)"
    assert files_bytes(tmp_path / "cluster") == files_bytes(tmp_path / "local")
    assert "scenarios written" in out  # the report's counts came back from the units' tasks


DIE_AFTER_FIRST_UNIT = r"""
import os, signal, sys
import emp_data.transforms.units as u
u.MAX_BLOCKS_PER_UNIT = 1
real = u.run_unit_job
def dying(*args, on_unit=None, **kw):
    def die(result):
        on_unit(result)
        os.kill(os.getpid(), signal.SIGKILL)  # the client dies; tasks already submitted may still finish
    return real(*args, on_unit=die, **kw)
u.run_unit_job = dying
sys.argv = ["emp", *sys.argv[1:]]
from emp_cli.app import main
main()
"""


def test_a_killed_shaping_client_resumes_without_redoing_durable_units(logs, tmp_path, capsys, monkeypatch,
                                                                       shared_dask_cluster):  # noqa: F811
    addr = shared_dask_cluster.address
    args = ["window", str(logs), "--out", str(tmp_path / "w"), "--radius", "40", "--scheduler", addr]
    proc = subprocess.run([sys.executable, "-c", DIE_AFTER_FIRST_UNIT, *args], cwd=REPO, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(REPO)}, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    assert not (tmp_path / "w").exists()
    durable = sorted(p.name for p in (tmp_path / ".w.partial" / "parts").glob("unit-*.npz"))
    assert durable
    monkeypatch.setattr(units_module, "MAX_BLOCKS_PER_UNIT", 1)  # the same plan as the killed run's
    first_progress: list = []
    real = units_module.run_unit_job

    def recording(*a, on_done=None, **kw):
        def note(done, total):
            first_progress.append((done, total))
            on_done(done, total)
        return real(*a, on_done=note, **kw)

    monkeypatch.setattr(units_module, "run_unit_job", recording)
    emp_ok([*args, "--resume"], capsys)
    # the first progress call counts the durable units: they are not submitted again
    done0, total = first_progress[0]
    assert done0 >= len(durable) and total > done0, (first_progress[:3], durable)
    emp_ok(["window", logs, "--out", tmp_path / "w-local", "--radius", "40"], capsys)
    assert files_bytes(tmp_path / "w") == files_bytes(tmp_path / "w-local")


def test_emp_window_on_a_cluster_reads_and_writes_s3(tmp_path, capsys, s3_server, dask_cluster):  # noqa: F811
    # (s3_server before dask_cluster: the workers start with the server's AWS_* variables)
    from emp_data.objstore import upload_store
    from emp_data.store import open_store

    write_logs(tmp_path / "logs", [fleet_log("fleet", 0.25, agents_alive=12, seed=7)])
    src = s3_server.url("fleet/logs.zarr")
    upload_store(tmp_path / "logs", src)
    fs = s3_server.filesystem()

    def download(url: str) -> dict[str, bytes]:
        target = tmp_path / "down" / url.rpartition("/")[2]
        fs.get(url.removeprefix("s3://"), str(target), recursive=True)
        return files_bytes(target)

    # on the cluster: the tasks read s3:// and write their parts (the log's map part too) to the object
    # store; the reference is a local run from the same source (its URL is in the lineage) into a folder
    emp_ok(["window", src, "--out", tmp_path / "local", "--radius", "40"], capsys)
    out = s3_server.url("fleet/windows.zarr")
    emp_ok(["window", src, "--out", out, "--radius", "40", "--scheduler", dask_cluster.address], capsys)
    assert download(out) == files_bytes(tmp_path / "local")
    assert not fs.exists(f"{s3_server.bucket}/fleet/.windows.zarr.partial")  # the parts are gone after the commit
    assert len(open_store(out)) == len(open_store(tmp_path / "local")) > 0


@pytest.mark.parametrize("command, opts, given", [
    ("normalize", [], "window_dataset"),
    ("filter", ["--radius", "25"], "window_dataset"),  # (the units share each shard's map as the local stream does)
    ("window", ["--radius", "40"], "log_dataset"),  # (each scene's rows are read from its own shard)
    ("shape", ["--radius", "40"], "log_dataset"),
])
def test_shaping_a_manifest_dataset_on_a_cluster_writes_the_local_bytes(command, opts, given, request, tmp_path,
                                                                         capsys, shared_dask_cluster):  # noqa: F811
    # the input is a dataset of two shard stores committed as a manifest: one log each, or its windows
    from emp_data.store import open_store

    data, _ = request.getfixturevalue(given)
    emp_ok([command, data, "--out", tmp_path / "local", *opts], capsys)
    emp_ok([command, data, "--out", tmp_path / "cluster", *opts, "--scheduler", shared_dask_cluster.address], capsys)
    local = files_bytes(tmp_path / "local")
    assert files_bytes(tmp_path / "cluster") == local and len(local) > 10
    assert len(open_store(tmp_path / "cluster")) > 0
