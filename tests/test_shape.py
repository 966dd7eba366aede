"""Shaping at fleet scale: the window crop, the block-wise windowing, `emp shape` (one pass) against the
three commands, worker-count independence, the disk budget on a simulated city, kill -9 and --resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from emp_data.store import open_store
from emp_data.transforms import blocks
from emp_data.transforms.filter import FilterConfig, FilterReport, filter_scene
from emp_data.transforms.normalize import normalize_scene
from emp_data.transforms.testing import constant_velocity_log, fleet_log
from emp_data.transforms.window import WindowConfig, WindowReport, window_scene, window_scenes
from tests.test_window import _log_tracks, files_bytes, run_emp, write_logs

REPO = Path(__file__).resolve().parents[1]


def assert_same_scene(a, b) -> None:
    assert a.scene_id == b.scene_id and a.focal_agent == b.focal_agent
    for part in ("agents", "states"):
        ca, cb = getattr(a, part), getattr(b, part)
        assert ca.keys() == cb.keys()
        for k in ca:
            nan = ca[k].dtype.kind == "f"
            assert np.array_equal(ca[k], cb[k], equal_nan=nan), (a.scene_id, part, k)
    assert np.array_equal(a.timestamps_ns, b.timestamps_ns)
    if b.map is not None:  # (block tests pass no map: windowing does not touch it)
        assert np.array_equal(a.map.lanes["lane_id"], b.map.lanes["lane_id"])


def crop_then_filter_equals_filter(scenes, radius: float, **window) -> tuple[WindowReport, FilterReport]:
    cropped, full = WindowReport(), WindowReport()
    fcfg = FilterConfig(radius=radius)
    a = list(window_scenes(scenes, WindowConfig(radius=radius, **window), cropped))
    b = list(window_scenes(scenes, WindowConfig(radius=None, **window), full))
    assert len(a) == len(b) > 0
    fr = FilterReport()
    for x, y in zip(a, b, strict=True):
        assert x.num_agents <= y.num_agents
        assert_same_scene(filter_scene(x, fcfg), filter_scene(y, fcfg, fr))
    assert cropped.agents_in == full.agents_in
    # nothing dropped silently: every agent of a window is kept or counted against one crop rule
    assert cropped.agents_in == cropped.agents_out + cropped.dropped_radius + cropped.dropped_not_observed_at_current
    assert cropped.dropped_radius > 0 and cropped.agents_out < full.agents_out
    return cropped, fr


# --- the crop ------------------------------------------------------------------------------------


def test_crop_then_filter_equals_filter_on_the_real_av2_sample(av2_sample_dir, tmp_path, capsys):
    code, _, err = run_emp(["import", "av2", av2_sample_dir.parent, "--out", tmp_path / "av2"], capsys)
    assert code == 0, err
    [scene] = list(open_store(tmp_path / "av2").iter_scenes())
    for radius in (30.0, 150.0):
        crop, fr = crop_then_filter_equals_filter([scene], radius)
        # the published filter drops what the crop dropped, and more (off-lane): the crop is a superset
        assert fr.agents_out <= crop.agents_out
    # and through the CLI: the stores hold the same scenarios (only the recorded window config differs)
    common = ["--radius", "30"]
    assert run_emp(["window", tmp_path / "av2", "--out", tmp_path / "wc", *common], capsys)[0] == 0
    assert run_emp(["window", tmp_path / "av2", "--out", tmp_path / "wf", "--radius", "0"], capsys)[0] == 0
    for w in ("wc", "wf"):
        assert run_emp(["filter", tmp_path / w, "--out", tmp_path / f"{w}-f", *common], capsys)[0] == 0
    assert_same_store_content(tmp_path / "wc-f", tmp_path / "wf-f")


def assert_same_store_content(a: Path, b: Path) -> None:
    """Every array's bytes equal; the root attributes may differ (lineage)."""
    fa, fb = files_bytes(a), files_bytes(b)
    assert fa.keys() == fb.keys()
    differ = [k for k in fa if fa[k] != fb[k]]
    assert differ == ["zarr.json"], differ


def test_block_windowing_equals_whole_scene_windowing_at_any_rate(tmp_path):
    logs = [constant_velocity_log("logA", _log_tracks("A"), 400, 10.0, gaps=[(200, 2.0)]),
            fleet_log("f", 1.0, hz=20.0, agents_alive=25, seed=2)]
    write_logs(tmp_path / "logs", logs)
    store = open_store(tmp_path / "logs")
    # 20 -> 10 Hz decimation, 10/20 -> 4 Hz and -> 25 Hz interpolation (blocks start on whole source steps)
    for cfg in (WindowConfig(), WindowConfig(hz=4.0, stride_s=0.5), WindowConfig(hz=25.0, stride_s=0.2, radius=30)):
        whole, by_block = WindowReport(), WindowReport()
        ref = list(window_scenes(store.iter_scenes(), cfg, whole))
        got = []
        for b in blocks.plan_blocks(store, cfg, by_block):
            got += blocks.window_block(store, blocks.LogMeta(store, b.scene), b, cfg, None, by_block)
        assert len(got) == len(ref) > 100
        for x, y in zip(ref, got, strict=True):
            assert_same_scene(x, y)
        assert whole.as_dict() == by_block.as_dict()


