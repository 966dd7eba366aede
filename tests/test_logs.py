"""emp import logs end to end: one generated fleet log with known motion, written in four file formats and
unit conventions, imports to the same scenes, equal to the known motion; duplicates, unsorted rows,
lat/lon, maps, --check, workers and the store's attributes."""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl
import pytest
from logs_synth import (
    fleet_log,
    shuffled,
    truth_at_grid,
    write_csv_s_rad,
    write_ipc_ns_vxvy,
    write_ndjson_datetime_mph,
    write_parquet_ms_compass_kmh,
)
from typer.testing import CliRunner

from emp_adapters.logs.geo import Projection
from emp_adapters.logs.importer import import_logs
from emp_cli.app import app
from emp_data.errors import InputError
from emp_data.schema import LinkKind, ObjectType
from emp_data.store import open_store
from emp_data.validate import validate_store

LABEL_TYPE = {
    "car": ObjectType.VEHICLE,
    "lorry": ObjectType.TRUCK,
    "cyclist": ObjectType.CYCLIST,
    "walker": ObjectType.PEDESTRIAN,
    "tram": ObjectType.UNKNOWN,
}


@pytest.fixture(scope="module")
def log_df() -> pl.DataFrame:
    return fleet_log(seed=3)


def _scenes(path):
    store = open_store(path)
    return sorted(store.scenes(range(len(store))), key=lambda s: s.scene_id), store


def _assert_same_scenes(a, b, atol_xy=1e-6, atol_f32=2e-5):
    assert [s.scene_id for s in a] == [s.scene_id for s in b]
    for sa, sb in zip(a, b, strict=True):
        assert sa.num_steps == sb.num_steps
        np.testing.assert_array_equal(sa.timestamps_ns, sb.timestamps_ns)
        for col in ("track_id", "object_type", "first_step", "step_count", "state_start", "valid_steps"):
            np.testing.assert_array_equal(sa.agents[col], sb.agents[col], err_msg=col)
        np.testing.assert_array_equal(sa.states["valid"], sb.states["valid"])
        for col in ("x", "y"):
            np.testing.assert_allclose(sa.states[col], sb.states[col], atol=atol_xy, rtol=0, err_msg=col)
        for col in ("vx", "vy"):
            np.testing.assert_allclose(sa.states[col], sb.states[col], atol=atol_f32, rtol=0, err_msg=col)
        dh = np.angle(np.exp(1j * (sa.states["heading"].astype(float) - sb.states["heading"])))
        assert np.abs(dh).max() <= atol_f32
        np.testing.assert_allclose(sa.agents["length"], sb.agents["length"], rtol=1e-6)


def _states_frame(scene) -> pl.DataFrame:
    d = scene.dense()
    a, t = np.nonzero(d["valid"])
    return pl.DataFrame(
        {
            "track": scene.agents["track_id"][a].astype(str),
            "t_ms": scene.timestamps_ns[t] // 1_000_000,
            "sx": d["x"][a, t],
            "sy": d["y"][a, t],
            "sh": d["heading"][a, t].astype(np.float64),
            "svx": d["vx"][a, t].astype(np.float64),
            "svy": d["vy"][a, t].astype(np.float64),
        }
    )


