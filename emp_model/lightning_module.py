"""The Lightning module: EMP + its published loss, optimiser and schedule, and exact validation metrics.

- Loss: `loss.emp_loss` (reg + cls + others). Per-epoch train losses are exact scenario means
  (sum of batch loss x batch size over all ranks / scenarios), not means of batch means.
- Optimiser: AdamW with the published parameter groups (`optim.parameter_groups`); the schedule is the
  published per-epoch warm-up + cosine or the per-step one over the run's steps (emp_model/schedules.py);
  gradient clipping is the Trainer's (norm 3.0 as published).
- Validation: `metrics.MetricAccumulator` (minADE/minFDE/MR/brier at k = 1, 6) merged across ranks at
  the epoch end, logged as val_minFDE6 etc.: exact means over the validation scenarios on any number
  of ranks (the published code logs a mean of batch means).
- Determinism: the global RNG (drop path) is re-seeded before every step from (seed, step, rank), so a
  resumed run draws what an uninterrupted one draws, whatever else consumed random numbers in between
  (DataLoader iterators draw their worker seeds from it, at points that differ after a restore).
- Checkpoints carry the ``emp`` section of the checkpoint contract (emp_model/checkpoint.py) and are
  checked to be plain data before they are written.
"""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
import torch.distributed as dist

from emp_model.checkpoint import check_plain, emp_section
from emp_model.loss import emp_loss
from emp_model.metrics import MetricAccumulator
from emp_model.model import EMP, EMPConfig
from emp_model.optim import parameter_groups
from emp_model.schedules import (
    set_lr,
    step_warmup_cosine_lr,
    step_warmup_cosine_scheduler,
    warmup_cosine_scheduler,
)

# What `--freeze encoders` freezes: the temporal agent encoder, the lane encoder, the scene encoder
# (positional embedding, blocks, final norm) and the type embeddings. The heads (dense predictor and
# the EMP-M / EMP-D decoder) keep training.
ENCODER_MODULES = ("h_proj", "h_embed", "lane_embed", "pos_embed", "blocks", "norm")
ENCODER_PARAMETERS = ("actor_type_embed", "lane_type_embed")
FREEZABLE = ("encoders",)
LOSS_KEYS = ("loss", "reg_loss", "cls_loss", "others_reg_loss")


def step_seed(seed: int, step: int, rank: int) -> int:
    """The global RNG seed of an optimiser step on a rank (distinct per rank: drop path differs)."""
    return (seed * 1_000_003 + step * 10_007 + rank) % (2**63)