# --- a simulated city (real SUMO) ----------------------------------------------------------------


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """30 simulated seconds of Berlin (hundreds of objects at once), imported as one log."""
    pytest.importorskip("sumo", reason="Eclipse SUMO (extra 'sim') is not installed")
    from typer.testing import CliRunner

    from emp_cli.app import app

    d = tmp_path_factory.mktemp("city")
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "--out", str(d / "sim"), "--network", "berlin", "--minutes", "0.5",
                              "--warmup", "30", "--seed", "3"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["import", "logs", "--tracks", str(d / "sim" / "tracks.parquet"), "--mapping",
                              str(d / "sim" / "mapping.toml"), "--map", str(d / "sim" / "lanes.geojson"),
                              "--out", str(d / "log")])
    assert res.exit_code == 0, res.output
    return d


def test_city_crop_equivalence_one_pass_equals_three_commands_and_workers(city, tmp_path, capsys):
    log = city / "log"
    opts = ["--stride", "3", "--max-focal-per-window", "20"]
    # crop equivalence on the city, in memory (uncropped windows of a city are large: keep it short)
    [scene] = list(open_store(log).iter_scenes())
    crop_then_filter_equals_filter([scene], 60.0, stride_s=9.0, max_focal_per_window=10)

    three = [
        ["window", log, "--out", tmp_path / "w", *opts],
        ["filter", tmp_path / "w", "--out", tmp_path / "f"],
        ["normalize", tmp_path / "f", "--out", tmp_path / "n"],
    ]
    for args in three:
        code, _, err = run_emp(args, capsys)
        assert code == 0, err
    for workers in ("1", "2"):
        code, out, err = run_emp(["shape", log, "--out", tmp_path / f"s{workers}", *opts, "--workers", workers],
                                 capsys)
        assert code == 0, err
        assert files_bytes(tmp_path / f"s{workers}") == files_bytes(tmp_path / "n"), f"--workers {workers}"
    assert "dropped by the crop: --radius" in out and "removed by --max-lane-distance" in out
    lineage = open_store(tmp_path / "s2").attrs["lineage"]
    assert [s["command"] for s in lineage["stages"]] == ["emp window", "emp filter", "emp normalize"]
    assert lineage["stages"][0]["config"]["radius"] == 150.0 and lineage["stages"][1]["config"]["radius"] == 150.0
    assert lineage["parents"][0]["content_hash"] == open_store(log).attrs["lineage"]["content_hash"]
    # emp window alone: the same bytes with 1 or 2 workers, and the log's map stored once
    assert run_emp(["window", log, "--out", tmp_path / "w2", *opts, "--workers", "2"], capsys)[0] == 0
    assert files_bytes(tmp_path / "w2") == files_bytes(tmp_path / "w")
    assert open_store(tmp_path / "w").num_rows("lanes") == scene.map.num_lanes


def test_city_shapes_with_default_options_inside_the_disk_budget(city, tmp_path, capsys):
    from emp_data.validate import validate_store

    code, out, err = run_emp(["shape", city / "log", "--out", tmp_path / "s", "--workers", "2"], capsys)
    assert code == 0, err
    store = open_store(tmp_path / "s")
    [log] = list(open_store(city / "log").iter_scenes())
    first, count = log.agents["first_step"], log.agents["step_count"]
    mid = log.num_steps // 2
    assert int(((first <= mid) & (first + count > mid)).sum()) >= 300  # hundreds of objects at once
    assert len(store) > 1000  # every moving focal agent of a busy city
    per_scenario = store.size_on_disk() / len(store)
    # The test's budget. An uncropped window of this city is ~1 MB a scenario; the 71 kB (the
    # published .pt per AV2 scenario) is met before lane splitting (58.6 kB) but not with Berlin's lanes
    # split at 30 m, the import default (~76 kB: 1.5x the lane tokens); docs/transforms.md.
    assert per_scenario <= 100_000, f"{per_scenario:.0f} bytes per scenario"
    assert validate_store(str(store.path)).ok
    # --precision float32 (the published .pt's precision): the same scenarios, positions rounded, under 71 kB
    code, _, err = run_emp(["shape", city / "log", "--out", tmp_path / "f", "--workers", "2", "--precision",
                            "float32"], capsys)
    assert code == 0, err
    f32 = open_store(tmp_path / "f")
    assert len(f32) == len(store) and f32.attrs["precision"] == "float32"
    np.testing.assert_array_equal(f32.column("lane_points", "x"),
                                  store.column("lane_points", "x").astype(np.float32).astype(np.float64))
    f32_per_scenario = f32.size_on_disk() / len(f32)
    assert f32_per_scenario <= min(71_000, 0.8 * per_scenario), (f32_per_scenario, per_scenario)
    assert validate_store(str(f32.path)).ok


