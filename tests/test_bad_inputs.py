"""The bad-input corpus: one table of malformed inputs across the adapters, each run through the real CLI.

Every case builds its files in a fresh folder (from the real AV2 sample, the AV1 spec fixtures or a small
fleet log), runs `emp import ...` and checks one of three outcomes:

- error:    exit code non-zero, stderr is ONE line holding the expected message, no traceback, no store;
- reported: exit code 0, the bad input is a row of STORE.status.csv with the expected reason, the good
            inputs beside it are imported and the store validates;
- imports:  the input is odd but valid (unicode / long ids, BOM, dangling links): it imports, validates
            and keeps what is odd about it.

docs/reliability.md lists this table; `pytest tests/test_bad_inputs.py -v` prints one line per case.
"""

from __future__ import annotations

import json
import math
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pytest
from av1_fixtures import EGO_UUID, grid_city, map_file_name, straight_track, write_sequence_csv, write_vector_map
from av2_fixtures import (
    SAMPLE_MAP,
    SAMPLE_PARQUET,
    copy_id,
    make_copies,
    nan_at,
    sample_table,
    with_column,
    write_scenario,
)
from logs_synth import MINIMAL_MAPPING

from emp_cli.app import app
from emp_cli.console import run_guarded
from emp_data.store import open_store
from emp_data.validate import validate_store

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@dataclass(frozen=True)
class Case:
    id: str
    adapter: str
    what: str  # what is wrong with the input (for docs/reliability.md)
    build: Callable[[Path], list[str]]  # writes the inputs under a folder; returns the CLI args (no --out)
    outcome: str  # error | reported | imports
    expect: str  # the message (error), the status-table reason (reported), or a kept value (imports)


# --- AV2: one good copy of the real sample beside the bad scenario ------------------------------------------
BAD = "bad-scenario"


def av2(mutate: Callable[[Path], None]) -> Callable[[Path], list[str]]:
    def build(d: Path) -> list[str]:
        make_copies(d / "src", 1)
        mutate(d / "src")
        return ["import", "av2", str(d / "src")]

    return build


def av2_table(fn: Callable[[pa.Table], pa.Table]) -> Callable[[Path], None]:
    return lambda src: write_scenario(src, BAD, fn(sample_table()))


def av2_parquet_bytes(fn: Callable[[bytes], bytes]) -> Callable[[Path], None]:
    def mutate(src: Path) -> None:
        (src / BAD).mkdir()
        (src / BAD / f"scenario_{BAD}.parquet").write_bytes(fn(SAMPLE_PARQUET.read_bytes()))
        shutil.copyfile(SAMPLE_MAP, src / BAD / f"log_map_archive_{BAD}.json")

    return mutate


def av2_map(fn: Callable[[dict], object] | None = None, raw: str | None = None) -> Callable[[Path], None]:
    def mutate(src: Path) -> None:
        write_scenario(src, BAD, sample_table())
        target = src / BAD / f"log_map_archive_{BAD}.json"
        target.write_text(raw if raw is not None else json.dumps(fn(json.loads(SAMPLE_MAP.read_text()))))

    return mutate


def _cast(table: pa.Table, name: str, typ: pa.DataType) -> pa.Table:
    i = table.column_names.index(name)
    return table.set_column(i, name, table.column(name).cast(typ))


def _scale(table: pa.Table, name: str, factor: float) -> pa.Table:
    return with_column(table, name, table.column(name).to_numpy() * factor)


def _set_at(table: pa.Table, name: str, row: int, value: float) -> pa.Table:
    v = table.column(name).to_numpy().copy()
    v[row] = value
    return with_column(table, name, v)


def _dup_rows(t: pa.Table) -> pa.Table:
    return pa.concat_tables([t, t.slice(10, 3)])


def _dangling(doc: dict) -> dict:
    for lane in doc["lane_segments"].values():
        lane["successors"] = [987654321]
        lane["predecessors"] = [987654322]
    return doc


def _long_unicode_ids(t: pa.Table) -> pa.Table:
    ids = t.column("track_id").to_pylist()
    focal = t.column("focal_track_id")[0].as_py()
    new = {tid: ("Ünïcødé-轨迹-🚗-" + tid + "-" + "x" * 300) for tid in set(ids)}
    t = with_column(t, "track_id", [new[i] for i in ids])
    return with_column(t, "focal_track_id", [new[focal]] * t.num_rows)