def test_four_formats_and_unit_conventions_import_to_identical_scenes(tmp_path, log_df):
    sources = {}
    (tmp_path / "csv").mkdir()
    sources["parquet"] = (
        tmp_path / "log.parquet",
        write_parquet_ms_compass_kmh(shuffled(log_df), tmp_path / "log.parquet"),
    )
    sources["csv"] = (tmp_path / "csv", write_csv_s_rad(log_df, tmp_path / "csv"))
    sources["ipc"] = (tmp_path / "log.arrow", write_ipc_ns_vxvy(log_df, tmp_path / "log.arrow"))
    sources["ndjson"] = (tmp_path / "log.ndjson", write_ndjson_datetime_mph(log_df, tmp_path / "log.ndjson"))
    results = {}
    for name, (tracks, mapping) in sources.items():
        store, report = import_logs(str(tracks), mapping, tmp_path / f"{name}.emp")
        assert report.scenes_written == 3 and not report.problems, (name, report.problems)
        results[name] = _scenes(tmp_path / f"{name}.emp")[0]
        assert validate_store(tmp_path / f"{name}.emp").ok
    for name in ("csv", "ipc", "ndjson"):
        _assert_same_scenes(results["parquet"], results[name])

    # and the scenes are the known motion: every 10 Hz step is an input row on a round time
    truth = truth_at_grid(log_df)
    for scene in results["parquet"]:
        got = _states_frame(scene)
        want = truth.filter(pl.col("log") == scene.scene_id)
        joined = want.join(got, on=["track", "t_ms"], how="full", coalesce=True)
        assert joined.height == want.height == got.height  # every true state, no invented one
        assert np.abs(joined["sx"] - joined["x"]).max() < 1e-9
        assert np.abs(joined["sy"] - joined["y"]).max() < 1e-9
        assert np.abs(joined["svx"] - joined["vx"]).max() < 1e-4
        assert np.abs(joined["svy"] - joined["vy"]).max() < 1e-4
        dh = np.angle(np.exp(1j * (joined["sh"].to_numpy() - joined["heading"].to_numpy())))
        assert np.abs(dh).max() < 1e-5
        labels = want.group_by("track").agg(pl.col("label").first()).sort("track")
        np.testing.assert_array_equal(scene.agents["track_id"].astype(str), labels["track"].to_numpy())
        np.testing.assert_array_equal(scene.agents["object_type"], [int(LABEL_TYPE[v]) for v in labels["label"]])
        assert scene.current_step == -1 and scene.focal_agent == -1 and scene.map.num_lanes == 0


def test_store_attributes_and_report_counts(tmp_path, log_df):
    mapping = write_parquet_ms_compass_kmh(shuffled(log_df), tmp_path / "log.parquet")
    store, report = import_logs(str(tmp_path / "log.parquet"), mapping, tmp_path / "s.emp")
    attrs = store.attrs
    assert attrs["frame"] == "global" and attrs["hz"] == 10.0 and attrs["source"] == "logs"
    assert attrs["history_steps"] is None and attrs["future_steps"] is None and attrs["projection"] is None
    assert attrs["lineage"]["config"]["mapping"]["tracks"]["timestamp"]["unit"] == "ms"
    assert report.counters["input rows"] == log_df.height
    trams = log_df.filter(pl.col("label") == "tram").height
    assert report.counters["rows with unmapped type label 'tram' -> unknown"] == trams > 0
    assert report.counters["rows out of time order (sorted)"] > 0  # the file was shuffled
    # the generated holes (1.2 s > max_gap) leave invalid steps inside tracks, counted
    assert report.counters["steps invalid inside a track (gaps, jumps)"] > 0
    scenes, _ = _scenes(tmp_path / "s.emp")
    assert (
        sum(int((~s.states["valid"]).sum()) for s in scenes)
        == report.counters["steps invalid inside a track (gaps, jumps)"]
    )


def test_duplicates_and_unsorted_rows_are_counted_and_do_not_change_the_scenes(tmp_path, log_df):
    clean = write_parquet_ms_compass_kmh(log_df, tmp_path / "clean.parquet")
    import_logs(str(tmp_path / "clean.parquet"), clean, tmp_path / "clean.emp")
    dup_rows = log_df.sample(n=200, seed=5)
    messy = shuffled(pl.concat([log_df, dup_rows]), seed=9)
    (tmp_path / "m").mkdir()
    mapping = write_parquet_ms_compass_kmh(messy, tmp_path / "m" / "messy.parquet")
    _, report = import_logs(str(tmp_path / "m" / "messy.parquet"), mapping, tmp_path / "messy.emp")
    assert report.counters["duplicate timestamps dropped (first row kept)"] == 200
    assert report.counters.get("duplicate timestamps with different positions", 0) == 0
    assert report.counters["rows out of time order (sorted)"] > 1000
    _assert_same_scenes(_scenes(tmp_path / "clean.emp")[0], _scenes(tmp_path / "messy.emp")[0], 0, 0)


