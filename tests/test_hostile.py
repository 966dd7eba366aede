"""Hostile files: a checkpoint whose unpickling would create a file, a store whose metadata claims absurd
sizes, and SQL that tries to touch files, each refused with one clear line through the real CLI.

Registry path traversal and a corrupted registry file are proven in tests/test_registry.py
(test_names_cannot_escape, test_corrupted_registry_is_a_clear_error_and_paths_still_work); SQL lockdown at
the library level in tests/test_query.py (test_sql_cannot_read_or_write_files).
"""

from __future__ import annotations

import builtins
import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
import zarr
from conftest import make_scene, store_attrs
from train_fixtures import normalized_store

from emp_cli.app import app
from emp_cli.console import run_guarded
from emp_data.errors import EmpError, InputError
from emp_data.store import StoreWriter, open_store
from emp_data.validate import validate_store
from emp_model.checkpoint import load_model, save_model
from emp_model.model import EMP, EMPConfig


def run_cli(args: list, capsys) -> tuple[int, str, str]:
    code = run_guarded(lambda: app([str(a) for a in args], standalone_mode=False))
    cap = capsys.readouterr()
    return code, cap.out, cap.err


def one_line_error(code: int, err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip() and "━" not in ln]
    assert code != 0 and len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# --- a checkpoint that would run code ------------------------------------------------------------------------
class _CreatesAFile:
    """Unpickling this calls open(path, 'w'): the file appearing would prove the pickle ran code."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self):
        return (builtins.open, (self.path, "w"))


@pytest.fixture
def evil_checkpoint(tmp_path) -> tuple[Path, Path]:
    model = EMP(EMPConfig(dim=32, encoder_depth=1, num_heads=2, decoder_depth=1, history_steps=16, future_steps=14))
    meta = {"hz": 10.0, "history_steps": 16, "future_steps": 14, "decoder": "mlp", "lineage": {}, "epoch": 0}
    good = save_model(tmp_path / "good.ckpt", model, meta)
    ckpt = torch.load(good, weights_only=True)
    marker = tmp_path / "PWNED"
    ckpt["payload"] = _CreatesAFile(marker)  # a real EMP checkpoint with one hostile entry
    torch.save(ckpt, tmp_path / "evil.ckpt")
    assert not marker.exists()
    return tmp_path / "evil.ckpt", marker


def test_load_model_refuses_a_pickle_that_would_create_a_file(evil_checkpoint):
    path, marker = evil_checkpoint
    with pytest.raises(InputError, match="refusing to load: the file holds a Python object") as err:
        load_model(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    assert not marker.exists()


def test_cli_eval_finetune_export_refuse_the_hostile_checkpoint(evil_checkpoint, tmp_path, capsys):
    path, marker = evil_checkpoint
    data = normalized_store(tmp_path / "data", 4)
    for args in (
        ["eval", "--checkpoint", path, "--dataset", data],
        ["finetune", "--from", path, "--dataset", data, "--out", tmp_path / "ft", "--accelerator", "cpu",
         "--no-progress"],
        ["export", "--checkpoint", path, "--out", tmp_path / "m.onnx"],
    ):
        code, _, err = run_cli(args, capsys)
        line = one_line_error(code, err)
        assert "refusing to load" in line and str(path) in line, (args[0], line)
        assert not marker.exists(), args[0]
    assert not (tmp_path / "m.onnx").exists()
    assert not (tmp_path / "ft" / "checkpoints").exists()


# --- a store whose metadata lies about its size ---------------------------------------------------------------
@pytest.fixture
def store_path(tmp_path) -> Path:
    path = tmp_path / "s.zarr"
    with StoreWriter(path, store_attrs()) as w:
        w.append([make_scene(1), make_scene(2)])
    return path


def _claim(store: Path, array: str, shape: list[int]) -> None:
    meta = store / array / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["shape"] = shape
    meta.write_text(json.dumps(doc))


@pytest.mark.parametrize("array, shape, expect", [
    ("agents/object_type", [3_000_000_000], "claims 3,000,000,000 rows"),
    ("states/x", [10**15], "claims"),
    ("scenes/agent_start", [-5], ""),
])
def test_absurd_metadata_refused_by_validate_cli_and_reader(store_path, capsys, array, shape, expect):
    _claim(store_path, array, shape)
    report = validate_store(str(store_path))
    assert not report.ok
    assert expect in " ".join(v.example for v in report.violations)
    code, out, err = run_cli(["validate", store_path], capsys)
    assert code == 1 and "Traceback" not in out + err
    # a reader refuses before allocating what the metadata claims (3e9 int8 or 1e15 float = 8 PB)
    table, column = array.split("/")
    with pytest.raises(EmpError) as e:
        store = open_store(store_path)
        store.column(table, column)
        store[0]
    assert "\n" not in str(e.value) and str(store_path) in str(e.value)
    assert expect in str(e.value) or "outside the array of -5 rows" in str(e.value), str(e.value)


def test_negative_offsets_are_refused_by_validate_and_reader(store_path, capsys):
    # rewrite scenes/agent_start with a negative range start through zarr itself (a real zarr write)
    arr = zarr.open_array(str(store_path / "scenes" / "agent_start"), mode="r+")
    values = np.asarray(arr[:])
    values[1] = -1_000_000_000
    arr[:] = values
    report = validate_store(str(store_path))
    assert not report.ok
    code, out, err = run_cli(["validate", store_path], capsys)
    assert code == 1 and "Traceback" not in out + err
    with pytest.raises(EmpError) as e:
        open_store(store_path)[1]
    assert "\n" not in str(e.value)
    assert "scene 1 (scene-2) claims agents rows -1000000000" in str(e.value)


# --- SQL through the CLI ---------------------------------------------------------------------------------------
def test_cli_query_cannot_copy_out_or_read_system_files(store_path, tmp_path, capsys):
    target = tmp_path / "leak.csv"
    for sql in (f"COPY (SELECT * FROM scenes) TO '{target}'", "SELECT * FROM read_csv('/etc/passwd')"):
        code, out, err = run_cli(["query", store_path, sql], capsys)
        line = one_line_error(code, err)
        assert line.startswith("error: SQL error: "), line
        assert "root:" not in out + err
    assert not target.exists()
    # the explicit output option is the one way to write a file, and only the one named
    code, _, err = run_cli(["query", store_path, "SELECT count(*) AS n FROM scenes", "--format", "parquet",
                            "--out", tmp_path / "n.parquet"], capsys)
    assert code == 0, err
    assert pl.read_parquet(tmp_path / "n.parquet")["n"].to_list() == [2]
