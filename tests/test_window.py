"""emp window: counts against closed forms, gaps, logs, rate change, focal policies, and the store."""

from __future__ import annotations

import math

import numpy as np
import pytest

from emp_data.errors import ConfigError, InputError
from emp_data.scene import Scene
from emp_data.schema import ObjectType, TrackCategory
from emp_data.transforms.testing import Track, constant_velocity_log, log_timestamps
from emp_data.transforms.window import WindowConfig, WindowReport, window_scene, window_scenes

VEH, PED, STATIC = int(ObjectType.VEHICLE), int(ObjectType.PEDESTRIAN), int(ObjectType.STATIC)


def _starts_in(lo: int, hi: int, stride: int) -> int:
    """How many multiples of `stride` lie in [lo, hi] (closed form)."""
    if hi < lo:
        return 0
    return hi // stride - math.ceil(lo / stride) + 1


def _log_tracks(prefix: str) -> list[Track]:
    return [
        Track(f"{prefix}car", VEH, 0.0, 0.0, 10.0, 0.0),  # moves the whole log
        Track(f"{prefix}slow", VEH, 5.0, 3.5, 0.1, 0.0),  # 1.09 m per window: below min_motion
        Track(f"{prefix}parked", VEH, 50.0, 7.0, 0.0, 0.0),
        Track(f"{prefix}walker", PED, 0.0, -3.0, 1.2, 0.0, birth_step=37, death_step=390),
        Track(f"{prefix}cone", STATIC, 20.0, 0.0, 0.5, 0.0),  # moves but is not a focal type
        Track(f"{prefix}late", VEH, 0.0, 3.5, -8.0, 0.0, birth_step=250),
    ]


def test_window_counts_match_closed_form_and_never_cross_gap_or_log():
    hz, n_steps, gap_at = 10.0, 600, 260
    logs = [
        constant_velocity_log("logA", _log_tracks("A"), n_steps, hz, gaps=[(gap_at, 4.0)]),
        constant_velocity_log("logB", _log_tracks("B"), 300, hz),
    ]
    cfg = WindowConfig(history_s=5, future_s=6, stride_s=1, hz=10, min_motion=2.0)
    report = WindowReport()
    out = list(window_scenes(logs, cfg, report))

    W, S = 110, 10
    expected_windows = 0
    expected_scenarios = 0
    for log, segments in ((logs[0], [(0, gap_at), (gap_at, n_steps)]), (logs[1], [(0, 300)])):
        tracks = _log_tracks(log.scene_id[-1])
        n_log = log.num_steps
        for a, b in segments:
            expected_windows += _starts_in(0, b - a - W, S)
            for tr in tracks:
                death = n_log if tr.death_step is None else tr.death_step
                moved = math.hypot(tr.vx, tr.vy) * (W - 1) / hz
                if tr.object_type == STATIC or moved < cfg.min_motion:
                    continue
                # window [a+s, a+s+W) inside the segment and inside the track's life
                lo = max(0, tr.birth_step - a)
                hi = min(b - a, death - a) - W
                expected_scenarios += _starts_in(lo, hi, S)
    assert report.windows == expected_windows == 16 + 24 + 20
    assert report.scenarios == len(out) == expected_scenarios
    assert report.gaps == 1 and report.segments == 3
    assert report.windows_without_focal == 0

    period = int(1e9 / hz)
    for s in out:
        assert s.num_steps == 110 and s.current_step == 49
        assert (np.diff(s.timestamps_ns) == period).all(), "a window spans a gap"
        prefix = s.log_id[-1]
        assert all(str(t).startswith(prefix) for t in s.agents["track_id"]), "a window mixes logs"
        src = logs[0] if s.log_id == "logA" else logs[1]
        assert s.map is src.map  # windows of a log share its map object
        cats = s.agents["category"]
        assert (cats == int(TrackCategory.FOCAL)).sum() == 1 and cats[s.focal_agent] == int(TrackCategory.FOCAL)
        # the focal's positions are the known motion at the window's own timestamps
        tr = next(t for t in _log_tracks(prefix) if t.track_id == s.agents["track_id"][s.focal_agent])
        d = s.dense()
        t_s = (s.timestamps_ns - src.timestamps_ns[0]) / 1e9
        np.testing.assert_allclose(d["x"][s.focal_agent], tr.x0 + tr.vx * t_s, atol=1e-9)
        assert d["valid"][s.focal_agent].all()
    ids = [s.scene_id for s in out]
    assert len(set(ids)) == len(ids)