def test_lat_lon_round_trip_through_the_stored_projection(tmp_path, log_df):
    # the metric truth, placed near Vienna through a known projection, then given to the importer as lat/lon
    place = Projection.local(48.2082, 16.3738)
    lat, lon = place.to_latlon(log_df["x"].to_numpy(), log_df["y"].to_numpy())
    geo = log_df.with_columns(pl.Series("lat", lat), pl.Series("lon", lon)).drop("x", "y")
    geo.write_parquet(tmp_path / "geo.parquet")
    (tmp_path / "geo.toml").write_text(
        """
[tracks]
log_id = "log"
timestamp = { column = "t_ms", unit = "ms" }
track_id = "track"
lat = "lat"
lon = "lon"
heading = "heading"
speed = "speed"
"""
    )
    store, _ = import_logs(str(tmp_path / "geo.parquet"), tmp_path / "geo.toml", tmp_path / "geo.emp")
    proj = store.attrs["projection"]
    assert proj["source_crs"] == "EPSG:4326" and "+proj=tmerc" in proj["crs"]
    assert abs(proj["origin_lat"] - 48.2082) < 0.01 and abs(proj["origin_lon"] - 16.3738) < 0.01
    back = Projection(proj["crs"])
    truth = truth_at_grid(geo)
    for scene in _scenes(tmp_path / "geo.emp")[0]:
        got = _states_frame(scene)
        glat, glon = back.to_latlon(got["sx"].to_numpy(), got["sy"].to_numpy())
        got = got.with_columns(pl.Series("glat", glat), pl.Series("glon", glon))
        j = truth.filter(pl.col("log") == scene.scene_id).join(got, on=["track", "t_ms"])
        assert j.height == got.height > 0
        assert np.abs(j["glat"] - j["lat"]).max() < 1e-9 and np.abs(j["glon"] - j["lon"]).max() < 1e-9
        # distances survive: the local frame is metric (scale 1 at its origin)
        d_true = np.hypot(np.diff(log_df["x"].to_numpy()[:50]), np.diff(log_df["y"].to_numpy()[:50]))
        x2, y2 = back.to_xy(lat[:50], lon[:50])
        np.testing.assert_allclose(np.hypot(np.diff(x2), np.diff(y2)), d_true, rtol=1e-4)


def test_compass_heading_conversion(tmp_path):
    # one object heading north-east by compass (45 deg), one due east (90), one south (180), one west (270)
    t = np.arange(10) * 100
    rows = []
    for k, (compass, dx, dy) in enumerate([(45, 1, 1), (90, 1, 0), (180, 0, -1), (270, -1, 0)]):
        rows.append(
            pl.DataFrame(
                {"t": T(t), "id": f"o{k}", "x": dx * t / 100.0, "y": dy * t / 100.0, "yaw": float(compass), "v": 36.0}
            )
        )
    pl.concat(rows).write_csv(tmp_path / "c.csv")
    (tmp_path / "c.toml").write_text(
        '[tracks]\ntimestamp = { column = "t", unit = "ms" }\ntrack_id = "id"\nx = "x"\ny = "y"\n'
        'heading = { column = "yaw", unit = "deg", convention = "compass" }\nspeed = { column = "v", unit = "km/h" }\n'
    )
    store, _ = import_logs(str(tmp_path / "c.csv"), tmp_path / "c.toml", tmp_path / "c.emp")
    scene = store[0]
    d = scene.dense()
    want = np.array([math.pi / 4, 0.0, -math.pi / 2, math.pi])  # ENU: NE, E, S, W
    np.testing.assert_allclose(np.angle(np.exp(1j * (d["heading"][:, 0] - want))), 0, atol=1e-6)
    assert np.all(np.abs(d["heading"]) <= math.pi)
    # speed 36 km/h = 10 m/s along the converted heading
    np.testing.assert_allclose(d["vx"][:, 0], [10 / math.sqrt(2), 10, 0, -10], atol=1e-5)
    np.testing.assert_allclose(d["vy"][:, 0], [10 / math.sqrt(2), 0, -10, 0], atol=1e-5)


