"""Perception noise of `emp simulate` (emp_sim/noise.py): seeded, its statistics where configured,
and a noisy simulation imports through `emp import logs` with its problems counted, nothing dropped."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from emp_data.errors import ConfigError
from emp_data.scene import Scene
from emp_sim.noise import NoiseConfig, add_noise, measure_tracks, parse_noise, smooth_noise

HZ = 10.0


def _tracks(n_objects: int = 300, seconds: float = 60.0) -> pl.DataFrame:
    """Half the cars parked, half driving at 10 m/s along x, all for the whole log."""
    steps = int(seconds * HZ)
    obj = np.repeat(np.arange(n_objects), steps)
    k = np.tile(np.arange(steps), n_objects)
    moving = obj % 2 == 1
    return pl.DataFrame({
        "log": ["log-000"] * len(obj),
        "t_ms": 1_000_000 + k * 100,
        "object_id": [f"car{i}" for i in obj],
        "x": np.where(moving, k * 1.0, 0.0) + obj * 10.0,
        "y": obj * 5.0,
        "angle": np.full(len(obj), 90.0, dtype=np.float32),
        "speed": np.where(moving, 10.0, 0.0).astype(np.float32),
        "class": ["car"] * len(obj),
    }).sort("log", "t_ms", "object_id")


def _scene(t: pl.DataFrame) -> Scene:
    t = t.sort("object_id", "t_ms")
    ids = t.get_column("object_id").unique(maintain_order=True).to_list()
    times = np.unique(t.get_column("t_ms").to_numpy())
    a = np.searchsorted(np.array(ids, dtype=object).astype(str), t.get_column("object_id").to_numpy().astype(str),
                        sorter=np.argsort(np.array(ids).astype(str)))
    a = np.argsort(np.array(ids).astype(str))[a]
    s = np.searchsorted(times, t.get_column("t_ms").to_numpy())
    pos = np.zeros((len(ids), len(times), 2))
    valid = np.zeros((len(ids), len(times)), dtype=bool)
    heading = np.zeros((len(ids), len(times)))
    vel = np.zeros((len(ids), len(times), 2))
    pos[a, s, 0], pos[a, s, 1] = t.get_column("x").to_numpy(), t.get_column("y").to_numpy()
    enu = np.radians(90.0 - t.get_column("angle").to_numpy().astype(float))
    heading[a, s] = enu
    sp = t.get_column("speed").to_numpy().astype(float)
    vel[a, s, 0], vel[a, s, 1] = sp * np.cos(enu), sp * np.sin(enu)
    valid[a, s] = True
    return Scene.from_dense("log", ids, np.zeros(len(ids), dtype=int), np.ones(len(ids), dtype=int), pos, heading,
                            vel, valid, times * 1_000_000, HZ)


def test_same_seed_same_rows_other_seed_other_rows():
    t = _tracks(40, 20.0)
    a, _ = add_noise(t, NoiseConfig(), seed=3, hz=HZ)
    b, _ = add_noise(t, NoiseConfig(), seed=3, hz=HZ)
    c, _ = add_noise(t, NoiseConfig(), seed=4, hz=HZ)
    assert a.equals(b) and not a.equals(c)
    assert a.columns == t.columns and a.schema == t.schema
    assert a.equals(a.sort("log", "t_ms", "object_id"))


def test_measured_statistics_are_in_the_configured_range():
    cfg = NoiseConfig()
    t = _tracks()
    noisy, summary = add_noise(t, cfg, seed=0, hz=HZ)
    clean = measure_tracks([_scene(t)])
    assert clean.parked_jitter_m == 0 and clean.speed_step_mps == 0
    stats = measure_tracks([_scene(noisy)])
    # parked: within AV2's ranges around its measured values (the defaults were fitted to them on a SUMO
    # run: docs/simulate.md); a change of the model or of the measurement that moves them fails here
    assert stats.parked_vehicles > 100
    assert 0.10 < stats.parked_jitter_m < 0.20  # AV2: 0.153
    assert 0.012 < stats.parked_step_m < 0.035  # AV2: 0.023
    assert 0.06 < stats.parked_heading_step_deg < 0.2  # AV2: 0.11
    # moving at constant speed: the reported speed's step changes are the white speed noise (sqrt 2 sigma)
    assert stats.speed_step_mps == pytest.approx(np.sqrt(2) * cfg.speed_mps, rel=0.1)
    # rows: dropped frames, late starts, occlusions take what they say
    drop_expected = cfg.drop_share * t.height
    assert abs(summary.dropped_frames - drop_expected) < 5 * np.sqrt(drop_expected)
    assert abs(summary.late_tracks - cfg.late_share * 300) < 5 * np.sqrt(300 * 0.3 * 0.7)
    switches_expected = cfg.id_switches_per_min * 300 * 1.0  # 300 tracks of one minute
    assert abs(summary.id_switches - switches_expected) < 5 * np.sqrt(switches_expected)
    # each switch continues the track under a new id (unless an occlusion swallowed the whole fragment)
    renamed = noisy.filter(pl.col("object_id").str.contains("~")).get_column("object_id").n_unique()
    assert 0.9 * summary.id_switches <= renamed <= summary.id_switches
    assert summary.tracks_out == noisy.select("log", "object_id").unique().height == 300 + renamed
    assert summary.rows_out == noisy.height < t.height
    assert noisy.get_column("speed").min() >= 0
    assert ((noisy.get_column("angle") >= 0) & (noisy.get_column("angle") < 360)).all()


def test_smooth_noise_is_unit_variance_and_stationary_from_the_first_step():
    rng = np.random.default_rng(1)
    starts = np.arange(0, 400 * 50, 50)
    e = smooth_noise(starts, 400 * 50, 10.0, rng).reshape(400, 50)
    assert e.std() == pytest.approx(1.0, rel=0.1)
    assert e[:, 0].std() == pytest.approx(1.0, rel=0.15)  # the burn-in: no quiet start
    assert np.corrcoef(e[:, 0], e[:, 1])[0, 1] > 0.9  # smooth from step to step


def test_off_and_overrides_parse_and_bad_values_are_one_line_errors():
    assert parse_noise("off") is None
    assert parse_noise("default") == NoiseConfig()
    cfg = parse_noise("position_m=0.3, drop_share=0.05, occlusion_s=0.5:2")
    assert cfg.position_m == 0.3 and cfg.drop_share == 0.05 and cfg.occlusion_s == (0.5, 2.0)
    with pytest.raises(ConfigError, match="--noise: expected off, default or key=value"):
        parse_noise("loud")
    with pytest.raises(ConfigError, match="--noise drop_share"):
        parse_noise("drop_share=0.9")
    with pytest.raises(ConfigError, match="--noise position_m: not a number"):
        parse_noise("position_m=big")


@pytest.mark.slow
def test_noisy_simulation_is_seeded_and_imports_with_its_problems_counted(tmp_path):
    pytest.importorskip("sumo", reason="Eclipse SUMO (the extra 'sim') is not installed")
    from emp_adapters.logs.importer import import_logs
    from emp_data.validate import validate_store
    from emp_sim.sumo import simulate

    kw = dict(warmup_s=20, noise=NoiseConfig(), max_lane_length=30.0)
    a = simulate(tmp_path / "a", "grid", 0.4, 6, **kw)
    b = simulate(tmp_path / "b", "grid", 0.4, 6, **kw)
    for name in ("tracks.parquet", "lanes.geojson", "meta.json"):
        assert (a.out_dir / name).read_bytes() == (b.out_dir / name).read_bytes(), name
    # the split lanes.geojson is a consistent lane graph: every link names a feature, prev inverts next
    import json

    features = json.loads(a.lanes.read_text())["features"]
    props = {f["properties"]["id"]: f["properties"] for f in features}
    assert len(props) == len(features) == a.lane_count
    assert any("#" in lane for lane in props) and all(len(f["geometry"]["coordinates"]) >= 2 for f in features)
    for lane, p in props.items():
        assert set(p["next"]) <= set(props) and set(p["prev"]) <= set(props) and set(p["neighbours"]) <= set(props)
        assert all(lane in props[n]["prev"] for n in p["next"])
        assert all(lane in props[q]["next"] for q in p["prev"])
    tracks = pl.read_parquet(a.tracks)
    fragments = tracks.filter(pl.col("object_id").str.contains("~")).get_column("object_id").n_unique()
    assert fragments > 0
    store, report = import_logs(str(a.tracks), a.mapping, tmp_path / "a.emp", map_path=a.lanes,
                                max_lane_length=30.0)
    assert validate_store(str(store.path)).ok
    # every track of the noisy log is in the store: fragments are agents, gaps are invalid steps
    agents = store.polars("agents")
    assert agents.height == tracks.select("log", "object_id").unique().height
    assert report.skipped == 0
    # the occlusions longer than max_gap (0.5 s) are counted as invalid steps, not dropped rows
    assert report.counters["steps invalid inside a track (gaps, jumps)"] > 0
    assert not any(k.startswith("rows dropped") for k in report.counters)
    # the pieces from emp simulate are not split again
    assert report.counters["lanes longer than 30 m, split into pieces"] == 0
    assert len(store.column("lanes", "lane_id")) == a.lane_count
    stats = measure_tracks(list(store.iter_scenes()))
    assert 0.05 < stats.parked_jitter_m < 0.4 and stats.gaps_per_track_min > 0
