"""emp validate catches each kind of corruption introduced by editing arrays of a valid store."""

from __future__ import annotations

import numpy as np
import pytest
import zarr
from conftest import make_scene, store_attrs
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.store import StoreWriter
from emp_data.validate import validate_store


@pytest.fixture
def valid_store(tmp_path):
    path = tmp_path / "s"
    with StoreWriter(path, store_attrs()) as w:
        w.append([make_scene(i) for i in range(6)])
    return path


def edit(path, array, fn):
    group = zarr.open_group(str(path), mode="r+")
    a = np.asarray(group[array][:])
    group[array][:] = fn(a.copy())


def first_valid_row(path):
    group = zarr.open_group(str(path), mode="r")
    return int(np.flatnonzero(np.asarray(group["states/valid"][:]))[0])


def set_at(i, value):
    def fn(a):
        a[i] = value
        return a
    return fn


def focal_invalid(path):
    group = zarr.open_group(str(path), mode="r")
    s = {k: np.asarray(group[f"scenes/{k}"][:]) for k in ("agent_start", "focal_agent", "current_step")}
    row = s["agent_start"][2] + s["focal_agent"][2]
    state_row = int(group["agents/state_start"][row]) + int(s["current_step"][2] - group["agents/first_step"][row])
    edit(path, "states/valid", set_at(state_row, False))
    for col in ("x", "y", "heading", "vx", "vy"):  # keep "zero where invalid" true: only the focal check fires
        edit(path, f"states/{col}", set_at(state_row, 0))


CORRUPTIONS = {
    "object_type codes known": lambda p: edit(p, "agents/object_type", set_at(3, 99)),
    "category codes known": lambda p: edit(p, "agents/category", set_at(0, -4)),
    "states.heading in [-pi, pi]": lambda p: edit(p, "states/heading", set_at(first_valid_row(p), 5.0)),
    "states.x finite where valid": lambda p: edit(p, "states/x", set_at(first_valid_row(p), np.nan)),
    "states.x/y within +-1e7 m": lambda p: edit(p, "states/y", set_at(first_valid_row(p), 1e12)),
    "scene agent ranges contiguous (monotone offsets)": lambda p: edit(p, "scenes/agent_start", set_at(2, 1)),
    "focal_agent within the scene's agents": lambda p: edit(p, "scenes/focal_agent", set_at(1, 500)),
    "focal agent valid at the current step": focal_invalid,
    "current_step within the scene": lambda p: edit(p, "scenes/current_step", set_at(0, 10_000)),
    "lane_type codes known": lambda p: edit(p, "lanes/lane_type", set_at(0, 42)),
    "lane link targets inside their map (or -1 dangling)": lambda p: edit(p, "lane_links/target", set_at(0, 10**6)),
    "timestamps strictly increasing within a scene": lambda p: edit(p, "timestamps/timestamp_ns", set_at(5, 0)),
    "lane_points.x finite": lambda p: edit(p, "lane_points/x", set_at(0, np.inf)),
    "hz positive and finite": lambda p: edit(p, "scenes/hz", set_at(0, 0.0)),
    "states are zero where not valid": lambda p: edit(
        p, "states/x", set_at(int(np.flatnonzero(~np.asarray(zarr.open_group(str(p))["states/valid"][:]))[0]), 3.0)
    ),
    "agent steps within the scene": lambda p: edit(p, "agents/first_step", set_at(1, 5000)),
    "agents.track_id string offsets monotone and in range": lambda p: edit(
        p, "agents/track_id/offsets", set_at(2, 0)
    ),
    "scene ids unique": lambda p: None,  # filled in below: needs strings
    "lineage has a content hash": lambda p: _set_attr(p, "lineage", {}),
    "code table object_type matches schema v1": lambda p: _set_attr(
        p, "code_tables", {**dict(zarr.open_group(str(p)).attrs)["code_tables"], "object_type": {"car": 0}}
    ),
}


def _set_attr(path, key, value):
    group = zarr.open_group(str(path), mode="r+")
    group.attrs[key] = value


def test_valid_store_passes(valid_store):
    report = validate_store(str(valid_store))
    assert report.ok, [str(v) for v in report.violations]
    assert report.checks_run > 50


@pytest.mark.parametrize("invariant", [k for k in CORRUPTIONS if k != "scene ids unique"])
def test_each_corruption_is_caught(valid_store, invariant):
    CORRUPTIONS[invariant](valid_store)
    report = validate_store(str(valid_store))
    names = [v.check for v in report.violations]
    assert invariant in names, names


def test_duplicate_scene_ids_caught(tmp_path):
    path = tmp_path / "s"
    a, b = make_scene(1), make_scene(2)
    b.scene_id = a.scene_id
    with StoreWriter(path, store_attrs()) as w:
        w.append([a, b])
    assert "scene ids unique" in [v.check for v in validate_store(str(path)).violations]


def test_absurd_sizes_refused_before_allocation(valid_store):
    meta = valid_store / "agents" / "object_type" / "zarr.json"
    text = meta.read_text()
    import json

    doc = json.loads(text)
    doc["shape"] = [3_000_000_000]
    meta.write_text(json.dumps(doc))
    report = validate_store(str(valid_store))
    assert not report.ok
    assert "claims 3,000,000,000 rows" in " ".join(v.example for v in report.violations)


def test_cli_exit_codes(valid_store):
    runner = CliRunner()
    ok = runner.invoke(app, ["validate", str(valid_store)], standalone_mode=False)
    assert ok.exit_code == 0 and "checks passed" in ok.output
    CORRUPTIONS["lane_type codes known"](valid_store)
    bad = runner.invoke(app, ["validate", str(valid_store)])
    assert bad.exit_code == 1
    assert "lane_type codes known" in bad.output


def test_block_by_block_checks_report_one_violation_with_the_total_count(valid_store, monkeypatch):
    """States and lane points are checked in blocks so that a big store is never read whole (lane points
    were read whole: ~0.16 MB per AV2-sized scene). A violation found in several blocks is still one
    line with the total count, naming the first row."""
    import emp_data.validate as validate_module

    group = zarr.open_group(str(valid_store), mode="r")
    n_points = group["lane_points/x"].shape[0]
    assert n_points > 300
    edit(valid_store, "lane_points/x", set_at(5, np.nan))
    edit(valid_store, "lane_points/x", set_at(n_points - 2, np.inf))
    valid = np.flatnonzero(np.asarray(group["states/valid"][:]))
    first, last = int(valid[0]), int(valid[-1])
    assert last - first > 200  # in different blocks of 64
    edit(valid_store, "states/heading", set_at(first, 5.0))
    edit(valid_store, "states/heading", set_at(last, -5.0))
    whole = validate_store(str(valid_store))
    monkeypatch.setattr(validate_module, "STATE_BLOCK", 64)  # many blocks on this small store
    blocked = validate_store(str(valid_store))
    for report in (whole, blocked):
        [v] = [v for v in report.violations if v.check == "lane_points.x finite"]
        assert v.count == 2 and v.example == "lane point row 5"
        [v] = [v for v in report.violations if v.check == "states.heading in [-pi, pi]"]
        assert v.count == 2 and v.example == f"state row {first}"
    assert [str(v) for v in blocked.violations] == [str(v) for v in whole.violations]
    assert blocked.checks_run == whole.checks_run
