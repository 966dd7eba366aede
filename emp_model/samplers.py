"""The training and validation orders: which dataset rows each rank takes, as a function of (seed, epoch).

Samplers are built by the data module, not by Lightning (`use_distributed_sampler=False`), so that

- the training order is a function of (seed, epoch) only: a resumed run sees the same order as an
  uninterrupted one, and a single process sees the same global batches as W ranks with 1/W of the batch
  each (rank r takes every W-th index of the same permutation, `epoch_order`);
- validation is split without padding (`ShardSampler`), so every scenario is counted exactly once and
  the metrics are exact scenario means on any number of ranks.

Size-bucketed training order (`SizeBucketSampler`): batches of scenes with similar agent + lane counts.
A batch is padded to its largest scene. The agent encoder skips padded agents, but the scene encoder
attends over every padded token and, as published, the lane encoder's BatchNorm runs over padded lanes
too, so one 160-lane scene makes a batch of 40-lane scenes cost as much as 32 large ones. Mixed road
networks are the worst case (benchmarks/bench_train.py prints the padding and the speed-up). It keeps
the rule above:

1. the epoch's permutation, exactly the one DistributedSampler draws (`epoch_order`);
2. cut into pools of `pool_batches` global batches; each pool sorted by scene size (stable), so a
   batch holds similar scenes drawn from a random 1/`pool_batches`-th of the data;
3. the pool is cut into global batches and the batches of the whole epoch are shuffled (seeded), the
   one short batch, if any, kept last;
4. padded by repeating from the start to a multiple of W, as DistributedSampler does; rank r takes
   every W-th index, so each rank's consecutive B indices are its share of one global batch.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The training permutation of an epoch (what DistributedSampler draws)."""
    g = torch.Generator()
    g.manual_seed(seed + epoch)
    return torch.randperm(n, generator=g).numpy()


class ShardSampler(Sampler[int]):
    """Rank r of W gets rows r, r+W, r+2W, ... in order: disjoint, complete, no padding."""

    def __init__(self, n: int, rank: int = 0, world_size: int = 1) -> None:
        self.n, self.rank, self.world_size = n, rank, world_size

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.n, self.world_size))

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world_size))


def bucketed_order(sizes: np.ndarray, global_batch: int, seed: int, epoch: int, pool_batches: int = 50) -> np.ndarray:
    """The epoch's order of all rows (before the split across ranks); see the module docstring."""
    if global_batch < 1 or pool_batches < 1:
        raise ValueError("global_batch and pool_batches must be at least 1")
    sizes = np.asarray(sizes)
    order = epoch_order(len(sizes), seed, epoch)
    pool = global_batch * pool_batches
    batches: list[np.ndarray] = []
    for start in range(0, len(order), pool):
        part = order[start : start + pool]
        part = part[np.argsort(sizes[part], kind="stable")]
        batches.extend(part[k : k + global_batch] for k in range(0, len(part), global_batch))
    short = batches.pop() if batches and len(batches[-1]) < global_batch else None
    g = torch.Generator()
    g.manual_seed(seed + epoch + 1_000_003)  # not the permutation's stream
    shuffled = [batches[i] for i in torch.randperm(len(batches), generator=g).tolist()]
    if short is not None:
        shuffled.append(short)
    return np.concatenate(shuffled) if shuffled else np.empty(0, dtype=np.int64)


class SizeBucketSampler(Sampler[int]):
    """Rank `rank`'s share of the size-bucketed epoch order (`bucketed_order`); Lightning calls
    `set_epoch` before each epoch, as for DistributedSampler."""

    def __init__(self, sizes: np.ndarray, batch_size: int, *, rank: int = 0, world_size: int = 1,
                 seed: int = 0, pool_batches: int = 50) -> None:
        self.sizes = np.asarray(sizes)
        self.batch_size, self.rank, self.world_size = batch_size, rank, world_size
        self.seed, self.pool_batches = seed, pool_batches
        self.epoch = 0
        self.num_samples = -(-len(self.sizes) // world_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        order = bucketed_order(self.sizes, self.batch_size * self.world_size, self.seed, self.epoch,
                               self.pool_batches)
        total = self.num_samples * self.world_size
        if len(order) and total > len(order):
            order = np.concatenate([order, np.resize(order, total - len(order))])
        return iter(order[self.rank : total : self.world_size].tolist())

    def __len__(self) -> int:
        return self.num_samples
