"""Shaping as units with durable parts, in local worker processes (the cluster's code path without a
cluster): `emp filter --workers 2` writes the bytes of the streaming `--workers 1` run, where the filter
cuts some scenes' maps and leaves others their log's whole, shared map, and over more maps than the
reader's map cache holds (so a local run stores some maps twice: the units must do the same)."""

from __future__ import annotations

import dataclasses

import numpy as np

import emp_data.transforms.units as units_module
from emp_data.lineage import make_lineage
from emp_data.scene import MapData
from emp_data.store import StoreWriter, open_store
from emp_data.transforms.testing import fleet_log
from tests.test_window import files_bytes, run_emp, write_logs

LOGS = 100  # maps: more than the reader's cache of 64
# on lanes 3.5 m apart: a focal on an inner lane keeps the whole map, one on an outer lane loses the far
# lane (a map of its own)
LANE_RADIUS = 8.0


def windowed_store(tmp_path, capsys):
    """LOGS logs of a few windows each, each log's windows sharing one stored map (`emp window`'s layout)."""
    write_logs(tmp_path / "logs", [fleet_log("fleet", 0.25, agents_alive=10, seed=3)])
    code, out, err = run_emp(["window", tmp_path / "logs", "--out", tmp_path / "w1", "--radius", "40"], capsys)
    assert code == 0, out + err
    # two windows whose focal keeps the whole map under the filter below, one whose focal does not
    from emp_data.transforms.filter import FilterConfig, filter_scene

    cfg = FilterConfig(radius=40.0, lane_radius=LANE_RADIUS)
    every = list(open_store(tmp_path / "w1").iter_scenes())
    whole = [w for w in every if filter_scene(w, cfg).map is w.map]
    cut = [w for w in every if filter_scene(w, cfg).map is not w.map]
    assert len(whole) >= 2 and cut, (len(whole), len(cut))
    windows = [whole[0], cut[0], whole[1]]
    scenes = []
    for k in range(LOGS):
        m = windows[0].map
        own = MapData(**{t: {c: v.copy() for c, v in getattr(m, t).items()} for t in
                         ("lanes", "lane_points", "lane_links", "polygons", "polygon_points")})
        scenes += [dataclasses.replace(w, scene_id=f"{w.scene_id}-{k}", log_id=f"log{k}", map=own) for w in windows]
    src = open_store(tmp_path / "w1")
    attrs = {k: src.attrs[k] for k in ("frame", "hz", "history_steps", "future_steps", "source")}
    attrs["lineage"] = make_lineage([], "test", {"logs": LOGS})
    with StoreWriter(tmp_path / "w", attrs) as w:
        w.append(scenes)
    store = open_store(tmp_path / "w")
    assert store.attrs["counts"]["lanes"] == LOGS * m.num_lanes  # one stored map per log
    return tmp_path / "w"


def test_emp_filter_in_units_writes_the_streaming_bytes(tmp_path, capsys, monkeypatch):
    src = windowed_store(tmp_path, capsys)
    assert units_module.local_map_epochs(open_store(src)).max() >= 1  # the reader's cache starts over
    monkeypatch.setattr(units_module, "MAX_SCENES_PER_UNIT", 64)  # several units (the client plans them)
    opts = ["--radius", "40", "--lane-radius", str(LANE_RADIUS)]
    for workers in ("1", "2"):
        code, out, err = run_emp(["filter", src, "--out", tmp_path / f"f{workers}", *opts, "--workers", workers],
                                 capsys)
        assert code == 0, out + err
    one = open_store(tmp_path / "f1")
    kept_whole = np.count_nonzero(one.scene_table["lane_count"] == 4)
    assert 0 < kept_whole < len(one), "the data must mix whole and cut maps"
    assert files_bytes(tmp_path / "f2") == files_bytes(tmp_path / "f1")
    assert "removed by --lane-radius" in out  # the units' counts reach the summary table


def test_emp_shape_shards_writes_a_dataset_of_shard_stores_that_reads_as_the_one_store(tmp_path, capsys,
                                                                                        monkeypatch):
    write_logs(tmp_path / "logs", [fleet_log("fleet", 0.4, agents_alive=20, seed=7)])
    monkeypatch.setattr(units_module, "MAX_BLOCKS_PER_UNIT", 4)  # several units: several shards
    opts = ["--radius", "40"]
    code, out, err = run_emp(["shape", tmp_path / "logs", "--out", tmp_path / "one", *opts], capsys)
    assert code == 0, out + err
    code, out, err = run_emp(["shape", tmp_path / "logs", "--out", tmp_path / "many", *opts, "--shards",
                              "--workers", "2"], capsys)
    assert code == 0, out + err
    one, many = open_store(tmp_path / "one"), open_store(tmp_path / "many")
    shards = sorted((tmp_path / "many" / "shards").glob("shard-*.zarr"))
    assert len(shards) > 1 and (tmp_path / "many" / "dataset.json").is_file()
    assert len(many) == len(one) > 0
    assert list(many.scene_table["scene_id"]) == list(one.scene_table["scene_id"])
    for k in (0, len(one) // 2, len(one) - 1):
        a, b = one[k], many[k]
        assert a.scene_id == b.scene_id and a.agents["track_id"].tolist() == b.agents["track_id"].tolist()
        np.testing.assert_array_equal(a.states["x"], b.states["x"])
        np.testing.assert_array_equal(a.map.lane_points["x"], b.map.lane_points["x"])
    # a second run without --overwrite or --resume refuses; --resume keeps the complete shards
    code, out, err = run_emp(["shape", tmp_path / "logs", "--out", tmp_path / "many", *opts, "--shards"], capsys)
    assert code != 0 and "already exists" in out + err
    before = {p.name: (p / "zarr.json").stat().st_mtime_ns for p in shards}
    code, out, err = run_emp(["shape", tmp_path / "logs", "--out", tmp_path / "many", *opts, "--shards",
                              "--resume"], capsys)
    assert code == 0, out + err
    assert {p.name: (p / "zarr.json").stat().st_mtime_ns for p in shards} == before
