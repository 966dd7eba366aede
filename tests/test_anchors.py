"""Anchors (EMPConfig.cv_anchor_scales and cv_anchor_lateral, emp_model/anchors.py): fitted from real zarr
stores whose focal agents change speed and direction by known amounts, decoded by the model, and carried by a
real training run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import store_attrs
from train_fixtures import normalized_store, tiny_options

from emp_data.errors import ConfigError
from emp_data.scene import MapData, Scene
from emp_data.store import StoreWriter
from emp_data.transforms.normalize import normalize_scene
from emp_model.anchors import anchors_alone, fit_cv_anchors
from emp_model.baseline import constant_velocity
from emp_model.checkpoint import load_model
from emp_model.config import TrainConfig, load_toml
from emp_model.dataset import EMPDataset, collate
from emp_model.model import EMP, EMPConfig
from emp_model.testing import random_batch
from emp_model.training import train

H, F = 11, 20  # 1 s of history, 2 s of future at 10 Hz


def speed_change_scene(i: int, ratio: float, speed: float = 10.0, turn_deg: float = 0.0) -> Scene:
    """The focal agent drives straight at `speed` (heading i * 40 degrees) and, from the first future step,
    at `ratio` x `speed`, turned `turn_deg` to the left; a second agent stands beside the road."""
    steps = H + F
    v = np.where(np.arange(steps) < H, speed, ratio * speed)
    yaw = np.deg2rad(40.0 * i)
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    yaws = np.where(np.arange(steps) < H, yaw, yaw + np.deg2rad(turn_deg))
    step = np.stack([np.cos(yaws), np.sin(yaws)], 1) * (v * 0.1)[:, None]
    step[0] = 0.0
    pos = np.stack([500.0 + np.cumsum(step, 0), np.tile([520.0, 480.0], (steps, 1))])
    vel = np.stack([step * 10.0, np.zeros((steps, 2))])
    heading = np.stack([yaws, np.zeros(steps)])
    lane = np.stack([np.linspace(0, 60, 12), np.zeros(12)], 1) @ np.array([direction, [-direction[1], direction[0]]])
    lanes = MapData.from_lanes([f"l{i}"], [lane + 500.0], [0], [False])
    return Scene.from_dense(f"anchor-{i}", [f"focal-{i}", f"parked-{i}"], np.array([0, 0]), np.array([3, 0]), pos,
                            heading, vel, np.ones((2, steps), bool), np.arange(steps) * 100_000_000, 10.0, map=lanes,
                            log_id="log-0", city="PIT", split="train", current_step=H - 1, focal_agent=0)


def speed_change_store(path: Path, ratios: list[float], turns: list[float] | None = None) -> Path:
    turns = turns or [0.0] * len(ratios)
    scenes = [normalize_scene(speed_change_scene(i, r, turn_deg=t))
              for i, (r, t) in enumerate(zip(ratios, turns, strict=True))]
    with StoreWriter(path, store_attrs(frame="focal", history_steps=H, future_steps=F)) as w:
        w.append(scenes)
    return path


RATIOS = [0.5, 0.62, 0.7, 0.81, 0.9, 0.95, 1.0, 1.0, 1.04, 1.1, 1.2, 1.35]
# a fleet where a third of the agents bend 12 degrees to the left as the future starts: 20 m on, about 4 m
# from the straight extrapolation, twice AV2's miss threshold (left only, so a turn decoded to the wrong
# side misses them)
BEND_RATIOS = [0.8, 1.0, 1.0, 1.0, 1.2, 1.0, 1.0, 1.0, 1.05, 0.95, 1.0, 1.0]
BEND_TURNS = [0.0] * 8 + [12.0] * 4


def test_fitted_scales_are_the_mid_quantiles_of_each_focal_agents_speed_change(tmp_path) -> None:
    store = speed_change_store(tmp_path / "s", RATIOS)
    fit = fit_cv_anchors(store, 6, "quantiles")
    # the store's futures say each agent covered `ratio` times what constant velocity predicts
    expected = np.quantile(RATIOS, (np.arange(6) + 0.5) / 6)
    assert fit.scales == pytest.approx(expected, abs=2e-3)
    assert list(fit.scales) == sorted(fit.scales)
    assert (fit.used, fit.read, fit.skipped_slow, fit.skipped_unobserved) == (12, 12, 0, 0)
    # an agent that constant velocity does not move has no ratio: counted, left out
    few = speed_change_store(tmp_path / "few", RATIOS[:5])
    with StoreWriter(tmp_path / "slow", store_attrs(frame="focal", history_steps=H, future_steps=F)) as w:
        w.append([normalize_scene(speed_change_scene(i, r, speed=10.0 if i else 0.0)) for i, r in enumerate(RATIOS)])
    fit2 = fit_cv_anchors(tmp_path / "slow", 6, "quantiles")
    assert (fit2.used, fit2.skipped_slow) == (11, 1)
    with pytest.raises(ConfigError, match=r"5 focal agents.*at least 6"):
        fit_cv_anchors(few, 6)


def anchor_misses(store: Path, fit) -> np.ndarray:
    """Per scene: True where no anchor of `fit`, decoded by a real EMP with nothing learned, ends within AV2's
    2 m of the focal agent's true end."""
    cfg = EMPConfig(dim=32, encoder_depth=1, num_heads=2, decoder_depth=1, history_steps=H, future_steps=F,
                    residual_to_cv=True, cv_anchor_scales=fit.scales,
                    cv_anchor_lateral=fit.lateral if any(fit.lateral) else ())
    ds = EMPDataset(store)
    batch = collate(ds.__getitems__(list(range(len(ds)))))
    with torch.no_grad():
        ends = anchors_alone(EMP(cfg))(batch)["y_hat"][:, :, -1] - batch["x_centers"][:, :1]  # [B,K,2]
    errors = torch.linalg.vector_norm(ends - batch["y"][:, :1, -1], dim=-1)
    return (errors.min(1).values > 2.0).numpy()


