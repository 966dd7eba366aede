"""`emp demo`, the README's main job, end to end at a tiny scale: real SUMO, every real stage, a real
Lightning run of the full-size EMP-M for a few steps, a real evaluation against constant velocity."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from emp_cli.app import app

pytest.importorskip("sumo", reason="the demo needs the sim extra (eclipse-sumo)")


@pytest.mark.slow
def test_tiny_demo_runs_every_stage_and_reports_the_held_out_city(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    res = CliRunner().invoke(app, ["demo", "--out", str(out), "--minutes", "0.4", "--train-steps", "2",
                                   "--epochs", "1"])
    assert res.exit_code == 0, res.output
    # the registry lives inside the demo folder and names the three splits
    assert any(p.is_file() for p in (out / "emp_home").rglob("*"))
    for split in ("train", "val", "test"):
        assert f"demo-{split}" in res.output
    stores = {p.name for p in (out / "stores").iterdir()}
    for stage in ("logs", "normalized"):  # emp shape: window, filter and normalize in one pass
        assert f"test-braunschweig-{stage}" in stores and f"train-berlin-{stage}" in stores
    # every split's commands are logged and shown, with the one-pass shaping
    assert (out / "logs" / "test-braunschweig.log").read_text().count("$ emp ") == 3
    assert "$ emp shape" in res.output
    # simulated with the default perception noise and lanes split to AV2's scale, filtered with the
    # segment lane test
    meta = json.loads((out / "sim" / "train-grid11" / "meta.json").read_text())
    assert meta["noise"]["config"]["position_m"] > 0 and meta["noise"]["rows_out"] < meta["noise"]["rows_in"]
    assert meta["lanes"]["split"]["max_lane_length"] == 30.0 and meta["lanes"]["split"]["lanes_split"] > 0
    from emp_data.store import open_store

    shaped = open_store(out / "stores" / "test-braunschweig-normalized")
    assert shaped.attrs["shaping"]["filter"]["lane_test"] == "segments"
    report = json.loads((out / "eval_test.json").read_text())
    assert report["scenarios"] > 0
    model, cv = report["metrics"]["model"]["overall"], report["metrics"]["constant_velocity"]["overall"]
    for key in ("minFDE6", "MR6", "brier-minFDE6"):
        assert model[key] is not None and cv[key] is not None and model[key] >= 0
    plots = list((out / "plots").iterdir())
    assert plots and all(p.suffix == ".png" for p in plots)
    ckpt = out / "runs" / "emp-m" / "checkpoints" / "best.ckpt"
    assert ckpt.is_file()
    assert "held-out city" in res.output and "everything is in" in res.output
    run_config = (out / "runs" / "emp-m" / "config.toml").read_text()
    assert "bucket_by_size = true" in run_config and "ema_decay = 0.99" in run_config
    # the checkpoint holds the moving average; the trained weights ride along
    assert "current_model_state" in torch.load(ckpt, map_location="cpu", weights_only=True)


def test_a_failing_split_stops_the_others_and_names_its_command(tmp_path: Path) -> None:
    from emp_cli.commands.demo import Pipeline, _run_pipelines
    from emp_data.errors import EmpError

    slow = Pipeline("slow", tmp_path / "logs" / "slow.log",
                    [["simulate", "--out", str(tmp_path / "sim"), "--network", "grid", "--minutes", "20"]])
    broken = Pipeline("broken", tmp_path / "logs" / "broken.log", [["datasets", "info", str(tmp_path / "missing")]])
    with pytest.raises(EmpError) as err:
        _run_pipelines([slow, broken], parallel=2)
    assert "emp datasets info" in str(err.value) and str(broken.log) in str(err.value)
    assert "missing" in broken.log.read_text()  # the command's own message is kept in its log
    assert not (tmp_path / "sim" / "tracks.parquet").exists()  # the slow split was stopped, not finished


@pytest.mark.slow
def test_data_only_demo_registers_the_three_splits_and_trains_nothing(tmp_path: Path, monkeypatch) -> None:
    # benchmarks/quality.py makes its data this way, then trains EMP-M and EMP-D itself
    out = tmp_path / "demo"
    monkeypatch.setenv("EMP_HOME", str(out / "emp_home"))  # the demo sets it in-process; restored afterwards
    res = CliRunner().invoke(app, ["demo", "--out", str(out), "--minutes", "0.2", "--history", "1", "--future", "1",
                                   "--data-only"])
    assert res.exit_code == 0, res.output
    assert not (out / "runs").exists() and not (out / "eval_test.json").exists()
    from emp_data.registry import list_datasets
    from emp_data.store import open_store

    assert {"demo-train", "demo-val", "demo-test"} <= set(list_datasets())
    test_store = open_store(out / "stores" / "test-braunschweig-normalized")
    assert len(test_store) > 0 and test_store.attrs["history_steps"] == 10