def test_window_without_eligible_focal_is_counted_not_written():
    tracks = [Track("parked", VEH, 0, 0, 0, 0), Track("cone", STATIC, 0, 3, 2, 0)]
    log = constant_velocity_log("quiet", tracks, 200, 10.0)
    report = WindowReport()
    out = list(window_scene(log, WindowConfig(), report))
    assert out == []
    assert report.windows == _starts_in(0, 200 - 110, 10) == 10
    assert report.windows_without_focal == report.windows


def test_decimation_copies_rows_exactly():
    tracks = [Track("car", VEH, 1.0, 2.0, 7.3, -1.1), Track("walker", PED, 0, 0, 1.0, 0.5, birth_step=3)]
    log = constant_velocity_log("fast", tracks, 400, 20.0)
    out = list(window_scene(log, WindowConfig(hz=10.0)))
    assert out
    src = log.dense()
    t_src = log.timestamps_ns
    for s in out:
        assert s.hz == 10.0 and s.num_steps == 110
        d = s.dense()
        # every target step is a source step (20 Hz / 10 Hz = 2): bit-identical values
        idx = np.searchsorted(t_src, s.timestamps_ns)
        assert (t_src[idx] == s.timestamps_ns).all()
        for a, tid in enumerate(s.agents["track_id"]):
            i = list(log.agents["track_id"]).index(tid)
            v = d["valid"][a]
            assert np.array_equal(d["x"][a][v], src["x"][i, idx][v])
            assert np.array_equal(d["heading"][a][v], src["heading"][i, idx][v])


@pytest.mark.parametrize("src_hz,dst_hz", [(10.0, 4.0), (10.0, 25.0), (15.0, 10.0)])
def test_interpolation_keeps_constant_velocity_exact(src_hz, dst_hz):
    tracks = [Track("car", VEH, -3.0, 1.0, 9.0, 2.0), Track("bike", int(ObjectType.CYCLIST), 4, 4, -3.0, 0.7)]
    n = int(30 * src_hz)
    log = constant_velocity_log("rate", tracks, n, src_hz)
    cfg = WindowConfig(history_s=2.0, future_s=3.0, stride_s=2.0, hz=dst_hz)
    out = list(window_scene(log, cfg))
    assert out
    for s in out:
        assert s.num_steps == round(5.0 * dst_hz) and s.current_step == round(2.0 * dst_hz) - 1
        assert np.allclose(np.diff(s.timestamps_ns), 1e9 / dst_hz, atol=1)
        d = s.dense()
        t_s = (s.timestamps_ns - log.timestamps_ns[0]) / 1e9
        for a, tid in enumerate(s.agents["track_id"]):
            tr = next(t for t in tracks if t.track_id == tid)
            assert d["valid"][a].all()
            np.testing.assert_allclose(d["x"][a], tr.x0 + tr.vx * t_s, atol=1e-6)
            np.testing.assert_allclose(d["y"][a], tr.y0 + tr.vy * t_s, atol=1e-6)
            np.testing.assert_allclose(d["vx"][a], tr.vx, atol=1e-5)


def _scene_from_arrays(heading: np.ndarray, valid: np.ndarray, hz: float, x: np.ndarray | None = None) -> Scene:
    n = len(heading)
    pos = np.zeros((1, n, 2))
    pos[0, :, 0] = np.arange(n) * 1.0 if x is None else x
    return Scene.from_dense(
        "turn", ["car"], np.array([VEH]), np.array([int(TrackCategory.UNSCORED)]), pos,
        heading[None], np.ones((1, n, 2)), valid[None], log_timestamps(n, hz), hz,
    )


def test_heading_interpolated_on_the_circle_and_gaps_in_a_track_stay_invalid():
    n = 60
    heading = np.where(np.arange(n) % 2 == 0, np.pi - 0.02, -np.pi + 0.02)  # straddles +-pi
    valid = np.ones(n, dtype=bool)
    valid[31] = False  # a missing state inside the track
    scene = _scene_from_arrays(heading, valid, 10.0)
    # 10 Hz -> 20 Hz: odd target steps lie halfway between two source steps
    cfg = WindowConfig(history_s=1.0, future_s=1.95, stride_s=0.5, hz=20.0, min_motion=0.5, focal="moving")
    report = WindowReport()
    list(window_scene(scene, cfg, report))
    from emp_data.transforms.resample import resample_runs, scene_runs

    runs = resample_runs(scene_runs(scene, 0, n), 10.0, 20.0)
    h = runs.states["heading"].astype(np.float64)
    v = runs.states["valid"]
    half = np.arange(len(h)) % 2 == 1
    # the midpoint of pi-0.02 and -pi+0.02 on the circle is +-pi, never 0
    assert np.all(np.abs(np.abs(h[half & v]) - np.pi) < 1e-6)
    assert np.all(np.abs(h) <= np.pi)
    # steps next to the missing source step 31 (targets 61, 62, 63) are invalid, and zero
    assert not v[61:64].any() and v[60] and v[64]
    assert (runs.states["x"][61:64] == 0).all()
    # a window whose focal would need the missing state is not a focal window
    assert report.windows_without_focal > 0


