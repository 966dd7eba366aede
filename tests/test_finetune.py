"""`emp finetune`: real Lightning runs from a trained tiny checkpoint onto other small stores."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from train_fixtures import normalized_store, tiny_options
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.errors import ConfigError
from emp_model.checkpoint import load_model
from emp_model.config import FINETUNE_DEFAULTS, TrainConfig, load_toml
from emp_model.finetuning import finetune_config, initial_weights
from emp_model.lightning_module import ENCODER_MODULES, ENCODER_PARAMETERS
from emp_model.training import train
from emp_model.training_data import inspect_dataset

runner = CliRunner()
ENCODER_PREFIXES = tuple(f"{m}." for m in ENCODER_MODULES) + ENCODER_PARAMETERS
HEAD_PREFIXES = ("dense_predictor.", "decoder.")


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    """A checkpoint trained one epoch on one store (H = 16, F = 14 at 10 Hz)."""
    d = tmp_path_factory.mktemp("finetune")
    store = normalized_store(d / "pretrain", 8)
    opts = tiny_options(epochs=1, warmup_epochs=1, drop_path=0.2, encoder_depth=2)
    run = train(TrainConfig.from_dict({**opts, "dataset": str(store), "out": str(d / "base")}))
    return run.last


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    """Another dataset (other scenes) with the same window."""
    return normalized_store(tmp_path_factory.mktemp("fleet") / "fleet", 8, seed0=500)


def cli(*args: str):
    res = runner.invoke(app, list(args))
    return res.exit_code, res.output


def cpu_args(out: Path) -> list[str]:
    return ["--out", str(out), "--accelerator", "cpu", "--devices", "1", "--threads", "1", "--no-progress",
            "--batch-size", "4"]


def test_freeze_encoders_trains_only_the_heads(base, fleet, tmp_path) -> None:
    code, out = cli("finetune", "--from", str(base), "--dataset", str(fleet), "--freeze", "encoders",
                    "--epochs", "2", "--lr", "1e-3", *cpu_args(tmp_path / "ft"))
    assert code == 0, out
    before = load_model(base)[0].state_dict()
    after = load_model(tmp_path / "ft" / "checkpoints" / "last.ckpt")[0].state_dict()
    encoder = [k for k in before if k.startswith(ENCODER_PREFIXES)]
    heads = [k for k in before if k.startswith(HEAD_PREFIXES)]
    assert len(encoder) + len(heads) == len(before) and encoder and heads
    for k in encoder:  # weights and BatchNorm statistics alike
        assert torch.equal(before[k], after[k]), f"frozen {k} changed"
    changed = [k for k in heads if not torch.equal(before[k], after[k])]
    assert len(changed) == len(heads), sorted(set(heads) - set(changed))

    cfg = TrainConfig.from_dict(load_toml(tmp_path / "ft" / "config.toml"))
    assert (cfg.init_from, cfg.freeze, cfg.lr, cfg.epochs) == (str(base), "encoders", 1e-3, 2)
    assert cfg.warmup_epochs == FINETUNE_DEFAULTS["warmup_epochs"]
    assert (cfg.dim, cfg.encoder_depth) == (32, 2)  # the checkpoint's architecture
    lineage = json.loads((tmp_path / "ft" / "lineage.json").read_text())
    base_meta = load_model(base)[2]
    assert lineage["init_from"]["checkpoint"] == str(base)
    assert lineage["init_from"]["lineage"] == base_meta["lineage"]
    assert load_model(tmp_path / "ft" / "checkpoints" / "last.ckpt")[2]["freeze"] == ["encoders"]


def test_without_freeze_everything_trains(base, fleet, tmp_path) -> None:
    code, out = cli("finetune", "--from", str(base), "--dataset", str(fleet), "--epochs", "1", "--lr", "1e-3",
                    *cpu_args(tmp_path / "ft"))
    assert code == 0, out
    before = load_model(base)[0].state_dict()
    after = load_model(tmp_path / "ft" / "checkpoints" / "last.ckpt")[0].state_dict()
    assert not torch.equal(before["h_proj.weight"], after["h_proj.weight"])
    assert not torch.equal(before["decoder.loc.0.weight"], after["decoder.loc.0.weight"])


def test_another_future_horizon_reinitialises_only_the_output_layers(base, tmp_path) -> None:
    short = normalized_store(tmp_path / "short", 8, seed0=700, steps=24, current=15)  # H 16, F 8
    info = inspect_dataset(str(short), "training")
    assert (info.history_steps, info.future_steps) == (16, 8)
    cfg = finetune_config({"init_from": str(base), "dataset": str(short), "out": str(tmp_path / "x")})
    model, lineage, notes = initial_weights(cfg, info)
    assert model.cfg.future_steps == 8
    old = load_model(base)[0].state_dict()
    new = model.state_dict()
    reinit = sorted(k for k in new if new[k].shape != old[k].shape)
    assert reinit == lineage["reinitialised"] and reinit  # only the layers that output F*2 values
    assert {k.rsplit(".", 2)[0] for k in reinit} == {"dense_predictor", "decoder.loc"}
    for k in new:
        if k not in reinit:
            assert torch.equal(new[k], old[k]), k
    assert len(notes) == 1 and "re-initialising the output heads" in notes[0] and "14" in notes[0]

    code, out = cli("finetune", "--from", str(base), "--dataset", str(short), "--epochs", "1",
                    *cpu_args(tmp_path / "ft"))
    assert code == 0, out
    assert "future horizon differs" in out and "re-initialising the output heads" in out
    _, mcfg, meta = load_model(tmp_path / "ft" / "checkpoints" / "last.ckpt")
    assert (mcfg.future_steps, meta["future_steps"], meta["history_steps"]) == (8, 8, 16)


def test_incompatible_rate_history_or_architecture_is_a_clear_error(base, tmp_path) -> None:
    five_hz = normalized_store(tmp_path / "5hz", 2, hz=5.0)
    long_history = normalized_store(tmp_path / "long", 2, steps=30, current=20)  # H 21
    for store, expected in ((five_hz, "trained at 10 Hz but"), (long_history, "16 history steps")):
        code, out = cli("finetune", "--from", str(base), "--dataset", str(store), *cpu_args(tmp_path / "ft"))
        lines = [line for line in out.splitlines() if line.strip()]
        assert code == 1 and len(lines) == 1 and expected in lines[0] and "emp window" in lines[0], out
    with pytest.raises(ConfigError, match="keeps the checkpoint's architecture: do not change dim"):
        finetune_config({"init_from": str(base), "dataset": str(five_hz), "dim": 64})
    # the training recipe passed on as it is (the architecture it already has) is no error
    same = finetune_config({"init_from": str(base), "dataset": str(five_hz), "dim": 32, "residual_to_cv": "false"})
    assert (same.dim, same.residual_to_cv) == (32, False)
    code, out = cli("finetune", "--dataset", str(five_hz), *cpu_args(tmp_path / "ft"))
    assert code == 1 and "needs --from CHECKPOINT" in out
    code, out = cli("finetune", "--from", str(tmp_path / "nope.ckpt"), "--dataset", str(five_hz),
                    *cpu_args(tmp_path / "ft"))
    assert code == 1 and "no such checkpoint file" in out


def test_end_to_end_finetune_loads_the_checkpoint_checks_its_horizon_and_trains(base, fleet, tmp_path) -> None:
    """`emp finetune` with its defaults (per-step schedule): the base weights are the starting point, the
    horizon is the checkpoint's, the lr follows the per-step schedule by hand, and the loss on the new
    data goes down."""
    import math

    from emp_model.dataset import make_dataloader
    from emp_model.loss import emp_loss
    from emp_model.run_log import read_csv

    def mean_loss(model) -> float:
        total, n = 0.0, 0
        with torch.no_grad():
            for batch in make_dataloader(fleet, batch_size=4, shuffle=False):
                b = int(batch["x"].shape[0])
                total += float(emp_loss(model(batch), batch)["loss"]) * b
                n += b
        return total / n

    base_model, base_cfg, base_meta = load_model(base)
    run = tmp_path / "ft"
    code, out = cli("finetune", "--from", str(base), "--dataset", str(fleet), "--epochs", "3", "--lr", "2e-3",
                    *cpu_args(run))
    assert code == 0, out
    assert "fine-tuning EMP-M" in out and "per-step warm-up + cosine" in out
    model, cfg, meta = load_model(run / "checkpoints" / "last.ckpt")
    # the horizon and architecture are the checkpoint's (checked against the dataset before training)
    assert (cfg.history_steps, cfg.future_steps, meta["hz"]) == (base_cfg.history_steps, base_cfg.future_steps, 10.0)
    assert cfg.drop_path == base_cfg.drop_path == 0.2  # drop path defaults to the checkpoint's
    lineage = json.loads((run / "lineage.json").read_text())
    assert lineage["init_from"]["reinitialised"] == [] and lineage["init_from"]["future_steps"] == 14
    # 8 scenes, batch 4: 2 steps per epoch, T = 6; warm-up round(0.1 * 6) = 1 step, cosine over 1..5
    lrs = [float(r["lr"]) for r in read_csv(run / "steps.csv")]
    min_lr = TrainConfig.from_dict(load_toml(run / "config.toml")).min_lr
    hand = [2e-3] + [min_lr + 0.5 * (2e-3 - min_lr) * (1 + math.cos(math.pi * k / 4)) for k in range(5)]
    assert lrs == pytest.approx(hand, rel=1e-9)
    # it trained: the weights moved and the loss on the fine-tuning data went down
    assert not torch.equal(base_model.state_dict()["h_proj.weight"], model.state_dict()["h_proj.weight"])
    assert mean_loss(model) < mean_loss(base_model)


def test_a_run_never_overwrites_the_checkpoint_or_data_it_reads(base, fleet, tmp_path) -> None:
    """`--overwrite` deletes a run's files: a run directory holding its own --from checkpoint, or the
    store it trains on, is refused before anything is deleted (and so is an export over its checkpoint)."""
    run_dir = base.parent.parent  # .../base, which holds checkpoints/last.ckpt
    before = base.read_bytes()
    code, out = cli("finetune", "--from", str(base), "--dataset", str(fleet), *cpu_args(run_dir), "--overwrite")
    assert code == 1 and "contains the input" in out, out
    code, out = cli("train", "--dataset", str(fleet), *cpu_args(fleet.parent), "--overwrite")
    assert code == 1 and "contains the input" in out, out
    code, out = cli("export", "--checkpoint", str(base), "--out", str(base), "--overwrite")
    assert code == 1 and "is the input" in out, out
    assert base.read_bytes() == before and fleet.is_dir()


def test_a_scaled_drop_path_is_scaled_once_when_fine_tuning(base, tmp_path) -> None:
    ckpt = torch.load(base, map_location="cpu", weights_only=False)
    ckpt["emp"]["model_config"]["drop_path"] = 0.002  # what a run with scale_drop_path stores
    ckpt["emp"]["meta"]["train_config"]["drop_path"] = 0.2  # what it was configured with
    scaled = tmp_path / "scaled.ckpt"
    torch.save(ckpt, scaled)
    # scaling the fine-tune run starts from the configured rate, not from the already scaled one
    assert finetune_config({"init_from": str(scaled), "scale_drop_path": True}).drop_path == pytest.approx(0.2)
    # without scaling, the run keeps the checkpoint's effective rate
    assert finetune_config({"init_from": str(scaled)}).drop_path == pytest.approx(0.002)
    assert finetune_config({"init_from": str(scaled), "scale_drop_path": True,
                            "drop_path": 0.1}).drop_path == pytest.approx(0.1)


def test_a_fine_tune_keeps_its_checkpoints_anchors_and_says_so_when_asked_to_fit_them(tmp_path) -> None:
    """Anchors are architecture: a fine-tune from a checkpoint without them does not fit new ones (the
    trained offsets are relative to the old prior), and says so instead of ignoring the option."""
    store = normalized_store(tmp_path / "pretrain", 8)
    opts = {**tiny_options(epochs=1), "residual_to_cv": "true"}
    plain = train(TrainConfig.from_dict({**opts, "dataset": str(store), "out": str(tmp_path / "base")})).last
    code, out = cli("finetune", "--from", str(plain), "--dataset", str(store), "--epochs", "1",
                    "--set", "fit_cv_anchors=true", *cpu_args(tmp_path / "ft"))
    assert code == 0, out
    assert "fit_cv_anchors: not fitted" in " ".join(out.split())
    model, cfg, _ = load_model(tmp_path / "ft" / "checkpoints" / "last.ckpt")
    assert cfg.cv_anchor_scales == () and cfg.residual_to_cv
