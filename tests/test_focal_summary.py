"""Schema 1.2's focal-motion summaries: computed at write time, frame-independent, and stores written
before 1.2 (without them) still read, validate and give the same `emp stats` focal-motion split."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
from conftest import make_scene, store_attrs

from emp_data.errors import InputError
from emp_data.stats import _focal_motion_from_states, focal_motion
from emp_data.store import ScenarioStore, StoreWriter
from emp_data.transforms.normalize import normalize_scene
from emp_data.validate import validate_store


def by_hand(scene) -> tuple[float, float]:
    f = scene.focal_agent
    a0, n = int(scene.agents["state_start"][f]), int(scene.agents["step_count"][f])
    rows = [a0 + k for k in range(n) if scene.states["valid"][a0 + k]]
    if not rows:
        return 0.0, 0.0
    x, y, h = scene.states["x"], scene.states["y"], scene.states["heading"]
    a, b = rows[0], rows[-1]
    d = (h[b] - h[a] + math.pi) % (2 * math.pi) - math.pi
    return math.dist((x[a], y[a]), (x[b], y[b])), abs(d)


def scenes(n: int = 30) -> list:
    out = []
    for i in range(n):
        # the focal agent varies: agents 1.. have gaps, so first/last *valid* states matter
        s = make_scene(i, n_agents=6, n_steps=40, focal_agent=i % 6)
        if i == 7:
            s.states["valid"][:] = False  # focal without a valid state (counted stationary)
            for k in ("x", "y", "heading", "vx", "vy"):
                s.states[k][:] = 0
        out.append(s)
    return out


def write(path: Path, items: list) -> ScenarioStore:
    with StoreWriter(path, store_attrs()) as w:
        w.append(items)
    return ScenarioStore(path)


def test_summaries_match_a_hand_computation_and_survive_normalisation(tmp_path: Path) -> None:
    items = scenes()
    store = write(tmp_path / "g", items)
    moved, turn = store.scene_table["focal_displacement"], store.scene_table["focal_heading_change"]
    for i, s in enumerate(items):
        m, t = by_hand(s)
        assert moved[i] == np.float32(m) and abs(turn[i] - t) < 1e-6, i
    assert moved[7] == 0 and turn[7] == 0
    assert (turn >= 0).all() and (turn <= math.pi).all()
    normalized, keep = [], []
    for i, s in enumerate(items):
        try:
            normalized.append(normalize_scene(s))
            keep.append(i)
        except InputError:  # focal not valid at the current step: no frame to normalize into
            pass
    assert len(keep) >= 10
    norm = write(tmp_path / "n", normalized)
    np.testing.assert_allclose(norm.scene_table["focal_displacement"], moved[keep], atol=1e-3)
    np.testing.assert_allclose(norm.scene_table["focal_heading_change"], turn[keep], atol=1e-5)


def test_without_a_focal_agent_the_summaries_are_nan(tmp_path: Path) -> None:
    store = write(tmp_path / "s", [make_scene(1, focal_agent=-1, current_step=-1), make_scene(2)])
    table = store.scene_table
    assert np.isnan(table["focal_displacement"][0]) and np.isnan(table["focal_heading_change"][0])
    assert np.isfinite(store.scene_table["focal_displacement"][1])
    assert validate_store(store.path).ok


def as_pre_1_2_store(src: Path, dst: Path) -> Path:
    """The store as a 1.1 writer left it: no summary arrays, schema_version 1.1."""
    shutil.copytree(src, dst)
    for name in ("focal_displacement", "focal_heading_change"):
        shutil.rmtree(dst / "scenes" / name)
    meta = json.loads((dst / "zarr.json").read_text())
    meta["attributes"]["schema_version"] = "1.1"
    (dst / "zarr.json").write_text(json.dumps(meta))
    return dst


def test_a_store_written_before_1_2_reads_as_nan_and_stats_agree(tmp_path: Path) -> None:
    new = write(tmp_path / "new", scenes(40))
    old = ScenarioStore(as_pre_1_2_store(tmp_path / "new", tmp_path / "old"))
    assert np.isnan(old.scene_table["focal_displacement"]).all()
    assert np.isnan(old.table("scenes", ["focal_heading_change"]).column(0).to_numpy()).all()
    assert old[3].agents["track_id"].tolist() == new[3].agents["track_id"].tolist()
    # the same report as for the 1.2 store (whose gappy focal agents break one rule on purpose)
    report = validate_store(old.path)
    assert report.violations == validate_store(new.path).violations
    assert [v.check for v in report.violations] == ["focal agent valid at the current step"]
    # the states-table fallback computes what the writer stored
    has = np.flatnonzero(new.scene_table["focal_agent"] >= 0)
    moved, turn = _focal_motion_from_states(old, has)
    np.testing.assert_allclose(moved, new.scene_table["focal_displacement"][has], rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(turn, new.scene_table["focal_heading_change"][has], atol=1e-5)
    split = focal_motion(new)
    assert split == focal_motion(old)
    assert split["stationary"] + split["straight"] + split["turning"] == 40
    assert split["stationary"] >= 1 and split["straight"] + split["turning"] >= 1
