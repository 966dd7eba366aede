"""The fleet-log resampler against closed forms: constant velocity (20 Hz and irregular 7 Hz -> 10 Hz),
constant acceleration, gaps, headings on the circle, stationary objects, grid alignment and edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emp_adapters.logs.resample import Grid, TrackRows, derivative, resample

EPOCH = 1_700_000_000_000_000_000  # ns, a multiple of 100 ms


def _rows(tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]], **kw) -> TrackRows:
    """tracks: (t_ns, x, y) per track, already sorted."""
    n = [len(t) for t, _, _ in tracks]
    return TrackRows(
        track=np.repeat(np.arange(len(tracks)), n),
        t=np.concatenate([t for t, _, _ in tracks]).astype(np.int64),
        x=np.concatenate([x for _, x, _ in tracks]).astype(np.float64),
        y=np.concatenate([y for _, _, y in tracks]).astype(np.float64),
        n_tracks=len(tracks),
        **kw,
    )


def _per_track(res, k: int, name: str) -> np.ndarray:
    s, c = int(res.state_start[k]), int(res.step_count[k])
    return getattr(res, name)[s : s + c]


def _grid_seconds(res, k: int) -> np.ndarray:
    f, c = int(res.first_step[k]), int(res.step_count[k])
    return (res.timestamps_ns[f : f + c] - EPOCH) / 1e9


def test_constant_velocity_20hz_to_10hz_is_exact():
    vel = [(2.0, 0.5), (-3.0, 4.0), (0.0, -1.5)]
    tracks = []
    for k, (vx, vy) in enumerate(vel):
        t = EPOCH + k * 7_000_000 + np.arange(0, 101) * 50_000_000  # 20 Hz, offset 7 ms per track
        s = (t - EPOCH) / 1e9
        tracks.append((t, 10 + vx * s, -5 + vy * s))
    res = resample(_rows(tracks), hz=10, max_gap=0.5)
    assert np.all(np.diff(res.timestamps_ns) == 100_000_000) and res.timestamps_ns[0] % 100_000_000 == 0
    for k, (vx, vy) in enumerate(vel):
        s = _grid_seconds(res, k)
        # track 0 starts on the grid; the others 7 / 14 ms after it, so they start one step later
        assert res.step_count[k] == (50 if k else 51)
        np.testing.assert_allclose(_per_track(res, k, "x"), 10 + vx * s, atol=1e-9)
        np.testing.assert_allclose(_per_track(res, k, "y"), -5 + vy * s, atol=1e-9)
        np.testing.assert_allclose(_per_track(res, k, "vx"), vx, atol=1e-5)
        np.testing.assert_allclose(_per_track(res, k, "vy"), vy, atol=1e-5)
        if (vx, vy) != (0.0, 0.0):
            np.testing.assert_allclose(_per_track(res, k, "heading"), math.atan2(vy, vx), atol=1e-6)
        assert _per_track(res, k, "valid").all()


def test_irregular_7hz_to_10hz_constant_velocity_is_exact():
    rng = np.random.default_rng(0)
    dt = 1 / 7 + rng.uniform(-0.03, 0.03, 70)  # jittered 7 Hz
    t = EPOCH + 3_000_000 + np.round(np.cumsum(dt) * 1e9).astype(np.int64)
    s = (t - EPOCH) / 1e9
    res = resample(_rows([(t, 1.0 + 7.5 * s, 2.0 - 1.25 * s)]), hz=10, max_gap=0.5)
    g = _grid_seconds(res, 0)
    assert g[0] >= s[0] and g[-1] <= s[-1] and len(g) == math.floor(s[-1] * 10) - math.ceil(s[0] * 10) + 1
    np.testing.assert_allclose(_per_track(res, 0, "x"), 1.0 + 7.5 * g, atol=1e-9)
    np.testing.assert_allclose(_per_track(res, 0, "y"), 2.0 - 1.25 * g, atol=1e-9)
    np.testing.assert_allclose(_per_track(res, 0, "vx"), 7.5, atol=1e-4)
    np.testing.assert_allclose(_per_track(res, 0, "vy"), -1.25, atol=1e-4)


def test_constant_acceleration_velocity_is_exact_and_position_error_is_the_chord_bound():
    t = EPOCH + np.round(np.cumsum(np.r_[0.0, np.full(40, 1 / 7)]) * 1e9).astype(np.int64)  # 7 Hz
    s = (t - EPOCH) / 1e9
    a = 2.0
    res = resample(_rows([(t, 0.5 * a * s**2, np.zeros_like(s))]), hz=10, max_gap=0.5)
    g = _grid_seconds(res, 0)
    # the 3-point derivative is exact for quadratics, and velocity is linear in time: exact on the grid
    np.testing.assert_allclose(_per_track(res, 0, "vx"), a * g, atol=1e-4)
    # linear interpolation of a parabola errs by at most a*h^2/8 between rows h apart
    err = np.abs(_per_track(res, 0, "x") - 0.5 * a * g**2)
    assert err.max() <= a * (1 / 7) ** 2 / 8 + 1e-9 and err.max() > 0


def test_no_interpolation_across_a_gap_longer_than_max_gap():
    t = EPOCH + np.r_[np.arange(0, 11), np.arange(21, 31)] * 100_000_000  # 1.0 s..2.1 s missing
    s = (t - EPOCH) / 1e9
    res = resample(_rows([(t, 3 * s, 0 * s)]), hz=10, max_gap=0.5)
    valid = _per_track(res, 0, "valid")
    assert res.step_count[0] == 31 and valid.sum() == 21
    assert not valid[11:21].any() and valid[:11].all() and valid[21:].all()
    assert res.gap_steps == 10
    assert (_per_track(res, 0, "x")[~valid] == 0).all()  # invalid cells are 0, never NaN
    # with a max_gap above the hole, the same steps are interpolated
    res2 = resample(_rows([(t, 3 * s, 0 * s)]), hz=10, max_gap=1.5)
    assert _per_track(res2, 0, "valid").all()
    np.testing.assert_allclose(_per_track(res2, 0, "x"), 3 * _grid_seconds(res2, 0), atol=1e-9)


def test_jump_is_a_break_like_a_gap():
    t = EPOCH + np.arange(0, 21) * 50_000_000
    x = np.where(np.arange(21) < 10, 0.0, 500.0) + np.arange(21) * 0.1
    jump = np.zeros(21, bool)
    jump[9] = True
    res = resample(_rows([(t, x, 0 * x)], jump_after=jump), hz=10, max_gap=0.5)
    # rows 9 (0.45 s) and 10 (0.5 s): the 0.5 s step is row 10 itself, so nothing is left between them
    assert _per_track(res, 0, "valid").all()
    # velocity does not see the jump: derived only from rows on the same side
    np.testing.assert_allclose(_per_track(res, 0, "vx"), 2.0, atol=1e-4)


def test_heading_is_interpolated_on_the_circle():
    t = EPOCH + np.array([0, 200_000_000])
    rows = _rows([(t, np.array([0.0, 1.0]), np.array([0.0, 0.0]))])
    rows.heading = np.radians([179.0, -179.0])
    rows.speed = np.array([1.0, 1.0])
    res = resample(rows, hz=10, max_gap=0.5)
    mid = _per_track(res, 0, "heading")[1]
    assert abs(abs(mid) - math.pi) < 1e-6  # +-180 deg, not 0
    assert np.all(np.abs(_per_track(res, 0, "heading")) <= math.pi)


def test_stationary_object_keeps_its_last_moving_heading():
    t = EPOCH + np.arange(0, 41) * 50_000_000
    s = (t - EPOCH) / 1e9
    y = np.minimum(s, 1.0) * 2.0  # drives north for 1 s, then parks
    x = np.zeros_like(s) + np.where(s > 1.25, np.sin(np.arange(41)) * 0.002, 0.0)  # parked jitter
    res = resample(_rows([(t, x, y)]), hz=10, max_gap=0.5, heading_min_speed=0.5)
    h = _per_track(res, 0, "heading")
    np.testing.assert_allclose(h, math.pi / 2, atol=1e-6)


def test_object_that_never_moves_has_heading_zero_and_speed_zero():
    t = EPOCH + np.arange(0, 10) * 100_000_000
    res = resample(_rows([(t, np.full(10, 5.0), np.full(10, 6.0))]), hz=10, max_gap=0.5)
    assert (_per_track(res, 0, "heading") == 0).all() and (_per_track(res, 0, "vx") == 0).all()


def test_tracks_too_short_for_a_step_have_no_states_and_single_rows_on_the_grid_have_one():
    on = (np.array([EPOCH + 300_000_000]), np.array([1.0]), np.array([2.0]))
    off = (np.array([EPOCH + 120_000_000, EPOCH + 170_000_000]), np.array([0.0, 1.0]), np.array([0.0, 0.0]))
    res = resample(_rows([on, off]), hz=10, max_gap=0.5)
    assert res.step_count.tolist() == [1, 0]
    assert _per_track(res, 0, "valid").all() and _per_track(res, 0, "x")[0] == 1.0
    assert len(res.timestamps_ns) == 1 and res.timestamps_ns[0] == EPOCH + 300_000_000


def test_rate_whose_period_is_not_whole_nanoseconds():
    t = EPOCH + 1 + np.arange(0, 61) * 50_000_000
    s = (t - t[0]) / 1e9
    res = resample(_rows([(t, 4 * s, 0 * s)]), hz=3, max_gap=0.5)
    steps = res.timestamps_ns - t[0]
    np.testing.assert_allclose(steps, np.arange(len(steps)) * 1e9 / 3, atol=1)  # 1 ns rounding
    np.testing.assert_allclose(_per_track(res, 0, "x"), 4 * steps / 1e9, atol=1e-8)


def test_huge_time_spans_fall_back_to_grouped_search():
    # three tracks spanning ~95 years each: (track, time) keys would overflow int64 in one search
    span = 3 * 10**18
    tracks = []
    for k in range(3):
        t = np.array([0, span // 3, span]) + k * 10**9
        tracks.append((t, (t - k * 10**9) / 1e17 + k, np.zeros(3)))
    res = resample(_rows(tracks), hz=1e-8, max_gap=span)  # one step per 1e17 ns
    assert res.step_count.tolist() == [31, 30, 30]
    for k in range(3):
        g = res.timestamps_ns[res.first_step[k] : res.first_step[k] + res.step_count[k]]
        np.testing.assert_allclose(_per_track(res, k, "x"), (g - k * 10**9) / 1e17 + k, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.integers(min_value=1, max_value=400), min_size=2, max_size=60),
    st.floats(min_value=-20, max_value=20),
    st.floats(min_value=-20, max_value=20),
    st.sampled_from([5.0, 10.0, 20.0]),
)
def test_property_linear_motion_is_reproduced_at_any_timing(gaps_ms, vx, vy, hz):
    t = EPOCH + 12_345_678 + np.cumsum(np.r_[0, gaps_ms]).astype(np.int64) * 1_000_000
    s = (t - EPOCH) / 1e9
    res = resample(_rows([(t, vx * s, vy * s)]), hz=hz, max_gap=0.25)
    if res.step_count[0] == 0:
        return
    v = _per_track(res, 0, "valid")
    g = _grid_seconds(res, 0)
    np.testing.assert_allclose(_per_track(res, 0, "x")[v], vx * g[v], atol=1e-8)
    np.testing.assert_allclose(_per_track(res, 0, "y")[v], vy * g[v], atol=1e-8)
    # a step is invalid exactly when the two rows around it are more than max_gap apart
    idx = np.searchsorted(s, g, side="right") - 1
    exact = np.isclose(s[idx], g, atol=1e-12)
    nxt = np.minimum(idx + 1, len(s) - 1)
    expect = exact | ((s[nxt] - s[idx]) <= 0.25 + 1e-12)
    np.testing.assert_array_equal(v, expect)


def test_derivative_is_exact_for_quadratics_on_uneven_spacing():
    t = np.array([0, 90, 250, 300, 520], dtype=np.int64) * 1_000_000
    s = t / 1e9
    f = 3 * s**2 - 2 * s + 1
    brk = np.array([False, False, False, False, True])
    d = derivative(t, f, brk)
    np.testing.assert_allclose(d, 6 * s - 2, atol=1e-9)  # ends too: one-sided, second order
    # a run of two rows (break after row 1): the two-point slope on both
    brk2 = np.array([False, True, False, False, True])
    d2 = derivative(t, f, brk2)
    np.testing.assert_allclose(d2[:2], (f[1] - f[0]) / (s[1] - s[0]), atol=1e-9)
    np.testing.assert_allclose(d2[2:], 6 * s[2:] - 2, atol=1e-9)


@pytest.mark.parametrize("hz", [10.0, 20.0, 2.0])
def test_grid_is_aligned_to_multiples_of_the_period(hz):
    g = Grid.covering(EPOCH + 1, EPOCH + 3_000_000_001, hz)
    p = int(1e9 / hz)
    assert g.start_ns % p == 0 and g.start_ns >= EPOCH + 1
    assert g.times(np.array([g.num_steps - 1]))[0] <= EPOCH + 3_000_000_001
