"""End to end: a short `emp simulate` run (real SUMO) imported with `emp import logs` and the files the
simulator wrote (tracks.parquet, lanes.geojson, mapping.toml): the user path of the demo."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

pytest.importorskip("sumo", reason="Eclipse SUMO (extra 'sim') is not installed")

from emp_cli.app import app  # noqa: E402
from emp_data.schema import LinkKind, ObjectType  # noqa: E402
from emp_data.store import open_store  # noqa: E402
from emp_data.validate import validate_store  # noqa: E402
from emp_sim.sumo import simulate  # noqa: E402


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("sim") / "grid", "grid", 0.5, 7, warmup_s=20)


@pytest.mark.slow
def test_simulated_fleet_imports_end_to_end(sim, tmp_path):
    out = tmp_path / "sim.emp"
    res = CliRunner().invoke(
        app,
        [
            "import", "logs", "--tracks", str(sim.tracks), "--mapping", str(sim.mapping),
            "--map", str(sim.lanes), "--out", str(out), "--max-lane-length", "off",
        ],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert validate_store(out).ok
    status = (tmp_path / "sim.emp.status.csv").read_text().splitlines()
    assert status == ["scene_id,file,reason"]  # a clean simulation has no problems

    store = open_store(out)
    tracks = pl.read_parquet(sim.tracks)
    assert len(store) == len(sim.logs) and store.attrs["hz"] == 10.0
    mapping_values = {"car", "van", "truck", "bus", "motorbike", "bicycle", "pedestrian"}
    assert set(tracks["class"].unique()) <= mapping_values
    want_type = {
        "car": ObjectType.VEHICLE, "van": ObjectType.VEHICLE, "truck": ObjectType.TRUCK, "bus": ObjectType.BUS,
        "motorbike": ObjectType.MOTORCYCLIST, "bicycle": ObjectType.CYCLIST, "pedestrian": ObjectType.PEDESTRIAN,
    }  # fmt: skip
    for scene in store.scenes(range(len(store))):
        rows = tracks.filter(pl.col("log") == scene.scene_id)
        d = scene.dense()
        a, t = np.nonzero(d["valid"])
        got = pl.DataFrame(
            {
                "object_id": scene.agents["track_id"][a].astype(str),
                "t_ms": scene.timestamps_ns[t] // 1_000_000,
                "sx": d["x"][a, t],
                "sy": d["y"][a, t],
                "sh": d["heading"][a, t].astype(float),
                "sv": np.hypot(d["vx"][a, t], d["vy"][a, t]).astype(float),
            }
        )
        j = rows.with_columns(pl.col("object_id").cast(pl.String)).join(got, on=["object_id", "t_ms"])
        # FCD is on the 10 Hz grid: every row is exactly one state, none invented
        assert j.height == rows.height == got.height
        assert np.abs(j["sx"] - j["x"]).max() < 1e-6 and np.abs(j["sy"] - j["y"]).max() < 1e-6
        enu = np.pi / 2 - np.radians(j["angle"].to_numpy())  # SUMO angles are compass degrees
        assert np.abs(np.angle(np.exp(1j * (j["sh"].to_numpy() - enu)))).max() < 1e-5
        assert np.abs(j["sv"] - j["speed"]).max() < 1e-4
        first = rows.group_by("object_id").agg(pl.col("class").first()).sort("object_id")
        types = dict(zip(scene.agents["track_id"].astype(str), scene.agents["object_type"], strict=True))
        for oid, cls in first.iter_rows():
            assert types[str(oid)] == int(want_type[cls]), (oid, cls)

    # the map: every lane once, links and sides as the GeoJSON says
    features = json.loads(Path(sim.lanes).read_text())["features"]
    m = store[0].map
    assert m.num_lanes == len(features) == len(store.column("lanes", "lane_id"))
    by_id = {f["properties"]["id"]: f["properties"] for f in features}
    for i in range(0, m.num_lanes, max(1, m.num_lanes // 50)):
        props = by_id[str(m.lanes["lane_id"][i])]
        assert m.links_of(i, LinkKind.SUCCESSOR) == [str(x) for x in props["next"]]
        assert m.links_of(i, LinkKind.LEFT_NEIGHBOUR) == ([props["left"]] if props["left"] else [])
        assert bool(m.lanes["is_intersection"][i]) == bool(props["in_junction"])
    assert math.isclose(
        float(m.lane_points["x"].min()), min(c[0] for f in features for c in f["geometry"]["coordinates"])
    )
