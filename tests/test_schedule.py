"""The training recipe for short runs: the per-step schedule in real Lightning runs (also after --resume),
drop path scaled to the run, best.ckpt chosen by brier-minFDE6, and the soft classification target."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from train_fixtures import normalized_store, tiny_options

from emp_model.checkpoint import load_model
from emp_model.config import PUBLISHED_STEPS, TrainConfig, resolve_config
from emp_model.loss import emp_loss
from emp_model.run_log import read_csv
from emp_model.schedules import step_warmup_cosine_lr, warmup_cosine_lr
from emp_model.testing import random_batch
from emp_model.training import effective_drop_path, planned_steps, train

LR, MIN_LR = 1e-3, 1e-5


@pytest.fixture(scope="module")
def stores(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("schedule_stores")
    return normalized_store(d / "train", 16), normalized_store(d / "val", 6, seed0=300)


def config(stores, out: Path, **extra) -> TrainConfig:
    train_path, val_path = stores
    return TrainConfig.from_dict({**tiny_options(**extra), "dataset": str(train_path), "val": str(val_path),
                                  "out": str(out)})


def step_lrs(run: Path) -> dict[int, float]:
    """optimiser step (0-based) -> the lr it trained with, from steps.csv."""
    return {int(r["global_step"]) - 1: float(r["lr"]) for r in read_csv(run / "steps.csv")}


def test_step_schedule_by_hand() -> None:
    # T = 10 steps, warm-up round(0.2 * 10) = 2 steps, then cosine over steps 2..9 (span 7) to min_lr
    got = [step_warmup_cosine_lr(s, lr=LR, min_lr=MIN_LR, total_steps=10, warmup_fraction=0.2) for s in range(10)]
    assert got[0] == pytest.approx(LR / 2) and got[1] == pytest.approx(LR)
    assert got[2] == pytest.approx(LR)  # the cosine starts at the peak
    assert got[9] == pytest.approx(MIN_LR)  # and ends at the minimum on the last step run
    assert got[5] == pytest.approx(MIN_LR + 0.5 * (LR - MIN_LR) * (1 + math.cos(math.pi * 3 / 7)))
    assert all(a >= b for a, b in zip(got[1:], got[2:], strict=False))
    # the published per-epoch recipe is still there, unchanged: W = 10 of E = 60
    assert warmup_cosine_lr(0) == pytest.approx(1e-4) and warmup_cosine_lr(9) == pytest.approx(1e-3)
    assert warmup_cosine_lr(35, lr=1e-3, min_lr=1e-6) == pytest.approx(1e-6 + 0.5 * (1e-3 - 1e-6))


def test_step_schedule_in_a_run_follows_the_steps_actually_run_also_after_resume(stores, tmp_path) -> None:
    """16 scenes, batch 4, --limit-train-batches 2, 3 epochs: T = 6 steps, warm-up round(0.34 * 6) = 2."""
    opts = dict(epochs=3, limit_train_batches=2, schedule="step", warmup_fraction=0.34, lr=LR, min_lr=MIN_LR)
    full = train(config(stores, tmp_path / "full", **opts))
    assert planned_steps(config(stores, tmp_path / "x", **opts), 16, 1) == 6
    hand = [LR / 2, LR] + [MIN_LR + 0.5 * (LR - MIN_LR) * (1 + math.cos(math.pi * k / 3)) for k in range(4)]
    lrs = step_lrs(full.run_dir)
    assert sorted(lrs) == list(range(6))
    assert [lrs[s] for s in range(6)] == pytest.approx(hand, rel=1e-9)
    assert lrs[5] == pytest.approx(MIN_LR)

    # interrupted after epoch 1 (--max-steps 2: that run's own schedule is T = 2), then resumed with the
    # limit lifted: from step 2 on the lr is the 6-step schedule's, as in the uninterrupted run
    part = tmp_path / "part"
    first = train(config(stores, part, **opts, max_steps=2))
    assert load_model(first.last)[2]["epoch"] == 0  # stopped at the end of epoch 1, its checkpoint written
    assert [step_lrs(part)[s] for s in (0, 1)] == pytest.approx([LR, MIN_LR])  # W = 1, then the last step
    resumed = train(resolve_config({"out": str(part), "max_steps": -1}, resume=True), resume=True)
    assert resumed.epochs == 3
    after = step_lrs(part)
    assert sorted(after) == list(range(6))
    assert [after[s] for s in range(2, 6)] == pytest.approx(hand[2:], rel=1e-9)


def test_drop_path_scales_with_the_run_and_can_be_set(stores, tmp_path) -> None:
    cfg = config(stores, tmp_path / "dp", epochs=2, drop_path=0.2, scale_drop_path=True, encoder_depth=2)
    steps = planned_steps(cfg, 16, 1)
    assert steps == 8 and effective_drop_path(cfg, steps) == pytest.approx(0.2 * 8 / PUBLISHED_STEPS)
    assert effective_drop_path(cfg.updated(scale_drop_path=False), steps) == 0.2
    run = train(cfg)
    model, mcfg, meta = load_model(run.last)
    assert mcfg.drop_path == pytest.approx(0.2 * 8 / PUBLISHED_STEPS)  # what the run trained with
    assert meta["train_config"]["drop_path"] == 0.2 and meta["train_config"]["scale_drop_path"] is True
    assert model.h_embed[1].drop_path1.p == pytest.approx(mcfg.drop_path)  # linspace(0, p, depth)


def test_best_checkpoint_by_brier_min_fde6(stores, tmp_path) -> None:
    run = train(config(stores, tmp_path / "brier", epochs=4, best_by="brier-minFDE6", lr=3e-3, warmup_epochs=1))
    rows = read_csv(run.run_dir / "metrics.csv")
    scores = [float(r["val_brier-minFDE6"]) for r in rows]
    assert all("val_minFDE1" in r and "val_minFDE6" in r for r in rows)
    meta = load_model(run.best)[2]
    assert meta["monitor"] == "val_brier-minFDE6"
    assert meta["epoch"] == scores.index(min(scores))
    assert meta["val_metrics"]["val_brier-minFDE6"] == pytest.approx(min(scores), rel=1e-6)


def test_soft_fde_target_is_the_cross_entropy_against_softmax_of_minus_fde() -> None:
    batch = random_batch(5, 4, 3, 16, 14, seed=2)
    g = torch.Generator().manual_seed(0)
    out = {"y_hat": torch.randn(5, 6, 14, 2, generator=g) * 3, "pi": torch.randn(5, 6, generator=g),
           "y_hat_others": torch.randn(5, batch["x"].shape[1] - 1, 14, 2, generator=g)}
    soft = emp_loss(out, batch, cls_target="soft-fde", cls_temperature=2.0)
    fde = torch.linalg.vector_norm(out["y_hat"][:, :, -1] - batch["y"][:, 0, -1][:, None], dim=-1)  # [B, K]
    target = torch.exp(-fde / 2.0) / torch.exp(-fde / 2.0).sum(-1, keepdim=True)
    hand = -(target * torch.log_softmax(out["pi"], -1)).sum(-1).mean()
    assert float(soft["cls_loss"]) == pytest.approx(float(hand), rel=1e-6)
    published = emp_loss(out, batch)
    assert float(soft["reg_loss"]) == float(published["reg_loss"])  # only the classification term differs
    assert float(soft["cls_loss"]) != pytest.approx(float(published["cls_loss"]))
    with pytest.raises(ValueError, match="cls_target"):
        emp_loss(out, batch, cls_target="ranking")


def test_trajectory_heads_learn_at_their_own_scale_of_the_schedule_also_after_resume(stores, tmp_path) -> None:
    """trajectory_lr_scale 0.1: the heads' groups run at a tenth of the schedule at every step (the
    checkpoints' optimiser states, before and after a resume), and their weights move about a tenth as far
    as in the same run at scale 1, while the encoders move about as far."""
    opts = dict(epochs=2, limit_train_batches=2, schedule="step", warmup_fraction=0.25, lr=LR, min_lr=MIN_LR,
                seed=7)
    start = load_model(train(config(stores, tmp_path / "zero", **{**opts, "lr": 1e-12}, max_steps=1)).last)[0]

    def moved(run: Path, name: str) -> float:
        model = load_model(run / "checkpoints" / "last.ckpt")[0]
        return (model.get_submodule(name).weight - start.get_submodule(name).weight).abs().mean().item()

    def group_lrs(ckpt: Path) -> list[tuple[float, float]]:
        state = torch.load(ckpt, map_location="cpu", weights_only=False)["optimizer_states"][0]
        return [(g["lr"], g.get("lr_scale", 1.0)) for g in state["param_groups"]]

    plain = train(config(stores, tmp_path / "plain", **opts)).run_dir
    part = tmp_path / "scaled"
    train(config(stores, part, **opts, max_steps=2, trajectory_lr_scale=0.1))
    lrs = group_lrs(part / "checkpoints" / "last.ckpt")
    assert len(lrs) == 4 and [s for _, s in lrs] == [1.0, 1.0, 0.1, 0.1]
    assert lrs[2][0] == pytest.approx(0.1 * lrs[0][0]) and lrs[3][0] == pytest.approx(0.1 * lrs[1][0])
    train(resolve_config({"out": str(part), "max_steps": -1}, resume=True), resume=True)
    assert len(step_lrs(part)) == 4  # the resumed run made the other two steps
    lrs = group_lrs(part / "checkpoints" / "last.ckpt")
    assert lrs[2][0] == pytest.approx(0.1 * lrs[0][0]) and lrs[3][0] == pytest.approx(0.1 * lrs[1][0])
    head = moved(part, "decoder.loc.4") / moved(plain, "decoder.loc.4")
    encoder = moved(part, "h_proj") / moved(plain, "h_proj")
    assert head < 0.3 and 0.5 < encoder < 2.0
