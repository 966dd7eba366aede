"""Lightning data module: EMP batches from normalized stores, split across DDP ranks.

Samplers are built here, not by Lightning (`use_distributed_sampler=False`), so that

- the training order is a function of (seed, epoch) only: a resumed run sees the same order as an
  uninterrupted one, and a single process sees the same global batches as W ranks with 1/W of the batch
  each (rank r takes every W-th index of the same permutation);
- validation is split without padding (`ShardSampler`), so every scenario is counted exactly once and
  the metrics are exact scenario means on any number of ranks.

Batches carry ``index`` (the dataset rows they hold), for the per-rank sample log.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from emp_model.bucketing import SizeBucketSampler
from emp_model.dataset import EMPDataset, collate
from emp_model.packing import PackedLoader, packing_collate


class IndexedDataset(EMPDataset):
    """EMPDataset whose samples also carry their dataset row (``index``)."""

    def __getitems__(self, indices: Sequence[int]) -> list[dict]:
        samples = super().__getitems__(indices)
        for i, s in zip(indices, samples, strict=True):
            s["index"] = int(i)
        return samples


def collate_indexed(samples: Sequence[dict]) -> dict[str, Any]:
    batch = collate(samples)
    batch["index"] = torch.tensor([s["index"] for s in samples], dtype=torch.int64)
    return batch


class ShardSampler(Sampler[int]):
    """Rank r of W gets rows r, r+W, r+2W, ... in order: disjoint, complete, no padding."""

    def __init__(self, n: int, rank: int = 0, world_size: int = 1) -> None:
        self.n, self.rank, self.world_size = n, rank, world_size

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.rank, self.n, self.world_size))

    def __len__(self) -> int:
        return len(range(self.rank, self.n, self.world_size))


class EMPDataModule(pl.LightningDataModule):
    """Train / val loaders over stores (paths, registered names or open stores)."""

    def __init__(
        self,
        train: Any,
        val: Any | None = None,
        *,
        batch_size: int = 96,
        val_batch_size: int | None = None,
        num_workers: int = 0,
        seed: int = 2333,
        bucket_by_size: bool = False,
    ) -> None:
        super().__init__()
        self.train_set = IndexedDataset(train)
        self.val_set = IndexedDataset(val) if val is not None else None
        self.batch_size = batch_size
        self.val_batch_size = val_batch_size or batch_size
        self.num_workers = num_workers
        self.seed = seed
        self.bucket_by_size = bucket_by_size

    def _ranks(self) -> tuple[int, int]:
        trainer = self.trainer
        return (trainer.global_rank, trainer.world_size) if trainer is not None else (0, 1)

    def _loader(self, dataset: IndexedDataset, sampler: Sampler, batch_size: int) -> DataLoader:
        return PackedLoader(  # workers send one shared-memory buffer per batch (emp_model/packing.py)
            dataset,
            batch_size=batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            collate_fn=packing_collate(collate_indexed),
            persistent_workers=self.num_workers > 0,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader:
        rank, world = self._ranks()
        # Lightning calls sampler.set_epoch(epoch) before every epoch: the permutation is seed + epoch.
        sampler: Sampler
        if self.bucket_by_size:
            sampler = SizeBucketSampler(self.train_set.scene_sizes(), self.batch_size, rank=rank,
                                        world_size=world, seed=self.seed)
        else:
            sampler = DistributedSampler(self.train_set, num_replicas=world, rank=rank, shuffle=True, seed=self.seed)
        return self._loader(self.train_set, sampler, self.batch_size)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:
            return []
        rank, world = self._ranks()
        return self._loader(self.val_set, ShardSampler(len(self.val_set), rank, world), self.val_batch_size)


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The training permutation of an epoch (what DistributedSampler draws), for tests and logs."""
    g = torch.Generator()
    g.manual_seed(seed + epoch)
    return torch.randperm(n, generator=g).numpy()
