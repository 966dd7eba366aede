"""Lightning data module: EMP batches from normalized stores, split across DDP ranks.

The samplers (emp_model/samplers.py) are built here, not by Lightning (`use_distributed_sampler=False`):
the order is a function of (seed, epoch) only, and validation is split across ranks without padding.

Batches carry ``index`` (the dataset rows they hold), for the per-rank sample log.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from emp_model.dataset import EMPDataset, collate
from emp_model.packing import PackedLoader, packing_collate
from emp_model.samplers import ShardSampler, SizeBucketSampler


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