def test_policies_max_focal_and_scored():
    tracks = [
        Track("a", VEH, 0, 0, 5.0, 0), Track("b", VEH, 0, 3.5, 12.0, 0), Track("c", VEH, 0, 7, 8.0, 0),
        Track("p", PED, 0, -3, 0.0, 0), Track("d", VEH, 0, 10, 3.0, 0, birth_step=100),
    ]
    log = constant_velocity_log("pol", tracks, 111, 10.0)  # exactly two windows at stride 0.1 s
    cfg = WindowConfig(stride_s=0.1, max_focal_per_window=2, scored=True, radius=None)  # no crop: d is kept
    out = list(window_scene(log, cfg))
    assert len(out) == 4  # 2 windows x the 2 most moving (b then c)
    assert [s.agents["track_id"][s.focal_agent] for s in out] == ["b", "c", "b", "c"]
    s = out[0]
    cats = dict(zip(s.agents["track_id"], s.agents["category"], strict=True))
    assert cats["b"] == TrackCategory.FOCAL
    assert cats["a"] == cats["c"] == TrackCategory.SCORED  # valid over the window, focal types
    assert cats["p"] == TrackCategory.SCORED  # pedestrians are a focal type; scored needs no motion
    assert cats["d"] == TrackCategory.UNSCORED  # appears late: not valid over the whole window

    # `given` keeps the source focal and the source categories
    given_log = Scene(**{**log.__dict__, "focal_agent": 0})
    given_log.agents = dict(log.agents)
    given_log.agents["category"] = np.array([3, 2, 1, 1, 0], dtype=np.int8)
    out = list(window_scene(given_log, WindowConfig(stride_s=0.1)))
    assert len(out) == 2
    assert all(s.agents["track_id"][s.focal_agent] == "a" for s in out)
    assert list(out[0].agents["category"][:4]) == [3, 2, 1, 1]


def test_bad_options_and_inputs_are_clear_errors():
    log = constant_velocity_log("e", [Track("a", VEH, 0, 0, 5, 0)], 200, 10.0)
    with pytest.raises(ConfigError, match="whole number of steps"):
        list(window_scene(log, WindowConfig(history_s=0.55)))
    with pytest.raises(ConfigError, match="focal policy"):
        list(window_scene(log, WindowConfig(focal="random")))
    with pytest.raises(InputError, match="no focal agent"):
        list(window_scene(log, WindowConfig(focal="given")))
    bad = Scene(**{**log.__dict__, "timestamps_ns": log.timestamps_ns[::-1].copy()})
    with pytest.raises(InputError, match="scene e: timestamps do not increase at step 1"):
        list(window_scene(bad, WindowConfig()))


# --- through the store and the CLI ---------------------------------------------------------------


def run_emp(args: list[str], capsys) -> tuple[int, str, str]:
    from emp_cli.app import app
    from emp_cli.console import run_guarded

    code = run_guarded(lambda: app([str(a) for a in args], standalone_mode=False))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def write_logs(path, logs: list[Scene]):
    from emp_data.lineage import make_lineage
    from emp_data.store import StoreWriter

    attrs = {"frame": "global", "hz": float(logs[0].hz), "history_steps": None, "future_steps": None,
             "source": "test-logs", "lineage": make_lineage([], "test", {"logs": len(logs)})}
    with StoreWriter(path, attrs) as w:
        w.append(logs)


def files_bytes(root) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def log_store(tmp_path):
    logs = [
        constant_velocity_log("logA", _log_tracks("A"), 400, 10.0, gaps=[(200, 2.0)]),
        constant_velocity_log("logB", _log_tracks("B"), 250, 10.0),
    ]
    path = tmp_path / "logs"
    write_logs(path, logs)
    return path, logs


