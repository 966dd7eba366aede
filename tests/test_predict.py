"""`emp predict`: global-frame predictions that map back exactly to the model's focal-frame outputs, the
AV2 submission read back with av2's own ChallengeSubmission, and test splits without ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from eval_fixtures import global_scene, save_checkpoint, small_model, write_store
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.store import open_store
from emp_model.dataset import collate
from emp_model.evaluate import model_dataset
from emp_model.predict import SCHEMA, ranked, scene_origins, to_focal, to_global

H, F, STEPS = 50, 60, 110  # the AV2 window: 5 s history, 6 s future at 10 Hz
runner = CliRunner()


@pytest.fixture(scope="module")
def av2_like(tmp_path_factory) -> tuple[Path, list]:
    """Six scenes ~3 km from the global origin with random focal headings, normalized."""
    raw = [global_scene(s, STEPS, H - 1) for s in range(6)]
    return write_store(tmp_path_factory.mktemp("predict") / "norm", raw, H, F), raw


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> tuple[Path, object]:
    model = small_model(H, F)
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "m.ckpt", model), model


def focal_outputs(model, path: Path) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(scenario ids, ranked focal-frame trajectories, probabilities, origins) from one plain forward."""
    store = open_store(path)
    ds = model_dataset(store, model)
    batch = collate(ds.__getitems__(list(range(len(ds)))))
    with torch.no_grad():
        out = model(batch)
    traj, prob = ranked(out["y_hat"], out["pi"])
    return list(batch["scenario_id"]), traj, prob, scene_origins(store)[1]


def predict(ckpt: Path, store: Path, out: Path, fmt: str, *extra: str):
    return runner.invoke(app, ["predict", "--checkpoint", str(ckpt), "--dataset", str(store), "--out", str(out),
                               "--format", fmt, "--batch-size", "4", "--device", "cpu", *extra])


def test_av2_submission_reads_back_with_av2_and_maps_back_to_the_focal_outputs(av2_like, checkpoint, tmp_path) -> None:
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    store, raw = av2_like
    ckpt, model = checkpoint
    out = tmp_path / "submission.parquet"
    res = predict(ckpt, store, out, "av2")
    assert res.exit_code == 0, res.output
    assert "6 scenarios x 6 modes (av2)" in res.stdout
    sub = ChallengeSubmission.from_parquet(out)
    ids, traj, prob, origins = focal_outputs(model, store)
    assert sorted(sub.predictions) == sorted(ids) == sorted(s.scene_id for s in raw)
    for i, sid in enumerate(ids):
        probs, tracks = sub.predictions[sid]
        assert list(tracks) == [f"track-{sid.split('-')[1]}-0"]  # the focal track
        got = tracks[next(iter(tracks))]
        assert got.shape == (6, 60, 2) and np.isclose(probs.sum(), 1.0)
        assert np.abs(got).max() > 2000  # really global (the scenes are ~3 km out), not focal
        np.testing.assert_allclose(probs, prob[i], rtol=0, atol=1e-6)  # av2 sorts by probability too
        np.testing.assert_allclose(to_focal(got[None], origins[i : i + 1])[0], traj[i], rtol=0, atol=1e-4)
    assert prob.std(axis=1).min() > 1e-3  # the modes' probabilities differ, so the ranking is exercised


def test_the_global_frame_is_the_frame_the_scenes_came_from(av2_like, checkpoint) -> None:
    """Independent of the inverse: the focal ground truth, mapped to global, is the raw scene's track."""
    store, raw = av2_like
    _, model = checkpoint
    ds = model_dataset(open_store(store), model)
    batch = collate(ds.__getitems__(list(range(len(ds)))))
    focal_future = (batch["y"][:, 0] + batch["x_centers"][:, 0, None]).double().numpy()
    got = to_global(focal_future[:, None], scene_origins(open_store(store))[1])[:, 0]
    for i, scene in enumerate(raw):
        d = scene.dense()
        want = np.stack([d["x"][scene.focal_agent, H:], d["y"][scene.focal_agent, H:]], -1)
        np.testing.assert_allclose(got[i], want, rtol=0, atol=1e-4)  # features are float32 in the focal frame


def test_parquet_predictions_have_the_documented_columns_and_round_trip(av2_like, checkpoint, tmp_path) -> None:
    store, _ = av2_like
    ckpt, model = checkpoint
    out = tmp_path / "out" / "pred.parquet"
    res = predict(ckpt, store, out, "parquet")
    assert res.exit_code == 0, res.output
    assert [p.name for p in out.parent.iterdir()] == ["pred.parquet"]  # no partial file left behind
    table = pq.read_table(out)
    assert table.schema.equals(SCHEMA)
    ids, traj, prob, origins = focal_outputs(model, store)
    assert table.num_rows == 6 * len(ids)
    df = table.to_pandas()
    assert df["scenario_id"].tolist() == [s for s in ids for _ in range(6)]
    assert df["mode"].tolist() == list(range(6)) * len(ids)
    p = df["probability"].to_numpy().reshape(len(ids), 6)
    assert (np.diff(p, axis=1) <= 0).all() and np.allclose(p.sum(1), 1.0)
    np.testing.assert_allclose(p, prob, rtol=0, atol=1e-6)
    xy = np.stack([np.stack(df["trajectory_x"].to_numpy()), np.stack(df["trajectory_y"].to_numpy())], -1)
    xy = xy.reshape(len(ids), 6, F, 2)
    np.testing.assert_allclose(to_focal(xy, origins), traj, rtol=0, atol=1e-4)
    again = predict(ckpt, store, out, "parquet")
    assert again.exit_code == 1 and "already exists" in again.output
    assert predict(ckpt, store, out, "parquet", "--overwrite").exit_code == 0


def test_a_test_split_without_futures_is_predicted(checkpoint, tmp_path) -> None:
    from av2.datasets.motion_forecasting.eval.submission import ChallengeSubmission

    ckpt, model = checkpoint
    scenes = [global_scene(s, H, H - 1, has_future=False, split="test") for s in range(3)]
    store = write_store(tmp_path / "test-norm", scenes, H, 0)
    assert open_store(store).attrs["future_steps"] == 0
    out = tmp_path / "test-submission.parquet"
    res = predict(ckpt, store, out, "av2")
    assert res.exit_code == 0, res.output
    sub = ChallengeSubmission.from_parquet(out)
    ids, traj, prob, origins = focal_outputs(model, store)
    assert sorted(sub.predictions) == sorted(ids) and len(ids) == 3
    for i, sid in enumerate(ids):
        probs, tracks = sub.predictions[sid]
        np.testing.assert_allclose(to_focal(next(iter(tracks.values()))[None], origins[i : i + 1])[0], traj[i],
                                   atol=1e-4)


def test_av2_format_needs_sixty_steps_and_bad_format_is_refused(tmp_path) -> None:
    model = small_model(16, 14)
    ckpt = save_checkpoint(tmp_path / "short.ckpt", model)
    store = write_store(tmp_path / "norm", [global_scene(s, 30, 15) for s in range(2)], 16, 14)
    res = predict(ckpt, store, tmp_path / "x.parquet", "av2")
    assert res.exit_code == 1 and "needs 60 future steps" in res.output
    assert len(res.output.strip().splitlines()) == 1 and not (tmp_path / "x.parquet").exists()
    res = predict(ckpt, store, tmp_path / "x.parquet", "csv")
    assert res.exit_code == 1 and "choose one of parquet, av2" in res.output