# --- AV1: a small grid city and spec-shaped sequence CSVs ---------------------------------------------------
def _tracks():
    return [straight_track(EGO_UUID, "AV", (10.0, 20.0), (5.0, 0.0)),
            straight_track("aaaa-agent", "AGENT", (30.0, 21.0), (8.0, 1.0)),
            straight_track("bbbb-parked", "OTHERS", (50.0, 50.0), (0.0, 0.0))]


def av1(bad_csv: Callable[[Path], None] | None = None, bad_map: Callable[[Path], None] | None = None):
    def build(d: Path) -> list[str]:
        maps = d / "maps" / "map_files"
        write_vector_map(maps / map_file_name("PIT"), grid_city(3))
        write_sequence_csv(d / "train" / "data" / "good.csv", _tracks())
        if bad_csv:
            bad_csv(d / "train" / "data" / "bad.csv")
        if bad_map:
            bad_map(maps / map_file_name("PIT"))
        return ["import", "av1", str(d / "train"), "--map-dir", str(d / "maps")]

    return build


def _csv_text(fn: Callable[[str], str]) -> Callable[[Path], None]:
    def write(path: Path) -> None:
        write_sequence_csv(path, _tracks())
        path.write_bytes(fn(path.read_text()).encode("utf-8"))

    return write


def _csv_bom(path: Path) -> None:
    write_sequence_csv(path, _tracks())
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())


def _not_a_vector_map(path: Path) -> None:
    path.write_text('<?xml version="1.0"?>\n<osm version="0.6"><node id="1" lat="0" lon="0"/></osm>\n')


def _av1_dangling(path: Path) -> None:
    text = path.read_text()
    # every successor points at a lane the map does not hold
    path.write_text(re.sub(r'k="successor" v="\d+"', 'k="successor" v="999999"', text))


# --- fleet logs: a small CSV of two logs (A, B) with two tracks each, and a mapping TOML --------------------
MAPPING = MINIMAL_MAPPING
HEADING_RAD = MAPPING + 'heading = { column = "h", unit = "rad" }\n'


def fleet(n: int = 30) -> pl.DataFrame:
    parts = []
    for log in ("A", "B"):
        for k in range(2):
            t = 1_700_000_000_000 + np.arange(n) * 100
            heading = np.full(n, 0.3 * k)
            parts.append(pl.DataFrame({"trip": log, "t": t, "obj": f"{log}{k}",
                                       "px": 100.0 + 1.5 * np.arange(n) * np.cos(heading) + 5 * k,
                                       "py": 200.0 + 1.5 * np.arange(n) * np.sin(heading), "h": heading}))
    return pl.concat(parts)


def logs(edit: Callable[[pl.DataFrame], pl.DataFrame] | None = None, *, mapping: str = MAPPING,
         writer: Callable[[pl.DataFrame, Path], Path] | None = None, lanes: str | None = None):
    def build(d: Path) -> list[str]:
        df = fleet() if edit is None else edit(fleet())
        if writer is None:
            path = d / "log.csv"
            df.write_csv(path)
        else:
            path = writer(df, d)
        (d / "m.toml").write_text(mapping)
        args = ["import", "logs", "--tracks", str(path), "--mapping", str(d / "m.toml")]
        if lanes is not None:
            (d / "lanes.geojson").write_text(lanes)
            args += ["--map", str(d / "lanes.geojson")]
        return args

    return build


def _in_log_b(df: pl.DataFrame, expr: pl.Expr, column: str) -> pl.DataFrame:
    """Replace `column` by `expr` on the 8th row of track B0 only (log A stays good)."""
    row = (pl.col("obj") == "B0") & (pl.col("t") == 1_700_000_000_700)
    return df.with_columns(pl.when(row).then(expr).otherwise(pl.col(column)).alias(column))


def _write_bytes(data: bytes, name: str) -> Callable[[pl.DataFrame, Path], Path]:
    def writer(df: pl.DataFrame, d: Path) -> Path:
        (d / name).write_bytes(data)
        return d / name

    return writer


