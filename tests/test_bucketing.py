"""Size-bucketed training order: a permutation per epoch, less padding, the DDP batch rule, a real run."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from train_fixtures import normalized_store, tiny_options

from emp_model.config import TrainConfig, load_toml
from emp_model.datamodule import EMPDataModule
from emp_model.run_log import read_csv
from emp_model.samplers import SizeBucketSampler, bucketed_order, epoch_order
from emp_model.training import train


def mixed_sizes(n: int, seed: int = 0) -> np.ndarray:
    """Agents + lanes of scenes from a mix of small and large road networks (like the demo's)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(10, 60, n)
    large = rng.integers(120, 220, n)
    return np.where(rng.random(n) < 0.3, large, small)


def padded_tokens(order: np.ndarray, sizes: np.ndarray, batch: int) -> int:
    return sum(int(sizes[order[k : k + batch]].max()) * len(order[k : k + batch]) for k in range(0, len(order), batch))


@pytest.mark.parametrize("n", [1, 31, 32, 1000, 1601])
def test_every_row_once_per_epoch_deterministic_and_reshuffled(n: int) -> None:
    sizes = mixed_sizes(n)
    a = bucketed_order(sizes, 32, seed=5, epoch=3)
    assert np.array_equal(np.sort(a), np.arange(n))
    assert np.array_equal(a, bucketed_order(sizes, 32, seed=5, epoch=3))
    if n > 32:
        assert not np.array_equal(a, bucketed_order(sizes, 32, seed=5, epoch=4))
        assert not np.array_equal(a, bucketed_order(sizes, 32, seed=6, epoch=3))


def test_bucketed_batches_pad_far_less_than_random_ones_and_draw_from_the_whole_set() -> None:
    sizes = mixed_sizes(3200)
    bucketed = bucketed_order(sizes, 32, seed=1, epoch=0)
    random = epoch_order(len(sizes), 1, 0)
    real = int(sizes.sum())
    # random batches almost always hold a large scene: ~ every batch pads to ~200 tokens
    assert padded_tokens(random, sizes, 32) > 2.5 * real
    assert padded_tokens(bucketed, sizes, 32) < 1.2 * real
    # batches are not sorted across the epoch: large and small batches alternate
    batch_max = [sizes[bucketed[k : k + 32]].max() for k in range(0, len(bucketed), 32)]
    assert not (np.all(np.diff(batch_max) >= 0) or np.all(np.diff(batch_max) <= 0))
    # the short batch (none here) would be last; every batch is full
    assert len(bucketed) % 32 == 0


def test_w_ranks_with_batch_b_see_the_global_batches_of_one_process_with_batch_w_times_b() -> None:
    sizes = mixed_sizes(203)
    world, batch = 2, 4
    single = list(SizeBucketSampler(sizes, world * batch, seed=9))
    ranks = []
    for r in range(world):
        s = SizeBucketSampler(sizes, batch, rank=r, world_size=world, seed=9)
        s.set_epoch(0)
        ranks.append(list(s))
    assert len(ranks[0]) == len(ranks[1]) == len(SizeBucketSampler(sizes, batch, world_size=world)) == 102
    for k in range(0, len(single) - world * batch, world * batch):  # every full global batch
        j = k // world
        both = set(ranks[0][j : j + batch]) | set(ranks[1][j : j + batch])
        assert both == set(single[k : k + world * batch])
    covered = set(ranks[0]) | set(ranks[1])
    assert covered == set(range(len(sizes)))


def test_data_module_reads_scene_sizes_from_the_store(tmp_path: Path) -> None:
    store = normalized_store(tmp_path / "s", 9)
    dm = EMPDataModule(str(store), batch_size=4, bucket_by_size=True)
    sizes = dm.train_set.scene_sizes()
    from emp_data.store import open_store

    st = open_store(store)
    expect = [len(st[i].agents["track_id"]) + len(st[i].map.lanes["lane_id"]) for i in range(9)]
    assert sizes.tolist() == expect
    loader = dm.train_dataloader()
    assert isinstance(loader.sampler, SizeBucketSampler)
    seen = np.concatenate([b["index"].numpy() for b in loader])
    assert sorted(seen.tolist()) == list(range(9))


def test_a_bucketed_lightning_run_trains_every_scene_each_epoch_and_is_reproducible(tmp_path: Path) -> None:
    store = normalized_store(tmp_path / "train", 10)
    runs = []
    for name in ("a", "b"):
        cfg = TrainConfig.from_dict({**tiny_options(epochs=2, batch_size=4, log_samples=True, bucket_by_size=True),
                                     "dataset": str(store), "out": str(tmp_path / name)})
        runs.append(train(cfg).run_dir)
    assert TrainConfig.from_dict(load_toml(runs[0] / "config.toml")).bucket_by_size is True
    rows = read_csv(runs[0] / "samples" / "rank0.csv")
    for epoch in ("0", "1"):
        seen = [int(i) for r in rows if r["epoch"] == epoch for i in r["indices"].split()]
        assert sorted(seen) == list(range(10))
    losses = [[r["loss"] for r in read_csv(run / "steps.csv")] for run in runs]
    assert losses[0] == losses[1] and len(losses[0]) == 6
