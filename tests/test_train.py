"""`emp train`: real Lightning runs of a tiny EMP on small real zarr stores (a few steps each)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from train_fixtures import normalized_store, tiny_options
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.errors import ConfigError, InputError
from emp_data.store import StoreWriter, open_store
from emp_model.checkpoint import check_plain, emp_section, load_model, read_checkpoint, save_model
from emp_model.config import TrainConfig, load_toml, resolve_config, to_toml
from emp_model.dataset import make_dataloader
from emp_model.metrics import MetricAccumulator
from emp_model.model import EMP, EMPConfig
from emp_model.run_log import TIMING_FIELDS, read_csv
from emp_model.training import train

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("train_stores")
    return normalized_store(d / "train", 12), normalized_store(d / "val", 7, seed0=100)


def config(stores, out: Path, **extra) -> TrainConfig:
    train_path, val_path = stores
    return TrainConfig.from_dict({**tiny_options(**extra), "dataset": str(train_path), "val": str(val_path),
                                  "out": str(out)})


def cli(*args: str):
    res = runner.invoke(app, list(args))
    return res.exit_code, res.output


def weights(path: Path) -> dict[str, torch.Tensor]:
    return load_model(path)[0].state_dict()


def assert_same_weights(a: Path, b: Path) -> None:
    wa, wb = weights(a), weights(b)
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def untimed(path: Path) -> list[dict[str, str]]:
    """The rows of a run's CSV without the wall-time columns (which differ between identical runs)."""
    return [{k: v for k, v in r.items() if k not in TIMING_FIELDS} for r in read_csv(path)]


def metric_rows(run: Path) -> list[dict[str, str]]:
    return untimed(run / "metrics.csv")


# --- a CLI run and what it leaves in RUN_DIR -----------------------------------------------------------------
def test_cli_train_writes_the_run_dir_and_checkpoints_follow_the_contract(stores, tmp_path) -> None:
    train_path, val_path = stores
    run = tmp_path / "run"
    (tmp_path / "opts.toml").write_text("[optimisation]\nepochs = 1\nbatch_size = 3\nlr = 0.002\n")
    code, out = cli(
        "train", "--dataset", str(train_path), "--val", str(val_path), "--decoder", "detr", "--out", str(run),
        "--config", str(tmp_path / "opts.toml"), "--epochs", "2", "--batch-size", "4", "--warmup-epochs", "1",
        "--dim", "32", "--encoder-depth", "1", "--set", "num_heads=2", "--set", "decoder_depth=1",
        "--accelerator", "cpu", "--devices", "1", "--threads", "1", "--no-progress",
    )
    assert code == 0, out
    assert "epoch 2/2" in out and "val minFDE6" in out and "scen/s" in out

    # resolved config: the CLI beats the file, the file beats the defaults, the rest are the defaults
    cfg = TrainConfig.from_dict(load_toml(run / "config.toml"))
    assert (cfg.epochs, cfg.batch_size, cfg.lr, cfg.decoder, cfg.dim) == (2, 4, 0.002, "detr", 32)
    assert (cfg.weight_decay, cfg.grad_clip, cfg.seed, cfg.min_lr) == (1e-4, 3.0, 2333, 1e-6)

    lineage = json.loads((run / "lineage.json").read_text())
    for role, path in (("train", train_path), ("val", val_path)):
        assert lineage[role]["content_hashes"] == [open_store(path).attrs["lineage"]["content_hash"]]
        assert lineage[role]["scenes"] == len(open_store(path))

    rows = read_csv(run / "metrics.csv")
    assert [int(r["epoch"]) for r in rows] == [0, 1]
    assert all(float(r["train_scenarios"]) == 12 and float(r["val_scenarios"]) == 7 for r in rows)
    assert [float(r["lr"]) for r in rows] == [0.002, 0.002]  # warm-up 1 epoch, cosine at its start
    steps = read_csv(run / "steps.csv")
    assert [int(r["global_step"]) for r in steps] == list(range(1, 7))  # 12 scenes / batch 4 x 2 epochs

    # both checkpoints load with weights_only=True and carry the contract's meta
    for name in ("last.ckpt", "best.ckpt"):
        raw = torch.load(run / "checkpoints" / name, weights_only=True)
        check_plain(raw)
        model, mcfg, meta = load_model(run / "checkpoints" / name)
        assert isinstance(model, EMP) and not model.training and mcfg.decoder == "detr"
        assert (meta["hz"], meta["history_steps"], meta["future_steps"], meta["decoder"]) == (10.0, 16, 14, "detr")
        assert (mcfg.history_steps, mcfg.future_steps, mcfg.dim) == (16, 14, 32)
        assert meta["lineage"]["train"]["content_hashes"] == lineage["train"]["content_hashes"]
    best_meta = load_model(run / "checkpoints" / "best.ckpt")[2]
    best_row = min(rows, key=lambda r: float(r["val_minFDE6"]))
    assert best_meta["epoch"] == int(best_row["epoch"])
    assert load_model(run / "checkpoints" / "last.ckpt")[2]["epoch"] == 1

    # the logged val minFDE6 is the exact mean over the 7 scenarios: recompute it with another batch size
    model, _, _ = load_model(run / "checkpoints" / "best.ckpt")
    acc = MetricAccumulator()
    with torch.no_grad():
        for batch in make_dataloader(val_path, batch_size=5, shuffle=False):
            out_ = model(batch)
            acc.update(out_["y_hat"], out_["pi"], batch["y"][:, 0])
    assert acc.count == 7
    for key in ("minFDE6", "minADE6", "MR6", "brier-minFDE6", "minFDE1"):
        assert acc.compute()[key] == pytest.approx(float(best_row[f"val_{key}"]), rel=1e-6, abs=1e-7), key


