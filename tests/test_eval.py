"""`emp eval` and emp_model/evaluate.py on real zarr stores: exact scenario means that equal a direct
computation, the baseline exact on constant motion, skipped scenarios counted, stable JSON, plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_scene
from eval_fixtures import drop_focal_step, global_scene, png_is_a_real_image, save_checkpoint, small_model, write_store
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.scene import Scene
from emp_data.schema import ObjectType
from emp_data.store import open_store
from emp_model.baseline import constant_velocity
from emp_model.dataset import EMPDataset, collate
from emp_model.evaluate import evaluate, model_dataset, reported_names
from emp_model.metrics import object_type_names, scenario_metrics

STEPS, CURRENT = 30, 15  # H = 16, F = 14
H, F = CURRENT + 1, STEPS - CURRENT - 1
runner = CliRunner()


def eval_scenes() -> list[Scene]:
    scenes = [global_scene(s, STEPS, CURRENT) for s in range(11)]
    scenes[4].agents["object_type"][0] = ObjectType.UNKNOWN  # unsupervised focal: future masked
    drop_focal_step(scenes[7], CURRENT + 6)  # focal unobserved at one future step
    return scenes


@pytest.fixture(scope="module")
def store_path(tmp_path_factory) -> Path:
    return write_store(tmp_path_factory.mktemp("eval") / "norm", eval_scenes(), H, F)


@pytest.fixture(scope="module")
def model():
    return small_model(H, F)


def direct(model, path: Path) -> dict:
    """The same metrics the plain way: every scene in one batch, one forward, numpy means per type."""
    ds = EMPDataset(path)
    batch = collate(ds.__getitems__(list(range(len(ds)))))
    with torch.no_grad():
        out = model(batch)
    base = constant_velocity(batch, num_modes=6, hz=10.0)
    keep = ~batch["x_padding_mask"][:, 0, H:].any(-1)
    y = batch["y"][:, 0] + batch["x_centers"][:, 0, None]
    types = batch["x_attr"][keep, 0, 0].numpy()
    res = {}
    for name, o in (("model", out), ("cv", base)):
        v = {k: t.numpy() for k, t in scenario_metrics(o["y_hat"][keep], o["pi"][keep], y[keep]).items()}
        res[name] = {"overall": {k: float(a.mean()) for k, a in v.items()}, "by_type": {}}
        for code in np.unique(types):
            sel = types == code
            res[name]["by_type"][object_type_names()[int(code)]] = {k: float(a[sel].mean()) for k, a in v.items()}
    res["keep"] = keep
    res["scenario_id"] = batch["scenario_id"]
    return res


def test_metrics_are_exact_scenario_means_equal_to_a_direct_computation(store_path, model) -> None:
    got = evaluate(model, model_dataset(open_store(store_path), model), hz=10.0, batch_size=4)
    want = direct(model, store_path)
    assert got.scenarios == 9 == int(want["keep"].sum())
    assert got.skipped == {"incomplete_future": 1, "unsupervised_type": 1}
    names = reported_names(6)
    assert names == ["minADE1", "minFDE1", "minADE6", "minFDE6", "MR6", "brier-minFDE6"]
    for ours, theirs in ((got.model, want["model"]), (got.baseline, want["cv"])):
        for n in names:
            assert ours["overall"][n] == pytest.approx(theirs["overall"][n], abs=1e-5), n
        assert set(ours["by_type"]) == set(theirs["by_type"]) == {"vehicle", "pedestrian", "cyclist", "bus"}
        for t, row in theirs["by_type"].items():
            for n in names:
                assert ours["by_type"][t][n] == pytest.approx(row[n], abs=1e-5), (t, n)
    counts = {t: r["count"] for t, r in got.model["by_type"].items()}
    assert sum(counts.values()) == 9
    # the horizon curves are consistent with the metrics: endpoint = FDE, mean over steps = ADE
    e = got.horizon_error
    assert len(e["model_best"]) == F
    assert got.horizon_s[0] == pytest.approx(0.1) and got.horizon_s[-1] == pytest.approx(1.4)
    assert e["model_best"][-1] == pytest.approx(got.model["overall"]["minFDE6"], abs=1e-6)
    assert np.mean(e["model_best"]) == pytest.approx(got.model["overall"]["minADE6"], abs=1e-6)
    assert e["model_top1"][-1] == pytest.approx(got.model["overall"]["minFDE1"], abs=1e-6)
    assert np.mean(e["model_top1"]) == pytest.approx(got.model["overall"]["minADE1"], abs=1e-6)
    assert e["constant_velocity"][-1] == pytest.approx(got.baseline["overall"]["minFDE1"], abs=1e-6)


def test_batch_size_does_not_change_the_result(store_path, model) -> None:
    ds = model_dataset(open_store(store_path), model)
    one = evaluate(model, ds, hz=10.0, batch_size=1)
    many = evaluate(model, ds, hz=10.0, batch_size=11)
    for n, v in one.model["overall"].items():
        assert many.model["overall"][n] == pytest.approx(v, abs=1e-5), n


def straight_scene(seed: int) -> Scene:
    """Every agent on a straight line at constant speed (global frame, random headings)."""
    rng = np.random.default_rng(seed)
    a = 6
    t = np.arange(STEPS) / 10.0
    yaw = rng.uniform(-np.pi, np.pi, a)
    speed = rng.uniform(2.0, 15.0, a)
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)
    pos = rng.uniform(-50, 50, (a, 1, 2)) + 5000.0 + vel[:, None] * t[None, :, None]
    return Scene.from_dense(
        f"straight-{seed}", [f"s{seed}-{i}" for i in range(a)], np.zeros(a), np.r_[3, np.ones(a - 1)], pos,
        np.repeat(yaw[:, None], STEPS, 1), np.repeat(vel[:, None], STEPS, 1), np.ones((a, STEPS), bool),
        np.arange(STEPS) * 100_000_000, 10.0, map=make_scene(seed).map, current_step=CURRENT, focal_agent=0,
    )


def test_the_baseline_is_exact_on_constant_motion(tmp_path) -> None:
    path = write_store(tmp_path / "straight", [straight_scene(s) for s in range(5)], H, F)
    model = small_model(H, F)
    got = evaluate(model, model_dataset(open_store(path), model), hz=10.0, batch_size=2)
    b = got.baseline["overall"]
    assert b["minFDE6"] < 1e-4 and b["minADE1"] < 1e-4 and b["MR6"] == 0.0
    assert b["brier-minFDE6"] == pytest.approx((5 / 6) ** 2, abs=1e-4)  # uniform probabilities
    assert max(got.horizon_error["constant_velocity"]) < 1e-4
    assert got.model["overall"]["minFDE6"] > 1.0  # an untrained model is not


def test_emp_eval_json_is_stable_and_plots_are_written(store_path, model, tmp_path) -> None:
    ckpt = save_checkpoint(tmp_path / "m.ckpt", model)
    plots = tmp_path / "plots"
    args = ["eval", "--checkpoint", str(ckpt), "--dataset", str(store_path), "--batch-size", "4", "--device", "cpu"]
    res = runner.invoke(app, [*args, "--json", "--plots", str(plots), "--num-plots", "2"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert list(doc) == ["schema", "checkpoint", "dataset", "model", "scenarios", "skipped", "ks", "metric_names",
                         "metrics", "horizon", "plots"]
    assert doc["schema"] == "emp-eval/1" and doc["scenarios"] == 9 and doc["ks"] == [1, 6]
    assert doc["model"] == {"label": "EMP-M", "decoder": "mlp", "num_modes": 6, "hz": 10.0, "history_steps": H,
                            "future_steps": F, "epoch": 0, "precision": "fp32"}
    assert doc["dataset"]["scenes"] == 11 and len(doc["dataset"]["content_hash"]) > 8
    assert doc["skipped"] == {"incomplete_future": 1, "unsupervised_type": 1}
    want = evaluate(model, model_dataset(open_store(store_path), model), hz=10.0, batch_size=4)
    for part, ref in (("model", want.model), ("constant_velocity", want.baseline)):
        assert set(doc["metrics"][part]) == {"overall", "by_type"}
        assert list(doc["metrics"][part]["overall"]) == doc["metric_names"]
        for n in doc["metric_names"]:
            assert doc["metrics"][part]["overall"][n] == pytest.approx(ref["overall"][n], abs=1e-9)
        assert doc["metrics"][part]["by_type"]["vehicle"]["count"] == ref["by_type"]["vehicle"]["count"]
    assert set(doc["horizon"]) == {"seconds", "model_top1", "model_best", "constant_velocity"}
    assert len(doc["horizon"]["seconds"]) == F
    # plots: the horizon curve and 2 scenarios, real images
    written = [Path(p) for p in doc["plots"]]
    assert [p.name for p in written][0] == "horizon.png" and len(written) == 3
    assert sorted(p.name for p in plots.iterdir()) == sorted(p.name for p in written)
    for p in written:
        png_is_a_real_image(p)
    # the table shows both predictors per group
    table = runner.invoke(app, args)
    assert table.exit_code == 0, table.output
    for text in ("EMP-M", "const. velocity", "vehicle", "pedestrian", "minFDE6", "brier-minFDE6", "left out"):
        assert text in table.stdout, text


def test_eval_refuses_a_store_of_other_lengths_and_a_test_split(tmp_path) -> None:
    model = small_model(H, F + 1)
    ckpt = save_checkpoint(tmp_path / "m.ckpt", model)
    store = write_store(tmp_path / "norm", [global_scene(s, STEPS, CURRENT) for s in range(2)], H, F)
    res = runner.invoke(app, ["eval", "--checkpoint", str(ckpt), "--dataset", str(store), "--device", "cpu"])
    assert res.exit_code == 1
    assert "14 future steps vs the model's 15" in res.output and len(res.output.strip().splitlines()) == 1

    test_scenes = [global_scene(s, H, CURRENT, has_future=False) for s in range(2)]
    test_store = write_store(tmp_path / "test", test_scenes, H, 0)
    ckpt = save_checkpoint(tmp_path / "ok.ckpt", small_model(H, F))
    res = runner.invoke(app, ["eval", "--checkpoint", str(ckpt), "--dataset", str(test_store), "--device", "cpu"])
    assert res.exit_code == 1 and "no ground-truth future" in res.output and "emp predict" in res.output
    assert len(res.output.strip().splitlines()) == 1



def test_eval_bf16_runs_under_autocast_and_stays_close_to_fp32(store_path, model, tmp_path) -> None:
    ckpt = save_checkpoint(tmp_path / "m.ckpt", model)
    args = ["eval", "--checkpoint", str(ckpt), "--dataset", str(store_path), "--device", "cpu", "--json"]
    fp32, bf16 = (json.loads(runner.invoke(app, a).stdout) for a in (args, [*args, "--bf16"]))
    assert (fp32["model"]["precision"], bf16["model"]["precision"]) == ("fp32", "bf16-autocast")
    a, b = fp32["metrics"]["model"]["overall"], bf16["metrics"]["model"]["overall"]
    assert a != b  # bf16 really ran: some metric moved
    for name in ("minADE6", "minFDE6", "brier-minFDE6"):
        assert b[name] == pytest.approx(a[name], rel=0.05), name
    assert bf16["metrics"]["constant_velocity"] == fp32["metrics"]["constant_velocity"]


def test_eval_threads_sets_torch_threads_and_keeps_the_metrics(store_path, model, tmp_path) -> None:
    import torch

    ckpt = save_checkpoint(tmp_path / "m.ckpt", model)
    args = ["eval", "--checkpoint", str(ckpt), "--dataset", str(store_path), "--device", "cpu", "--json"]
    before = torch.get_num_threads()
    try:
        default = json.loads(runner.invoke(app, args).stdout)
        one = runner.invoke(app, [*args, "--threads", "1"])
        assert one.exit_code == 0, one.output
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert json.loads(one.stdout)["metrics"]["model"]["overall"] == pytest.approx(
        default["metrics"]["model"]["overall"], rel=1e-5)
