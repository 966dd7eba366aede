"""Shaping a dataset of shard stores (a `dataset.json` manifest, what `emp import ... --shards` writes)
in one process and with `--workers 2`, no Dask: `emp window` and `emp shape` read each scene's rows from
its own shard, and `emp filter` keeps the maps shared as the one-process stream shares them.

The contract against one store of the same logs, in the same order: every array of the output is the
same, byte for byte. Only the root attributes' lineage differs, by design: it names the parent (the
dataset's folder, not the store's path) and so the content hash differs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from emp_data.manifest import shard_entry, write_manifest
from emp_data.store import open_store
from emp_data.transforms.testing import fleet_log
from tests.test_window import files_bytes, run_emp, write_logs

LOGS = (("fleet", 7), ("quiet", 8))


def emp_ok(args, capsys) -> str:
    code, out, err = run_emp(args, capsys)
    assert code == 0, out + err
    return out


def _fleet(k: int):
    name, seed = LOGS[k]
    return fleet_log(name, 0.3, agents_alive=10, seed=seed)


def manifest_of(folder: Path, build) -> Path:
    """A dataset at `folder` of one shard per log: `build(k, shard_path)` writes shard k."""
    rels = [f"shards/shard-{k:05d}.zarr" for k in range(len(LOGS))]
    for k, rel in enumerate(rels):
        build(k, folder / rel)
    shards = [open_store(folder / rel) for rel in rels]
    write_manifest(folder, [shard_entry(s, rel) for s, rel in zip(shards, rels, strict=True)], shards[0].attrs)
    return folder


@pytest.fixture
def log_dataset(tmp_path) -> tuple[Path, Path]:
    """(a dataset of two log shards, one store of the same two logs in the same order)."""
    data = manifest_of(tmp_path / "logs", lambda k, p: write_logs(p, [_fleet(k)]))
    write_logs(tmp_path / "one", [_fleet(k) for k in range(len(LOGS))])
    assert len(open_store(data).shards) == 2
    return data, tmp_path / "one"


def assert_same_data(got: Path, want: Path) -> None:
    """Every array file equal; the root attributes equal except the lineage's parent and content hash."""
    a, b = files_bytes(got), files_bytes(want)
    assert set(a) == set(b) and len(a) > 10
    assert [k for k in a if a[k] != b[k]] == ["zarr.json"]
    ra, rb = (json.loads(x["zarr.json"])["attributes"] for x in (a, b))
    for attrs in (ra, rb):
        del attrs["lineage"]["parents"], attrs["lineage"]["content_hash"]
    assert ra == rb


@pytest.mark.parametrize("command", ["window", "shape"])
def test_window_and_shape_of_a_dataset_of_shards_equal_one_store_of_the_same_logs(command, log_dataset,
                                                                                 tmp_path, capsys):
    data, one = log_dataset
    opts = ["--radius", "40"]
    emp_ok([command, data, "--out", tmp_path / "m1", *opts], capsys)
    emp_ok([command, data, "--out", tmp_path / "m2", *opts, "--workers", "2"], capsys)
    emp_ok([command, one, "--out", tmp_path / "one-out", *opts], capsys)
    assert files_bytes(tmp_path / "m2") == files_bytes(tmp_path / "m1")
    assert_same_data(tmp_path / "m1", tmp_path / "one-out")
    out = open_store(tmp_path / "m1")
    assert len(out) > 0 and {str(i) for i in out.scene_table["log_id"]} == {"fleet", "quiet"}
    if command == "window":  # the windows of each log share its one stored map: 2 maps of 4 lanes
        assert out.attrs["counts"]["lanes"] == 8


def test_shape_of_a_dataset_of_shards_into_shards_reads_as_the_one_store_result(log_dataset, tmp_path, capsys):
    # the pipeline `emp import ... --shards` then `emp shape --shards`: no single store anywhere
    data, one = log_dataset
    emp_ok(["shape", data, "--out", tmp_path / "ds", "--radius", "40", "--shards", "--workers", "2"], capsys)
    emp_ok(["shape", one, "--out", tmp_path / "one-out", "--radius", "40"], capsys)
    got, want = open_store(tmp_path / "ds"), open_store(tmp_path / "one-out")
    assert len(got.shards) >= 2 and len(got) == len(want) > 0
    assert list(got.scene_table["scene_id"]) == list(want.scene_table["scene_id"])
    for table, col in (("states", "x"), ("agents", "track_id"), ("lane_points", "y")):
        assert np.array_equal(got.column(table, col), want.column(table, col)), (table, col)


@pytest.fixture
def window_dataset(tmp_path, capsys) -> tuple[Path, Path]:
    """(a dataset of two shards, the windows of one log each; one store of the windows of both logs)."""
    def window(k: int, shard: Path) -> None:
        write_logs(tmp_path / f"log-{k}", [_fleet(k)])
        emp_ok(["window", tmp_path / f"log-{k}", "--out", shard, "--radius", "40"], capsys)

    data = manifest_of(tmp_path / "windows", window)
    write_logs(tmp_path / "logs-one", [_fleet(k) for k in range(len(LOGS))])
    emp_ok(["window", tmp_path / "logs-one", "--out", tmp_path / "windows-one", "--radius", "40"], capsys)
    return data, tmp_path / "windows-one"


@pytest.mark.parametrize("command, opts", [("filter", ["--radius", "25"]), ("normalize", [])])
def test_filter_and_normalize_of_a_dataset_of_shards_with_two_workers(command, opts, window_dataset, tmp_path,
                                                                     capsys):
    data, one = window_dataset
    emp_ok([command, data, "--out", tmp_path / "w1", *opts], capsys)
    emp_ok([command, data, "--out", tmp_path / "w2", *opts, "--workers", "2"], capsys)
    emp_ok([command, one, "--out", tmp_path / "one-out", *opts], capsys)
    assert files_bytes(tmp_path / "w2") == files_bytes(tmp_path / "w1")
    assert_same_data(tmp_path / "w1", tmp_path / "one-out")
    if command == "filter":  # the radius cut no lane: each shard's scenes still share their log's map
        assert open_store(tmp_path / "w2").attrs["counts"]["lanes"] == 8
