"""Bad input to `emp import logs`: every case gets one clear line naming the file, section / column and row
(or track), lands in the status table, and --strict makes it fatal."""

from __future__ import annotations

import csv
import json

import numpy as np
import polars as pl
import pytest
from logs_synth import MINIMAL_MAPPING
from typer.testing import CliRunner

from emp_adapters.base import ImportReport
from emp_adapters.logs.importer import import_logs
from emp_adapters.logs.lanes_geojson import load_lanes
from emp_adapters.logs.mapping import load_mapping, parse_mapping
from emp_cli.app import app
from emp_data.errors import ConfigError, InputError

GOOD = MINIMAL_MAPPING


def _log(n: int = 20) -> pl.DataFrame:
    t = 1_700_000_000_000 + np.arange(n) * 100
    return pl.concat(
        [
            pl.DataFrame({"trip": "A", "t": t, "obj": f"o{k}", "px": 2.0 * np.arange(n) * 0.1 + k, "py": float(k)})
            for k in range(2)
        ]
    )


def _write(tmp_path, df: pl.DataFrame, name: str = "log.csv", mapping: str = GOOD):
    df.write_csv(tmp_path / name)
    (tmp_path / "m.toml").write_text(mapping)
    return str(tmp_path / name), tmp_path / "m.toml"


# ---- mapping errors: always fatal, named by file, section and key ------------------------------------


@pytest.mark.parametrize(
    "edit, expected",
    [
        (('unit = "ms"', 'unit = "msec"'), ["[tracks.timestamp] unit", "'msec'", "did you mean 'ms'"]),
        (('x = "px"', 'x = "px"\nheding = "yaw"'), ["[tracks] heding", "unknown key", "did you mean 'heading'"]),
        (("[tracks]", '[resample]\nhz = "10"\n[tracks]'), ["[resample] hz must be", "got string '10'"]),
        (("[tracks]", "[resampel]\n[tracks]"), ["unknown section [resampel]", "did you mean 'resample'"]),
        (('track_id = "obj"\n', ""), ["[tracks] track_id is required"]),
        (('y = "py"\n', ""), ["x and y must both be given"]),
        (('x = "px"', 'x = { column = "px", unit = "yards" }'), ["[tracks.x] unit", "'yards'", "known: m, cm"]),
        (
            ('x = "px"', 'x = "px"\nobject_type = { column = "c", values = { lorry = "truk" } }'),
            ["[tracks] object_type", "'lorry' maps to 'truk'", "did you mean 'truck'"],
        ),
        (
            ('x = "px"', 'x = "px"\nheading = { column = "h", unit = "deg", convention = "north" }'),
            ["[tracks.heading] convention", "'north'", "known: enu, compass"],
        ),
        (("[tracks]", "[checks]\nmax_speed = -1\n[tracks]"), ["[checks] max_speed must be a positive number"]),
    ],
)
def test_mapping_errors_name_file_section_and_key(tmp_path, edit, expected):
    p = tmp_path / "bad.toml"
    p.write_text(GOOD.replace(*edit))
    with pytest.raises(ConfigError) as err:
        load_mapping(p)
    msg = str(err.value)
    assert msg.startswith(str(p)) and "\n" not in msg
    for text in expected:
        assert text in msg, (text, msg)