# --- interruption -------------------------------------------------------------------------------


def _emp(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "emp_cli.app", *args], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)


@pytest.fixture
def busy_log(tmp_path):
    write_logs(tmp_path / "logs", [fleet_log("fleet", 1.4, agents_alive=40, seed=5)])  # ~1,000 scenarios
    return tmp_path / "logs"


def test_kill_minus_9_then_rerun_gives_the_same_bytes(busy_log, tmp_path, capsys):
    opts = ["--radius", "40"]
    assert run_emp(["shape", busy_log, "--out", tmp_path / "ref", *opts], capsys)[0] == 0
    ref = files_bytes(tmp_path / "ref")
    assert len(open_store(tmp_path / "ref")) > 700  # two parts of 512 scenes
    parts = tmp_path / ".out.partial" / "parts"
    for rerun in (["--resume"], []):
        p = _emp("shape", str(busy_log), "--out", str(tmp_path / "out"), *opts)
        deadline = time.time() + 120
        while not list(parts.glob("part-*.npz")) and p.poll() is None and time.time() < deadline:
            time.sleep(0.02)
        assert p.poll() is None, "finished before it could be killed"
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        assert not (tmp_path / "out").exists() and list(parts.glob("part-*.npz"))
        code, out, err = run_emp(["shape", busy_log, "--out", tmp_path / "out", *opts, *rerun], capsys)
        assert code == 0, err
        assert files_bytes(tmp_path / "out") == ref, f"re-run {rerun}"
        assert not parts.parent.exists()
        os.rename(tmp_path / "out", tmp_path / f"done{len(rerun)}")


def test_a_failed_transform_keeps_its_parts_and_resume_finishes_it(busy_log, tmp_path):
    from emp_data.errors import InputError
    from emp_data.transforms.driver import run_transform

    def failing(scenes, fail_after: int | None):
        for k, s in enumerate(window_scenes(scenes, WindowConfig(radius=40.0))):
            if fail_after is not None and k == fail_after:
                raise InputError(f"scene {s.scene_id}: broken on purpose")
            yield normalize_scene(s)  # (a map of its own per scene: nothing shared across a resume point)

    ref = run_transform(busy_log, tmp_path / "ref", command="t", config={}, transform=lambda s: failing(s, None))
    with pytest.raises(InputError):
        run_transform(busy_log, tmp_path / "out", command="t", config={}, transform=lambda s: failing(s, 600))
    assert len(list((tmp_path / ".out.partial" / "parts").glob("part-*.npz"))) == 1  # 512 scenes kept
    out = run_transform(busy_log, tmp_path / "out", command="t", config={}, transform=lambda s: failing(s, None),
                        resume=True)
    assert files_bytes(Path(out.path)) == files_bytes(Path(ref.path))


def test_resume_refuses_to_split_a_shared_map(busy_log, tmp_path, capsys):
    from emp_data.errors import ConfigError
    from emp_data.transforms.driver import run_transform

    def windows(scenes, fail: bool):
        for k, s in enumerate(window_scenes(scenes, WindowConfig(radius=40.0))):
            if fail and k == 550:
                raise KeyboardInterrupt
            yield s

    with pytest.raises(KeyboardInterrupt):
        run_transform(busy_log, tmp_path / "w", command="t", config={}, transform=lambda s: windows(s, True))
    with pytest.raises(ConfigError, match="share one map"):
        run_transform(busy_log, tmp_path / "w", command="t", config={}, transform=lambda s: windows(s, False),
                      resume=True)
    # without --resume it starts over
    run_transform(busy_log, tmp_path / "w", command="t", config={}, transform=lambda s: windows(s, False))
    assert open_store(tmp_path / "w").num_rows("lanes") == open_store(busy_log)[0].map.num_lanes


# --- the window of a given-focal source keeps windowing by itself --------------------------------


def test_given_focal_scene_windows_by_block(tmp_path):
    log = constant_velocity_log("g", _log_tracks("G"), 300, 10.0)
    log.focal_agent = 0
    write_logs(tmp_path / "logs", [log])
    store = open_store(tmp_path / "logs")
    cfg = WindowConfig(focal="given", stride_s=2.0)
    ref = list(window_scene(store[0], cfg))
    rep = WindowReport()
    got = [s for b in blocks.plan_blocks(store, cfg, rep)
           for s in blocks.window_block(store, blocks.LogMeta(store, 0), b, cfg, None, rep)]
    assert len(got) == len(ref) > 0
    for x, y in zip(ref, got, strict=True):
        assert_same_scene(x, y)
