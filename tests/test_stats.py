"""emp stats: every number equals the same number computed independently with polars on the store."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pytest
from conftest import make_scene, store_attrs
from test_window import run_emp

from emp_data.scene import MapData
from emp_data.schema import LaneType, ObjectType, TrackCategory
from emp_data.stats import PERCENTILES, STATIONARY_M, TURN_DEG, store_stats
from emp_data.store import StoreWriter, open_store


def _scenes():
    out = []
    shared = make_scene(100).map  # two scenes of one log share a map object: stored once
    for i in range(14):
        kw = {"map": shared} if i in (3, 4) else {}
        if i == 5:
            kw = {"map": MapData()}  # a scene without a map
        s = make_scene(i, n_agents=8 + i, n_steps=20 + 2 * i, **kw)
        s.split = ("train", "val", "test")[i % 3]
        s.city = ("PIT", "MIA", "")[i % 2]
        if i == 6:  # a stationary focal agent
            s.states["x"][: s.agents["step_count"][0]] = s.states["x"][0]
            s.states["y"][: s.agents["step_count"][0]] = s.states["y"][0]
        out.append(s)
    return out


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("stats") / "s"
    with StoreWriter(path, store_attrs()) as w:
        w.append(_scenes())
    return open_store(path)


def _frames(store):
    scenes = store.polars("scenes").with_row_index("scene")
    agents = store.polars("agents").with_columns(
        scene=pl.Series(np.repeat(np.arange(len(store)), store.scene_table["agent_count"]), dtype=pl.UInt32)
    )
    agents = agents.join(scenes.select("scene", "hz"), on="scene").with_columns(
        duration=pl.col("valid_steps") / pl.col("hz").cast(pl.Float64)
    )
    return scenes, agents


def test_scene_split_city_log_numbers_equal_polars(store):
    st = store_stats(store)
    scenes, _ = _frames(store)
    dur = scenes["num_steps"] / scenes["hz"].cast(pl.Float64)
    assert st["scenes"]["count"] == scenes.height == 14
    assert st["scenes"]["duration_s"]["total"] == pytest.approx(dur.sum())
    assert st["scenes"]["duration_s"]["p50"] == pytest.approx(dur.quantile(0.5, "linear"))
    assert st["splits"] == dict(scenes.group_by("split").len().iter_rows())
    assert st["cities"] == dict(scenes.group_by("city").len().iter_rows())
    per_log = scenes.group_by("log_id").len().sort(["len", "log_id"], descending=[True, False])
    assert st["logs"]["count"] == per_log.height
    assert st["logs"]["top"][0] == {"log_id": per_log["log_id"][0], "scenes": per_log["len"][0]}
    assert st["logs"]["scenes_per_log"]["p50"] == pytest.approx(per_log["len"].quantile(0.5, "linear"))


def test_agent_and_track_numbers_equal_polars(store):
    st = store_stats(store)
    _, agents = _frames(store)
    assert st["agents"]["count"] == agents.height
    assert st["agents"]["states"] == store.num_rows("states")
    by_type = {ObjectType(t).name.lower(): n for t, n in agents.group_by("object_type").len().iter_rows()}
    by_cat = {TrackCategory(c).name.lower(): n for c, n in agents.group_by("category").len().iter_rows()}
    assert st["agents"]["per_type"] == by_type and st["agents"]["per_category"] == by_cat
    assert st["agents"]["per_scene"]["mean"] == pytest.approx(float(np.mean(store.scene_table["agent_count"])))
    seen = agents.filter(pl.col("valid_steps") > 0)
    assert set(st["tracks"]) == {ObjectType(t).name.lower() for t in seen["object_type"].unique()}
    for (t,), group in seen.group_by(["object_type"]):
        tr = st["tracks"][ObjectType(t).name.lower()]
        assert tr["count"] == group.height
        for key, col in (("duration_s", "duration"), ("path_length_m", "path_length"),
                         ("mean_speed_mps", "mean_speed"), ("max_speed_mps", "max_speed")):
            for p in PERCENTILES:
                expect = group[col].cast(pl.Float64).quantile(p / 100, "linear")
                assert tr[key][f"p{p}"] == pytest.approx(expect, rel=1e-6, abs=1e-6), (t, key, p)


def test_lane_map_and_focal_motion_numbers_equal_polars(store):
    st = store_stats(store)
    scenes, agents = _frames(store)
    lanes = store.polars("lanes")
    assert st["lanes"]["count"] == lanes.height
    per_type = {LaneType(t).name.lower(): n for t, n in lanes.group_by("lane_type").len().iter_rows()}
    assert st["lanes"]["per_type"] == per_type
    assert st["lanes"]["intersection_fraction"] == pytest.approx(lanes["is_intersection"].mean())
    with_map = scenes.filter(pl.col("lane_count") > 0)
    assert st["map"]["scenes_with_map"] == with_map.height == 13
    assert st["map"]["distinct_maps"] == with_map["lane_start"].n_unique() == 12  # scenes 3 and 4 share one
    assert st["map"]["lanes_per_scene"]["p95"] == pytest.approx(scenes["lane_count"].quantile(0.95, "linear"))

    # focal motion: first and last state of each focal agent, with polars
    states = store.polars("states").with_row_index("row")
    focal = scenes.select(row=pl.col("agent_start") + pl.col("focal_agent"))
    fa = agents.with_row_index("row").join(focal, on="row").select(
        first=pl.col("state_start"), last=pl.col("state_start") + pl.col("step_count") - 1
    )
    a = fa.join(states, left_on="first", right_on="row").join(states, left_on="last", right_on="row", suffix="_l")
    moved = ((a["x_l"] - a["x"]) ** 2 + (a["y_l"] - a["y"]) ** 2).sqrt()
    dh = np.abs(np.angle(np.exp(1j * (a["heading_l"].cast(pl.Float64) - a["heading"].cast(pl.Float64)).to_numpy())))
    stationary = (moved < STATIONARY_M).to_numpy()
    turning = ~stationary & (dh >= np.deg2rad(TURN_DEG))
    fm = st["focal_motion"]
    assert fm["scenes_with_focal"] == 14
    assert (fm["stationary"], fm["turning"], fm["straight"]) == (
        int(stationary.sum()), int(turning.sum()), int((~stationary & ~turning).sum())
    )
    assert fm["stationary"] >= 1 and fm["straight"] + fm["turning"] >= 1


def test_cli_json_is_the_stable_document_and_stores_sit_side_by_side(store, tmp_path, capsys):
    other = tmp_path / "other"
    with StoreWriter(other, store_attrs(hz=10.0)) as w:
        w.append([make_scene(50 + i) for i in range(3)])
    code, out, err = run_emp(["stats", store.path, other, "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert list(doc) == ["format", "version", "percentiles", "stores"]
    assert (doc["format"], doc["version"], doc["percentiles"]) == ("emp-stats", 1, list(PERCENTILES))
    assert [s["label"] for s in doc["stores"]] == [str(store.path), str(other)]
    assert list(doc["stores"][0]) == [
        "label", "path", "content_hash", "frame", "hz", "history_steps", "future_steps", "size_bytes",
        "scenes", "splits", "cities", "logs", "agents", "tracks", "lanes", "focal_motion", "map",
    ]
    assert doc["stores"][1]["scenes"]["count"] == 3
    assert json.loads(json.dumps(store_stats(store, str(store.path)))) == doc["stores"][0]
    code, out, _ = run_emp(["stats", store.path, other], capsys)
    assert code == 0
    for title in ("overview", "agents per type", "tracks per type", "focal motion", "map coverage"):
        assert title in out
    assert "other" in out
