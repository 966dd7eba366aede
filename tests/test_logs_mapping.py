"""The mapping file's forms and options: the issue's example, shorthands, datetime formats, projections,
lon/lat maps, and a log split over several files."""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl
import pytest
import tomllib
from logs_synth import fleet_log, write_parquet_ms_compass_kmh

from emp_adapters.logs.geo import Projection
from emp_adapters.logs.importer import import_logs
from emp_adapters.logs.mapping import parse_mapping
from emp_data.errors import ConfigError

ISSUE_EXAMPLE = """
[tracks]
log_id      = "trip"
timestamp   = { column = "t", unit = "ms" }
track_id    = "obj_id"
x           = "px"
y           = "py"
heading     = { column = "yaw", unit = "deg", convention = "compass" }
speed       = { column = "v", unit = "km/h" }
@OBJECT_TYPE@

[map]
format          = "geojson"
lane_id         = "id"
successors      = "next"
predecessors    = "prev"
is_intersection = "in_junction"
lane_type       = { property = "kind", values = { road = "vehicle", cycleway = "bike" } }

[resample]
hz      = 10
max_gap = 0.5   # seconds
""".replace(
    "@OBJECT_TYPE@",  # the issue's line, longer than this file's line limit
    'object_type = { column = "class", values = { car = "vehicle", lorry = "vehicle", '
    'cyclist = "cyclist", walker = "pedestrian" } }',
)


def test_the_issue_example_parses_to_what_it_says():
    m = parse_mapping(tomllib.loads(ISSUE_EXAMPLE), "example.toml")
    t = m.tracks
    assert (t.log_id, t.track_id, t.x.column, t.y.column) == ("trip", "obj_id", "px", "py")
    assert (t.timestamp.column, t.timestamp.unit) == ("t", "ms")
    assert (t.heading.unit, t.heading.convention) == ("deg", "compass")
    assert t.speed.scale == pytest.approx(1 / 3.6)
    assert t.object_type.values == {"car": "vehicle", "lorry": "vehicle", "cyclist": "cyclist", "walker": "pedestrian"}
    assert m.map.lane_type.column == "kind" and m.map.lane_type.values["cycleway"] == "bike"
    assert (m.resample.hz, m.resample.max_gap) == (10.0, 0.5)
    assert m.to_dict()["tracks"]["heading"]["convention"] == "compass"  # lineage config is plain data


def test_shorthands_take_the_default_units():
    m = parse_mapping(
        {"tracks": {"timestamp": "t", "track_id": "id", "x": "a", "y": "b", "heading": "h", "speed": "v"}}
    )
    assert m.tracks.timestamp.unit == "s" and m.tracks.x.unit == "m"
    assert (m.tracks.heading.unit, m.tracks.heading.convention) == ("rad", "enu") and m.tracks.speed.unit == "m/s"


@pytest.mark.parametrize(
    "tracks, message",
    [
        ({"x": "a", "y": "b", "lat": "la", "lon": "lo"}, r"either x/y \(metres\) or lat/lon"),
        ({"x": "a", "y": "b", "speed": "s", "vx": "u", "vy": "w"}, "either speed or vx/vy"),
        ({"x": "a", "y": "b", "vx": "u"}, "vx and vy must both be given"),
        ({"lat": "la"}, "lat and lon must both be given"),
        ({}, "positions are required"),
    ],
)
def test_inconsistent_position_and_speed_fields(tracks, message):
    with pytest.raises(ConfigError, match=message):
        parse_mapping({"tracks": {"timestamp": "t", "track_id": "id", **tracks}}, "m.toml")


def test_projection_needs_lat_lon_and_a_metric_crs():
    base = {"timestamp": "t", "track_id": "id", "x": "a", "y": "b"}
    with pytest.raises(ConfigError, match=r"\[projection\] only applies to lat/lon"):
        parse_mapping({"tracks": base, "projection": {"origin": [48.0, 16.0]}}, "m.toml")
    with pytest.raises(ConfigError, match=r"origin.*outside the globe"):
        parse_mapping({"tracks": {**base}, "projection": {"origin": [148.0, 16.0]}}, "m.toml")


def test_datetime_strings_with_a_format(tmp_path):
    t = np.arange(20) * 100
    df = pl.DataFrame({"when": [f"14/11/2023 22:13:{20 + k // 10:02d}.{k % 10}00" for k in range(20)], "id": "a",
                       "x": t / 1000.0, "y": 0.0})  # fmt: skip
    df.write_csv(tmp_path / "d.csv")
    (tmp_path / "d.toml").write_text(
        '[tracks]\ntimestamp = { column = "when", unit = "datetime", format = "%d/%m/%Y %H:%M:%S%.f" }\n'
        'track_id = "id"\nx = "x"\ny = "y"\n'
    )
    store, report = import_logs(str(tmp_path / "d.csv"), tmp_path / "d.toml", tmp_path / "d.emp")
    assert not report.problems
    s = store[0]
    assert s.num_steps == 20 and s.timestamps_ns[0] == 1_700_000_000_000_000_000  # 2023-11-14 22:13:20 UTC
    np.testing.assert_allclose(s.dense()["vx"][0], 1.0, atol=1e-6)  # derived from positions


