"""EMPConfig.start_at_anchors: an untrained anchored model predicts exactly its anchors, it still learns
away from them, and a fine-tune onto refitted anchors starts at the new ones with the checkpoint's
encoders and scores. Scenes and stores from the real pipeline (tests/test_lane_paths.py's curves)."""

from __future__ import annotations

import pytest
import torch
from test_lane_paths import F, H, batch_of, curve_scene, curve_store
from train_fixtures import tiny_options

from emp_model.anchors import anchors_alone
from emp_model.baseline import constant_velocity
from emp_model.checkpoint import load_model
from emp_model.config import TrainConfig
from emp_model.finetuning import initial_weights
from emp_model.loss import emp_loss
from emp_model.model import EMP, EMPConfig
from emp_model.training import train
from emp_model.training_data import inspect_dataset

SCALES = (0.6, 0.8, 0.9, 1.0, 1.1, 1.3)
SMALL = dict(dim=32, encoder_depth=1, num_heads=2, decoder_depth=1, history_steps=H, future_steps=F)


def anchored(decoder: str, lane: bool, start: bool) -> EMP:
    torch.manual_seed(0)
    return EMP(EMPConfig(**SMALL, decoder=decoder, residual_to_cv=True, cv_anchor_scales=SCALES, lane_anchors=lane,
                         start_at_anchors=start)).eval()


def curves() -> dict:
    return batch_of(curve_scene(0, 9.0, True), curve_scene(1, 11.0, False), curve_scene(2, 7.0, True))


def gap_to_anchors(model: EMP, batch: dict) -> float:
    """The largest distance (m) between a predicted point and the model's own anchors."""
    with torch.no_grad():
        return (model(batch)["y_hat"] - anchors_alone(model)(batch)["y_hat"]).abs().max().item()


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
@pytest.mark.parametrize("lane", [True, False])
def test_an_untrained_model_that_starts_at_its_anchors_predicts_them(decoder: str, lane: bool) -> None:
    batch = curves()
    assert gap_to_anchors(anchored(decoder, lane, start=True), batch) == 0.0
    assert gap_to_anchors(anchored(decoder, lane, start=False), batch) > 0.05  # xavier offsets move every mode
    with torch.no_grad():
        others = anchored(decoder, lane, start=True)(batch)["y_hat_others"]
    cv = constant_velocity(batch, num_modes=1, future_steps=F, speed_fallback=False)["y_hat_others"]
    assert torch.equal(others, cv.to(others.dtype))  # the other agents start at constant velocity


def test_it_still_learns_away_from_the_anchors() -> None:
    """The zero layer gets gradients at once and passes them on after the first step, so the whole head
    trains: a few steps move the trajectories and the head's hidden layers."""
    model = anchored("mlp", True, start=True).train()
    hidden_before = model.decoder.loc[0].weight.detach().clone()
    batch = curves()
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    for _ in range(3):
        opt.zero_grad()
        emp_loss(model(batch), batch)["loss"].backward()
        opt.step()
    assert gap_to_anchors(model.eval(), batch) > 0.01
    assert not torch.equal(model.decoder.loc[0].weight, hidden_before)


def test_start_at_anchors_needs_residual_to_cv() -> None:
    with pytest.raises(ValueError, match="start_at_anchors needs residual_to_cv"):
        EMPConfig(start_at_anchors=True)


def test_a_fine_tune_onto_refitted_anchors_starts_at_them_with_the_checkpoints_encoders_and_scores(tmp_path) -> None:
    store = curve_store(tmp_path / "curves", [8.0, 10.0, 12.0] * 4, [True, False] * 6)
    options = {**tiny_options(epochs=1), "residual_to_cv": "true", "lane_anchors": "true",
               "cv_anchor_scales": list(SCALES), "start_at_anchors": "true"}
    base = train(TrainConfig.from_dict({**options, "dataset": str(store), "out": str(tmp_path / "b")})).last
    trained, _, _ = load_model(base)
    batch = curves()
    assert gap_to_anchors(trained, batch) > 1e-3  # the checkpoint learnt offsets
    data = inspect_dataset(str(store), "train")

    def fine_tune_start(start: bool) -> tuple[EMP, dict, list[str]]:
        refitted = {**options, "cv_anchor_scales": [0.5, 0.7, 0.85, 1.0, 1.2, 1.5], "fit_cv_anchors": "true",
                    "start_at_anchors": str(start).lower(), "init_from": str(base), "dataset": str(store),
                    "out": str(tmp_path / "ft")}
        model, lineage, notes = initial_weights(TrainConfig.from_dict(refitted), data)
        return model.eval(), lineage, notes

    model, lineage, notes = fine_tune_start(True)
    assert gap_to_anchors(model, batch) == 0.0 and lineage["trajectory_outputs_zeroed"]
    assert any("start at zero again" in n for n in notes)
    own, theirs = model.state_dict(), trained.state_dict()
    zeroed = (f"decoder.loc.{len(model.decoder.loc) - 1}.", f"dense_predictor.{len(model.dense_predictor) - 1}.")
    kept = [k for k in theirs if not k.startswith(zeroed)]
    assert kept and all(torch.equal(own[k], theirs[k]) for k in kept)  # encoders, scores, hidden layers
    kept_offsets, lineage, _ = fine_tune_start(False)  # without it, the checkpoint's offsets are kept
    assert not lineage["trajectory_outputs_zeroed"] and gap_to_anchors(kept_offsets, batch) > 1e-3