class EMPModule(pl.LightningModule):
    """EMP trained with the published recipe.

    `meta` is what every checkpoint records about the data (hz, history/future steps, lineage, features,
    the run's config); `epoch` and `global_step` are added at save time.
    """

    def __init__(
        self,
        model_config: EMPConfig,
        *,
        meta: dict[str, Any],
        lr: float = 1e-3,
        min_lr: float = 1e-6,
        weight_decay: float = 1e-4,
        warmup_epochs: int = 10,
        epochs: int = 60,
        seed: int = 2333,
        mask_missing_focal: bool = False,
        schedule: str = "epoch",
        warmup_fraction: float = 0.1,
        cls_target: str = "best-mode",
        cls_temperature: float = 1.0,
        freeze: tuple[str, ...] = (),
        model: EMP | None = None,
        trajectory_lr_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.model = model if model is not None else EMP(model_config)
        self.meta = dict(meta)
        self.lr, self.min_lr, self.weight_decay = lr, min_lr, weight_decay
        self.trajectory_lr_scale = trajectory_lr_scale
        self.warmup_epochs, self.epochs, self.seed = warmup_epochs, epochs, seed
        self.mask_missing_focal = mask_missing_focal
        if schedule not in ("epoch", "step"):
            raise ValueError(f"schedule must be 'epoch' or 'step', got {schedule!r}")
        self.schedule, self.warmup_fraction = schedule, warmup_fraction
        self.total_steps = 0  # of the per-step schedule, set when the optimiser is configured
        self.loss_options = {"mask_missing_focal": mask_missing_focal, "cls_target": cls_target,
                             "cls_temperature": cls_temperature}
        unknown = sorted(set(freeze) - set(FREEZABLE))
        if unknown:
            raise ValueError(f"cannot freeze {', '.join(unknown)}: choose from {', '.join(FREEZABLE)}")
        self.freeze = tuple(freeze)
        if "encoders" in self.freeze:
            for module in self.encoder_modules():
                module.requires_grad_(False)
            for name in ENCODER_PARAMETERS:
                getattr(self.model, name).requires_grad_(False)
            self.train()  # modules start in training mode and Lightning does not call train() itself
        self.val_metrics = MetricAccumulator()
        self._train_sums = torch.zeros(len(LOSS_KEYS) + 1, dtype=torch.float64)
        self._val_sums = torch.zeros(len(LOSS_KEYS) + 1, dtype=torch.float64)
        self.train_epoch: dict[str, float] = {}  # exact means of the last train epoch
        self.val_epoch: dict[str, float] = {}  # exact means of the last validation
        self.val_by_type: dict[str, dict[str, float]] = {}
        self.val_epoch_index = -1  # the epoch val_epoch belongs to
        self._train_done = False

    # --- freezing ---------------------------------------------------------------------------------------
    def encoder_modules(self) -> list[torch.nn.Module]:
        return [getattr(self.model, name) for name in ENCODER_MODULES]

    def train(self, mode: bool = True) -> EMPModule:
        super().train(mode)
        if "encoders" in self.freeze:
            # frozen encoders stay in eval mode: BatchNorm statistics and drop path are frozen too
            for module in self.encoder_modules():
                module.eval()
        return self

    # --- optimisation -----------------------------------------------------------------------------------
    def configure_optimizers(self) -> dict[str, Any]:
        groups = []
        for g in parameter_groups(self.model, self.weight_decay, self.trajectory_lr_scale):
            params = [p for p in g["params"] if p.requires_grad]
            if params:
                groups.append({**g, "params": params})
        optimizer = torch.optim.AdamW(groups, lr=self.lr)
        if self.schedule == "step":
            # the steps this run makes: epochs x batches per epoch (after limit_train_batches), capped by
            # max_steps; on resume the same number, so the lr continues where it was
            self.total_steps = int(self.trainer.estimated_stepping_batches)
            scheduler = step_warmup_cosine_scheduler(optimizer, lr=self.lr, min_lr=self.min_lr,
                                                     total_steps=self.total_steps, warmup_fraction=self.warmup_fraction)
            return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "step",
                                                             "frequency": 1}}
        scheduler = warmup_cosine_scheduler(
            optimizer, lr=self.lr, min_lr=self.min_lr, warmup_epochs=self.warmup_epochs, epochs=self.epochs
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch", "frequency": 1}}

    def forward(self, batch: dict) -> dict:
        return self.model(batch)

    def on_train_start(self) -> None:
        if self.schedule == "step" and self.global_step > 0:
            # Resumed: the optimiser's lr was saved under the total steps of the interrupted run; a resume
            # may change epochs or max_steps, so the next step takes its lr from this run's schedule.
            lr = step_warmup_cosine_lr(self.global_step, lr=self.lr, min_lr=self.min_lr,
                                       total_steps=self.total_steps, warmup_fraction=self.warmup_fraction)
            set_lr(self.trainer.optimizers[0], lr)

    # --- training ---------------------------------------------------------------------------------------
    def on_train_epoch_start(self) -> None:
        if self.freeze:  # whatever switched modes before (validation, a restore), frozen stays in eval
            self.train(self.training)
        self._train_sums.zero_()
        self._train_done = False

    def _accumulate(self, sums: torch.Tensor, losses: dict[str, torch.Tensor], b: int) -> None:
        vals = torch.stack([losses[k].detach().double().cpu() for k in LOSS_KEYS])
        sums[: len(LOSS_KEYS)] += vals * b
        sums[-1] += b

    def on_train_batch_start(self, batch: dict, batch_idx: int) -> None:
        torch.manual_seed(step_seed(self.seed, self.global_step, self.global_rank))

    def training_step(self, batch: dict, batch_idx: int) -> dict[str, torch.Tensor]:
        out = self.model(batch)
        losses = emp_loss(out, batch, **self.loss_options)
        b = int(batch["x"].shape[0])
        self._accumulate(self._train_sums, losses, b)
        self.log("loss", losses["loss"].detach(), prog_bar=True, on_step=True, on_epoch=False, batch_size=b)
        return losses

    def _reduce_sums(self, sums: torch.Tensor) -> torch.Tensor:
        if self.trainer.world_size > 1:
            return self.trainer.strategy.reduce(sums.to(self.device), reduce_op="sum").double().cpu()
        return sums.clone()

    def finish_train_epoch(self) -> dict[str, float]:
        """The epoch's exact train means over all ranks (computed once per epoch; every rank calls it)."""
        if not self._train_done:
            total = self._reduce_sums(self._train_sums)
            n = float(total[-1])
            self.train_epoch = {f"train_{k}": float(total[i]) / n for i, k in enumerate(LOSS_KEYS)} if n else {}
            self.train_epoch["train_scenarios"] = n
            self._train_done = True
        return self.train_epoch

    def on_train_epoch_end(self) -> None:
        means = self.finish_train_epoch()
        if "train_loss" in means:  # the monitor of best.ckpt when there is no validation set
            self.log("train_loss", means["train_loss"], on_epoch=True, sync_dist=True)

    # --- validation -------------------------------------------------------------------------------------
    def on_validation_epoch_start(self) -> None:
        self.val_metrics.reset()
        self._val_sums.zero_()

    def validation_step(self, batch: dict, batch_idx: int) -> None:
        out = self.model(batch)
        if "y" not in batch:
            raise ValueError("the validation set has no ground-truth futures (y): use a store with futures")
        self.val_metrics.update(
            out["y_hat"].float(), out["pi"].float(), batch["y"][:, 0], types=batch["x_attr"][:, 0, 0]
        )
        losses = emp_loss({k: v.float() for k, v in out.items()}, batch, **self.loss_options)
        self._accumulate(self._val_sums, losses, int(batch["x"].shape[0]))

    def _merged_metrics(self) -> MetricAccumulator:
        if self.trainer.world_size == 1 or not (dist.is_available() and dist.is_initialized()):
            return self.val_metrics
        parts: list[Any] = [None] * dist.get_world_size()
        dist.all_gather_object(parts, self.val_metrics)
        merged = MetricAccumulator()
        for p in parts:
            merged.merge(p)
        return merged

    def on_validation_epoch_end(self) -> None:
        if self.trainer.sanity_checking:
            return
        acc = self._merged_metrics()
        total = self._reduce_sums(self._val_sums)
        values = {f"val_{k}": v for k, v in acc.compute().items()}
        n = float(total[-1])
        values.update({f"val_{k}": float(total[i]) / n for i, k in enumerate(LOSS_KEYS)} if n else {})
        values["val_scenarios"] = float(acc.count)
        self.val_epoch = values
        self.val_epoch_index = int(self.current_epoch)
        self.val_by_type = acc.compute_by_type()
        # identical on every rank already; sync_dist only keeps Lightning's DDP check quiet
        self.log_dict({k: v for k, v in values.items() if k != "val_scenarios"}, sync_dist=True)

    # --- checkpoints ------------------------------------------------------------------------------------
    def checkpoint_meta(self) -> dict[str, Any]:
        meta = dict(self.meta)
        meta["epoch"] = int(self.current_epoch)
        meta["global_step"] = int(self.global_step)
        meta["freeze"] = list(self.freeze)
        if self.val_epoch:
            meta["val_metrics"] = {k: float(v) for k, v in self.val_epoch.items()}
        if self.train_epoch:
            meta["train_metrics"] = {k: float(v) for k, v in self.train_epoch.items()}
        return meta

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["emp"] = emp_section(self.model, self.checkpoint_meta())
        check_plain(checkpoint)  # the file must load with torch.load(weights_only=True)
