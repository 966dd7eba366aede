"""`emp import ... --shards`: each unit's task writes a complete shard store, the client commits one
dataset manifest. The dataset reads as the single-store import (scenes, stats, SQL), locally, on a real
Dask cluster (127.0.0.1) and on a real S3-protocol server (moto); --resume keeps complete shards and
still reports the problems those shards' units found."""

from __future__ import annotations

import json

import numpy as np
import pytest
from av2_fixtures import make_copies
from dask_fixtures import dask_cluster  # noqa: F401 - the fixture
from logs_synth import fleet_log, write_parquet_ms_compass_kmh
from s3_fixtures import s3_server  # noqa: F401 - the fixture

from emp_adapters.argoverse.av2 import import_av2
from emp_adapters.logs.importer import import_logs
from emp_data.store import open_store
from tests.test_window import files_bytes, run_emp

N = 20  # copies of the real AV2 sample: 2 units (16 and 4 inputs), so 2 shards


@pytest.fixture
def av2_src(tmp_path, av2_sample_dir):
    src = tmp_path / "src" / "val"
    make_copies(src, N)
    # one scenario without its map: a problem the status table must list however the run went
    broken = sorted(src.iterdir())[N - 3]
    next(broken.glob("log_map_archive_*.json")).unlink()
    return src.parent


def same_scenes(one, many) -> None:
    assert len(many) == len(one) > 0
    assert list(many.scene_table["scene_id"]) == list(one.scene_table["scene_id"])
    for k in (0, len(one) // 2, len(one) - 1):
        a, b = one[k], many[k]
        assert a.agents["track_id"].tolist() == b.agents["track_id"].tolist()
        np.testing.assert_array_equal(a.states["x"], b.states["x"])
        np.testing.assert_array_equal(a.map.lane_points["x"], b.map.lane_points["x"])


def test_emp_import_av2_shards_reads_as_the_one_store_and_resumes_with_its_problems(av2_src, tmp_path, capsys):
    from emp_data.sql import StoreSQL
    from emp_data.stats import store_stats

    one, one_report = import_av2(av2_src, tmp_path / "one", log=lambda m: None)
    code, out, err = run_emp(["import", "av2", av2_src, "--out", tmp_path / "many", "--shards", "--workers", "2"],
                             capsys)
    assert code == 0, out + err
    many = open_store(tmp_path / "many")
    shards = sorted((tmp_path / "many" / "shards").glob("shard-*.zarr"))
    assert len(shards) == 2 and json.loads((tmp_path / "many" / "dataset.json").read_text())["shards"]
    same_scenes(one, many)
    assert len(one) == N - 1 and len(one_report.problems) == 1
    status = (tmp_path / "many.status.csv").read_text()
    assert "missing map file" in status
    stats_one, stats_many = store_stats(one), store_stats(many)
    for key in ("scenes", "splits", "cities", "logs", "agents", "tracks", "lanes"):  # not its path, size, hash
        assert stats_many[key] == stats_one[key], key
    assert StoreSQL(many).sql("SELECT count(*), sum(agent_count) FROM scenes").fetchall() == \
        StoreSQL(one).sql("SELECT count(*), sum(agent_count) FROM scenes").fetchall()

    # the last shard is lost (its zarr.json: the last thing a shard writes); --resume rewrites only it
    kept = {p.name: (p / "zarr.json").stat().st_mtime_ns for p in shards[:1]}
    (shards[1] / "zarr.json").unlink()
    (tmp_path / "many" / "dataset.json").unlink()
    notes: list[str] = []
    again, report = import_av2(av2_src, tmp_path / "many", shards=True, log=notes.append)
    assert any(n.startswith("resuming: 1 of 2 shards") for n in notes), notes
    assert {p.name: (p / "zarr.json").stat().st_mtime_ns for p in shards[:1]} == kept
    same_scenes(one, again)
    assert [p.reason for p in report.problems] == [p.reason for p in one_report.problems]
    # with the broken input's shard (unit 1) kept, its problem comes back from the shard's note
    (shards[0] / "zarr.json").unlink()
    (tmp_path / "many" / "dataset.json").unlink()
    again, report = import_av2(av2_src, tmp_path / "many", shards=True, log=lambda m: None)
    assert [p.reason for p in report.problems] == [p.reason for p in one_report.problems]
    assert report.scenes_written == len(one)
    # a finished dataset is not replaced without --overwrite
    code, out, err = run_emp(["import", "av2", av2_src, "--out", tmp_path / "many", "--shards", "--no-resume"],
                             capsys)
    assert code != 0 and "already exists" in out + err


def test_fleet_logs_shards_on_a_cluster_equal_the_local_shards(tmp_path, dask_cluster):  # noqa: F811
    from tests.test_logs import MAP_SECTION

    mapping = write_parquet_ms_compass_kmh(fleet_log(seed=3, n_logs=4), tmp_path / "log.parquet")
    mapping.write_text(mapping.read_text() + MAP_SECTION)
    lane = {"type": "Feature", "geometry": {"type": "LineString", "coordinates": [[0, 0], [100, 0]]},
            "properties": {"id": "L0", "next": [], "prev": [], "kind": "road", "in_junction": False, "nb": []}}
    lanes = tmp_path / "lanes.geojson"
    lanes.write_text(json.dumps({"type": "FeatureCollection", "features": [lane]}))
    tracks = str(tmp_path / "log.parquet")
    one, _ = import_logs(tracks, mapping, tmp_path / "one", map_path=lanes)
    local, _ = import_logs(tracks, mapping, tmp_path / "local", map_path=lanes, shards=True, workers=2)
    remote, report = import_logs(tracks, mapping, tmp_path / "cluster", map_path=lanes, shards=True,
                                 scheduler=dask_cluster.address)
    assert files_bytes(tmp_path / "cluster") == files_bytes(tmp_path / "local")
    same_scenes(one, remote)
    assert report.scenes_written == len(one)
    # every shard is a complete store: it holds the one map its scenes use
    for shard in (tmp_path / "cluster" / "shards").glob("shard-*.zarr"):
        assert open_store(shard).attrs["counts"]["lanes"] == 1


def test_emp_import_av2_shards_to_s3_reads_as_the_one_store(av2_src, tmp_path, s3_server):  # noqa: F811
    one, _ = import_av2(av2_src, tmp_path / "one", log=lambda m: None)
    url = s3_server.url("fleet/av2-shards")
    many, report = import_av2(av2_src, url, shards=True, log=lambda m: None)
    fs = s3_server.filesystem()
    assert fs.exists(f"{s3_server.bucket}/fleet/av2-shards/dataset.json")
    remote = open_store(url)
    assert list(remote.scene_table["scene_id"]) == list(one.scene_table["scene_id"])
    np.testing.assert_array_equal(remote[len(one) - 1].states["x"], one[len(one) - 1].states["x"])
    assert len(report.problems) == 1