def T(ms: np.ndarray) -> np.ndarray:  # noqa: N802 - a time column
    return 1_700_000_000_000 + ms


def _lanes_geojson(path, geometry_type="LineString"):
    def feat(i, coords, nxt, prev, kind, junction, nb):
        geom = {
            "type": geometry_type,
            "coordinates": coords if geometry_type == "LineString" else [coords + [coords[0]]],
        }
        props = {"id": f"L{i}", "next": nxt, "prev": prev, "kind": kind, "in_junction": junction, "nb": nb}
        return {"type": "Feature", "geometry": geom, "properties": props}

    feats = [
        feat(0, [[0, 0], [50, 0], [100, 0]], ["L1"], [], "road", False, ["L2"]),
        feat(1, [[100, 0], [120, 5, 1.5]], [], ["L0"], "road", True, []),
        feat(2, [[0, 3.5], [100, 3.5]], "L9", None, "cycleway", False, ["L0"]),  # L9: dangling
        feat(3, [[0, -3.5], [100, -3.5]], [], [], "footway", False, ["L0"]),  # unmapped type
    ]
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return path


MAP_SECTION = """
[map]
format = "geojson"
lane_id = "id"
successors = "next"
predecessors = "prev"
neighbours = "nb"
is_intersection = "in_junction"
lane_type = { property = "kind", values = { road = "vehicle", cycleway = "bike" } }
"""


def test_geojson_lanes_are_stored_once_with_links_types_and_sides(tmp_path, log_df):
    mapping = write_parquet_ms_compass_kmh(log_df, tmp_path / "log.parquet")
    mapping.write_text(mapping.read_text() + MAP_SECTION)
    lanes = _lanes_geojson(tmp_path / "lanes.geojson")
    store, report = import_logs(str(tmp_path / "log.parquet"), mapping, tmp_path / "m.emp", map_path=lanes)
    assert validate_store(tmp_path / "m.emp").ok
    scenes, _ = _scenes(tmp_path / "m.emp")
    assert len(scenes) == 3
    assert len(store.column("lanes", "lane_id")) == 4  # one copy for all scenes of the shared map
    m = scenes[1].map
    assert list(m.lanes["lane_id"]) == ["L0", "L1", "L2", "L3"]
    assert m.lanes["lane_type"].tolist() == [0, 0, 1, 4]  # vehicle, vehicle, bike, unknown
    assert m.lanes["is_intersection"].tolist() == [False, True, False, False]
    assert m.links_of(0, LinkKind.SUCCESSOR) == ["L1"] and m.links_of(1, LinkKind.PREDECESSOR) == ["L0"]
    assert m.links_of(2, LinkKind.SUCCESSOR) == ["L9"]  # kept, dangling
    # side-less neighbours sorted by geometry: L2 lies left of L0 (north of an eastbound lane)
    assert m.links_of(0, LinkKind.LEFT_NEIGHBOUR) == ["L2"] and m.links_of(2, LinkKind.RIGHT_NEIGHBOUR) == ["L0"]
    assert m.links_of(3, LinkKind.LEFT_NEIGHBOUR) == ["L0"]
    np.testing.assert_allclose(m.polyline(1), [[100, 0], [120, 5]])
    assert report.counters["lane links to ids not in the map (kept, target -1)"] == 1
    assert report.counters["lanes with unmapped type 'footway' -> unknown"] == 1


def test_check_prints_what_each_column_becomes(tmp_path, log_df):
    mapping = write_parquet_ms_compass_kmh(log_df, tmp_path / "log.parquet")
    res = CliRunner().invoke(
        app,
        ["import", "logs", "--tracks", str(tmp_path / "log.parquet"), "--mapping", str(mapping), "--check"],
        env={"COLUMNS": "200"},
    )
    assert res.exit_code == 0, res.output
    first = log_df.head(1)
    out = res.output
    for text in ("timestamp", "ms -> ns", "deg, compass -> rad", "km/h -> m/s", "obj_id", "value table"):
        assert text in out, text
    assert f"{first['t_ms'][0] * 1_000_000}" in out  # the converted timestamp of row 0
    assert f"{first['speed'][0]:.6g}" in out  # km/h back to m/s
    assert not (tmp_path / "out").exists()


