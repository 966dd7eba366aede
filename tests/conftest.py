"""Shared fixtures: where ../shared is, a private EMP_HOME per test, and small realistic scenes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
# wide, colourless terminal for CLI output assertions (rich reads these when consoles are created)
os.environ.setdefault("COLUMNS", "200")
os.environ.setdefault("NO_COLOR", "1")
AV2_SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(autouse=True)
def _private_emp_home(tmp_path_factory, monkeypatch):
    """Every test gets its own registry, so tests never touch (or depend on) the user's."""
    monkeypatch.setenv("EMP_HOME", str(tmp_path_factory.mktemp("emp_home")))
    yield


@pytest.fixture
def av2_sample_dir() -> Path:
    d = SHARED / "data" / "av2" / AV2_SAMPLE_ID
    if not d.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{d} is missing in CI: ../shared must be beside the project")
        pytest.skip(f"real AV2 sample not available at {d} (../shared is absent in a user's clone)")
    return d


def make_scene(seed: int, n_agents: int = 12, n_steps: int = 30, n_lanes: int = 6, **fields):
    """A realistic scene: agents driving smooth arcs with gaps, lanes with boundaries and links."""
    from emp_data.scene import MapData, Scene
    from emp_data.schema import LinkKind

    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) / 10.0
    speed = rng.uniform(0, 15, size=(n_agents, 1))
    yaw0 = rng.uniform(-np.pi, np.pi, size=(n_agents, 1))
    yaw_rate = rng.uniform(-0.2, 0.2, size=(n_agents, 1))
    yaw = yaw0 + yaw_rate * t
    start = rng.uniform(-80, 80, size=(n_agents, 1, 2)) + 3000.0
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], axis=-1)
    pos = start + np.cumsum(vel * 0.1, axis=1)
    valid = np.ones((n_agents, n_steps), bool)
    for a in range(1, n_agents):
        lo = rng.integers(0, n_steps)
        valid[a, lo : lo + rng.integers(0, n_steps // 2)] = False
    valid[0] = True
    heading = np.angle(np.exp(1j * yaw))
    lane_ids = [f"{seed}-{k}" for k in range(n_lanes)]
    centers = []
    lefts, rights = [], []
    for k in range(n_lanes):
        n = int(rng.integers(2, 25))
        base = np.stack([np.linspace(0, 40, n), np.full(n, 3.5 * k)], axis=1) + 3000.0
        centers.append(base)
        lefts.append(base + [0, 1.75])
        rights.append(base - [0, 1.75])
    links = {
        LinkKind.SUCCESSOR: [[lane_ids[(k + 1) % n_lanes]] for k in range(n_lanes)],
        LinkKind.PREDECESSOR: [[lane_ids[k - 1]] if k else ["missing-lane"] for k in range(n_lanes)],
    }
    lane_map = fields.pop("map", None) or MapData.from_lanes(
        lane_ids, centers, rng.integers(0, 3, n_lanes), rng.random(n_lanes) < 0.3, lefts, rights, links
    )
    return Scene.from_dense(
        f"scene-{seed}",
        [f"track-{seed}-{a}" for a in range(n_agents)],
        rng.integers(0, 10, n_agents),
        np.r_[3, rng.integers(0, 3, n_agents - 1)],
        pos,
        heading,
        vel,
        valid,
        1_600_000_000_000_000_000 + np.arange(n_steps) * 100_000_000,
        10.0,
        map=lane_map,
        **{"log_id": f"log-{seed % 3}", "city": "PIT", "split": "train", "current_step": n_steps // 2,
           "focal_agent": 0, **fields},
    )


def store_attrs(**extra) -> dict:
    attrs = {"frame": "global", "hz": 10.0, "history_steps": 15, "future_steps": 15, "source": "test", "lineage": {}}
    attrs.update(extra)
    return attrs