def test_coverage_anchors_turn_to_reach_agents_that_bend_where_speeds_alone_miss(tmp_path) -> None:
    store = speed_change_store(tmp_path / "bend", BEND_RATIOS, BEND_TURNS)
    cover, quant = fit_cv_anchors(store, 6, "coverage"), fit_cv_anchors(store, 6, "quantiles")
    assert cover.method == "coverage" and (cover.used, cover.read) == (12, 12)
    assert list(cover.scales) == sorted(cover.scales)
    # the bend is an anchor of its own: it turns left by about sin(12 deg) ~ 0.2 of the travel, none turns right
    assert max(cover.lateral) == pytest.approx(0.2, abs=0.05) and min(cover.lateral) >= -0.02
    assert quant.lateral == (0.0,) * 6
    # decoded by the model, the turned anchors reach every bending agent; six speeds alone reach none of them
    missed_cover, missed_quant = anchor_misses(store, cover), anchor_misses(store, quant)
    bending = np.array(BEND_TURNS) != 0
    assert not missed_cover[bending].any() and missed_quant[bending].all()
    assert missed_cover.sum() < missed_quant.sum()
    with pytest.raises(ConfigError, match="choose one of coverage, quantiles"):
        fit_cv_anchors(store, 6, "kmeans")


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
def test_each_mode_decodes_from_its_own_scaled_extrapolation(decoder) -> None:
    scales, lateral = (0.5, 0.8, 1.0, 1.0, 1.2, 1.5), (0.0, 0.0, -0.1, 0.1, 0.0, 0.05)
    b = random_batch(4, 5, 6, 12, 9, seed=21, min_lanes=1)
    cfg = EMPConfig(dim=32, encoder_depth=1, num_heads=2, decoder_depth=1, decoder=decoder, history_steps=12,
                    future_steps=9, residual_to_cv=True, cv_anchor_scales=scales, cv_anchor_lateral=lateral)
    model = EMP(cfg).eval()
    with torch.no_grad():
        trained = model(b)
        out = anchors_alone(model)(b)  # the trajectory offsets and scores zeroed: the anchors as they are
    assert not torch.allclose(trained["y_hat"], out["y_hat"])  # the copy, not the model, lost its offsets
    assert torch.equal(out["pi"], torch.zeros_like(out["pi"]))  # equally likely modes
    cv = constant_velocity(b, num_modes=1, future_steps=9, speed_fallback=False)["y_hat"]
    center = b["x_centers"][:, :1, None]
    rel = cv - center
    left = torch.stack([-rel[..., 1], rel[..., 0]], -1)  # the extrapolation's displacement turned 90 deg left
    for k, (s, c) in enumerate(zip(scales, lateral, strict=True)):
        torch.testing.assert_close(out["y_hat"][:, k], (center + s * rel + c * left)[:, 0], rtol=0, atol=1e-5)
    assert not torch.allclose(out["y_hat"][:, 0], out["y_hat"][:, 5])  # the modes start apart
    with pytest.raises(ValueError, match="3 values for 6 cv_anchor_scales"):
        EMPConfig(residual_to_cv=True, cv_anchor_scales=scales, cv_anchor_lateral=(0.0, 0.1, 0.2))
    with pytest.raises(ValueError, match="6 modes"):
        EMPConfig(residual_to_cv=True, cv_anchor_scales=(1.0, 1.0))
    with pytest.raises(ValueError, match="needs residual_to_cv"):
        EMPConfig(cv_anchor_scales=scales)
    with pytest.raises(ConfigError, match="no anchors"):
        anchors_alone(EMP(EMPConfig(dim=32, encoder_depth=1, num_heads=2, history_steps=12, future_steps=9)))