def test_cli_import_writes_store_and_status_table(tmp_path, log_df):
    mapping = write_parquet_ms_compass_kmh(log_df, tmp_path / "log.parquet")
    out = tmp_path / "cli.emp"
    res = CliRunner().invoke(
        app, ["import", "logs", "--tracks", str(tmp_path / "log.parquet"), "--mapping", str(mapping), "--out", str(out)]
    )
    assert res.exit_code == 0, res.output
    assert "3 scenes written" in res.output and "input rows" in res.output
    assert len(open_store(out)) == 3
    assert (tmp_path / "cli.emp.status.csv").exists()


def test_two_workers_write_the_same_store_as_one(tmp_path, log_df):
    # logs contiguous in the file: one unit of work per log, so the worker pool gets three
    mapping = write_parquet_ms_compass_kmh(log_df, tmp_path / "log.parquet")
    s1, _ = import_logs(str(tmp_path / "log.parquet"), mapping, tmp_path / "w1.emp", workers=1)
    s2, _ = import_logs(str(tmp_path / "log.parquet"), mapping, tmp_path / "w2.emp", workers=2)
    assert s1.attrs["lineage"]["content_hash"] == s2.attrs["lineage"]["content_hash"]


def test_interrupted_import_resumes_without_duplicates(tmp_path, monkeypatch):
    import emp_data.storage.writer as store_module

    monkeypatch.setattr(store_module, "PART_SCENES", 2)  # a durable part every 2 logs, as with 512 big ones
    df = fleet_log(seed=5, n_logs=7, n_tracks=3, duration_s=4.0)
    bad_log = df["log"].unique(maintain_order=True)[5]
    first_bad = df.with_row_index().filter(pl.col("log") == bad_log)["index"][3]
    df = df.with_columns(
        pl.when(pl.int_range(pl.len()) == first_bad).then(float("nan")).otherwise(pl.col("x")).alias("x")
    )
    mapping = write_parquet_ms_compass_kmh(df, tmp_path / "log.parquet")
    tracks = str(tmp_path / "log.parquet")
    full, full_report = import_logs(tracks, mapping, tmp_path / "full.emp")

    out = tmp_path / "r.emp"
    with pytest.raises(InputError, match=rf"row {first_bad}"):
        import_logs(tracks, mapping, out, strict=True)  # fatal at log 5: logs 0-3 are durable, log 4 buffered
    assert not out.exists() and (tmp_path / ".r.emp.partial").exists()
    notes: list[str] = []
    store, report = import_logs(tracks, mapping, out, log=notes.append)
    assert notes == ["resuming: 4 scenes already written, 4 of 7 logs done"]
    assert store.attrs["lineage"]["content_hash"] == full.attrs["lineage"]["content_hash"]
    assert [(p.scene_id, p.reason) for p in report.problems] == [(p.scene_id, p.reason) for p in full_report.problems]
    assert report.counters == full_report.counters and report.scenes_written == 7


def test_cli_import_json_summary_is_one_object_on_stdout(tmp_path, log_df):
    mapping = write_parquet_ms_compass_kmh(log_df, tmp_path / "log.parquet")
    out = tmp_path / "j.emp"
    res = CliRunner().invoke(app, ["import", "logs", "--tracks", str(tmp_path / "log.parquet"), "--mapping",
                                   str(mapping), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)  # stdout holds the JSON alone: progress and notes go to stderr
    assert summary["scenes_written"] == len(open_store(out)) == 3
    assert summary["store"] == str(out) and summary["bytes_on_disk"] > 0
    assert summary["counters"]["input rows"] == log_df.height
