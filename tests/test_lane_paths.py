"""The lane ahead (emp_model/lane_paths.py) and the anchors along it (EMPConfig.lane_anchors): scenes built
through the real pipeline (Scene -> normalize -> features -> collate) whose focal agent drives a curve, and
a real zarr store of such agents for the fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import store_attrs
from train_fixtures import tiny_options
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.scene import MapData, Scene
from emp_data.store import StoreWriter
from emp_data.transforms.normalize import normalize_scene
from emp_model.anchors import anchors_alone, fit_cv_anchors
from emp_model.baseline import constant_velocity
from emp_model.checkpoint import load_model
from emp_model.config import TrainConfig
from emp_model.dataset import collate
from emp_model.features import scene_features
from emp_model.lane_paths import MAX_PATH_SCALE, PATH_STEPS, along_path, lane_path
from emp_model.model import EMP, EMPConfig
from emp_model.training import train

H, F = 11, 30  # 1 s of history, 3 s of future at 10 Hz
RADIUS_M = 25.0  # the curve's radius: 30 m of future at 10 m/s turn the agent by 69 degrees


def curve_points(arc_start: float, arc_end: float, n: int, left: bool = True) -> np.ndarray:
    """Points on a road that runs along +x up to the origin, then bends left (or right) on a circle of
    RADIUS_M; arc length s < 0 is the straight approach."""
    s = np.linspace(arc_start, arc_end, n)
    sign = 1.0 if left else -1.0
    angle = np.clip(s, 0.0, None) / RADIUS_M
    x = np.where(s < 0, s, RADIUS_M * np.sin(angle))
    y = np.where(s < 0, 0.0, sign * RADIUS_M * (1.0 - np.cos(angle)))
    return np.stack([x, y], 1)


def curve_scene(i: int, speed: float = 10.0, left: bool = True, lane_reversed: bool = False,
                with_lanes: bool = True) -> Scene:
    """The focal agent drives the road at `speed`, reaching the bend at the current step; the road is mapped
    as 20 m lanes from 40 m behind it to 60 m beyond (reversed: the lanes point the other way, as an oncoming
    road would). A second agent stands beside it."""
    steps = H + F
    arc = (np.arange(steps) - (H - 1)) * speed * 0.1
    pos = curve_points(arc[0], arc[-1], steps, left)
    pos = pos + np.array([100.0 + i, 50.0])  # away from the origin, so normalizing moves it
    d = np.gradient(pos, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    poses = np.stack([pos, np.tile(pos[H - 1] + [0.0, -8.0], (steps, 1))])
    vel = np.stack([d * 10.0, np.zeros((steps, 2))])
    headings = np.stack([heading, np.zeros(steps)])
    lanes = []
    for start in range(-40, 60, 20):
        piece = curve_points(float(start), float(start + 20), 11, left) + np.array([100.0 + i, 50.0])
        lanes.append(piece[::-1] if lane_reversed else piece)
    lane_map = (MapData.from_lanes([f"l{k}" for k in range(len(lanes))], lanes, [0] * len(lanes),
                                   [False] * len(lanes)) if with_lanes else MapData.from_lanes([], [], [], []))
    return Scene.from_dense(f"curve-{i}", [f"focal-{i}", f"parked-{i}"], np.array([0, 0]), np.array([3, 0]), poses,
                            headings, vel, np.ones((2, steps), bool), np.arange(steps) * 100_000_000, 10.0,
                            map=lane_map, log_id="log-0", city="PIT", split="train", current_step=H - 1,
                            focal_agent=0)


def batch_of(*scenes: Scene) -> dict:
    return collate([scene_features(normalize_scene(s)) for s in scenes])


def path_and_prior(batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
    prior = constant_velocity(batch, num_modes=1, speed_fallback=False)["y_hat"][:, 0, -1]
    return lane_path(batch, prior), prior


def test_the_path_follows_a_bend_that_constant_velocity_runs_off() -> None:
    batch = batch_of(curve_scene(0, left=True), curve_scene(1, left=False))
    path, prior = path_and_prior(batch)
    assert path.shape == (2, PATH_STEPS + 1, 2)
    truth = batch["y"][:, 0, -1] + batch["x_centers"][:, 0]  # the true end, in the batch's frame
    on_lane = along_path(path, torch.ones(1))[:, 0]  # constant velocity's distance, along the lane
    assert torch.linalg.vector_norm(prior - truth, dim=-1).min() > 8.0  # straight on misses the bend
    assert torch.linalg.vector_norm(on_lane - truth, dim=-1).max() < 1.0
    # the left bend's path ends left of the heading, the right one's right (the frame is the agent's)
    heading = prior - batch["x_centers"][:, 0]
    side = heading[:, 0] * (on_lane[:, 1] - prior[:, 1]) - heading[:, 1] * (on_lane[:, 0] - prior[:, 0])
    assert side[0] > 0 > side[1]


def test_without_a_lane_in_its_direction_the_path_is_the_extrapolation() -> None:
    for scene in (curve_scene(0, lane_reversed=True), curve_scene(0, with_lanes=False)):
        batch = batch_of(scene)
        path, prior = path_and_prior(batch)
        expected = along_path(path, torch.tensor([0.5, 1.0, MAX_PATH_SCALE]))[0]
        here = batch["x_centers"][0, 0]
        assert torch.allclose(expected, here + torch.tensor([0.5, 1.0, MAX_PATH_SCALE])[:, None] * (prior[0] - here),
                              atol=1e-4)


def test_a_standing_agent_stays_where_it_is() -> None:
    batch = batch_of(curve_scene(0, speed=0.0))
    path, _ = path_and_prior(batch)
    assert torch.allclose(path[0], batch["x_centers"][0, 0].expand_as(path[0]), atol=1e-5)


def curve_store(path: Path, speeds: list[float], lefts: list[bool]) -> Path:
    scenes = [normalize_scene(curve_scene(i, s, left)) for i, (s, left) in enumerate(zip(speeds, lefts, strict=True))]
    with StoreWriter(path, store_attrs(frame="focal", history_steps=H, future_steps=F)) as w:
        w.append(scenes)
    return path


def test_lane_anchors_fitted_on_bending_agents_reach_them_where_straight_anchors_do_not(tmp_path) -> None:
    store = curve_store(tmp_path / "curves", [8.0, 10.0, 12.0] * 4, [True, False] * 6)
    lane_fit = fit_cv_anchors(store, 6, lane=True)
    straight_fit = fit_cv_anchors(store, 6)
    assert lane_fit.lateral == (0.0,) * 6 and lane_fit.used == 12
    batch = batch_of(*(curve_scene(i, s, left) for i, (s, left) in enumerate([(9.0, True), (11.0, False)])))
    truth = batch["y"][:, 0]  # [B, F, 2] relative to the current position

    def alone(scales: tuple, lateral: tuple, lane: bool) -> torch.Tensor:
        cfg = EMPConfig(dim=16, encoder_depth=1, num_heads=2, decoder_depth=1, history_steps=H, future_steps=F,
                        residual_to_cv=True, cv_anchor_scales=scales, cv_anchor_lateral=lateral, lane_anchors=lane)
        model = anchors_alone(EMP(cfg))
        with torch.no_grad():
            ends = model(batch)["y_hat"][:, :, -1] - batch["x_centers"][:, 0, None]
        return torch.linalg.vector_norm(ends - truth[:, None, -1], dim=-1).min(1).values  # [B] min FDE

    lane_fde = alone(lane_fit.scales, lane_fit.lateral, True)
    straight_fde = alone(straight_fit.scales, straight_fit.lateral or (0.0,) * 6, False)
    assert lane_fde.max() < 1.5 < 2.0 < straight_fde.min()  # hits (AV2's 2 m) against misses


def test_lane_anchors_refuse_turns_and_speeds_beyond_the_path() -> None:
    scales = (0.5, 0.8, 1.0, 1.0, 1.2, 1.5)
    with pytest.raises(ValueError, match="lane_anchors follow the lane"):
        EMPConfig(residual_to_cv=True, cv_anchor_scales=scales, cv_anchor_lateral=(0.0, 0.1, 0, 0, 0, 0),
                  lane_anchors=True)
    with pytest.raises(ValueError, match="lane path's reach"):
        EMPConfig(residual_to_cv=True, cv_anchor_scales=(*scales[:5], 2.5), lane_anchors=True)
    with pytest.raises(ValueError, match="needs residual_to_cv"):
        EMPConfig(lane_anchors=True)


def test_a_fine_tune_given_the_demos_recipe_keeps_lane_anchors_and_refits_them_along_the_lane(tmp_path) -> None:
    """The recipe passes `--set lane_anchors=true` on to `emp finetune`: it agrees with the checkpoint, so it
    is no change of architecture (it is only valid beside residual_to_cv, which the checkpoint holds)."""
    base_store = curve_store(tmp_path / "base", [8.0, 10.0, 12.0] * 4, [True, False] * 6)
    options = {**tiny_options(epochs=1), "residual_to_cv": "true", "fit_cv_anchors": "true", "lane_anchors": "true"}
    base = train(TrainConfig.from_dict({**options, "dataset": str(base_store), "out": str(tmp_path / "b")})).last
    fleet = curve_store(tmp_path / "fleet", [6.0, 7.0, 9.0, 11.0, 13.0, 14.0] * 2, [False, True] * 6)
    res = CliRunner().invoke(app, ["finetune", "--from", str(base), "--dataset", str(fleet), "--epochs", "1",
                                   "--set", "lane_anchors=true", "--set", "residual_to_cv=true",
                                   "--set", "fit_cv_anchors=true", "--out", str(tmp_path / "ft"),
                                   "--accelerator", "cpu", "--devices", "1", "--threads", "1", "--no-progress",
                                   "--batch-size", "4"])
    assert res.exit_code == 0, res.output
    assert "refitted on the fine-tuning data" in " ".join(res.output.split())
    _, cfg, _ = load_model(tmp_path / "ft" / "checkpoints" / "last.ckpt")
    assert cfg.lane_anchors and len(cfg.cv_anchor_scales) == 6 and not any(cfg.cv_anchor_lateral)