def test_mapping_not_toml_and_missing(tmp_path):
    (tmp_path / "x.toml").write_text("[tracks\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_mapping(tmp_path / "x.toml")
    with pytest.raises(ConfigError, match="mapping file not found"):
        load_mapping(tmp_path / "nope.toml")


def test_cli_prints_mapping_error_as_one_line(tmp_path):
    tracks, mapping = _write(tmp_path, _log(), mapping=GOOD.replace('unit = "ms"', 'unit = "minutes"'))
    res = CliRunner().invoke(app, ["import", "logs", "--tracks", tracks, "--mapping", str(mapping), "--out", "o"])
    assert res.exit_code == 1
    (line,) = [x for x in res.output.splitlines() if x.strip()]
    assert line.startswith(f"error: {mapping}: ") and "unknown unit 'minutes'; known: s, ms" in line


def test_cli_error_line_keeps_the_toml_section_name(tmp_path):
    tracks, mapping = _write(tmp_path, _log(), mapping=GOOD.replace('unit = "ms"', 'unit = "minutes"'))
    res = CliRunner().invoke(app, ["import", "logs", "--tracks", tracks, "--mapping", str(mapping), "--out", "o"])
    assert f"error: {mapping}: [tracks.timestamp] unit: unknown unit 'minutes'" in res.output


# ---- data errors: reported (status table) or fatal with --strict ---------------------------------------


def test_missing_column_skips_that_file_and_names_it(tmp_path):
    good = _log()
    good.write_csv(tmp_path / "a.csv")
    good.rename({"px": "pos_x"}).with_columns(pl.lit("B").alias("trip")).write_csv(tmp_path / "b.csv")
    (tmp_path / "m.toml").write_text(GOOD)
    store, report = import_logs(str(tmp_path / "*.csv"), tmp_path / "m.toml", tmp_path / "s.emp")
    assert len(store) == 1 and report.counters["files skipped"] == 1
    (p,) = report.problems
    assert p.file.endswith("b.csv") and "column 'px' (mapped to [tracks] x) is not in the file" in p.reason
    assert "pos_x" in p.reason  # the columns it does have
    path = report.write(tmp_path / "s.emp")
    rows = list(csv.reader(open(path)))
    assert rows[0] == ["scene_id", "file", "reason"] and "column 'px'" in rows[1][2]
    with pytest.raises(InputError, match=r"b\.csv: column 'px' \(mapped to \[tracks\] x\) is not in the file"):
        import_logs(str(tmp_path / "*.csv"), tmp_path / "m.toml", tmp_path / "s2.emp", strict=True)
    assert not (tmp_path / "s2.emp").exists()


def test_only_bad_files_is_an_error(tmp_path):
    tracks, mapping = _write(tmp_path, _log().rename({"py": "why"}))
    with pytest.raises(InputError, match=r"no logs to import .*column 'py'"):
        import_logs(tracks, mapping, tmp_path / "s.emp")


def test_unparsable_timestamp_names_file_column_row_and_value(tmp_path):
    df = _log().with_columns(pl.col("t").cast(pl.String))
    df = df.with_columns(
        pl.when(pl.int_range(pl.len()) == 3).then(pl.lit("12:00:01")).otherwise(pl.col("t")).alias("t")
    )
    tracks, mapping = _write(tmp_path, df)
    store, report = import_logs(tracks, mapping, tmp_path / "s.emp")
    (p,) = report.problems
    assert p.scene_id == "A" and p.file == tracks
    assert "column 't': timestamp '12:00:01' is not a number of ms (row 3); dropped" in p.reason
    assert report.counters["rows dropped: bad timestamp"] == 1
    # 39 rows are left; the 0.3 s step of track o0 is interpolated across the 0.2 s hole (< max_gap)
    assert store[0].agents["valid_steps"].tolist() == [20, 20]
    with pytest.raises(InputError, match=r"log\.csv: column 't': timestamp '12:00:01' is not a number of ms \(row 3\)"):
        import_logs(tracks, mapping, tmp_path / "s2.emp", strict=True)


def test_unparsable_datetime_string(tmp_path):
    t = pl.from_epoch(_log()["t"], time_unit="ms").dt.strftime("%Y-%m-%dT%H:%M:%S%.3fZ")
    df = _log().with_columns(t.alias("t"))
    df = df.with_columns(
        pl.when(pl.int_range(pl.len()) == 25).then(pl.lit("yesterday")).otherwise(pl.col("t")).alias("t")
    )
    with open(tmp_path / "log.ndjson", "w") as f:
        for row in df.iter_rows(named=True):
            f.write(json.dumps(row) + "\n")
    (tmp_path / "m.toml").write_text(GOOD.replace('unit = "ms"', 'unit = "datetime"'))
    _, report = import_logs(str(tmp_path / "log.ndjson"), tmp_path / "m.toml", tmp_path / "s.emp")
    (p,) = report.problems
    assert "column 't': timestamp 'yesterday' is not a datetime (row 25)" in p.reason


def test_nan_and_absurd_coordinates_name_column_and_row(tmp_path):
    df = _log().with_columns(
        pl.when(pl.int_range(pl.len()) == 5).then(float("nan")).otherwise(pl.col("px")).alias("px"),
        pl.when(pl.int_range(pl.len()) == 7).then(3e9).otherwise(pl.col("py")).alias("py"),
    )
    tracks, mapping = _write(tmp_path, df, name="log.parquet")
    df.write_parquet(tmp_path / "log.parquet")
    _, report = import_logs(tracks, mapping, tmp_path / "s.emp")
    reasons = [p.reason for p in report.problems]
    assert any("column 'px': NaN or absurd coordinate" in r and "(row 5)" in r for r in reasons), reasons
    assert any("column 'py'" in r and "max_abs_coordinate 1e+07" in r and "(row 7)" in r for r in reasons), reasons
    assert report.counters["rows dropped: bad coordinates"] == 2
    # the bound is configurable: with a larger one, row 7 is kept (and its jump is reported instead)
    (tmp_path / "m2.toml").write_text(GOOD + "\n[checks]\nmax_abs_coordinate = 1e10\n")
    _, report2 = import_logs(tracks, tmp_path / "m2.toml", tmp_path / "s2.emp")
    assert report2.counters["rows dropped: bad coordinates"] == 1
    assert any("jumps" in p.reason for p in report2.problems)


def test_jump_names_track_and_row_and_is_not_interpolated(tmp_path):
    df = _log()
    df = df.with_columns(pl.when(pl.int_range(pl.len()) >= 30).then(pl.col("px") + 800).otherwise(pl.col("px")))
    tracks, mapping = _write(tmp_path, df)
    store, report = import_logs(tracks, mapping, tmp_path / "s.emp")
    (p,) = report.problems
    assert "track 'o1' jumps 800.2 m in 0.100 s (8002 m/s > max_speed 100) at row 30" in p.reason
    assert report.counters["jumps faster than max_speed (not interpolated across)"] == 1
    (tmp_path / "fast.toml").write_text(GOOD + "\n[checks]\nmax_speed = 1e5\n")
    _, report2 = import_logs(tracks, tmp_path / "fast.toml", tmp_path / "s2.emp")
    assert not report2.problems
    with pytest.raises(InputError, match=r"log\.csv: track 'o1' jumps .* at row 30"):
        import_logs(tracks, mapping, tmp_path / "s3.emp", strict=True)


def test_cli_strict_fails_with_one_line_and_non_strict_writes_status_table(tmp_path):
    df = _log().with_columns(
        pl.when(pl.int_range(pl.len()) == 4).then(float("nan")).otherwise(pl.col("py")).alias("py")
    )
    tracks, mapping = _write(tmp_path, df)
    out = tmp_path / "s.emp"
    res = CliRunner().invoke(
        app, ["import", "logs", "--tracks", tracks, "--mapping", str(mapping), "--out", str(out), "--strict"]
    )
    assert res.exit_code == 1
    (line,) = [x for x in res.output.splitlines() if x.startswith("error:")]
    assert line.startswith(f"error: {tracks}: column 'py': NaN or absurd coordinate") and "(row 4)" in line
    assert not out.exists()
    res = CliRunner().invoke(app, ["import", "logs", "--tracks", tracks, "--mapping", str(mapping), "--out", str(out)])
    assert res.exit_code == 0, res.output
    status = list(csv.reader(open(tmp_path / "s.emp.status.csv")))
    assert len(status) == 2 and "(row 4)" in status[1][2]


def test_check_flags_a_missing_column_in_red_and_exits_1(tmp_path):
    tracks, mapping = _write(tmp_path, _log().rename({"px": "east"}))
    res = CliRunner().invoke(app, ["import", "logs", "--tracks", tracks, "--mapping", str(mapping), "--check"])
    assert res.exit_code == 1 and "column not in the file" in res.output


def test_unknown_file_type_and_empty_glob(tmp_path):
    (tmp_path / "m.toml").write_text(GOOD)
    (tmp_path / "log.xlsx").write_text("x")
    with pytest.raises(InputError, match=r"log\.xlsx: unknown track file type '\.xlsx'"):
        import_logs(str(tmp_path / "log.xlsx"), tmp_path / "m.toml", tmp_path / "s.emp")
    with pytest.raises(InputError, match="no track files match"):
        import_logs(str(tmp_path / "*.parquet"), tmp_path / "m.toml", tmp_path / "s.emp")


# ---- map errors -------------------------------------------------------------------------------------------

MAP = GOOD + '\n[map]\nlane_id = "id"\nsuccessors = "next"\n'


def _map_file(tmp_path, features):
    p = tmp_path / "lanes.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    return p


def _feature(fid, geom_type="LineString", coords=((0, 0), (10, 0)), **props):
    if geom_type == "Polygon":
        coords = [list(map(list, coords)) + [list(coords[0])]]
    return {
        "type": "Feature",
        "geometry": {"type": geom_type, "coordinates": coords},
        "properties": {"id": fid, **props},
    }


def test_polygon_instead_of_linestring_names_the_feature(tmp_path):
    m = parse_mapping(__import__("tomllib").loads(MAP), "m.toml")
    p = _map_file(tmp_path, [_feature("a", next=["b"]), _feature("b", "Polygon", ((0, 0), (1, 0), (1, 1)))])
    with pytest.raises(InputError) as err:
        load_lanes(p, m, None, ImportReport())
    assert str(err.value) == f"{p} feature 1 (id 'b'): geometry is Polygon, expected a LineString lane centre line"


def test_map_property_no_feature_has_is_a_config_error(tmp_path):
    m = parse_mapping(__import__("tomllib").loads(MAP.replace('"next"', '"nxt"')), "m.toml")
    p = _map_file(tmp_path, [_feature("a", next=["b"]), _feature("b")])
    with pytest.raises(ConfigError, match=r"m\.toml: \[map\] successors = 'nxt', but no feature .* has that property"):
        load_lanes(p, m, None, ImportReport())


def test_map_feature_without_id_and_short_line(tmp_path):
    m = parse_mapping(__import__("tomllib").loads(MAP), "m.toml")
    no_id = _feature(None, next=[])
    with pytest.raises(InputError, match=r"feature 0: lane has no property 'id'"):
        load_lanes(_map_file(tmp_path, [no_id]), m, None, ImportReport())
    short = _feature("a", coords=((0, 0),), next=[])
    with pytest.raises(InputError, match=r"feature 0 \(id 'a'\): a lane centre line needs at least 2"):
        load_lanes(_map_file(tmp_path, [short]), m, None, ImportReport())
    with pytest.raises(InputError, match="ids must be unique"):
        load_lanes(_map_file(tmp_path, [_feature("a", next=[]), _feature("a", next=[])]), m, None, ImportReport())
