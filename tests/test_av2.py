"""emp import av2 on the real sample: the store equals av2's own loaders, field by field; the test split,
workers, shards, resume after an interruption and every kind of bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest
from av2_fixtures import (
    SAMPLE_ID,
    SAMPLE_MAP,
    SAMPLE_PARQUET,
    copy_id,
    make_copies,
    nan_at,
    sample_table,
    with_column,
    write_scenario,
)
from typer.testing import CliRunner

from emp_adapters.argoverse.av2 import av2_attrs, convert_av2, find_av2_inputs, import_av2
from emp_adapters.argoverse.av2_map import read_av2_map
from emp_adapters.base import ImportReport
from emp_adapters.import_loop import run_import
from emp_data.datasets import register_dataset
from emp_data.errors import InputError
from emp_data.multistore import MultiStore
from emp_data.schema import LaneType, LinkKind, ObjectType, PolygonKind
from emp_data.storage import writer as store_module
from emp_data.store import open_store


@pytest.fixture(scope="module")
def sample_store(tmp_path_factory):
    if not SAMPLE_PARQUET.exists():
        pytest.skip(f"real AV2 sample not available at {SAMPLE_PARQUET.parent}")
    out = tmp_path_factory.mktemp("av2") / "sample.zarr"
    store, report = import_av2(SAMPLE_PARQUET.parents[1], out, log=lambda m: None)
    assert report.skipped == 0
    return store


@pytest.fixture(scope="module")
def av2_api():
    pytest.importorskip("av2")
    from av2.datasets.motion_forecasting import scenario_serialization as ss
    from av2.geometry.interpolate import compute_midpoint_line
    from av2.map.map_api import ArgoverseStaticMap

    return ss, ArgoverseStaticMap, compute_midpoint_line


def files_of(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# --- equality with av2's API ----------------------------------------------------------------------
def test_store_equals_av2_scenario_loader(sample_store, av2_api):
    ss, _, _ = av2_api
    scn = ss.load_argoverse_scenario_parquet(SAMPLE_PARQUET)
    scene = sample_store[0]
    assert len(sample_store) == 1
    assert scene.scene_id == scn.scenario_id == SAMPLE_ID
    assert scene.city == scn.city_name == "austin"
    assert scene.current_step == 49 and scene.has_future and scene.num_steps == 110 and scene.hz == 10.0
    # exact integer timestamps; av2 rebuilds the same values as float64
    assert scene.timestamps_ns.dtype == np.int64
    np.testing.assert_array_equal(scene.timestamps_ns.astype(np.float64), scn.timestamps_ns)
    assert np.all(np.diff(scene.timestamps_ns) == 100_000_000)

    assert list(scene.agents["track_id"]) == [t.track_id for t in scn.tracks]
    assert scene.agents["track_id"][scene.focal_agent] == scn.focal_track_id
    d = scene.dense()
    n_states = 0
    for i, track in enumerate(scn.tracks):
        assert scene.agents["object_type"][i] == ObjectType.parse(track.object_type.value)
        assert scene.agents["category"][i] == int(track.category.value)
        steps = np.array([s.timestep for s in track.object_states])
        pos = np.array([s.position for s in track.object_states])
        assert d["valid"][i].sum() == len(steps)  # no state invented, none lost
        assert d["valid"][i, steps].all()
        np.testing.assert_array_equal(d["x"][i, steps], pos[:, 0])
        np.testing.assert_array_equal(d["y"][i, steps], pos[:, 1])
        np.testing.assert_array_equal(
            d["heading"][i, steps], np.array([s.heading for s in track.object_states], np.float32)
        )
        vel = np.array([s.velocity for s in track.object_states], np.float32)
        np.testing.assert_array_equal(d["vx"][i, steps], vel[:, 0])
        np.testing.assert_array_equal(d["vy"][i, steps], vel[:, 1])
        observed = np.array([s.observed for s in track.object_states])
        np.testing.assert_array_equal(observed, steps <= scene.current_step)
        n_states += len(steps)
    assert n_states == 2434  # every row of the file


def test_store_equals_av2_map_api(sample_store, av2_api):
    _, ArgoverseStaticMap, compute_midpoint_line = av2_api
    m = ArgoverseStaticMap.from_json(SAMPLE_MAP)
    raw = json.loads(SAMPLE_MAP.read_text())
    md = sample_store[0].map
    lane_ids = list(md.lanes["lane_id"])
    assert lane_ids == [str(k) for k in m.vector_lane_segments]
    assert len(lane_ids) == 71
    known = set(lane_ids)
    dangling = 0
    for i, (lid, ls) in enumerate(m.vector_lane_segments.items()):
        assert md.lanes["lane_type"][i] == LaneType.parse(ls.lane_type.value)
        assert md.lanes["is_intersection"][i] == ls.is_intersection
        assert md.links_of(i, LinkKind.SUCCESSOR) == [str(s) for s in ls.successors]
        assert md.links_of(i, LinkKind.PREDECESSOR) == [str(p) for p in ls.predecessors]
        neighbours = {LinkKind.LEFT_NEIGHBOUR: ls.left_neighbor_id, LinkKind.RIGHT_NEIGHBOUR: ls.right_neighbor_id}
        for kind, nb in neighbours.items():
            assert md.links_of(i, kind) == ([] if nb is None else [str(nb)])
        refs = [*ls.successors, *ls.predecessors, *(n for n in neighbours.values() if n is not None)]
        dangling += sum(str(r) not in known for r in refs)
        # boundaries exactly as av2 holds them (z is float32 in the schema)
        for which, poly in (("left", ls.left_lane_boundary.xyz), ("right", ls.right_lane_boundary.xyz)):
            s, c = md.lanes[f"{which}_start"][i], md.lanes[f"{which}_count"][i]
            np.testing.assert_array_equal(md.lane_points["x"][s : s + c], poly[:, 0])
            np.testing.assert_array_equal(md.lane_points["y"][s : s + c], poly[:, 1])
            np.testing.assert_array_equal(md.lane_points["z"][s : s + c], poly[:, 2].astype(np.float32))
        # the JSON centerline, point for point
        center = np.array([[p["x"], p["y"]] for p in raw["lane_segments"][str(lid)]["centerline"]])
        np.testing.assert_array_equal(md.polyline(i, "centerline"), center)
        # av2's own centre line (boundary midpoint) recomputed from what the store holds
        left = np.column_stack([md.polyline(i, "left"), _z(md, i, "left")])
        right = np.column_stack([md.polyline(i, "right"), _z(md, i, "right")])
        mid, _ = compute_midpoint_line(left, right)
        np.testing.assert_allclose(mid, m.get_lane_segment_centerline(int(lid)), rtol=0, atol=1e-5)
    targets = md.lane_links["target"]
    assert (targets < 0).sum() == dangling == 17  # 8 successors + 9 predecessors point outside the crop
    ok = targets >= 0
    assert list(md.lanes["lane_id"][targets[ok]]) == list(md.lane_links["target_id"][ok])

    poly = md.polygons
    areas = [k for k in range(len(poly["kind"])) if poly["kind"][k] == PolygonKind.DRIVABLE_AREA]
    crossings = [k for k in range(len(poly["kind"])) if poly["kind"][k] == PolygonKind.PEDESTRIAN_CROSSING]
    assert [poly["polygon_id"][k] for k in areas] == [str(k) for k in m.vector_drivable_areas]
    assert [poly["polygon_id"][k] for k in crossings] == [str(k) for k in m.vector_pedestrian_crossings]
    expected = [a.xyz[:-1] for a in m.vector_drivable_areas.values()]  # av2 closes the ring
    expected += [c.polygon[:-1] for c in m.vector_pedestrian_crossings.values()]
    for k, ring in zip(areas + crossings, expected, strict=True):
        s, c = poly["point_start"][k], poly["point_count"][k]
        got = np.column_stack([md.polygon_points["x"][s : s + c], md.polygon_points["y"][s : s + c]])
        np.testing.assert_array_equal(got, ring[:, :2])
        np.testing.assert_array_equal(md.polygon_points["z"][s : s + c], ring[:, 2].astype(np.float32))


def _z(md, lane, which):
    s, c = md.lanes[f"{which}_start"][lane], md.lanes[f"{which}_count"][lane]
    return md.lane_points["z"][s : s + c].astype(np.float64)


def test_map_without_centerline_gets_av2_midpoint_line(tmp_path, av2_api, av2_sample_dir):
    _, ArgoverseStaticMap, _ = av2_api
    raw = json.loads(SAMPLE_MAP.read_text())
    for seg in raw["lane_segments"].values():
        del seg["centerline"]  # as in sensor-dataset maps
    path = tmp_path / f"log_map_archive_{SAMPLE_ID}.json"
    path.write_text(json.dumps(raw))
    md, stats = read_av2_map(path)
    assert stats.computed_centerlines == 71
    m = ArgoverseStaticMap.from_json(path)
    for i, lid in enumerate(md.lanes["lane_id"]):
        expected = m.get_lane_segment_centerline(int(lid))
        assert md.lanes["centerline_count"][i] == 10
        np.testing.assert_allclose(md.polyline(i, "centerline"), expected[:, :2], rtol=0, atol=1e-9)


# --- splits, workers, shards, resume ---------------------------------------------------------------
def test_test_split_imports_without_future(tmp_path, av2_api, av2_sample_dir):
    ss, _, _ = av2_api
    scn = ss.load_argoverse_scenario_parquet(SAMPLE_PARQUET)
    for track in scn.tracks:
        track.object_states = [s for s in track.object_states if s.observed]
    scn.tracks = [t for t in scn.tracks if t.object_states]
    scn.timestamps_ns = scn.timestamps_ns[:50]
    folder = tmp_path / "test" / SAMPLE_ID
    folder.mkdir(parents=True)
    ss.serialize_argoverse_scenario_parquet(folder / f"scenario_{SAMPLE_ID}.parquet", scn)
    shutil.copyfile(SAMPLE_MAP, folder / SAMPLE_MAP.name)

    store, report = import_av2(tmp_path / "test", tmp_path / "test.zarr", log=lambda m: None)
    scene = store[0]
    assert report.skipped == 0
    assert scene.split == "test" and not scene.has_future
    assert scene.num_steps == 50 and scene.current_step == 49
    assert store.attrs["future_steps"] == 0 and store.attrs["history_steps"] == 50
    d = scene.dense()
    assert d["valid"].sum() == 1130  # the observed rows of the real file
    assert scene.num_agents == len(scn.tracks)


def test_test_split_with_full_length_timestamps(tmp_path, av2_sample_dir):
    """Observed rows only, but num_timestamps still 110: no future either, all 110 timestamps kept."""
    t = sample_table()
    t = t.filter(pc.equal(t["observed"], True))
    write_scenario(tmp_path / "test", SAMPLE_ID, t)
    store, _ = import_av2(tmp_path / "test", tmp_path / "t.zarr", log=lambda m: None)
    scene = store[0]
    assert not scene.has_future and scene.num_steps == 110 and len(scene.timestamps_ns) == 110
    assert scene.dense()["valid"][:, 50:].sum() == 0


def test_workers_give_identical_bytes(tmp_path, av2_sample_dir):
    make_copies(tmp_path / "src" / "val", 24)
    s1, _ = import_av2(tmp_path / "src", tmp_path / "w1.zarr", workers=1, log=lambda m: None)
    s2, _ = import_av2(tmp_path / "src", tmp_path / "w2.zarr", workers=2, log=lambda m: None)
    assert len(s1) == len(s2) == 24
    assert [s1[i].scene_id for i in range(24)] == sorted(copy_id(k) for k in range(24))
    assert s1[0].split == "val"
    assert files_of(tmp_path / "w1.zarr") == files_of(tmp_path / "w2.zarr")


def test_shards_are_disjoint_and_read_as_the_whole(tmp_path, av2_sample_dir):
    make_copies(tmp_path / "src", 10)
    whole, _ = import_av2(tmp_path / "src", tmp_path / "all.zarr", log=lambda m: None)
    shards = []
    for k in (1, 2, 3):
        s, _ = import_av2(tmp_path / "src", tmp_path / f"s{k}.zarr", shard=f"{k}/3", log=lambda m: None)
        shards.append(s)
    ids = [[s[i].scene_id for i in range(len(s))] for s in shards]
    assert [len(x) for x in ids] == [3, 3, 4]
    assert sum(ids, []) == [whole[i].scene_id for i in range(len(whole))]  # disjoint, ordered, complete
    register_dataset("av2-sharded", [str(tmp_path / f"s{k}.zarr") for k in (1, 2, 3)])
    view = open_store("av2-sharded")  # the three shards, registered as one dataset, read as one
    assert isinstance(view, MultiStore) and len(view) == 10
    for i in (0, 4, 9):
        np.testing.assert_array_equal(view[i].dense()["x"], whole[i].dense()["x"])
    with pytest.raises(Exception, match="between 1 and N"):
        import_av2(tmp_path / "src", tmp_path / "bad.zarr", shard="0/3", log=lambda m: None)


def test_resume_after_interruption_finishes_without_duplicates(tmp_path, monkeypatch, av2_sample_dir):
    monkeypatch.setattr(store_module, "PART_SCENES", 4)  # small parts so a few scenes are durable
    make_copies(tmp_path / "src", 14)
    (tmp_path / "src" / copy_id(2) / f"scenario_{copy_id(2)}.parquet").write_bytes(b"not parquet")
    clean, clean_report = import_av2(tmp_path / "src", tmp_path / "clean.zarr", log=lambda m: None)
    assert len(clean) == 13 and clean_report.skipped == 1

    items = sorted(find_av2_inputs(tmp_path / "src"), key=lambda it: it.scene_id)
    calls = {"n": 0}

    def interrupted(item):
        calls["n"] += 1
        if calls["n"] == 12:
            raise KeyboardInterrupt  # Ctrl-C in the middle of the run
        return convert_av2(item)

    out = tmp_path / "resumed.zarr"
    with pytest.raises(KeyboardInterrupt):
        run_import(items, interrupted, out=out, attrs=av2_attrs(tmp_path / "src", items, None, ""),
                   report=ImportReport(), batch=1, log=lambda m: None)
    assert not out.exists()
    messages = []
    resumed, report = import_av2(tmp_path / "src", out, log=messages.append)
    assert any(m.startswith("resuming: 8 scenes already written, 9 of 14 inputs done") for m in messages)
    assert report.skipped == 1 and "unreadable parquet" in report.problems[0].reason
    assert files_of(out) == files_of(tmp_path / "clean.zarr")


# --- bad input -----------------------------------------------------------------------------------
@pytest.fixture
def bad_src(tmp_path, av2_sample_dir):
    src = tmp_path / "src"
    t = sample_table()
    good = make_copies(src, 2, start=100)
    write_scenario(src, "b1-missing-map", t, map_json=None)
    (src / "b2-unreadable").mkdir()
    (src / "b2-unreadable" / "scenario_b2-unreadable.parquet").write_bytes(b"PAR1 garbage")
    shutil.copyfile(SAMPLE_MAP, src / "b2-unreadable" / "log_map_archive_b2-unreadable.json")
    write_scenario(src, "b3-missing-column", t.drop(["heading"]))
    write_scenario(src, "b4-no-focal", with_column(t, "focal_track_id", ["999999"] * t.num_rows))
    backwards = [t["start_timestamp"][0].as_py() - 1e9] * t.num_rows  # ends before it starts
    write_scenario(src, "b5-timestamps", with_column(t, "end_timestamp", backwards))
    write_scenario(src, "b6-nan", nan_at(t, "position_x", 7))
    return src, good


EXPECTED_REASONS = {
    "b1-missing-map": "missing map file",
    "b2-unreadable": "unreadable parquet",
    "b3-missing-column": "missing column 'heading'",
    "b4-no-focal": "no focal agent",
    "b5-timestamps": "non-monotonic timestamps",
    "b6-nan": "row 7 (track 138902, timestep 7): NaN",
}


def test_bad_inputs_are_reported_and_the_rest_imports(bad_src, tmp_path):
    src, good = bad_src
    store, report = import_av2(src, tmp_path / "out.zarr", log=lambda m: None)
    assert [store[i].scene_id for i in range(len(store))] == good
    reasons = {p.scene_id: p.reason for p in report.problems}
    assert set(reasons) == set(EXPECTED_REASONS)
    for sid, text in EXPECTED_REASONS.items():
        assert text in reasons[sid], (sid, reasons[sid])
    status = (tmp_path / "out.zarr.status.csv").read_text().splitlines()
    assert status[0] == "scene_id,file,reason" and len(status) == 1 + len(EXPECTED_REASONS)
    assert any("b1-missing-map" in row and "scenario_b1-missing-map.parquet" in row for row in status)


def test_strict_stops_at_the_first_problem_with_its_message(bad_src, tmp_path):
    src, _ = bad_src
    with pytest.raises(InputError) as err:
        import_av2(src, tmp_path / "strict.zarr", strict=True, log=lambda m: None)
    msg = str(err.value)
    assert "scene b1-missing-map: missing map file" in msg  # b1 sorts first
    assert not (tmp_path / "strict.zarr").exists()


def test_cli_import_summary_and_strict_exit(bad_src, tmp_path):
    from emp_cli.app import app

    src, _ = bad_src
    runner = CliRunner()
    res = runner.invoke(app, ["import", "av2", str(src), "--out", str(tmp_path / "cli.zarr"), "-j", "2"])
    assert res.exit_code == 0, res.output
    assert "2 scenes written, 6 skipped" in res.output
    assert "cli.zarr.status.csv" in res.output
    assert open_store(tmp_path / "cli.zarr")[0].scene_id == copy_id(100)
    help_text = runner.invoke(app, ["import", "av2", "--help"]).output
    assert "Example: emp import av2" in help_text


def test_timestamps_stay_exact_when_stored_as_integers(tmp_path, av2_sample_dir):
    t = sample_table()
    start = 315986559459579123  # not representable as float64
    t = with_column(t, "start_timestamp", [float(start)] * t.num_rows)
    t = t.set_column(t.column_names.index("start_timestamp"), "start_timestamp",
                     pa.array([start] * t.num_rows, pa.int64()))
    t = t.set_column(t.column_names.index("end_timestamp"), "end_timestamp",
                     pa.array([start + 109 * 100_000_000] * t.num_rows, pa.int64()))
    write_scenario(tmp_path / "src", "ints", t)
    store, _ = import_av2(tmp_path / "src", tmp_path / "o.zarr", log=lambda m: None)
    np.testing.assert_array_equal(store[0].timestamps_ns, start + np.arange(110) * 100_000_000)


def test_import_av2_json_summary(av2_sample_dir, tmp_path):
    from emp_cli.app import app

    res = CliRunner().invoke(app, ["import", "av2", str(av2_sample_dir.parent), "--out", str(tmp_path / "j"), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["scenes_written"] == 1 and summary["skipped"] == 0 and summary["problems"] == []
    assert summary["counters"]["lanes"] == open_store(tmp_path / "j").num_rows("lanes")
