"""ONNX export: the model's export mode equals the training path, and onnxruntime matches PyTorch to
1e-4 on the real AV2 sample (imported, filtered, normalized, featurised), padded agents and lanes
included, on batch sizes and agent / lane counts other than the export sample's."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from eval_fixtures import global_scene, save_checkpoint, small_model, write_store
from typer.testing import CliRunner

from emp_cli.app import app
from emp_data.scene import Scene
from emp_model.dataset import collate
from emp_model.export import (
    INPUT_NAMES,
    OUTPUT_NAMES,
    export_mode,
    export_onnx,
    max_differences,
    onnx_session,
    read_metadata,
    run_onnx,
)
from emp_model.features import scene_features
from emp_model.testing import random_batch

TOL = 1e-4
runner = CliRunner()


def randomise_batchnorm(model) -> None:
    """Non-trivial running statistics, as after training (eval BatchNorm then matters)."""
    g = torch.Generator().manual_seed(3)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g))
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)


@pytest.mark.parametrize("decoder", ["mlp", "detr"])
def test_export_mode_gives_the_training_paths_outputs(decoder: str) -> None:
    model = small_model(12, 9, decoder)
    randomise_batchnorm(model)
    # padded agents, padded lanes and scenes with no lane at all (EMP-D's all-masked lane rows)
    batch = random_batch(6, 7, 5, 12, 9, seed=4)
    assert batch["x_key_padding_mask"].any() and batch["lane_key_padding_mask"].all(-1).any()
    with torch.no_grad():
        want = model(batch)
        with export_mode(model):
            assert model.export_mode
            got = model(batch)
    assert not model.export_mode and not model.training
    for k in want:
        assert torch.isfinite(got[k]).all(), k
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-5)


def real_scene(av2_sample_dir: Path) -> Scene:
    from emp_adapters.argoverse.av2_map import read_av2_map
    from emp_adapters.argoverse.av2_scenario import read_av2_scenario
    from emp_data.transforms.filter import FilterConfig, filter_scene
    from emp_data.transforms.normalize import normalize_scene

    map_data, _ = read_av2_map(next(av2_sample_dir.glob("log_map_archive_*.json")))
    scene = read_av2_scenario(next(av2_sample_dir.glob("scenario_*.parquet")), map_data)
    return normalize_scene(filter_scene(scene, FilterConfig()))


def smaller(scene: Scene, n_agents: int, n_lanes: int) -> Scene:
    """The real scene with its focal agent and n_agents - 1 others, and its first n_lanes lanes."""
    from emp_data.transforms.select import subset_map, take_agents

    others = [a for a in range(scene.num_agents) if a != scene.focal_agent][: n_agents - 1]
    sub = take_agents(scene, np.array([scene.focal_agent, *others]))
    lanes = subset_map(scene.map, np.arange(n_lanes), np.arange(0))
    return dataclasses.replace(sub, map=lanes)


# the demo's model options: the constant-velocity prior and the mode scores that see their trajectories
DEMO_OPTIONS = {"residual_to_cv": True, "scores_see_modes": True}


# anchors: a speed and a turn per mode, constants in the graph
ANCHORED = {**DEMO_OPTIONS, "cv_anchor_scales": (0.7, 0.9, 1.0, 1.0, 1.1, 1.3),
            "cv_anchor_lateral": (0.0, 0.0, -0.05, 0.05, 0.0, 0.1)}
# the anchors along the lane ahead (emp_model/lane_paths.py): the path's loop and gathers are in the graph
LANE_ANCHORED = {**DEMO_OPTIONS, "cv_anchor_scales": (0.5, 0.8, 0.95, 1.0, 1.1, 1.4), "lane_anchors": True}


@pytest.mark.parametrize(("decoder", "options"),
                         [("mlp", {}), ("detr", {}), ("mlp", DEMO_OPTIONS), ("detr", ANCHORED),
                          ("mlp", LANE_ANCHORED)],
                         ids=["mlp", "detr", "mlp-demo-options", "detr-anchors", "mlp-lane-anchors"])
def test_onnx_matches_pytorch_on_the_real_sample_with_padded_agents(av2_sample_dir, tmp_path, decoder,
                                                                     options) -> None:
    scene = real_scene(av2_sample_dir)
    full = scene_features(scene)
    assert full["x"].shape[:2] == (20, 50) and full["lane_positions"].shape[0] == 71
    n_lanes_total = scene.map.num_lanes

    def batch(*sizes: tuple[int, int]) -> dict:
        return collate([scene_features(smaller(scene, a, min(m, n_lanes_total))) for a, m in sizes])

    model = small_model(50, 60, decoder, dim=32, num_heads=4, **options)
    randomise_batchnorm(model)
    sample = batch((20, 999), (6, 30))  # the export sample: B=2, agents padded in the second scene
    path = export_onnx(model, tmp_path / "emp.onnx", sample, meta={"hz": 10.0})

    checks = [
        batch((12, 50), (20, 999), (3, 10)),  # B=3: three agent and lane counts
        batch((2, 5), (8, 40)),  # fewer agents than the sample's max (N=8) and lanes
        batch((20, 999)),  # one scene, no padding
    ]
    assert [tuple(b["x"].shape[:2]) for b in checks] == [(3, 20), (2, 8), (1, 20)]
    assert checks[0]["x_key_padding_mask"].sum() == 8 + 17 and checks[1]["x_key_padding_mask"].sum() == 6
    diffs = max_differences(model, path, checks)
    assert max(diffs.values()) <= TOL, diffs

    session = onnx_session(path)
    out = run_onnx(session, checks[0])
    assert out["y_hat"].shape == (3, 6, 60, 2) and out["pi"].shape == (3, 6)
    assert out["y_hat_others"].shape == (3, 19, 60, 2)
    assert all(np.isfinite(v).all() for v in out.values())
    # the padded agents' rows of y_hat_others are what PyTorch gives too (finite, no NaN leaking into real rows)
    with torch.no_grad():
        want = model(checks[0])
    np.testing.assert_allclose(out["y_hat_others"][2, :2], want["y_hat_others"][2, :2].numpy(), atol=TOL)

    import onnx

    proto = onnx.load(str(path))
    ops = {n.op_type for n in proto.graph.node}
    assert "NonZero" not in ops  # no data-dependent shapes: the export mode encodes every row
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in proto.graph.input}
    assert list(dims) == list(INPUT_NAMES) and [o.name for o in proto.graph.output] == list(OUTPUT_NAMES)
    assert dims["x"] == ["batch", "agents", 50, 2] and dims["lane_positions"] == ["batch", "lanes", 20, 2]
    meta = read_metadata(path)
    assert meta["history_steps"] == 50 and meta["future_steps"] == 60 and meta["decoder"] == decoder
    assert meta["hz"] == 10.0 and meta["inputs"] == list(INPUT_NAMES)


def test_emp_export_cli_writes_a_checked_onnx_file(tmp_path) -> None:
    h, f = 16, 14
    model = small_model(h, f, "detr")
    ckpt = save_checkpoint(tmp_path / "m.ckpt", model)
    store = write_store(tmp_path / "norm", [global_scene(s, 30, 15) for s in range(5)], h, f)
    out = tmp_path / "emp.onnx"
    res = runner.invoke(app, ["export", "--checkpoint", str(ckpt), "--out", str(out), "--dataset", str(store)])
    assert res.exit_code == 0, res.output
    assert "dynamic batch" in res.stdout and "checked with onnxruntime" in res.stdout
    assert read_metadata(out)["future_steps"] == f
    # a batch the command never saw: 4 random scenes with other agent / lane counts
    other = random_batch(4, 11, 3, h, f, seed=7)
    diffs = max_differences(model, out, [other])
    assert max(diffs.values()) <= TOL, diffs
    again = runner.invoke(app, ["export", "--checkpoint", str(ckpt), "--out", str(out)])
    assert again.exit_code == 1 and "already exists" in again.output
    res = runner.invoke(app, ["export", "--checkpoint", str(ckpt), "--out", str(out), "--overwrite"])
    assert res.exit_code == 0 and "checked with onnxruntime" in res.stdout, res.output