# --- determinism and resume ---------------------------------------------------------------------------------
def test_same_seed_gives_identical_loss_curves_and_another_seed_does_not(stores, tmp_path) -> None:
    # encoder_depth 2: drop path is active in the second block, so the RNG is exercised
    opts = {"encoder_depth": 2, "drop_path": 0.2}
    runs = [train(config(stores, tmp_path / name, seed=seed, **opts)).run_dir
            for name, seed in (("a", 7), ("b", 7), ("c", 8))]
    curves = [[(r["loss"], r["lr"]) for r in read_csv(run / "steps.csv")] for run in runs]
    assert len(curves[0]) == 6
    assert curves[0] == curves[1]
    assert metric_rows(runs[0]) == metric_rows(runs[1])
    assert_same_weights(runs[0] / "checkpoints" / "last.ckpt", runs[1] / "checkpoints" / "last.ckpt")
    assert curves[2] != curves[0]


def test_one_epoch_then_resume_to_two_equals_two_epochs(stores, tmp_path) -> None:
    opts = {"encoder_depth": 2, "drop_path": 0.2, "warmup_epochs": 2}  # the lr changes between epochs
    full = train(config(stores, tmp_path / "full", **opts))
    train(config(stores, tmp_path / "part", epochs=1, **opts))
    code, out = cli("train", "--out", str(tmp_path / "part"), "--resume", "--epochs", "2", "--no-progress")
    assert code == 0, out
    assert "resuming from" in out and "epoch 2/2" in out
    # tolerance: none. On CPU with deterministic algorithms the resumed run is bit-identical.
    assert_same_weights(full.last, tmp_path / "part" / "checkpoints" / "last.ckpt")
    assert metric_rows(full.run_dir) == metric_rows(tmp_path / "part")
    assert untimed(full.run_dir / "steps.csv") == untimed(tmp_path / "part" / "steps.csv")
    lr = [float(r["lr"]) for r in read_csv(full.run_dir / "metrics.csv")]
    assert lr == [pytest.approx(5e-4), pytest.approx(1e-3)]


@pytest.mark.slow
def test_a_run_killed_mid_epoch_resumes_from_last_ckpt_to_the_uninterrupted_result(tmp_path) -> None:
    # 48 scenes, batch 2: 24 steps per epoch, so a kill soon after last.ckpt lands inside epoch 2
    train_path = normalized_store(tmp_path / "train", 48)
    opts = tiny_options(epochs=3, batch_size=2, encoder_depth=2, drop_path=0.2)
    run = tmp_path / "killed"
    args = [sys.executable, "-m", "emp_cli.app", "train", "--dataset", str(train_path), "--out", str(run),
            "--no-progress", *[a for k, v in opts.items() if k != "progress" for a in ("--set", f"{k}={v}")]]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    last = run / "checkpoints" / "last.ckpt"
    try:
        deadline = time.monotonic() + 300
        while not last.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert last.exists(), proc.communicate()[0] if proc.poll() is not None else "no last.ckpt in time"
        time.sleep(0.3)  # into epoch 2
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    meta_at_kill = load_model(last)[2]
    assert meta_at_kill["epoch"] < 2, "the run finished before it was killed"
    rows_at_kill = read_csv(run / "metrics.csv")
    assert len(rows_at_kill) < 3

    resumed = train(resolve_config({"out": str(run)}, resume=True), resume=True)
    assert resumed.epochs == 3
    ref = train(TrainConfig.from_dict({**opts, "dataset": str(train_path), "out": str(tmp_path / "ref")}))
    assert_same_weights(ref.last, resumed.last)
    assert metric_rows(ref.run_dir) == metric_rows(run)  # no duplicate or missing epoch rows
    assert untimed(ref.run_dir / "steps.csv") == untimed(run / "steps.csv")


