"""`emp shape --scheduler`: the one-pass shaping on a real Dask cluster (2 worker processes on 127.0.0.1)
writes the bytes of the local run."""

from __future__ import annotations

from dask_fixtures import dask_cluster  # noqa: F401 - the fixture

from emp_data.transforms.testing import fleet_log
from tests.test_window import files_bytes, run_emp, write_logs


def test_emp_shape_on_a_cluster_writes_the_local_bytes(tmp_path, capsys, dask_cluster):  # noqa: F811
    write_logs(tmp_path / "logs", [fleet_log("fleet", 0.4, agents_alive=20, seed=7)])
    opts = ["--radius", "40"]
    assert run_emp(["shape", tmp_path / "logs", "--out", tmp_path / "local", *opts], capsys)[0] == 0
    code, _, err = run_emp(["shape", tmp_path / "logs", "--out", tmp_path / "cluster", *opts,
                            "--scheduler", dask_cluster.address], capsys)
    assert code == 0, err
    assert files_bytes(tmp_path / "cluster") == files_bytes(tmp_path / "local")
    assert len(files_bytes(tmp_path / "local")) > 10
    from distributed import Client

    with Client(dask_cluster.address, set_as_default=False) as client:  # the blocks really ran there
        prefixes = client.run_on_scheduler(lambda dask_scheduler: list(dask_scheduler.task_prefixes))
    assert "emp" in prefixes, prefixes  # (the keys of map_ordered's futures: emp-<function>-<job>-<unit>)
