"""Velocity and heading of AV1 tracks, derived from positions (AV1 has neither column).

Method, on dense [tracks, steps] arrays with the exact step times:
- velocity: three-point central difference for non-uniform spacing (the weighted mean of the slopes to
  the previous and the next valid step, exact for constant acceleration) where both neighbouring steps
  are valid; a one-sided difference where only one is; underivable (stored as 0) for an isolated step.
- heading: atan2(vy, vx) where the speed is at least `min_speed` (default 0.5 m/s: below it the
  tracker's position noise dominates the direction); at slower steps the heading of the nearest
  earlier moving step of the same track, else of the nearest later one; underivable (stored as 0)
  for a track that never moves that fast.
`derivable` is False at every valid step whose velocity or heading could not be derived.
"""

from __future__ import annotations

import numpy as np

MIN_SPEED = 0.5


def derive_motion(
    pos: np.ndarray, valid: np.ndarray, t_s: np.ndarray, min_speed: float = MIN_SPEED
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(velocity [A,T,2], heading [A,T], derivable [A,T]) from positions [A,T,2], valid [A,T], times [T] s."""
    a, n = valid.shape
    vel = np.zeros((a, n, 2))
    if n < 2:
        return vel, np.zeros((a, n)), np.zeros((a, n), dtype=bool)
    h = np.diff(t_s)  # [T-1] > 0
    pair = valid[:, 1:] & valid[:, :-1]  # step k joins k+1
    slope = np.zeros((a, n - 1, 2))
    slope[pair] = (np.diff(pos, axis=1) / h[None, :, None])[pair]
    has_next = np.zeros((a, n), dtype=bool)
    has_prev = np.zeros((a, n), dtype=bool)
    has_next[:, :-1] = pair
    has_prev[:, 1:] = pair
    s_next = np.zeros((a, n, 2))
    s_prev = np.zeros((a, n, 2))
    s_next[:, :-1] = slope
    s_prev[:, 1:] = slope
    h_next = np.zeros(n)
    h_prev = np.zeros(n)
    h_next[:-1] = h
    h_prev[1:] = h
    both = has_next & has_prev
    with np.errstate(invalid="ignore", divide="ignore"):
        central = (s_prev * h_next[None, :, None] + s_next * h_prev[None, :, None]) / (
            (h_prev + h_next)[None, :, None]
        )
    vel = np.where(both[..., None], central, np.where(has_next[..., None], s_next, s_prev))
    vel_ok = valid & (has_next | has_prev)
    vel[~vel_ok] = 0.0

    speed = np.hypot(vel[..., 0], vel[..., 1])
    moving = vel_ok & (speed >= min_speed)
    raw = np.arctan2(vel[..., 1], vel[..., 0])
    idx = np.broadcast_to(np.arange(n), (a, n))
    last = np.maximum.accumulate(np.where(moving, idx, -1), axis=1)
    nxt = np.minimum.accumulate(np.where(moving, idx, n)[:, ::-1], axis=1)[:, ::-1]
    use = np.where(last >= 0, last, np.where(nxt < n, nxt, -1))
    heading = np.where(use >= 0, np.take_along_axis(raw, np.clip(use, 0, n - 1), axis=1), 0.0)
    heading_ok = valid & (use >= 0)
    heading[~valid] = 0.0
    return vel, heading, vel_ok & heading_ok