def test_a_run_fits_its_anchors_once_and_keeps_them_in_config_and_checkpoint(tmp_path, capsys) -> None:
    train_store = speed_change_store(tmp_path / "train", BEND_RATIOS, BEND_TURNS)
    val_store = normalized_store(tmp_path / "val", 4, steps=H + F, current=H - 1)
    options = {**tiny_options(epochs=1), "dataset": str(train_store), "val": str(val_store),
               "out": str(tmp_path / "run"), "residual_to_cv": "true", "fit_cv_anchors": "true"}
    result = train(TrainConfig.from_dict(options))
    printed = " ".join(capsys.readouterr().out.split())
    assert "anchors (fit_cv_anchors, coverage)" in printed and "12 focal agents of 12 scenes" in printed
    fit = fit_cv_anchors(train_store, 6)
    assert any(fit.lateral)  # the bends need turned anchors
    saved = load_toml(result.run_dir / "config.toml")
    # the numbers, so a resume does not refit
    assert (tuple(saved["cv_anchor_scales"]), tuple(saved["cv_anchor_lateral"])) == (fit.scales, fit.lateral)
    model, _, _ = load_model(result.last)
    assert (model.cfg.cv_anchor_scales, model.cfg.cv_anchor_lateral) == (fit.scales, fit.lateral)
    with pytest.raises(ConfigError, match="cv_anchor_fit"):
        TrainConfig.from_dict({**options, "cv_anchor_fit": "kmeans"})
    assert TrainConfig.from_dict({**options, "cv_anchor_scales": "0.5, 0.7,1,1,1.2,1.4"}).cv_anchor_scales == (
        0.5, 0.7, 1.0, 1.0, 1.2, 1.4)
    with pytest.raises(ConfigError, match="cv_anchor_scales"):
        TrainConfig.from_dict({**options, "cv_anchor_scales": "0.5,fast"})
    with pytest.raises(ConfigError, match="residual_to_cv"):
        TrainConfig.from_dict({**options, "residual_to_cv": "false"})


def test_a_fine_tune_with_fit_cv_anchors_refits_them_on_its_own_data_and_keeps_the_weights(tmp_path, capsys) -> None:
    """Anchors hold no weights: fine-tuning onto a fleet whose agents bend refits them there (the turned
    anchor appears), loads every weight of the checkpoint, and a plain fine-tune keeps the old ones."""
    from emp_model.finetuning import finetune_config
    from emp_model.training import finetune

    straight = speed_change_store(tmp_path / "straight", RATIOS)
    bend = speed_change_store(tmp_path / "bend", BEND_RATIOS, BEND_TURNS)
    options = {**tiny_options(epochs=1), "residual_to_cv": "true", "fit_cv_anchors": "true"}
    base = train(TrainConfig.from_dict({**options, "dataset": str(straight), "out": str(tmp_path / "base")})).last
    base_model, base_cfg, _ = load_model(base)
    assert not any(base_cfg.cv_anchor_lateral)  # straight agents: no turned anchor
    capsys.readouterr()

    def tune(name: str, **extra: str):
        opts = {"init_from": str(base), "dataset": str(bend), "out": str(tmp_path / name), "epochs": "1",
                "batch_size": "4", "threads": "1", "progress": "false", "accelerator": "cpu", **extra}
        return finetune(finetune_config(opts, None))

    refit = tune("refit", fit_cv_anchors="true")
    printed = " ".join(capsys.readouterr().out.split())
    assert "anchors refitted on the fine-tuning data (fit_cv_anchors, coverage)" in printed
    fit = fit_cv_anchors(bend, 6)
    model, cfg, _ = load_model(refit.last)
    assert (cfg.cv_anchor_scales, cfg.cv_anchor_lateral) == (fit.scales, fit.lateral) and any(fit.lateral)
    assert json.loads((refit.run_dir / "lineage.json").read_text())["init_from"]["reinitialised"] == []
    kept = tune("kept")
    _, kept_cfg, _ = load_model(kept.last)
    assert (kept_cfg.cv_anchor_scales, kept_cfg.cv_anchor_lateral) == (base_cfg.cv_anchor_scales, ())
