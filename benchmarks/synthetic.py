"""Synthetic AV2-sized scenes for benchmarks: smooth tracks and lane polylines, like real data compresses."""

from __future__ import annotations

import numpy as np

from emp_data.scene import MapData, Scene
from emp_data.schema import LinkKind


def av2_sized_scene(seed: int, n_agents: int = 60, n_steps: int = 110, n_lanes: int = 120, n_points: int = 20) -> Scene:
    """60 agents x 110 steps at 10 Hz and 120 lanes x 20 centre-line points (+ 10-point boundaries)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) * 0.1
    speed = rng.uniform(0, 15, (n_agents, 1))
    yaw = rng.uniform(-np.pi, np.pi, (n_agents, 1)) + rng.uniform(-0.1, 0.1, (n_agents, 1)) * t
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)
    pos = rng.uniform(-100, 100, (n_agents, 1, 2)) + np.cumsum(vel * 0.1, axis=1) + [4000.0, 1500.0]
    pos = np.round(pos, 4)  # sensor-like precision, as in AV2's parquet
    valid = np.ones((n_agents, n_steps), bool)
    for a in range(1, n_agents, 3):  # a third of the agents appear late or leave early
        valid[a, : rng.integers(0, 60)] = False
    lane_ids = [str(10_000_000 + seed * 1000 + k) for k in range(n_lanes)]
    starts = rng.uniform(-150, 150, (n_lanes, 1, 2)) + [4000.0, 1500.0]
    yaw_l = rng.uniform(-np.pi, np.pi, (n_lanes, 1))
    s = np.linspace(0, 30, n_points)[None, :, None]
    d = np.stack([np.cos(yaw_l), np.sin(yaw_l)], -1)
    centers = np.round(starts + s * d, 3)
    normal = np.stack([-np.sin(yaw_l), np.cos(yaw_l)], -1)
    sb = np.linspace(0, 30, 10)[None, :, None]
    left = np.round(starts + sb * d + 1.8 * normal, 3)
    right = np.round(starts + sb * d - 1.8 * normal, 3)
    z = np.zeros((n_lanes, 10, 1))
    links = {
        LinkKind.SUCCESSOR: [[lane_ids[(k + 1) % n_lanes]] for k in range(n_lanes)],
        LinkKind.PREDECESSOR: [[lane_ids[k - 1]] for k in range(n_lanes)],
        LinkKind.LEFT_NEIGHBOUR: [[lane_ids[(k + 7) % n_lanes]] if k % 2 else [] for k in range(n_lanes)],
    }
    lane_map = MapData.from_lanes(
        lane_ids, list(centers), rng.integers(0, 3, n_lanes), rng.random(n_lanes) < 0.2,
        [np.concatenate([b, z[0]], 1) for b in left], [np.concatenate([b, z[0]], 1) for b in right], links,
    )
    heading = np.angle(np.exp(1j * yaw)) * np.ones((1, n_steps))
    return Scene.from_dense(
        f"{seed:08x}-0000-4000-8000-000000000000", [str(100_000 + a) for a in range(n_agents)],
        rng.integers(0, 10, n_agents), np.r_[3, rng.integers(0, 3, n_agents - 1)], pos, heading, vel, valid,
        1_650_000_000_000_000_000 + np.arange(n_steps) * 100_000_000, 10.0, map=lane_map, log_id=f"log{seed % 40}",
        city="PIT", split="train", current_step=49, focal_agent=0,
    )
