"""Stores on object storage: a real S3-protocol server on 127.0.0.1 (moto), read through fsspec/s3fs."""

from __future__ import annotations

import numpy as np
from conftest import make_scene, store_attrs
from s3_fixtures import s3_server  # noqa: F401 - the fixture

from emp_data.store import StoreWriter, open_store


def _write_local(path, n=40):
    with StoreWriter(path, store_attrs()) as w:
        w.append([make_scene(seed) for seed in range(n)])
    return open_store(path)


def assert_same_table(a, b, name: str) -> None:
    """Column by column; NaN equals NaN (agents without a known size have NaN length and width)."""
    assert a.column_names == b.column_names, name
    for c in a.column_names:
        x, y = a[c].to_numpy(zero_copy_only=False), b[c].to_numpy(zero_copy_only=False)
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y, err_msg=f"{name}.{c}")
        else:
            assert x.tolist() == y.tolist(), f"{name}.{c}"


def test_a_store_uploaded_to_s3_reads_the_same_as_on_disk(s3_server, tmp_path):  # noqa: F811
    local = _write_local(tmp_path / "a.zarr")
    s3_server.filesystem().put(str(tmp_path / "a.zarr"), f"{s3_server.bucket}/a.zarr", recursive=True)
    remote = open_store(s3_server.url("a.zarr"))
    assert len(remote) == len(local)
    assert remote.attrs["lineage"]["content_hash"] == local.attrs["lineage"]["content_hash"]
    for table in ("scenes", "agents", "states", "lanes", "lane_points"):
        assert_same_table(remote.table(table), local.table(table), table)
    for i in (0, 17, 39):
        a, b = remote[i], local[i]
        assert a.scene_id == b.scene_id
        np.testing.assert_array_equal(a.states["x"], b.states["x"])
        np.testing.assert_array_equal(a.map.lanes["lane_id"], b.map.lanes["lane_id"])


def test_a_store_writer_at_an_s3_url_stages_locally_and_uploads_the_same_bytes(s3_server, tmp_path):  # noqa: F811
    from emp_data.storage.writer import staging_for

    local = _write_local(tmp_path / "a.zarr")
    url = s3_server.url("out/b.zarr")
    w = StoreWriter(url, store_attrs())
    w.append([make_scene(seed) for seed in range(40)])
    assert not s3_server.filesystem().exists(f"{s3_server.bucket}/out/b.zarr/zarr.json")  # nothing until commit
    remote = w.commit()
    assert remote.path == url and not staging_for(url).exists()
    s3_server.filesystem().get(f"{s3_server.bucket}/out/b.zarr", str(tmp_path / "down"), recursive=True)
    files = sorted(p.relative_to(tmp_path / "a.zarr") for p in (tmp_path / "a.zarr").rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(tmp_path / "down") for p in (tmp_path / "down").rglob("*") if p.is_file())
    for f in files:
        assert (tmp_path / "down" / f).read_bytes() == (tmp_path / "a.zarr" / f).read_bytes(), f
    assert len(remote) == len(local)
    import pytest

    from emp_data.errors import StoreError

    with pytest.raises(StoreError, match="out/b.zarr: already exists"):
        StoreWriter(url, store_attrs())


def test_a_shaping_command_refuses_to_write_over_its_own_s3_input(s3_server, tmp_path, capsys):  # noqa: F811
    from emp_data.objstore import upload_store
    from emp_data.transforms.testing import fleet_log
    from tests.test_window import run_emp, write_logs

    write_logs(tmp_path / "logs", [fleet_log("fleet", 0.2, agents_alive=6, seed=3)])
    src = s3_server.url("fleet/logs.zarr")
    upload_store(tmp_path / "logs", src)
    fs = s3_server.filesystem()
    before = {p: fs.info(p)["ETag"] for p in fs.find(f"{s3_server.bucket}/fleet")}
    for out in (src, src + "/", s3_server.url("fleet//logs.zarr/w")):
        code, stdout, err = run_emp(["window", src, "--out", out, "--radius", "30", "--overwrite"], capsys)
        assert code != 0
        message = [line for line in (stdout + err).splitlines() if line.strip()]
        assert len(message) == 1 and "input store" in message[0] and src in message[0], message
    fs.invalidate_cache()
    assert {p: fs.info(p)["ETag"] for p in fs.find(f"{s3_server.bucket}/fleet")} == before  # untouched
