"""states.motion_valid: steps whose heading/velocity could not be derived are marked, and survive the store."""

from __future__ import annotations

import numpy as np
from conftest import make_scene, store_attrs
from test_av1 import make_tracks, step_times, write_sequence_csv

from emp_adapters.argoverse.av1_scenario import read_av1_csv
from emp_data.store import ScenarioStore, StoreWriter
from emp_data.validate import validate_store


def test_av1_marks_underivable_steps_and_store_keeps_them(tmp_path):
    text, _ = step_times(50, jitter=0.004, seed=1)
    seq = read_av1_csv(write_sequence_csv(tmp_path / "1.csv", make_tracks(), "MIA", times=text), split="val")
    s = seq.scene
    parked = list(s.agents["track_id"]).index("bbbb-parked")
    start, count = int(s.agents["state_start"][parked]), int(s.agents["step_count"][parked])
    rows = slice(start, start + count)
    assert not s.states["motion_valid"][rows].any()  # never moves: heading not derivable anywhere
    assert int((s.states["valid"] & ~s.states["motion_valid"]).sum()) == seq.underivable_steps
    with StoreWriter(tmp_path / "st", store_attrs()) as w:
        w.append([s])
    back = ScenarioStore(tmp_path / "st")[0]
    np.testing.assert_array_equal(back.states["motion_valid"], s.states["motion_valid"])
    assert validate_store(str(tmp_path / "st")).ok


def test_producers_that_omit_it_get_valid(tmp_path):
    scene = make_scene(3)
    del scene.states["motion_valid"]
    with StoreWriter(tmp_path / "st", store_attrs()) as w:
        w.append([scene])
    back = ScenarioStore(tmp_path / "st")[0]
    np.testing.assert_array_equal(back.states["motion_valid"], back.states["valid"])
