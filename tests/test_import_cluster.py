"""Imports on a real Dask cluster (a scheduler and 2 worker processes on 127.0.0.1): the units' tasks
write durable parts into the destination, the client commits; the bytes equal the local run's, a worker
killed mid-import and a client killed mid-import (then --resume) change nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from av2_fixtures import make_copies
from dask_fixtures import dask_cluster  # noqa: F401 - the fixture
from logs_synth import fleet_log, write_parquet_ms_compass_kmh
from s3_fixtures import s3_server  # noqa: F401 - the fixture

from emp_adapters.argoverse.av2 import import_av2
from emp_adapters.logs.importer import import_logs

REPO = Path(__file__).resolve().parents[1]
N = 40  # copies of the real AV2 sample: 3 units of 16 inputs


def store_bytes(path: Path) -> dict[str, bytes]:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


@pytest.fixture
def av2_src(tmp_path, av2_sample_dir):
    src = tmp_path / "src" / "val"
    make_copies(src, N)
    return src.parent


def test_av2_on_a_cluster_with_a_worker_killed_equals_the_local_import(av2_src, tmp_path, dask_cluster):  # noqa: F811
    local, _ = import_av2(av2_src, tmp_path / "local.zarr", workers=2, log=lambda m: None)
    killed = []

    def kill_one(done: int, total: int) -> None:
        if done and not killed:  # after the first unit is in: one worker dies, its unit runs elsewhere
            pid = dask_cluster.worker_pids()[0]
            dask_cluster.kill_worker(pid)
            killed.append(pid)

    remote, report = import_av2(av2_src, tmp_path / "cluster.zarr", scheduler=dask_cluster.address,
                                on_progress=kill_one, log=lambda m: None)
    assert killed and len(remote) == N and report.scenes_written == N and not report.problems
    assert store_bytes(tmp_path / "cluster.zarr") == store_bytes(tmp_path / "local.zarr")
    assert not (tmp_path / ".cluster.zarr.partial").exists()


KILL_AFTER_FIRST_UNIT = r"""
import os, signal, sys
from pathlib import Path
from emp_adapters.argoverse.av2 import import_av2
def die(done, total):
    if done:
        os.kill(os.getpid(), signal.SIGKILL)  # the client dies; the cluster's tasks may still be running
import_av2(Path(sys.argv[1]), Path(sys.argv[2]), scheduler=sys.argv[3], on_progress=die, log=lambda m: None)
"""


def test_a_client_killed_mid_import_resumes_without_redoing_durable_units(av2_src, tmp_path,
                                                                         dask_cluster):  # noqa: F811
    out = tmp_path / "s.zarr"
    proc = subprocess.run([sys.executable, "-c", KILL_AFTER_FIRST_UNIT, str(av2_src), str(out),
                           dask_cluster.address], env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()
    parts = tmp_path / ".s.zarr.partial" / "parts"
    before = {p.name: p.stat().st_mtime_ns for p in parts.glob("unit-*.npz")}
    assert before  # at least the unit the client saw is durable
    notes = []
    store, report = import_av2(av2_src, out, scheduler=dask_cluster.address, log=notes.append)
    assert any(n.startswith(f"resuming: {len(before)} of 3 units") for n in notes), notes
    assert len(store) == N and report.scenes_written == N
    local, _ = import_av2(av2_src, tmp_path / "local.zarr", workers=1, log=lambda m: None)
    assert store_bytes(out) == store_bytes(tmp_path / "local.zarr")


def test_fleet_logs_with_one_map_on_a_cluster_equal_the_local_import(tmp_path, dask_cluster):  # noqa: F811
    import json

    from emp_adapters.logs.importer import NO_OVERLAP
    from tests.test_logs import MAP_SECTION

    mapping = write_parquet_ms_compass_kmh(fleet_log(seed=3, n_logs=4), tmp_path / "log.parquet")
    mapping.write_text(mapping.read_text() + MAP_SECTION)
    # one lanes file, 50 km from the tracks: both runs must warn (the cluster's tasks report the extent)
    lane = {"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[5e4, 5e4], [5e4 + 100, 5e4]]},
            "properties": {"id": "L0", "next": [], "prev": [], "kind": "road", "in_junction": False, "nb": []}}
    lanes = tmp_path / "lanes.geojson"
    lanes.write_text(json.dumps({"type": "FeatureCollection", "features": [lane]}))
    notes: dict[str, list] = {"local": [], "cluster": []}
    local, local_report = import_logs(str(tmp_path / "log.parquet"), mapping, tmp_path / "local.zarr", workers=1,
                                      map_path=lanes, log=notes["local"].append)
    remote, report = import_logs(str(tmp_path / "log.parquet"), mapping, tmp_path / "cluster.zarr",
                                 scheduler=dask_cluster.address, map_path=lanes, log=notes["cluster"].append)
    assert len(remote) == len(local) == 4
    assert store_bytes(tmp_path / "cluster.zarr") == store_bytes(tmp_path / "local.zarr")
    for side, rep in (("local", local_report), ("cluster", report)):
        assert rep.counters.get(NO_OVERLAP) == 1, (side, rep.counters)
        assert any("do not overlap" in n for n in notes[side]), (side, notes[side])


def test_emp_import_av2_out_s3_writes_the_local_bytes_to_the_object_store(av2_src, tmp_path, s3_server):  # noqa: F811
    from typer.testing import CliRunner

    from emp_cli.app import app
    from emp_data.store import open_store

    local, _ = import_av2(av2_src, tmp_path / "local.zarr", workers=1, log=lambda m: None)
    url = s3_server.url("fleet/av2.zarr")
    res = CliRunner().invoke(app, ["import", "av2", str(av2_src), "--out", url, "--workers", "2"])
    assert res.exit_code == 0, res.output
    s3_server.filesystem().get(f"{s3_server.bucket}/fleet/av2.zarr", str(tmp_path / "down"), recursive=True)
    assert store_bytes(tmp_path / "down") == store_bytes(tmp_path / "local.zarr")
    remote = open_store(url)
    assert len(remote) == N and remote[5].scene_id == local[5].scene_id