def _truncated_parquet(df: pl.DataFrame, d: Path) -> Path:
    df.write_parquet(d / "log.parquet")
    data = (d / "log.parquet").read_bytes()
    (d / "log.parquet").write_bytes(data[: len(data) // 2])
    return d / "log.parquet"


def _semicolons(df: pl.DataFrame, d: Path) -> Path:
    df.write_csv(d / "log.csv", separator=";")
    return d / "log.csv"


def _bom(df: pl.DataFrame, d: Path) -> Path:
    df.write_csv(d / "log.csv")
    (d / "log.csv").write_bytes(b"\xef\xbb\xbf" + (d / "log.csv").read_bytes())
    return d / "log.csv"


def _geojson(geometry: dict, props: dict | None = None) -> str:
    return json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": props or {"id": "lane-1"}, "geometry": geometry}]})


GEO_MAPPING = MAPPING.replace('x = "px"\ny = "py"', 'lat = "lat"\nlon = "lon"')


def _geographic(df: pl.DataFrame) -> pl.DataFrame:
    """The fleet in lat/lon near Munich (about 1.1 m per 1e-5 degree)."""
    return df.with_columns((48.1 + pl.col("py") * 1e-5).alias("lat"), (11.5 + pl.col("px") * 1e-5).alias("lon"))


def geo_logs(edit: Callable[[pl.DataFrame], pl.DataFrame] | None = None, *, mapping: str = GEO_MAPPING,
             lanes: str | None = None):
    return logs(lambda df: _geographic(df) if edit is None else edit(_geographic(df)), mapping=mapping, lanes=lanes)


def _lane(coordinates: list) -> str:
    return json.dumps({"type": "FeatureCollection", "features": [
        {"type": "Feature", "id": "lane-1", "properties": {}, "geometry": {"type": "LineString",
                                                                          "coordinates": coordinates}}]})


LANE_LONLAT = _lane([[11.5010, 48.1020], [11.5014, 48.1020]])  # beside the geographic fleet
LANE_UTM_METRES = _lane([[691000.0, 5330000.0], [691050.0, 5330000.0]])  # the same place, in projected metres


def _far_lane_point(doc: dict) -> dict:
    lane = next(iter(doc["lane_segments"].values()))
    lane["centerline"][0]["x"] = 1e12  # finite, but no position on Earth
    return doc


def _far_area_point(doc: dict) -> dict:
    area = next(iter(doc["drivable_areas"].values()))
    area["area_boundary"][0]["y"] = -1e12
    return doc


def av2_empty(d: Path) -> list[str]:
    (d / "src" / "train").mkdir(parents=True)
    return ["import", "av2", str(d / "src")]


def av2_linked(d: Path) -> list[str]:
    """One scenario folder in SRC, one linked into it from elsewhere, and a link back up to SRC (a loop)."""
    make_copies(d / "src", 1)
    [linked] = make_copies(d / "elsewhere", 1, start=7)
    (d / "src" / "linked").symlink_to(d / "elsewhere" / linked, target_is_directory=True)
    (d / "src" / "loop").symlink_to(d / "src", target_is_directory=True)
    return ["import", "av2", str(d / "src")]


LINE = {"type": "LineString", "coordinates": [[100.0, 200.0], [140.0, 200.0], [180.0, 201.0]]}
POLYGON = {"type": "Polygon", "coordinates": [[[100.0, 200.0], [140.0, 200.0], [140.0, 210.0], [100.0, 200.0]]]}
LONG_ID = "Ünïcødé-🚗-" + "y" * 500


CASES = [
    # --- AV2 ---------------------------------------------------------------------------------------------
    Case("av2-truncated-parquet", "av2", "parquet cut in half", av2(av2_parquet_bytes(lambda b: b[: len(b) // 2])),
         "reported", "unreadable parquet"),
    Case("av2-empty-parquet-file", "av2", "0-byte parquet", av2(av2_parquet_bytes(lambda b: b"")),
         "reported", "unreadable parquet"),
    Case("av2-zero-rows", "av2", "parquet with the schema and no rows", av2(av2_table(lambda t: t.slice(0, 0))),
         "reported", "parquet has no rows"),
    Case("av2-string-positions", "av2", "position_x stored as strings",
         av2(av2_table(lambda t: _cast(t, "position_x", pa.string()))), "reported",
         "column 'position_x' is string, expected numbers"),
    Case("av2-missing-column", "av2", "no heading column", av2(av2_table(lambda t: t.drop(["heading"]))),
         "reported", "missing column 'heading'"),
    Case("av2-missing-map", "av2", "no log_map_archive JSON",
         av2(lambda src: write_scenario(src, BAD, sample_table(), map_json=None)), "reported", "missing map file"),
    Case("av2-map-not-json", "av2", "map file is not JSON", av2(av2_map(raw="{ not json")), "reported",
         "unreadable map JSON"),
    Case("av2-map-empty", "av2", "0-byte map file", av2(av2_map(raw="")), "reported", "unreadable map JSON"),
    Case("av2-map-missing-keys", "av2", "map JSON without lane_segments",
         av2(av2_map(lambda d: {k: v for k, v in d.items() if k != "lane_segments"})), "reported",
         "malformed map JSON (ValueError: no 'lane_segments' key)"),
    Case("av2-map-dangling-only", "av2", "every lane link points at a missing lane",
         av2(av2_map(_dangling)), "imports", "counted: dangling lane links"),
    Case("av2-no-focal", "av2", "focal_track_id not among the tracks",
         av2(av2_table(lambda t: with_column(t, "focal_track_id", ["999999"] * t.num_rows))),
         "reported", "no focal agent"),
    Case("av2-timestamps-backwards", "av2", "end_timestamp before start_timestamp",
         av2(av2_table(lambda t: with_column(t, "end_timestamp", [t["start_timestamp"][0].as_py() - 1e9]
                                             * t.num_rows))), "reported", "non-monotonic timestamps"),
    Case("av2-duplicate-track-step", "av2", "a (track, timestep) row twice", av2(av2_table(_dup_rows)),
         "reported", "has several rows for timestep 10"),
    Case("av2-nan-position", "av2", "NaN position_x", av2(av2_table(lambda t: nan_at(t, "position_x", 7))),
         "reported", "row 7 (track 138902, timestep 7): NaN"),
    Case("av2-inf-heading", "av2", "inf heading", av2(av2_table(lambda t: _set_at(t, "heading", 3, math.inf))),
         "reported", "NaN or infinite position/heading/velocity"),
    Case("av2-huge-coordinates", "av2", "position_y of 1e12", av2(av2_table(lambda t: _set_at(t, "position_y", 5,
                                                                                              1e12))),
         "reported", "beyond +-1e+07 m"),
    Case("av2-heading-in-degrees", "av2", "heading column in degrees (declared radians)",
         av2(av2_table(lambda t: _scale(t, "heading", 180 / math.pi))), "reported",
         "outside [-pi, pi]"),
    Case("av2-unicode-long-ids", "av2", "unicode, 300+ character track ids",
         av2(av2_table(_long_unicode_ids)), "imports", "id:Ünïcødé-轨迹-🚗-"),
    # --- AV1 ---------------------------------------------------------------------------------------------
    Case("av1-map-not-vector-map", "av1", "XML that is an OSM file, not an AV1 vector map",
         av1(bad_map=_not_a_vector_map), "error", "line 2: bad <node>"),
    Case("av1-map-html", "av1", "XML of another kind (an HTML page)",
         av1(bad_map=lambda p: p.write_text("<html><body><p>map</p></body></html>")), "error",
         "unexpected <body> (AV1 maps hold only node and way)"),
    Case("av1-map-truncated", "av1", "vector map cut in half",
         av1(bad_map=lambda p: p.write_text(p.read_text()[: len(p.read_text()) // 2])), "error",
         "not well-formed XML"),
    Case("av1-map-dangling-only", "av1", "every successor id names a missing lane", av1(bad_map=_av1_dangling),
         "imports", "counted: dangling lane links 12"),
    Case("av1-csv-empty", "av1", "0-byte sequence CSV", av1(lambda p: p.write_text("")), "reported",
         "unreadable CSV (Empty CSV file)"),
    Case("av1-csv-bom", "av1", "UTF-8 BOM before the header", av1(_csv_bom), "imports", "id:bad"),
    Case("av1-csv-semicolons", "av1", "';' as the delimiter", av1(_csv_text(lambda s: s.replace(",", ";"))),
         "reported", "missing column 'TIMESTAMP' (header is TIMESTAMP;TRACK_ID;"),
    Case("av1-csv-bad-number", "av1", "X value that is not a number",
         av1(_csv_text(lambda s: s.replace("\n315969629.119700,aaaa-agent,AGENT,",
                                           "\n315969629.119700,aaaa-agent,AGENT,abc", 1))), "reported",
         "unreadable CSV (In CSV column #3: Row #6: CSV conversion error to double: invalid value 'abc30.8')"),
    # --- fleet logs: mapping TOML ------------------------------------------------------------------------
    Case("logs-mapping-unknown-key", "logs", "mapping TOML with a misspelt key",
         logs(mapping=MAPPING + 'heding = "h"\n'), "error", "[tracks] heding: unknown key"),
    Case("logs-mapping-wrong-type", "logs", "mapping TOML with a string where a number belongs",
         logs(mapping=MAPPING + '[resample]\nhz = "10"\n'), "error", "[resample] hz must be"),
    Case("logs-mapping-not-toml", "logs", "mapping file that is not TOML", logs(mapping="[tracks\nx ="),
         "error", "m.toml: not valid TOML (Expected ']' at the end of a table declaration"),
    # --- fleet logs: track files -------------------------------------------------------------------------
    Case("logs-empty-file", "logs", "0-byte CSV", logs(writer=_write_bytes(b"", "log.csv")), "error",
         "log.csv: cannot read as csv (empty CSV)"),
    Case("logs-truncated-parquet", "logs", "parquet cut in half", logs(writer=_truncated_parquet), "error",
         "log.parquet: cannot read as parquet (parquet: File out of specification"),
    Case("logs-semicolon-csv", "logs", "';' as the delimiter", logs(writer=_semicolons), "error",
         "column 'trip' (mapped to [tracks] log_id) is not in the file; its columns: trip;t;obj;px;py;h"),
    Case("logs-bom-csv", "logs", "UTF-8 BOM before the header", logs(writer=_bom), "imports", "id:A0"),
    Case("logs-string-x", "logs", "x column holding text", logs(lambda df: df.with_columns(
        pl.when(pl.col("obj") == "B0").then(pl.lit("east")).otherwise(pl.col("px").cast(pl.String)).alias("px"))),
         "reported", "column 'px': NaN or absurd coordinate (|x| > max_abs_coordinate 1e+07) (row 60 and 29 more"),
    Case("logs-nan-coordinate", "logs", "NaN x in log B", logs(lambda df: _in_log_b(df, pl.lit(float("nan")), "px")),
         "reported", "column 'px': NaN or absurd coordinate (|x| > max_abs_coordinate 1e+07) (row 67)"),
    Case("logs-inf-coordinate", "logs", "inf y in log B", logs(lambda df: _in_log_b(df, pl.lit(float("inf")), "py")),
         "reported", "column 'py': NaN or absurd coordinate (|y| > max_abs_coordinate 1e+07) (row 67)"),
    Case("logs-huge-coordinate", "logs", "x of 1e12 in log B", logs(lambda df: _in_log_b(df, pl.lit(1e12), "px")),
         "reported", "column 'px': NaN or absurd coordinate (|x| > max_abs_coordinate 1e+07) (row 67)"),
    Case("logs-timestamps-backwards", "logs", "rows in reverse time order",
         logs(lambda df: df.reverse()), "imports", "rows out of time order (sorted) 116"),
    Case("logs-duplicate-track-time", "logs", "each (track, time) row twice",
         logs(lambda df: pl.concat([df, df])), "imports",
         "duplicate timestamps dropped (first row kept) 120"),
    Case("logs-heading-degrees-as-rad", "logs", "heading of log B in degrees, mapping says rad",
         logs(lambda df: df.with_columns(pl.when(pl.col("trip") == "B").then(pl.col("h") * 57.29577951308232 + 120.0)
                                         .otherwise(pl.col("h")).alias("h")), mapping=HEADING_RAD),
         "reported", "column 'h': heading beyond +-2.5 pi rad, implausible for radians"),
    Case("logs-geojson-polygon", "logs", "GeoJSON lanes as Polygons", logs(lanes=_geojson(POLYGON)), "error",
         "lanes.geojson feature 0: geometry is Polygon, expected a LineString lane centre line"),
    Case("logs-geojson-not-json", "logs", "lanes file that is not JSON", logs(lanes="{ nope"), "error",
         "lanes.geojson: not valid JSON"),
    Case("logs-geojson-projected-metres", "logs", "lanes GeoJSON in projected metres, tracks in lat/lon",
         geo_logs(lanes=LANE_UTM_METRES), "error", "is not [lon, lat] in degrees"),
    Case("logs-one-column-two-fields", "logs", "mapping reads lat and lon from one column (lon = \"lat\")",
         geo_logs(mapping=GEO_MAPPING.replace('lon = "lon"', 'lon = "lat"')), "error",
         "[tracks] lat and lon both read column 'lat'"),
    Case("logs-lat-beyond-90", "logs", "every lat above 90 degrees",
         geo_logs(lambda df: df.with_columns(pl.col("lat") + 60.0)), "error",
         "no valid lat/lon values in columns 'lat'/'lon' (lat must lie in -90..90"),
    Case("logs-lat-lon-swapped", "logs", "lat and lon swapped in the mapping, lanes beside the true positions",
         geo_logs(mapping=GEO_MAPPING.replace('lat = "lat"\nlon = "lon"', 'lat = "lon"\nlon = "lat"'),
                  lanes=LANE_LONLAT), "imports", "tracks' extent does not overlap the map's extent 1"),
    Case("av2-map-lane-point-1e12", "av2", "a lane centre-line point at x = 1e12 in the map JSON",
         av2(av2_map(_far_lane_point)), "reported", "map: lane "),
    Case("av2-map-area-point-1e12", "av2", "a drivable-area point at y = -1e12 in the map JSON",
         av2(av2_map(_far_area_point)), "reported", "map: polygon "),
    Case("av2-no-scenarios", "av2", "a SRC folder with no scenario in it", av2_empty, "error",
         "no AV2 scenarios (scenario_<id>.parquet) found at any depth"),
    Case("av2-symlinked-folders", "av2", "a scenario folder linked into SRC, and a link back up to SRC",
         av2_linked, "imports", "id:" + copy_id(7)),
    Case("logs-unicode-long-ids", "logs", "unicode, 500+ character track and log ids",
         logs(lambda df: df.with_columns(pl.col("obj") + LONG_ID, pl.col("trip") + "-ログ")), "imports",
         "id:" + LONG_ID),
]


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    code = run_guarded(lambda: app([str(a) for a in args], standalone_mode=False))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def _all_ids(store) -> set[str]:
    return {str(v) for v in store.column("agents", "track_id")} | {str(v) for v in store.column("scenes", "scene_id")}


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, tmp_path, capsys, request):
    if case.adapter == "av2":
        request.getfixturevalue("av2_sample_dir")
    out = tmp_path / "out.zarr"
    args = case.build(tmp_path) + ["--out", str(out)]
    code, stdout, stderr = run_cli(args, capsys)
    assert "Traceback" not in stdout + stderr
    if case.outcome == "error":
        # a progress bar's last frame is not a message (rich draws it on stderr when that is not a terminal)
        lines = [ln for ln in stderr.splitlines() if ln.strip() and "━" not in ln]
        assert code != 0, stdout
        assert len(lines) == 1, stderr
        assert case.expect in lines[0], lines[0]
        assert not out.exists()
        assert not (out.parent / f"{out.name}.status.csv").exists(), "a failed import leaves no status table"
        return
    assert code == 0, stderr
    report = validate_store(str(out))
    assert report.ok, [v.check for v in report.violations]
    store = open_store(out)
    status = out.parent / f"{out.name}.status.csv"
    rows = status.read_text().splitlines()[1:] if status.exists() else []
    if case.outcome == "reported":
        assert len(store) >= 1, "the good inputs beside the bad one must be imported"
        assert any(case.expect in r for r in rows), rows
        return
    assert case.outcome == "imports"
    assert rows == [], "an odd but valid input must import whole"
    if case.expect.startswith("id:"):  # the odd ids are stored as given
        assert any(case.expect[3:] in i for i in _all_ids(store)), sorted(_all_ids(store))[:5]
    else:  # what was odd is counted in the summary
        assert case.expect in stdout, stdout
