"""`emp simulate`: real SUMO runs (short ones) on generated and real networks.

What is checked is what `emp import logs` and the model rely on: the files exist and agree with each
other, every track is a gap-free run on the time grid, positions, speeds and headings agree with the
conventions mapping.toml states, vehicles drive on the lanes of lanes.geojson, the labels and lane
types map onto the schema's code tables, and a seed reproduces the files byte for byte.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import tomllib
from filelock import FileLock

from emp_data.schema import LaneType, ObjectType
from emp_sim.demand import CLASS_VALUES, Reachability
from emp_sim.pose import body_pose, smooth_walker_jumps
from emp_sim.sumo import EPOCH_MS, TRACK_COLUMNS, SimulationResult, load_simulation, simulate

REPO = Path(__file__).resolve().parents[1]
OUTPUT_FILES = ("tracks.parquet", "lanes.geojson", "mapping.toml", "meta.json")
VEHICLE_CLASSES = ("car", "van", "truck", "bus", "motorbike")


def shared_simulation(tmp_path_factory, name: str, network: str, minutes: float, seed: int,
                      **kw) -> SimulationResult:
    """Run a simulation once per test session, also under pytest-xdist (the README runs `-n 2`): the
    workers share one folder and the first to take the lock runs SUMO, the others read its result."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent
    out = root / "emp-simulate" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(out) + ".lock"):
        if (out / "meta.json").exists():
            return load_simulation(out)
        return simulate(out, network, minutes, seed, **kw)


@pytest.fixture(scope="module")
def sumo_installed() -> None:
    pytest.importorskip("sumo", reason="Eclipse SUMO (the extra 'sim') is not installed")


@pytest.fixture(scope="module")
def sims(tmp_path_factory, sumo_installed) -> dict[str, SimulationResult]:
    """The module's simulations, each run once (SUMO is the slow part)."""
    def run(name: str, network: str, minutes: float, seed: int, **kw) -> SimulationResult:
        return shared_simulation(tmp_path_factory, name, network, minutes, seed, **kw)

    return {
        # 1.2 recorded minutes cut into 0.6-minute logs: two logs
        "grid": run("grid", "grid", 1.2, 3, warmup_s=30, log_minutes=0.6),
        "grid_again": run("grid_again", "grid", 1.2, 3, warmup_s=30, log_minutes=0.6),
        "grid_other_seed": run("grid_other", "grid", 0.5, 4, warmup_s=20),
        "grid_other_seed_xml": run("grid_other_xml", "grid", 0.5, 4, warmup_s=20, fcd_format="xml"),
        "ingolstadt": run("ingolstadt", "ingolstadt", 1.0, 1, warmup_s=30),
    }


def tracks(result: SimulationResult) -> pl.DataFrame:
    return pl.read_parquet(result.tracks)


def lanes(result: SimulationResult) -> list[dict]:
    doc = json.loads(result.lanes.read_text())
    assert doc["type"] == "FeatureCollection"
    return doc["features"]


def steps(t: pl.DataFrame) -> pl.DataFrame:
    """Consecutive rows of each object within a log, with displacement and time step."""
    return (
        t.sort("log", "object_id", "t_ms")
        .with_columns(
            dt=pl.col("t_ms").diff().over("log", "object_id") / 1000.0,
            dx=pl.col("x").diff().over("log", "object_id"),
            dy=pl.col("y").diff().over("log", "object_id"),
        )
        .drop_nulls("dt")
    )


def segments(features: list[dict], types: set[str]) -> np.ndarray:
    rows = []
    for f in features:
        if f["properties"]["type"] in types:
            c = np.asarray(f["geometry"]["coordinates"], dtype=float)
            rows.append(np.hstack([c[:-1], c[1:]]))
    return np.vstack(rows)


