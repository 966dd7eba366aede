"""Property-based tests (hypothesis): the fleet-log adapter and the transforms on arbitrary inputs.

- Any table that passes the mapping (the mapped columns exist with their types) either imports to a store
  that validates, with every input log either a scene or a reported problem, or fails with one clear line.
- Windowing an arbitrary gap-free scene gives the closed-form number of windows, each scenario W steps
  long, and copies the source states exactly (same rate: no interpolation).
- normalize_scene then to_global gives the scene back (positions, headings, velocities) for arbitrary
  valid tracks, and puts the focal agent at the origin heading east.

Examples are few (max_examples 25) so the file stays a few seconds; the seeds are hypothesis's own
(derandomize=True: the same examples on every run, so CI is reproducible).
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np
import polars as pl
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from logs_synth import MINIMAL_MAPPING

from emp_adapters.logs.importer import import_logs
from emp_data.errors import EmpError
from emp_data.scene import Scene
from emp_data.transforms.normalize import normalize_scene, to_global
from emp_data.transforms.window import WindowConfig, WindowReport, window_scenes
from emp_data.validate import validate_store

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

MAPPING = MINIMAL_MAPPING

coordinate = st.one_of(
    st.floats(-500.0, 500.0, allow_nan=False),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e12, -3e7, 0.0]),
)


@st.composite
def fleet_tables(draw) -> pl.DataFrame:
    """Rows of a few tracks in a few logs: mostly 10 Hz motion, with arbitrary duplicates, disorder, holes,
    odd ids and bad coordinates mixed in."""
    n_tracks = draw(st.integers(1, 4))
    frames = []
    for k in range(n_tracks):
        n = draw(st.integers(1, 40))
        t0 = draw(st.integers(0, 3000))
        dt = draw(st.sampled_from([50, 100, 100, 200, 700]))
        t = 1_700_000_000_000 + t0 + np.arange(n, dtype=np.int64) * dt
        v = draw(st.floats(0.0, 30.0))
        yaw = draw(st.floats(-math.pi, math.pi))
        x = 100.0 * k + v * np.cos(yaw) * (t - t[0]) / 1000.0
        y = -50.0 * k + v * np.sin(yaw) * (t - t[0]) / 1000.0
        for _ in range(draw(st.integers(0, 3))):  # a few rows replaced by arbitrary coordinates
            i = draw(st.integers(0, n - 1))
            x[i] = draw(coordinate)
            y[i] = draw(coordinate)
        frames.append(pl.DataFrame({
            "trip": draw(st.sampled_from(["log-a", "log-b", "Ünï-ログ"])),
            "t": t,
            "obj": draw(st.text(alphabet="ab🚗é-_0", min_size=1, max_size=12)) + f"#{k}",
            "px": x,
            "py": y,
        }))
    df = pl.concat(frames)
    if draw(st.booleans()):  # duplicated rows
        df = pl.concat([df, df.head(draw(st.integers(0, df.height)))])
    if draw(st.booleans()):  # any row order
        df = df.sample(fraction=1.0, shuffle=True, seed=draw(st.integers(0, 2**16)))
    return df


@settings(SETTINGS, max_examples=15)  # each example is a real import (~1 s on a shared machine)
@given(fleet_tables())
def test_any_mapped_table_imports_to_a_valid_store_or_fails_with_a_reason(df):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "log.parquet"
        df.write_parquet(path)
        (Path(d) / "m.toml").write_text(MAPPING)
        try:
            store, report = import_logs(str(path), Path(d) / "m.toml", Path(d) / "out.zarr")
        except EmpError as err:
            event("refused with a reason")
            msg = str(err)
            assert msg and "\n" not in msg and str(path) in msg, msg
            assert not (Path(d) / "out.zarr").exists()
            return
        event("imported" + (" with reported problems" if report.problems else ""))
        result = validate_store(str(Path(d) / "out.zarr"))
        assert result.ok, [(v.check, v.example) for v in result.violations]
        logs_in = set(df["trip"].unique().to_list())
        written = {str(v) for v in store.column("scenes", "log_id")}
        reported = {p.scene_id for p in report.problems}
        assert logs_in <= written | reported, (logs_in, written, reported)  # no log vanishes silently
        # every kept state is one the input had: no invented track ids
        tracks_in = set(df["obj"].unique().to_list())
        assert {str(v) for v in store.column("agents", "track_id")} <= tracks_in


# --- transforms ------------------------------------------------------------------------------------------------
@st.composite
def scenes(draw, min_steps: int = 2) -> Scene:
    """A gap-free 10 Hz scene of 1-5 agents with arbitrary validity; agent 0 (focal) valid at current step."""
    n_agents = draw(st.integers(1, 5))
    n_steps = draw(st.integers(min_steps, 60))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([1.0, 100.0, 1e5]))
    pos = rng.normal(0, 1, (n_agents, n_steps, 2)).cumsum(axis=1) + rng.uniform(-scale, scale, (n_agents, 1, 2))
    heading = rng.uniform(-math.pi, math.pi, (n_agents, n_steps))
    vel = rng.normal(0, 5, (n_agents, n_steps, 2))
    valid = rng.random((n_agents, n_steps)) < draw(st.floats(0.2, 1.0))
    current = draw(st.integers(0, n_steps - 1))
    valid[0, current] = True
    return Scene.from_dense(
        "s", [f"t{a}" for a in range(n_agents)], rng.integers(0, 3, n_agents).astype(np.int8),
        np.r_[3, np.zeros(n_agents - 1, dtype=int)], pos, heading, vel, valid,
        1_700_000_000_000_000_000 + np.arange(n_steps, dtype=np.int64) * 100_000_000, 10.0,
        log_id="L", city="X", split="train", current_step=current, focal_agent=0,
    )


def _angle_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(np.angle(np.exp(1j * (np.asarray(a, float) - np.asarray(b, float)))))


@SETTINGS
@given(scenes(), st.integers(1, 12), st.integers(0, 12), st.integers(1, 6))
def test_window_counts_and_exact_copies_for_arbitrary_tracks(scene, h, f, s):
    cfg = WindowConfig(history_s=h / 10, future_s=f / 10, stride_s=s / 10, hz=10.0, focal="moving",
                       focal_types=(0, 1, 2), min_motion=0.0)
    report = WindowReport()
    out = list(window_scenes([scene], cfg, report))
    w = h + f
    expected = (scene.num_steps - w) // s + 1 if scene.num_steps >= w else 0
    assert report.windows == expected
    assert report.windows == report.windows_without_focal + len({o.timestamps_ns[0] for o in out})
    assert report.scenarios == len(out)
    src = scene.dense()
    for o in out:
        assert o.num_steps == w and o.current_step == h - 1
        start = int((o.timestamps_ns[0] - scene.timestamps_ns[0]) // 100_000_000)
        assert (start % s) == 0
        np.testing.assert_array_equal(o.timestamps_ns, scene.timestamps_ns[start:start + w])
        d = o.dense()
        for i, tid in enumerate(o.agents["track_id"]):
            a = int(tid[1:])
            v = d["valid"][i]
            np.testing.assert_array_equal(v, src["valid"][a, start:start + w])
            np.testing.assert_array_equal(d["x"][i][v], src["x"][a, start:start + w][v])
            np.testing.assert_array_equal(d["y"][i][v], src["y"][a, start:start + w][v])
            assert (_angle_diff(d["heading"][i][v], src["heading"][a, start:start + w][v]) < 1e-6).all()


@SETTINGS
@given(scenes(min_steps=1))
def test_normalize_round_trip_for_arbitrary_tracks(scene):
    norm = normalize_scene(scene)
    back = to_global(norm)
    a, n, b = scene.dense(), norm.dense(), back.dense()
    v = a["valid"]
    np.testing.assert_array_equal(b["valid"], v)
    mag = max(1.0, float(np.abs(np.r_[a["x"][v], a["y"][v]]).max()))
    for k in ("x", "y", "vx", "vy"):
        np.testing.assert_allclose(b[k][v], a[k][v], rtol=0, atol=1e-9 * mag + 1e-6)
    assert (_angle_diff(b["heading"][v], a["heading"][v]) < 1e-5).all()
    c = scene.current_step
    assert abs(n["x"][0, c]) < 1e-6 * mag and abs(n["y"][0, c]) < 1e-6 * mag
    assert _angle_diff(n["heading"][0, c], 0.0) < 1e-5
