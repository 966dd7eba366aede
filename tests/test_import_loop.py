"""The one import loop: its units of work pickle (so they run the same in a worker or on a cluster), and
a unit unpickled elsewhere gives the same outcomes as the one converted here."""

from __future__ import annotations

import pickle

import numpy as np

from emp_adapters.argoverse.av2 import convert_av2, find_av2_inputs
from emp_adapters.import_loop import PerItem, Unit, resume_point, run_unit
from emp_data.execution import map_ordered


def _same(a, b) -> None:
    assert [(o.input_id, o.problems, o.counts, o.weight) for o in a] == [(o.input_id, o.problems, o.counts, o.weight)
                                                                          for o in b]
    for x, y in zip(a, b, strict=True):
        assert (x.scene is None) == (y.scene is None)
        if x.scene is not None:
            np.testing.assert_array_equal(x.scene.states["x"], y.scene.states["x"])


def test_an_av2_unit_pickles_and_converts_the_same_in_a_spawned_worker(av2_sample_dir, tmp_path):
    [item] = find_av2_inputs(av2_sample_dir)
    missing = type(item)("nomap", str(tmp_path / "scenario_nomap.parquet"), (str(tmp_path / "nope.json"), ""))
    unit = Unit(PerItem(convert_av2), (item, missing))
    here = run_unit(unit)
    assert here[0].scene is not None and here[1].scene is None
    assert "missing map file" in here[1].problems[0].reason
    [there] = list(map_ordered(run_unit, [pickle.loads(pickle.dumps(unit))], workers=2, start_method="spawn"))
    _same(here, there)


def test_resume_point_restarts_at_the_first_scene_not_durable():
    def e(i, scene):
        return {"index": i, "scene": scene, "weight": 1}

    journal = [e(0, True), e(1, False), e(2, True), e(3, True), e(4, False)]
    assert resume_point(journal, 0) == (0, [])
    assert resume_point(journal, 1) == (2, journal[:2])  # the problem input after a durable scene is done
    assert resume_point(journal, 3) == (5, journal)
    assert resume_point(journal, 4) is None  # more scenes than the journal knows: not this import's