def test_window_cli_byte_identical_lineage_name_and_one_map_per_log(tmp_path, log_store, capsys):
    from emp_data.store import open_store
    from emp_data.validate import validate_store

    src, logs = log_store
    args = ["window", src, "--history", 5, "--future", 6, "--stride", 1, "--scored"]
    code, out, err = run_emp([*args, "--out", tmp_path / "w1", "--name", "fleet-w"], capsys)
    assert code == 0, err
    assert "windows without an eligible focal agent" in out
    assert run_emp([*args, "--out", tmp_path / "w2"], capsys)[0] == 0
    b1, b2 = files_bytes(tmp_path / "w1"), files_bytes(tmp_path / "w2")
    assert b1.keys() == b2.keys() and all(b1[k] == b2[k] for k in b1), "same command, different bytes"

    store = open_store("fleet-w")  # registered by --name
    assert validate_store(str(store.path)).ok
    expected = sum(1 for _ in window_scenes(logs, WindowConfig(scored=True)))
    assert len(store) == expected > 0
    a = store.attrs
    assert (a["frame"], a["hz"], a["history_steps"], a["future_steps"]) == ("global", 10.0, 50, 60)
    lin = a["lineage"]
    assert lin["command"] == "emp window" and lin["config"]["history_s"] == 5.0 and lin["config"]["scored"]
    assert lin["parents"][0]["content_hash"] == open_store(src).attrs["lineage"]["content_hash"]
    # the map of each log is stored once, however many windows it has
    assert store.num_rows("lanes") == sum(log.map.num_lanes for log in logs)
    assert store.num_rows("lane_points") == sum(len(log.map.lane_points["x"]) for log in logs)
    # a changed option gives a new content hash
    assert run_emp([*args[:-1], "--out", tmp_path / "w3"], capsys)[0] == 0
    assert open_store(tmp_path / "w3").attrs["lineage"]["content_hash"] != lin["content_hash"]


def test_window_cli_errors_are_one_line(tmp_path, log_store, capsys):
    src, _ = log_store
    code, _, err = run_emp(["window", src, "--out", tmp_path / "x", "--history", 0.55], capsys)
    assert code == 1 and "whole number of steps" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_emp(["window", src, "--out", tmp_path / "x", "--focal-types", "car"], capsys)
    assert code == 1 and "--focal-types: unknown object type 'car'" in err
    assert not (tmp_path / "x").exists()


def test_real_av2_scenario_windows_to_itself_with_given_focal(av2_sample_dir):
    import emp_adapters.argoverse.av2 as av2  # plainly: a broken adapter must fail this test, not skip it
    [item] = av2.find_av2_inputs(av2_sample_dir)
    scene, _ = av2.convert_av2(item)
    report = WindowReport()
    [out] = list(window_scene(scene, WindowConfig(radius=None), report))  # auto -> given: one 5 s + 6 s window
    assert report.per_policy == {"given": 1}
    assert out.num_steps == 110 and out.current_step == 49 == scene.current_step
    assert out.agents["track_id"][out.focal_agent] == scene.agents["track_id"][scene.focal_agent]
    assert out.map is scene.map
    src = {str(t): i for i, t in enumerate(scene.agents["track_id"])}
    d0, d = scene.dense(), out.dense()
    for j, tid in enumerate(out.agents["track_id"]):
        i = src[str(tid)]
        assert np.array_equal(d["x"][j], d0["x"][i]) and np.array_equal(d["valid"][j], d0["valid"][i])
        assert out.agents["category"][j] == scene.agents["category"][i]  # AV2 categories are kept
    assert out.num_agents == int((scene.agents["valid_steps"] > 0).sum())


def test_run_index_clips_exactly_like_a_full_scan():
    from emp_data.transforms.resample import Runs, RunWindows, clip_runs

    rng = np.random.default_rng(3)
    n = 300
    first = rng.integers(0, 5000, n)
    count = np.where(rng.random(n) < 0.1, rng.integers(1500, 4000, n), rng.integers(1, 200, n))
    rows = int(count.sum())
    runs = Runs(
        agent=np.arange(n), first=first, count=count,
        states={"x": rng.normal(size=rows), "valid": rng.random(rows) < 0.9},
        timestamps_ns=np.arange(9000, dtype=np.int64),
    )
    index = RunWindows(runs, 110)
    assert len(index.long) > 0
    for start in range(0, 8000, 137):
        a, b = index.clip(start, start + 110), clip_runs(runs, start, start + 110)
        assert np.array_equal(a.agent, b.agent) and np.array_equal(a.first, b.first)
        assert np.array_equal(a.count, b.count) and np.array_equal(a.states["x"], b.states["x"])