def test_lat_lon_tracks_with_a_lon_lat_map_and_a_utm_crs(tmp_path):
    utm = Projection("EPSG:32633")  # UTM zone 33N (Vienna)
    x0, y0 = utm.to_xy(np.array([48.2]), np.array([16.37]))
    t = np.arange(30) * 100
    xs = x0[0] + t / 1000.0 * 3.0
    lat, lon = utm.to_latlon(xs, np.full(30, y0[0]))
    pl.DataFrame({"t": 1_700_000_000_000 + t, "id": "car", "la": lat, "lo": lon}).write_parquet(tmp_path / "g.parquet")
    lane_lat, lane_lon = utm.to_latlon(np.array([x0[0], x0[0] + 100.0]), np.array([y0[0], y0[0]]))
    lanes = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "id": "L", "properties": {},
         "geometry": {"type": "LineString", "coordinates": [[lane_lon[0], lane_lat[0]], [lane_lon[1], lane_lat[1]]]}},
    ]}  # fmt: skip
    (tmp_path / "lanes.geojson").write_text(json.dumps(lanes))
    (tmp_path / "g.toml").write_text(
        '[tracks]\ntimestamp = { column = "t", unit = "ms" }\ntrack_id = "id"\nlat = "la"\nlon = "lo"\n'
        '[projection]\ncrs = "EPSG:32633"\n[map]\nformat = "geojson"\n'
    )
    store, _ = import_logs(
        str(tmp_path / "g.parquet"), tmp_path / "g.toml", tmp_path / "g.emp", map_path=tmp_path / "lanes.geojson"
    )
    s = store[0]
    d = s.dense()
    np.testing.assert_allclose(d["x"][0], xs, atol=1e-6)  # metres of the CRS the mapping names
    np.testing.assert_allclose(d["vx"][0], 3.0, atol=1e-5)
    assert store.attrs["projection"]["crs"] == "EPSG:32633"
    np.testing.assert_allclose(s.map.polyline(0), [[x0[0], y0[0]], [x0[0] + 100.0, y0[0]]], atol=1e-6)
    assert s.map.lanes["lane_id"].tolist() == ["L"]  # the feature's own id when [map] names none
    assert math.isclose(float(d["heading"][0, 5]), 0.0, abs_tol=1e-6)  # due grid east


def test_a_log_split_over_two_files_is_one_scene(tmp_path):
    df = fleet_log(seed=11, n_logs=1)
    (tmp_path / "one").mkdir()
    (tmp_path / "two").mkdir()
    mapping = write_parquet_ms_compass_kmh(df, tmp_path / "one" / "all.parquet")
    half = df.height // 2
    write_parquet_ms_compass_kmh(df[:half], tmp_path / "two" / "a.parquet")
    write_parquet_ms_compass_kmh(df[half:], tmp_path / "two" / "b.parquet")
    one, _ = import_logs(str(tmp_path / "one" / "all.parquet"), mapping, tmp_path / "one.emp")
    two, report = import_logs(str(tmp_path / "two" / "*.parquet"), mapping, tmp_path / "two.emp")
    assert len(two) == 1 and report.counters["input rows"] == df.height
    a, b = one[0], two[0]
    assert a.scene_id == b.scene_id and a.num_steps == b.num_steps
    for col in ("x", "y", "heading", "vx", "vy", "valid"):
        np.testing.assert_array_equal(a.states[col], b.states[col])
    np.testing.assert_array_equal(a.agents["track_id"], b.agents["track_id"])


def test_check_shows_lat_as_north_and_lon_as_east_metres(tmp_path):
    from emp_adapters.logs.check import check_mapping

    t = np.arange(20) * 100
    lat, lon = 48.2 + t * 1e-7, 16.37 + t * 2e-7
    pl.DataFrame({"t": 1_700_000_000_000 + t, "id": "a", "la": lat, "lo": lon}).write_parquet(tmp_path / "g.parquet")
    (tmp_path / "g.toml").write_text(
        '[tracks]\ntimestamp = { column = "t", unit = "ms" }\ntrack_id = "id"\nlat = "la"\nlon = "lo"\n'
    )
    result = check_mapping(str(tmp_path / "g.parquet"), tmp_path / "g.toml", rows=10)
    rows = {r.field: r for r in result.rows}
    proj = Projection.local(round(float(lat[:10].mean()), 5), round(float(lon[:10].mean()), 5))
    x, y = proj.to_xy(lat[:3], lon[:3])
    assert rows["lat"].converted == ", ".join(f"{v:.6g}" for v in y)
    assert rows["lon"].converted == ", ".join(f"{v:.6g}" for v in x)
    assert rows["heading"].conversion == "derived from motion"
