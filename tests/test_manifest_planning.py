"""Planning a filter or normalize job on a dataset of shard stores reads its manifest only: the client
opens no shard (`plan_manifest_units`), the tasks open and validate the shards of their own unit, and
the output is byte-identical to the one-process run that streams every shard.

Why: at 22.6 ms per shard opened, the client of a job on 10,000 shards spent ~4 min planning, plus a
validation pass over all the data, before the first task ran (docs/scaling.md)."""

from __future__ import annotations

import numpy as np

from emp_data.store import open_store
from emp_data.transforms import units as units_mod
from emp_data.transforms.driver import run_transform
from emp_data.transforms.filter import FilterConfig, FilterReport, filter_scene
from emp_data.transforms.units import SceneUnit, filter_planner
from tests.test_manifest_shaping import manifest_of, window_dataset  # noqa: F401 - the fixture
from tests.test_transform_input_checks import _good_store, _nan_position
from tests.test_window import files_bytes, run_emp


def _filter_job(data, out, cfg: FilterConfig, workers: int):
    """`emp filter`'s call of the driver, on an already opened dataset (so the test sees what it opened)."""
    report = FilterReport()

    def transform(scenes):
        for scene in scenes:
            yield filter_scene(scene, cfg, report)

    return run_transform(data, out, command="filter", config=cfg.as_dict(), transform=transform, attrs={},
                         units=filter_planner(cfg, report), workers=workers), report


def test_a_filter_of_a_manifest_dataset_opens_no_shard_on_the_client_and_writes_the_streamed_bytes(
        window_dataset, tmp_path, monkeypatch):  # noqa: F811
    data, _ = window_dataset
    cfg = FilterConfig(radius=25.0)
    _, want = _filter_job(open_store(data), tmp_path / "stream", cfg, workers=1)
    for max_scenes in (units_mod.MAX_SCENES_PER_UNIT, 3):  # 3: every shard is cut into units
        monkeypatch.setattr(units_mod, "MAX_SCENES_PER_UNIT", max_scenes)
        ds = open_store(data)
        sizes = [int(e["scenes"]) for e in ds.manifest["shards"]]
        assert all(n > 3 for n in sizes)

        job, planned, _ = filter_planner(cfg, FilterReport())(ds)
        assert ds.shards.opened == 0  # planned from the manifest
        assert all(isinstance(u, SceneUnit) and u.shard_epochs for u in planned)
        assert planned[0].start == 0 and planned[-1].stop == len(ds)
        assert all(a.stop == b.start for a, b in zip(planned, planned[1:], strict=False))
        if max_scenes == 3:  # no unit crosses a shard it could not hold whole
            assert sizes[0] in [u.stop for u in planned] and all(u.stop - u.start <= 3 for u in planned)
        else:  # both small shards in one unit
            assert [(u.start, u.stop) for u in planned] == [(0, len(ds))]

        out, report = _filter_job(ds, tmp_path / f"units-{max_scenes}", cfg, workers=2)
        assert ds.shards.opened == 0  # the tasks, in their own processes, opened the shards
        assert files_bytes(tmp_path / f"units-{max_scenes}") == files_bytes(tmp_path / "stream")
        assert report == want and len(out) == sum(sizes)
        assert out.attrs["counts"]["lanes"] == 8  # each shard's windows still share their log's one map


def test_a_shard_that_fails_validation_stops_the_job_naming_the_shard(tmp_path, capsys):
    shards = [tmp_path / "ds" / "shards" / f"shard-{k:05d}.zarr" for k in range(2)]
    data = manifest_of(tmp_path / "ds", lambda k, p: _good_store(p))
    _nan_position(shards[1])
    for command in ("filter", "normalize"):
        code, out, err = run_emp([command, data, "--out", tmp_path / f"{command}-out", "--workers", "2"], capsys)
        text = " ".join((out + err).split())
        assert code != 0 and f"{shards[1]}: not a valid store, emp {command} refuses it" in text, text
        assert "states.x" in text and not (tmp_path / f"{command}-out").exists()
    code, out, err = run_emp(["filter", data, "--out", tmp_path / "one-process"], capsys)
    assert code != 0 and "refuses it" in out + err  # the streaming run: the client validates, as before
    assert np.isnan(open_store(shards[1]).column("states", "x")).any()