def distance_to_segments(points: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest segment (vectorised over points x segments)."""
    a, b = seg[None, :, :2], seg[None, :, 2:]
    p = points[:, None, :]
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.sqrt(((p - closest) ** 2).sum(-1)).min(axis=1)


# --- the pieces that need no SUMO run ------------------------------------------------------------


def test_reachability_follows_the_condensation_of_the_edge_graph():
    # d -> a -> b <-> c, and e alone: {b, c} is one component
    succ = {"a": ["b"], "b": ["c"], "c": ["b"], "d": ["a"], "e": []}
    reach = Reachability(list(succ), succ)
    comp = reach.component
    assert comp["b"] == comp["c"] and len({comp[n] for n in "abde"}) == 4

    def can(a: str, b: str) -> bool:
        return bool(reach.reachable(np.array([comp[a]]), np.array([comp[b]]))[0])

    assert can("d", "c") and can("a", "b") and can("c", "b") and can("b", "c")
    assert not can("c", "a") and not can("a", "d") and not can("e", "a") and not can("d", "e")


def _fcd(ids, xs, ys, angles, length, speed=None):
    n = len(xs)
    return pl.DataFrame({
        "id": ids, "time": np.arange(n) * 0.1, "x": np.asarray(xs, float), "y": np.asarray(ys, float),
        "angle": np.asarray(angles, float), "length": np.full(n, length),
        "speed": np.zeros(n) if speed is None else np.asarray(speed, float), "class": ["car"] * n,
    })


def test_body_pose_puts_the_centre_half_a_path_length_behind_the_bumper():
    # front drives north from (0, 0) to (0, 10), turns, and goes east to (3, 10): a 4 m car
    front = [(0.0, y) for y in range(0, 11)] + [(x, 10.0) for x in (1.0, 2.0, 3.0)]
    f = _fcd(["car1"] * len(front), [p[0] for p in front], [p[1] for p in front], [0.0] * 11 + [90.0] * 3, 4.0)
    posed = body_pose(f, pl.lit(True))
    first, straight, turned = posed.row(0, named=True), posed.row(8, named=True), posed.row(13, named=True)
    # before it has travelled a length, the rear is on the straight it departed along
    assert first["x"] == pytest.approx(0.0) and first["y"] == pytest.approx(-2.0) and first["angle"] == 0.0
    assert straight["y"] == pytest.approx(6.0) and straight["angle"] == pytest.approx(0.0)
    # after the turn: front (3, 10), rear 4 m back along the path at (0, 9)
    assert (turned["x"], turned["y"]) == (pytest.approx(1.5), pytest.approx(9.5))
    assert turned["angle"] == pytest.approx(np.degrees(np.arctan2(3.0, 1.0)))  # compass, from rear to front
    walkers = body_pose(f, pl.lit(False))
    assert walkers.get_column("x").to_list() == f.get_column("x").to_list()


def test_walker_jumps_are_walked_off_and_counted():
    x = np.arange(60) * 0.1  # 1 m/s east
    x[30:] += 2.0  # SUMO moves the walker 2 m in one step
    f = _fcd(["ped1"] * 60, x, np.zeros(60), np.full(60, 90.0), 0.25, speed=np.ones(60))
    smoothed, stats = smooth_walker_jumps(f, pl.lit(True), hz=10.0)
    assert stats == {"count": 1, "max_m": 2.1}
    steps_m = np.diff(smoothed.get_column("x").to_numpy())
    assert steps_m.max() <= 0.2 + 1e-9  # own 0.1 m per step plus at most 1 m/s of catching up
    assert smoothed.get_column("x").to_numpy()[-1] == pytest.approx(x[-1])  # back on SUMO's path after
    assert smoothed.get_column("x").to_numpy()[29] == x[29]  # nothing changes before the jump


# --- files and their agreement -------------------------------------------------------------------


def test_outputs_exist_with_the_documented_columns(sims):
    result = sims["grid"]
    for name in OUTPUT_FILES:
        assert (result.out_dir / name).stat().st_size > 0, name
    t = tracks(result)
    assert tuple(t.columns) == TRACK_COLUMNS
    assert t.schema["t_ms"] == pl.Int64 and t.schema["x"] == pl.Float64 and t.schema["angle"] == pl.Float32
    assert t.height == result.rows > 10_000
    assert t.null_count().sum_horizontal().item() == 0
    # a city mix: every kind of road user shows up in 2 minutes of a generated grid
    assert {"car", "pedestrian", "bicycle"} <= set(t.get_column("class").unique())
    assert not (result.out_dir / "sumo" / "fcd.parquet").exists()  # raw FCD removed once converted


def test_tracks_are_gap_free_runs_on_the_time_grid(sims):
    result = sims["grid"]
    t = tracks(result)
    # 1.2 recorded minutes in 0.6-minute logs
    assert result.logs == ["grid-s3-000", "grid-s3-001"]
    by_log = t.group_by("log").agg(lo=pl.col("t_ms").min(), hi=pl.col("t_ms").max()).sort("log")
    assert by_log.get_column("lo").to_list() == [EPOCH_MS, EPOCH_MS + 36_000]
    assert by_log.get_column("hi").to_list() == [EPOCH_MS + 35_900, EPOCH_MS + 71_900]
    assert ((t.get_column("t_ms") - EPOCH_MS) % 100 == 0).all()  # 10 Hz grid
    # each object appears once per time, and its rows are consecutive steps: no gaps, no repeats
    assert t.select(pl.struct("log", "t_ms", "object_id").is_unique().all()).item()
    assert (steps(t).get_column("dt") == 0.1).all()
    # rows are sorted by log, time, object
    assert t.equals(t.sort("log", "t_ms", "object_id"))


def test_speed_and_heading_follow_the_mapping_conventions(sims):
    """Positions, speed and heading agree once read in the units the mapping states."""
    result = sims["grid"]
    mapping = tomllib.loads(result.mapping.read_text())["tracks"]
    assert mapping["speed"]["unit"] == "m/s"
    assert mapping["heading"] == {"column": "angle", "unit": "deg", "convention": "compass"}
    s = steps(tracks(result))
    disp_speed = np.hypot(s["dx"].to_numpy(), s["dy"].to_numpy()) / s["dt"].to_numpy()
    error = np.abs(disp_speed - s["speed"].to_numpy())
    assert np.median(error) < 0.02 and np.quantile(error, 0.99) < 1.0
    walker = (s["class"] == "pedestrian").to_numpy()
    moving = (disp_speed > 2.0) & ~walker
    motion_enu = np.arctan2(s["dy"].to_numpy(), s["dx"].to_numpy())[moving]
    heading_enu = np.radians(90.0 - s["angle"].to_numpy().astype(float))[moving]  # compass -> ENU
    diff = np.degrees(np.abs(np.angle(np.exp(1j * (motion_enu - heading_enu)))))
    assert np.quantile(diff, 0.9) < 2.0
    assert np.quantile(diff, 0.99) < 15.0  # a box centre drifts off its heading in tight turns
    # nothing teleports: no vehicle moves faster than 45 m/s between steps, no walker faster than 4 m/s
    assert disp_speed[~walker].max() < 45.0
    assert disp_speed[walker].max() < 4.0


def test_class_sizes_and_speeds_are_plausible(sims):
    t = tracks(sims["grid"])
    per_class = t.group_by("class").agg(
        pl.col("length").min().alias("lmin"), pl.col("length").max().alias("lmax"),
        pl.col("speed").quantile(0.95).alias("v95"),
    )
    row = {r["class"]: r for r in per_class.to_dicts()}
    assert 3.5 < row["car"]["lmin"] <= row["car"]["lmax"] < 5.5
    assert 0.1 < row["pedestrian"]["lmax"] < 0.5 and 0.5 < row["pedestrian"]["v95"] < 2.2
    assert 1.5 < row["bicycle"]["lmin"] and row["bicycle"]["v95"] < 8.0
    if "bus" in row:
        assert row["bus"]["lmin"] >= 12.0


def test_mapping_toml_names_existing_columns_and_canonical_types(sims):
    result = sims["grid"]
    mapping = tomllib.loads(result.mapping.read_text())
    t = tracks(result)
    spec = mapping["tracks"]
    for key in ("log_id", "track_id", "x", "y", "length", "width"):
        assert spec[key] in t.columns, key
    for key in ("timestamp", "heading", "speed", "object_type"):
        assert spec[key]["column"] in t.columns, key
    assert spec["timestamp"]["unit"] == "ms"
    values = spec["object_type"]["values"]
    assert set(t.get_column("class").unique()) <= set(values)  # no label left unmapped
    assert values == CLASS_VALUES
    assert {ObjectType.parse(v) for v in values.values()} >= {
        ObjectType.VEHICLE, ObjectType.PEDESTRIAN, ObjectType.CYCLIST, ObjectType.BUS, ObjectType.TRUCK,
        ObjectType.MOTORCYCLIST,
    }
    m = mapping["map"]
    assert m["format"] == "geojson"
    props = lanes(result)[0]["properties"]
    for key in ("lane_id", "successors", "predecessors", "left_neighbours", "right_neighbours", "is_intersection"):
        assert m[key] in props, key
    lane_types = {f["properties"][m["lane_type"]["property"]] for f in lanes(result)}
    assert lane_types <= set(m["lane_type"]["values"])
    assert {LaneType.parse(v) for v in m["lane_type"]["values"].values()} >= {
        LaneType.VEHICLE, LaneType.BIKE, LaneType.PEDESTRIAN,
    }
    assert mapping["resample"] == {"hz": 10, "max_gap": 0.5}


def test_lanes_geojson_is_a_consistent_lane_graph(sims):
    features = lanes(sims["grid"])
    ids = [f["properties"]["id"] for f in features]
    assert len(ids) == len(set(ids)) == sims["grid"].lane_count
    known = set(ids)
    incoming: dict[str, set[str]] = {i: set() for i in ids}
    for f in features:
        assert f["geometry"]["type"] == "LineString" and len(f["geometry"]["coordinates"]) >= 2
        p = f["properties"]
        assert set(p["next"]) <= known and set(p["prev"]) <= known and set(p["neighbours"]) <= known
        assert p["in_junction"] == p["id"].startswith(":")  # SUMO names junction-internal lanes ":..."
        for n in p["next"]:
            incoming[n].add(p["id"])
    for f in features:  # predecessors are exactly the inverse of successors
        assert set(f["properties"]["prev"]) == incoming[f["properties"]["id"]]
    road = [f for f in features if f["properties"]["type"] == "road" and not f["properties"]["in_junction"]]
    # a vehicle lane entering a junction continues on an internal lane of that junction
    entering = [f for f in road if f["properties"]["next"]]
    assert entering and all(n.startswith(":") for f in entering for n in f["properties"]["next"])
    types = {f["properties"]["type"] for f in features}
    assert {"road", "sidewalk", "crossing"} <= types


def test_vehicles_drive_on_the_lanes_of_the_map(sims):
    """tracks and lanes share one metric frame: vehicle positions lie on road lane centre lines."""
    result = sims["grid"]
    t = tracks(result).filter(pl.col("class").is_in(VEHICLE_CLASSES)).sample(800, seed=0)
    points = t.select("x", "y").to_numpy()
    d = distance_to_segments(points, segments(lanes(result), {"road"}))
    assert np.quantile(d, 0.99) < 2.0  # within half a lane of a centre line (lane changes included)
    walkers = tracks(result).filter(pl.col("class") == "pedestrian").sample(400, seed=0).select("x", "y")
    to_road = distance_to_segments(walkers.to_numpy(), segments(lanes(result), {"road"}))
    to_walk = distance_to_segments(walkers.to_numpy(), segments(lanes(result), {"sidewalk", "crossing"}))
    assert np.mean(to_walk < to_road) > 0.9  # walkers keep to sidewalks and crossings


def test_meta_counts_agree_with_the_tracks(sims):
    result = sims["grid"]
    meta = json.loads(result.meta.read_text())
    t = tracks(result)
    assert meta["rows"] == t.height
    objects = t.group_by("class").agg(pl.col("object_id").n_unique())
    assert meta["objects"] == dict(objects.iter_rows()) == result.objects
    assert [log["log"] for log in meta["logs"]] == result.logs
    assert sum(log["rows"] for log in meta["logs"]) == t.height
    assert meta["seed"] == 3 and meta["network"]["kind"] == "generated" and meta["minutes"] == 1.2
    assert meta["sumo_version"].count(".") == 2
    # every trip drawn was routable: SUMO loaded and inserted every vehicle, dropped no person
    vehicles = sum(v for k, v in meta["trips"].items() if k != "ped")
    assert int(meta["sumo_statistics"]["vehicles"]["loaded"]) == vehicles
    assert int(meta["sumo_statistics"]["persons"]["loaded"]) == meta["trips"]["ped"]
    log = (result.out_dir / "sumo" / "sumo.log").read_text()
    assert "No connection" not in log and "Error" not in log


def test_emp_import_logs_reads_the_simulation_as_written(sims, tmp_path, capsys):
    """The user path end to end: the files go into `emp import logs` as they are, nothing is reported
    as bad input, and the store holds every log, object, class and lane of the simulation."""
    from emp_data.store import open_store

    result = sims["grid"]
    store_path = tmp_path / "store"
    code, out, err = emp_in_process(capsys, "import", "logs", "--tracks", str(result.tracks), "--mapping",
                                    str(result.mapping), "--map", str(result.lanes), "--out", str(store_path),
                                    "--strict")
    assert code == 0, err
    store = open_store(store_path)
    assert len(store) == len(result.logs)
    assert sorted(store.column("scenes", "log_id").tolist()) == result.logs
    agents = store.polars("agents")
    t = tracks(result)
    assert agents.height == t.select("log", "object_id").unique().height
    expected = {int(ObjectType.parse(CLASS_VALUES[c])) for c in t.get_column("class").unique()}
    assert set(agents.get_column("object_type").unique().to_list()) == expected
    # one map, stored once for both logs, its lanes longer than 30 m cut into pieces (the default)
    from emp_sim.lane_split import split_lane_features

    assert store.polars("lanes").height == len(split_lane_features(lanes(result), 30.0)[0]) > result.lane_count
    links = store.polars("lane_links")
    assert (links.get_column("target") >= 0).all()  # every successor / neighbour id resolved


# --- determinism -----------------------------------------------------------------------------------


def test_same_seed_gives_byte_identical_files(sims):
    a, b = sims["grid"], sims["grid_again"]
    for name in OUTPUT_FILES:
        assert (a.out_dir / name).read_bytes() == (b.out_dir / name).read_bytes(), name


def test_another_seed_gives_other_roads_and_traffic(sims):
    a, b = sims["grid"], sims["grid_other_seed"]
    meta_a, meta_b = (json.loads(r.meta.read_text()) for r in (a, b))
    assert meta_a["network"]["netgenerate_args"] != meta_b["network"]["netgenerate_args"]
    assert a.lanes.read_bytes() != b.lanes.read_bytes()
    assert b.logs == ["grid-s4-000"]
    assert not tracks(a).head(1000).equals(tracks(b).head(1000))


def test_xml_fcd_gives_the_same_tracks_as_parquet_fcd(sims):
    """The fallback for SUMO builds without Parquet reads the same simulation to the same rows."""
    a, b = tracks(sims["grid_other_seed"]), tracks(sims["grid_other_seed_xml"])
    assert a.height == b.height
    assert a.select("log", "t_ms", "object_id", "class").equals(b.select("log", "t_ms", "object_id", "class"))
    for col in ("x", "y", "speed"):
        np.testing.assert_allclose(a[col].to_numpy(), b[col].to_numpy(), atol=2e-3)
    angle_diff = (a["angle"].to_numpy() - b["angle"].to_numpy() + 180.0) % 360.0 - 180.0
    assert np.abs(angle_diff).max() < 0.1  # headings come from mm-rounded XML positions


# --- real city networks ---------------------------------------------------------------------------


def test_real_city_network_ingolstadt(sims):
    result = sims["ingolstadt"]
    t = tracks(result)
    meta = json.loads(result.meta.read_text())
    assert meta["network"]["kind"] == "shipped" and result.logs == ["ingolstadt-s1-000"]
    classes = set(t.get_column("class").unique())
    assert "car" in classes and "pedestrian" in classes  # an open corridor still gets through traffic
    features = lanes(result)
    assert {"road", "sidewalk", "crossing", "cycleway"} <= {f["properties"]["type"] for f in features}
    assert meta["lanes"]["walkingareas_omitted"] > 0  # reported, not silently dropped
    vehicles = t.filter(pl.col("class").is_in(VEHICLE_CLASSES))
    d = distance_to_segments(vehicles.sample(min(500, vehicles.height), seed=0).select("x", "y").to_numpy(),
                             segments(features, {"road"}))
    assert np.quantile(d, 0.99) < 2.0


def test_real_city_without_walking_areas_gets_them_so_walkers_never_jump(tmp_path, sumo_installed):
    """Braunschweig's shipped network has sidewalks but no walking areas; SUMO would then move walkers
    across a junction in one step. We rebuild it with walking areas."""
    result = simulate(tmp_path / "bs", "braunschweig", 0.5, 2, warmup_s=20)
    meta = json.loads(result.meta.read_text())
    assert meta["network"]["converted_from"].endswith("bs.net.xml")
    assert meta["network"]["file"] == "sumo/braunschweig.walk.net.xml"
    # SUMO's own walker jumps (stripe changes) stay small; without walking areas they are ~30 m
    assert meta["walker_jumps_smoothed"]["max_m"] < 8.0
    s = steps(tracks(result).filter(pl.col("class") == "pedestrian"))
    assert s.height > 1000
    assert (np.hypot(s["dx"].to_numpy(), s["dy"].to_numpy()) / s["dt"].to_numpy()).max() < 4.0


def test_network_file_path_is_accepted(tmp_path, sims):
    """A .net.xml path (here: the grid generated above) works like a name."""
    net_file = sims["grid_other_seed"].out_dir / "sumo" / "grid.net.xml"
    result = simulate(tmp_path / "file", str(net_file), 0.2, 9, warmup_s=10)
    meta = json.loads(result.meta.read_text())
    assert meta["network"]["kind"] == "file" and result.network == "grid"
    assert result.logs == ["grid-s9-000"] and result.rows > 0


# --- CLI ---------------------------------------------------------------------------------------------


def emp_in_process(capsys, *args: str) -> tuple[int, str, str]:
    """The CLI exactly as `emp` runs it (one-line error policy included), without a new interpreter."""
    from emp_cli.app import app
    from emp_cli.console import run_guarded

    code = run_guarded(lambda: app(list(args), standalone_mode=False))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_cli_help_has_an_example(capsys):
    code, out, _ = emp_in_process(capsys, "simulate", "--help")
    assert code == 0
    assert "Example" in out and "emp simulate --out" in out and "--list-networks" in out


def test_cli_lists_the_shipped_networks(capsys, sumo_installed):
    code, out, _ = emp_in_process(capsys, "simulate", "--list-networks")
    assert code == 0
    for name in ("grid", "spider", "random", "braunschweig", "ingolstadt", "berlin"):
        assert name in out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--network", "atlantis"], "unknown network 'atlantis'"),
        (["--minutes", "0"], "--minutes must be a positive number"),
        (["--minutes", "-2"], "--minutes must be a positive number"),
        (["--hz", "3"], "--hz must give a whole number of milliseconds"),
        (["--network", "missing/city.net.xml"], "network file missing/city.net.xml: no such file"),
        (["--fcd-piece-rows", "0"], "--fcd-piece-rows must be at least 1, got 0"),
    ],
)
def test_cli_bad_options_are_one_line_errors(tmp_path, capsys, args, message):
    code, _, err = emp_in_process(capsys, "simulate", "--out", str(tmp_path / "x"), *args)
    assert code == 1
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], err
    assert not (tmp_path / "x").exists()


def test_cli_simulates_prints_a_summary_and_refuses_to_overwrite(tmp_path, capsys, sumo_installed):
    target = tmp_path / "cli"
    code, out, err = emp_in_process(capsys, "simulate", "--out", str(target), "--network", "spider",
                                    "--minutes", "0.2", "--seed", "2", "--warmup", "10", "--fcd-piece-rows", "500")
    assert code == 0, err
    assert "simulated 0.2 min on spider-s2" in out and "rows" in out
    fcd = json.loads((target / "meta.json").read_text())["fcd_rows"]
    # where SUMO's rows went, in the summary: recorded, and the warm-up's left out
    assert f"SUMO output: {fcd['fcd_rows']:,} rows -> {fcd['kept_rows']:,} recorded" in out
    assert fcd["before_recording"] > 0 and f"{fcd['before_recording']:,} in the warm-up" in out
    assert all((target / name).exists() for name in OUTPUT_FILES)
    code, _, err = emp_in_process(capsys, "simulate", "--out", str(target), "--network", "spider",
                                  "--minutes", "0.2")
    assert code == 1 and "--overwrite" in err


def test_missing_sumo_names_the_extra_to_install(tmp_path):
    """Without the eclipse-sumo and sumolib packages (and no SUMO_HOME) the command says what to install."""
    code = (
        "import sys; sys.modules['sumo'] = None; sys.modules['sumolib'] = None\n"  # None: import fails
        "from emp_cli.app import main\n"
        f"sys.argv = ['emp', 'simulate', '--out', {str(tmp_path / 'x')!r}]\n"
        "main()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "SUMO_HOME"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, env=env,
                         timeout=120)
    assert out.returncode == 1
    lines = [line for line in out.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and 'pip install "emp-toolkit[sim]"' in lines[0], out.stderr