def test_bf16_mixed_precision_with_a_loader_worker(stores, tmp_path) -> None:
    run = train(config(stores, tmp_path / "bf16", epochs=1, precision="bf16-mixed", num_workers=1))
    rows = read_csv(run.run_dir / "metrics.csv")
    assert len(rows) == 1 and np.isfinite(float(rows[0]["train_loss"])) and float(rows[0]["val_scenarios"]) == 7
    model, cfg, meta = load_model(run.last)
    assert meta["train_config"]["precision"] == "bf16-mixed"
    assert all(p.dtype == torch.float32 for p in model.parameters())  # mixed: fp32 weights, bf16 compute


def test_resume_refuses_changed_settings_and_a_run_dir_is_not_reused_silently(stores, tmp_path) -> None:
    train(config(stores, tmp_path / "r", epochs=1))
    with pytest.raises(ConfigError, match="lr = 0.5 differs"):
        resolve_config({"out": str(tmp_path / "r"), "lr": 0.5}, resume=True)
    assert resolve_config({"out": str(tmp_path / "r"), "epochs": 3}, resume=True).epochs == 3
    with pytest.raises(ConfigError, match="already holds a run"):
        train(config(stores, tmp_path / "r", epochs=1))
    with pytest.raises(ConfigError, match="nothing to resume"):
        resolve_config({"out": str(tmp_path / "nothing")}, resume=True)
    again = train(config(stores, tmp_path / "r", epochs=1, seed=5), overwrite=True)
    assert TrainConfig.from_dict(load_toml(again.run_dir / "config.toml")).seed == 5


# --- configuration ------------------------------------------------------------------------------------------
def test_config_toml_round_trips_and_bad_options_are_clear_errors(tmp_path) -> None:
    cfg = TrainConfig(dataset="d", out="o", limit_train_batches=5, limit_val_batches=0.5, devices="0,1",
                      freeze="", precision="bf16-mixed")
    (tmp_path / "c.toml").write_text(to_toml(cfg))
    assert TrainConfig.from_dict(load_toml(tmp_path / "c.toml")) == cfg
    (tmp_path / "bad.toml").write_text("epochs = 2\nlearning_rate = 0.1\n")
    with pytest.raises(ConfigError, match="unknown option.*learning_rate"):
        resolve_config({}, tmp_path / "bad.toml")
    (tmp_path / "typo.toml").write_text("epochs = 'many'\n")
    with pytest.raises(ConfigError, match="epochs = 'many'"):
        resolve_config({}, tmp_path / "typo.toml")
    with pytest.raises(ConfigError, match="precision"):
        resolve_config({"precision": "8-bit"})
    with pytest.raises(ConfigError, match="freeze"):
        resolve_config({"freeze": "encoders"})  # freezing needs emp finetune


def test_bad_inputs_give_one_line_errors(stores, tmp_path) -> None:
    train_path, _ = stores
    raw = normalized_store(tmp_path / "raw", 2, frame="global")
    with StoreWriter(tmp_path / "empty", {"frame": "focal", "hz": 10.0, "history_steps": 16, "future_steps": 14,
                                          "source": "test", "lineage": {}}):
        pass
    base = ["train", "--out", str(tmp_path / "run"), "--accelerator", "cpu", "--no-progress"]
    for args, expected in (
        (["--dataset", str(raw)], "run `emp normalize"),
        (["--dataset", str(tmp_path / "empty")], "has no scenarios"),
        (["--dataset", str(train_path), "--decoder", "transformer"], "unknown decoder"),
        (["--dataset", str(train_path), "--val", str(raw)], "not 'focal'"),
        (["--dataset", str(tmp_path / "missing")], "no such store"),
    ):
        code, out = cli(*base, *args)
        assert code == 1, out
        lines = [line for line in out.splitlines() if line.strip()]
        assert len(lines) == 1 and expected in lines[0], out
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_checkpoints_hold_only_plain_data_and_foreign_pickles_are_refused(tmp_path) -> None:
    model = EMP(EMPConfig(dim=32, encoder_depth=1, num_heads=2, history_steps=16, future_steps=14))
    meta = {"hz": 10.0, "history_steps": 16, "future_steps": 14, "decoder": "mlp", "lineage": {}, "epoch": 0}
    with pytest.raises(InputError, match=r"\['hz'\] is a numpy.float64"):
        emp_section(model, {**meta, "hz": np.float64(10.0)})
    path = save_model(tmp_path / "bare.ckpt", model, meta)
    loaded, cfg, got = load_model(path)
    assert cfg == model.cfg and got == meta
    assert all(torch.equal(a, b) for a, b in zip(loaded.state_dict().values(), model.state_dict().values(),
                                                 strict=True))
    evil = read_checkpoint(path)
    evil["extra"] = Path("/etc/passwd")  # any non-plain object: weights_only refuses to unpickle it
    torch.save(evil, tmp_path / "evil.ckpt")
    with pytest.raises(InputError, match="refusing to load"):
        load_model(tmp_path / "evil.ckpt")
    (tmp_path / "junk.ckpt").write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="not a readable checkpoint"):
        load_model(tmp_path / "junk.ckpt")
    torch.save({"state_dict": {}}, tmp_path / "other.ckpt")
    with pytest.raises(InputError, match="not an EMP checkpoint"):
        load_model(tmp_path / "other.ckpt")


