"""A shaping command refuses an input that fails `emp validate`, with validate's own message, and writes
nothing: a derived store must never launder a broken one into something that looks trustworthy."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zarr
from conftest import make_scene, store_attrs
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.store import StoreWriter

runner = CliRunner()


def _good_store(path):
    with StoreWriter(path, store_attrs()) as w:
        w.append([make_scene(seed) for seed in range(3)])
    return path


def _set_attr(path, key, value):
    meta_path = path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"][key] = value
    meta_path.write_text(json.dumps(meta))


def _nan_position(path):
    # written through zarr-python, so the chunk's checksum is valid: only the value is wrong
    x = zarr.open_array(str(path / "states" / "x"), mode="r+")
    valid = zarr.open_array(str(path / "states" / "valid"), mode="r")[:]
    row = int(np.flatnonzero(valid)[0])
    x[row] = np.nan


def _link_outside_map(path):
    target = zarr.open_array(str(path / "lane_links" / "target"), mode="r+")
    target[0] = 10_000


DAMAGE = {
    "hz zero": (lambda p: _set_attr(p, "hz", 0), "hz is positive"),
    "hz a word": (lambda p: _set_attr(p, "hz", "ten"), "hz is positive"),
    "unknown frame": (lambda p: _set_attr(p, "frame", "ego"), "frame is known"),
    "NaN position": (_nan_position, "states.x"),
    "lane link outside its map": (_link_outside_map, "lane link targets inside their map"),
}


@pytest.mark.parametrize("command", [["filter"], ["normalize"], ["window", "--history", "1", "--future", "1"]])
@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_transform_refuses_an_input_that_fails_validate(tmp_path, damage, command):
    src = _good_store(tmp_path / "src")
    before = runner.invoke(app, [*command, str(src), "--out", str(tmp_path / "ok")])
    assert before.exit_code == 0, before.output  # the undamaged store goes through the same command
    damage_fn, check = DAMAGE[damage]
    damage_fn(src)
    res = runner.invoke(app, [*command, str(src), "--out", str(tmp_path / "out")])
    assert res.exit_code == 1, res.output
    assert "not a valid store" in res.output and check in res.output and str(src) in res.output
    assert not (tmp_path / "out").exists()
    assert not any(p.name.startswith(".out") for p in tmp_path.iterdir())  # no partial folder either
