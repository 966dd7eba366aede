"""EMPDataset / collate / make_dataloader over real zarr stores (workers included)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_scene, store_attrs

from emp_data.errors import ConfigError
from emp_data.scene import MapData
from emp_data.store import StoreWriter
from emp_data.transforms.normalize import normalize_scene
from emp_data.transforms.select import take_agents
from emp_model.dataset import EMPDataset, collate, make_dataloader
from emp_model.features import scene_features

STEPS = 30  # make_scene: current step 15 -> H = 16, F = 14


def normalized_scenes() -> list:
    scenes = [normalize_scene(make_scene(seed, n_steps=STEPS)) for seed in range(10)]
    lonely = take_agents(scenes[0], np.array([0]), focal_agent=0)  # one agent
    lonely.scene_id = "single-agent"
    mapless = normalize_scene(make_scene(99, n_steps=STEPS, map=MapData()))
    mapless.scene_id = "no-lanes"
    return [*scenes, lonely, mapless]


@pytest.fixture(scope="module")
def norm_store(tmp_path_factory) -> tuple[Path, list]:
    scenes = normalized_scenes()
    path = tmp_path_factory.mktemp("stores") / "norm"
    with StoreWriter(path, store_attrs(frame="focal", history_steps=16, future_steps=14)) as w:
        w.append(scenes)
    return path, scenes


def test_samples_from_the_store_equal_features_of_the_scenes_written(norm_store) -> None:
    path, scenes = norm_store
    ds = EMPDataset(path)
    assert len(ds) == len(scenes) == 12
    got = ds.__getitems__(list(range(len(ds))))
    for sample, scene in zip(got, scenes, strict=True):
        want = scene_features(scene)
        assert sample["scenario_id"] == scene.scene_id
        for key, v in want.items():
            if isinstance(v, np.ndarray) and v.dtype != object:
                np.testing.assert_allclose(sample[key], v, rtol=0, atol=1e-6, err_msg=f"{scene.scene_id} {key}")
            else:
                assert np.all(sample[key] == v), key
    single, mapless = got[-2], got[-1]
    assert single["x"].shape == (1, 16, 2) and mapless["lane_positions"].shape == (0, 20, 2)
    assert ds[10]["scenario_id"] == "single-agent"


def test_batched_and_per_range_readers_give_the_same_scenes(norm_store) -> None:
    from emp_data.store import open_store
    from emp_model.dataset import FEATURE_COLUMNS, read_feature_scenes

    path, _ = norm_store
    store = open_store(path)
    order = [11, 3, 10, 0, 7]
    fast, slow = read_feature_scenes(store, order), read_feature_scenes(store, order, batched=False)
    full = store.scenes(order)
    for a, b, c in zip(fast, slow, full, strict=True):
        assert a.scene_id == b.scene_id == c.scene_id
        for table, cols in FEATURE_COLUMNS.items():
            for col in cols:
                src = {
                    "agents": (a.agents, b.agents, c.agents),
                    "states": (a.states, b.states, c.states),
                    "lanes": (a.map.lanes, b.map.lanes, c.map.lanes),
                    "lane_points": (a.map.lane_points, b.map.lane_points, c.map.lane_points),
                }[table]
                np.testing.assert_array_equal(src[0][col], src[1][col], err_msg=f"{table}.{col}")
        fa, fc = scene_features(a), scene_features(c)
        for key in ("x", "y", "lane_positions", "lane_padding_mask", "x_attr"):
            np.testing.assert_array_equal(fa[key], fc[key], err_msg=key)


def test_a_batch_with_a_single_agent_and_a_mapless_scene_collates(norm_store) -> None:
    path, _ = norm_store
    ds = EMPDataset(path)
    batch = collate(ds.__getitems__([10, 11]))
    assert batch["scenario_id"] == ["single-agent", "no-lanes"]
    assert batch["num_lanes"].tolist() == [6, 0] and batch["lane_positions"].shape == (2, 6, 20, 2)
    assert batch["lane_key_padding_mask"][1].all() and not batch["lane_key_padding_mask"][0].any()
    assert batch["lane_padding_mask"][1].all() and (batch["lane_positions"][1] == 0).all()
    lone = collate(ds.__getitems__([11]))
    assert lone["lane_positions"].shape == (1, 1, 20, 2) and lone["lane_key_padding_mask"].all()
    assert batch["x_key_padding_mask"][0, 1:].all() and not batch["x_key_padding_mask"][0, 0]
    assert batch["y"].shape[2:] == (14, 2) and batch["x"].shape[2:] == (16, 2)


def epoch(path: Path, seed: int, workers: int) -> list[dict]:
    loader = make_dataloader(path, batch_size=5, shuffle=True, seed=seed, num_workers=workers)
    return list(loader)


def test_order_is_deterministic_for_a_seed_and_identical_across_worker_counts(norm_store) -> None:
    path, _ = norm_store
    runs = {w: epoch(path, seed=2333, workers=w) for w in (0, 1, 2)}
    ids = {w: [b["scenario_id"] for b in batches] for w, batches in runs.items()}
    assert ids[0] == ids[1] == ids[2]
    assert sorted(sum(ids[0], [])) == sorted(s.scene_id for s in normalized_scenes())
    assert [len(b) for b in ids[0]] == [5, 5, 2]
    for a, b in zip(runs[0], runs[2], strict=True):
        for key in ("x", "y", "x_padding_mask", "lane_positions", "lane_padding_mask", "x_attr"):
            assert torch.equal(a[key], b[key]), key
    assert ids[0] == [b["scenario_id"] for b in epoch(path, seed=2333, workers=0)]
    assert ids[0] != [b["scenario_id"] for b in epoch(path, seed=7, workers=0)]
    unshuffled = make_dataloader(path, batch_size=5, shuffle=False, num_workers=0)
    assert [b["scenario_id"] for b in unshuffled][0] == [f"scene-{i}" for i in range(5)]


def test_the_dataset_pickles_without_open_handles(norm_store) -> None:
    path, _ = norm_store
    ds = EMPDataset(path)
    ds[0]
    blob = pickle.dumps(ds)
    assert len(blob) < 10_000  # a path and a few settings, not the store
    again = pickle.loads(blob)
    assert again._store is None and again[3]["scenario_id"] == "scene-3"


def test_a_dataset_over_two_shards_reads_each_scene_from_its_shard(norm_store, tmp_path) -> None:
    from emp_data.multistore import MultiStore
    from emp_data.store import ScenarioStore

    path, scenes = norm_store
    second = tmp_path / "second"
    with StoreWriter(second, store_attrs(frame="focal", history_steps=16, future_steps=14)) as w:
        w.append(normalized_scenes()[3:6])
    ds = EMPDataset(MultiStore([ScenarioStore(path), ScenarioStore(second)]))
    assert len(ds) == 15
    again = pickle.loads(pickle.dumps(ds))  # reopened from the shard paths
    for d in (ds, again):
        got = d.__getitems__([2, 12, 14])
        assert [g["scenario_id"] for g in got] == ["scene-2", "scene-3", "scene-5"]
        np.testing.assert_allclose(got[1]["lane_positions"], scene_features(scenes[3])["lane_positions"])


def test_a_global_frame_store_is_refused_with_the_fix(tmp_path) -> None:
    path = tmp_path / "global"
    with StoreWriter(path, store_attrs(frame="global")) as w:
        w.append([make_scene(1, n_steps=STEPS)])
    with pytest.raises(ConfigError, match="run `emp normalize`"):
        EMPDataset(path)