def test_ema_decay_checkpoints_hold_the_average_of_the_trained_weights_and_resume_exactly(stores, tmp_path) -> None:
    """ema_decay > 0: validation and every checkpoint's weights are the moving average of the weights
    (emp_model/weight_averaging.py); the trained weights ride along in the checkpoint, and a resumed run
    continues both exactly."""
    opts = {"encoder_depth": 2, "drop_path": 0.2, "ema_decay": 0.5}
    plain = train(config(stores, tmp_path / "plain", **{**opts, "ema_decay": 0.0}))
    full = train(config(stores, tmp_path / "ema", **opts))
    # the same training (the average does not feed back): the trained weights are the plain run's
    ckpt = torch.load(full.last, map_location="cpu", weights_only=True)
    trained = {k.removeprefix("model."): v for k, v in ckpt["current_model_state"].items() if k.startswith("model.")}
    plain_w = weights(plain.last)
    for k, v in plain_w.items():
        assert torch.equal(trained[k], v), k
    # the loaded model is the average: between the weights of the last steps, not equal to them
    averaged = weights(full.last)
    moved = [k for k, v in averaged.items() if v.is_floating_point() and not torch.equal(v, plain_w[k])]
    assert moved, "the checkpoint holds the trained weights, not their average"
    assert untimed(plain.run_dir / "steps.csv") == untimed(full.run_dir / "steps.csv")
    assert metric_rows(plain.run_dir) != metric_rows(full.run_dir)  # validated with the average
    # resume: one epoch, then on to two, equals two epochs (the average included)
    train(config(stores, tmp_path / "part", epochs=1, **opts))
    code, out = cli("train", "--out", str(tmp_path / "part"), "--resume", "--epochs", "2", "--no-progress")
    assert code == 0, out
    assert_same_weights(full.last, tmp_path / "part" / "checkpoints" / "last.ckpt")
    assert metric_rows(full.run_dir) == metric_rows(tmp_path / "part")
    with pytest.raises(ConfigError, match="ema_decay"):
        TrainConfig.from_dict({**tiny_options(ema_decay=1.5), "dataset": "x", "out": "y"}).validate()


def test_growing_decay_ema_is_the_hand_computed_average_of_every_step(tmp_path) -> None:
    """GrowingDecayEMA in a real Lightning fit: after step t the average is d_t * average + (1 - d_t) *
    weights with d_t = min(decay, (1 + t) / (10 + t)), starting from the weights after step 1."""
    import lightning.pytorch as pl

    from emp_model.weight_averaging import GrowingDecayEMA, step_decay

    class Toy(pl.LightningModule):
        def __init__(self) -> None:
            super().__init__()
            self.net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4), torch.nn.Linear(4, 1))

        def training_step(self, batch, _idx):
            x, y = batch
            return torch.nn.functional.mse_loss(self.net(x), y)

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.1)

    class Record(pl.Callback):
        def __init__(self) -> None:
            self.seen: list[dict[str, torch.Tensor]] = []

        def on_train_batch_end(self, trainer, pl_module, *args) -> None:
            self.seen.append({k: v.detach().clone() for k, v in pl_module.net.state_dict().items()})

    torch.manual_seed(0)
    data = torch.utils.data.TensorDataset(torch.randn(64, 3), torch.randn(64, 1))
    loader = torch.utils.data.DataLoader(data, batch_size=8)
    record, ema = Record(), GrowingDecayEMA(0.9)
    toy = Toy()
    trainer = pl.Trainer(max_epochs=2, accelerator="cpu", devices=1, callbacks=[record, ema], logger=False,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                         default_root_dir=str(tmp_path))
    trainer.fit(toy, loader)
    assert len(record.seen) == 16
    expected = dict(record.seen[0])
    for t, w in enumerate(record.seen[1:], start=2):
        d = step_decay(0.9, t)
        expected = {k: (e * d + w[k] * (1 - d)) if e.is_floating_point() else w[k] for k, e in expected.items()}
    got = toy.net.state_dict()  # after fit the module holds the average (Lightning's on_train_end)
    for k, v in expected.items():
        torch.testing.assert_close(got[k], v, rtol=1e-6, atol=1e-7, msg=k)
    assert step_decay(0.9, 1) == pytest.approx(2 / 11) and step_decay(0.9, 10**6) == 0.9
    assert not torch.allclose(got["0.weight"], record.seen[-1]["0.weight"])
