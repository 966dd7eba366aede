"""Speed anchors (EMPConfig.cv_anchor_scales, emp_model/anchors.py): fitted from a real zarr store whose
focal agents change speed by known factors, decoded by the model, and carried by a real training run."""

from __future__ import annotations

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
from emp_model.anchors import anchors_alone, fit_cv_anchor_scales
from emp_model.baseline import constant_velocity
from emp_model.checkpoint import load_model
from emp_model.config import TrainConfig, load_toml
from emp_model.model import EMP, EMPConfig
from emp_model.testing import random_batch
from emp_model.training import train

H, F = 11, 20  # 1 s of history, 2 s of future at 10 Hz


def speed_change_scene(i: int, ratio: float, speed: float = 10.0) -> Scene:
    """The focal agent drives straight at `speed` (heading i * 40 degrees) and, from the first future step,
    at `ratio` x `speed`; a second agent stands beside the road."""
    steps = H + F
    v = np.where(np.arange(steps) < H, speed, ratio * speed)
    yaw = np.deg2rad(40.0 * i)
    direction = np.array([np.cos(yaw), np.sin(yaw)])
    travel = np.concatenate([[0.0], np.cumsum(v[1:] * 0.1)])
    pos = np.stack([500.0 + travel[:, None] * direction, np.tile([520.0, 480.0], (steps, 1))])
    vel = np.stack([v[:, None] * direction, np.zeros((steps, 2))])
    heading = np.stack([np.full(steps, yaw), np.zeros(steps)])
    lane = np.stack([np.linspace(0, 60, 12), np.zeros(12)], 1) @ np.array([direction, [-direction[1], direction[0]]])
    lanes = MapData.from_lanes([f"l{i}"], [lane + 500.0], [0], [False])
    return Scene.from_dense(f"anchor-{i}", [f"focal-{i}", f"parked-{i}"], np.array([0, 0]), np.array([3, 0]), pos,
                            heading, vel, np.ones((2, steps), bool), np.arange(steps) * 100_000_000, 10.0, map=lanes,
                            log_id="log-0", city="PIT", split="train", current_step=H - 1, focal_agent=0)


def speed_change_store(path: Path, ratios: list[float]) -> Path:
    scenes = [normalize_scene(speed_change_scene(i, r)) for i, r in enumerate(ratios)]
    with StoreWriter(path, store_attrs(frame="focal", history_steps=H, future_steps=F)) as w:
        w.append(scenes)
    return path


RATIOS = [0.5, 0.62, 0.7, 0.81, 0.9, 0.95, 1.0, 1.0, 1.04, 1.1, 1.2, 1.35]


def test_fitted_scales_are_the_mid_quantiles_of_each_focal_agents_speed_change(tmp_path) -> None:
    store = speed_change_store(tmp_path / "s", RATIOS)
    fit = fit_cv_anchor_scales(store, 6)
    # the store's futures say each agent covered `ratio` times what constant velocity predicts
    expected = np.quantile(RATIOS, (np.arange(6) + 0.5) / 6)
    assert fit.scales == pytest.approx(expected, abs=2e-3)
    assert list(fit.scales) == sorted(fit.scales)
    assert (fit.used, fit.read, fit.skipped_slow, fit.skipped_unobserved) == (12, 12, 0, 0)
    # an agent that constant velocity does not move has no ratio: counted, left out
    few = speed_change_store(tmp_path / "few", RATIOS[:5])
    with StoreWriter(tmp_path / "slow", store_attrs(frame="focal", history_steps=H, future_steps=F)) as w:
        w.append([normalize_scene(speed_change_scene(i, r, speed=10.0 if i else 0.0)) for i, r in enumerate(RATIOS)])
    fit2 = fit_cv_anchor_scales(tmp_path / "slow", 6)
    assert (fit2.used, fit2.skipped_slow) == (11, 1)
    with pytest.raises(ConfigError, match=r"5 focal agents.*at least 6"):
        fit_cv_anchor_scales(few, 6)


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
def test_each_mode_decodes_from_its_own_scaled_extrapolation(decoder) -> None:
    scales = (0.5, 0.8, 1.0, 1.0, 1.2, 1.5)
    b = random_batch(4, 5, 6, 12, 9, seed=21, min_lanes=1)
    cfg = EMPConfig(dim=32, encoder_depth=1, num_heads=2, decoder_depth=1, decoder=decoder, history_steps=12,
                    future_steps=9, residual_to_cv=True, cv_anchor_scales=scales)
    model = EMP(cfg).eval()
    with torch.no_grad():
        trained = model(b)
        out = anchors_alone(model)(b)  # the trajectory offsets and scores zeroed: the anchors as they are
    assert not torch.allclose(trained["y_hat"], out["y_hat"])  # the copy, not the model, lost its offsets
    assert torch.equal(out["pi"], torch.zeros_like(out["pi"]))  # equally likely modes
    cv = constant_velocity(b, num_modes=1, future_steps=9, speed_fallback=False)["y_hat"]
    center = b["x_centers"][:, :1, None]
    for k, s in enumerate(scales):
        torch.testing.assert_close(out["y_hat"][:, k], (center + s * (cv - center))[:, 0], rtol=0, atol=1e-5)
    assert not torch.allclose(out["y_hat"][:, 0], out["y_hat"][:, 5])  # the modes start apart
    with pytest.raises(ValueError, match="6 modes"):
        EMPConfig(residual_to_cv=True, cv_anchor_scales=(1.0, 1.0))
    with pytest.raises(ValueError, match="needs residual_to_cv"):
        EMPConfig(cv_anchor_scales=scales)
    with pytest.raises(ConfigError, match="no speed anchors"):
        anchors_alone(EMP(EMPConfig(dim=32, encoder_depth=1, num_heads=2, history_steps=12, future_steps=9)))


def test_a_run_fits_its_anchors_once_and_keeps_them_in_config_and_checkpoint(tmp_path, capsys) -> None:
    train_store = speed_change_store(tmp_path / "train", RATIOS)
    val_store = normalized_store(tmp_path / "val", 4, steps=H + F, current=H - 1)
    options = {**tiny_options(epochs=1), "dataset": str(train_store), "val": str(val_store),
               "out": str(tmp_path / "run"), "residual_to_cv": "true", "fit_cv_anchors": "true"}
    result = train(TrainConfig.from_dict(options))
    printed = " ".join(capsys.readouterr().out.split())
    assert "speed anchors (fit_cv_anchors)" in printed and "12 focal agents of 12 scenes" in printed
    expected = tuple(fit_cv_anchor_scales(train_store, 6).scales)
    saved = load_toml(result.run_dir / "config.toml")
    assert tuple(saved["cv_anchor_scales"]) == expected  # the numbers, so a resume does not refit
    model, _, _ = load_model(result.last)
    assert model.cfg.cv_anchor_scales == expected
    assert TrainConfig.from_dict({**options, "cv_anchor_scales": "0.5, 0.7,1,1,1.2,1.4"}).cv_anchor_scales == (
        0.5, 0.7, 1.0, 1.0, 1.2, 1.4)
    with pytest.raises(ConfigError, match="cv_anchor_scales"):
        TrainConfig.from_dict({**options, "cv_anchor_scales": "0.5,fast"})
    with pytest.raises(ConfigError, match="residual_to_cv"):
        TrainConfig.from_dict({**options, "residual_to_cv": "false"})
