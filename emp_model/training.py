"""`emp train` / `emp finetune`: the run, with Lightning.

The configuration is emp_model/config.py (`TrainConfig`), the datasets' checks emp_model/training_data.py,
the start from a checkpoint emp_model/finetuning.py. RUN_DIR holds:

    config.toml              the resolved configuration
    lineage.json             the datasets (paths, content hashes, counts) and, for fine-tuning, the base
    checkpoints/last.ckpt    written at every epoch end (what --resume continues from)
    checkpoints/best.ckpt    best val_<best_by> (val_minFDE6 by default; train_loss without a validation set)
    metrics.csv              one row per epoch: lr, exact train loss means, val metrics, throughput
    steps.csv                one row per optimiser step: losses (mean over ranks), lr
    tensorboard/             when the tensorboard package is installed
    samples/rank<R>.csv      with log_samples: the dataset rows each rank trained on, per step

Across processes and machines the ranks come from Lightning's cluster environments (SLURMEnvironment under
SLURM, TorchElasticEnvironment under torchrun, LightningEnvironment for its own launcher and
--num-nodes), read through the Trainer's strategy; only global rank 0 prepares and writes RUN_DIR.

>>> from emp_model.training import TrainConfig, train
>>> train(TrainConfig(dataset="fleet-train-norm", val="fleet-val-norm", out="runs/emp-m", epochs=2))
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console

from emp_data.errors import ConfigError, EmpError
from emp_data.paths import check_output_paths
from emp_data.registry import resolve_paths
from emp_model.config import CONFIG_TOML, PUBLISHED_STEPS, TrainConfig, parse_devices, to_toml
from emp_model.training_data import DatasetInfo, check_same_window, inspect_dataset

LINEAGE_JSON = "lineage.json"
CHECKPOINT_DIR = "checkpoints"
RUN_FILES = (CONFIG_TOML, LINEAGE_JSON, CHECKPOINT_DIR, "metrics.csv", "steps.csv", "samples", "tensorboard")


@dataclass
class RunResult:
    run_dir: Path
    last: Path
    best: Path | None
    epochs: int  # epochs completed (0-based epoch of last.ckpt + 1)
    train: dict[str, float]
    val: dict[str, float]


def _prepare_run_dir(config: TrainConfig, *, resume: bool, overwrite: bool, rank: int) -> Path | None:
    """Make RUN_DIR ready (global rank 0 only); returns last.ckpt to resume from (or None)."""
    run = Path(config.out)
    if not config.out:
        raise ConfigError("no run directory given (--out RUN_DIR)")
    last = run / CHECKPOINT_DIR / "last.ckpt"
    if resume:
        return last if last.is_file() else None
    # --overwrite deletes the run's files: the data and the checkpoint it starts from must lie elsewhere
    check_output_paths(_run_inputs(config), run)
    if rank == 0:
        busy = [name for name in RUN_FILES if (run / name).exists()]
        if busy and not overwrite:
            raise ConfigError(
                f"{run} already holds a run ({', '.join(busy)}): --resume to continue it, --overwrite to start "
                "over, or choose another --out"
            )
        for name in busy:
            p = run / name
            shutil.rmtree(p) if p.is_dir() else p.unlink()
        run.mkdir(parents=True, exist_ok=True)
    return None


def _run_inputs(config: TrainConfig) -> list[str]:
    """The paths a run reads: its stores (registered names resolved) and the checkpoint it starts from."""
    paths = [config.init_from] if config.init_from else []
    for name in (config.dataset, config.val):
        if name:
            try:
                paths.extend(resolve_paths(name))
            except EmpError:
                pass  # an unknown name is the data loader's error to report, in its own words
    return paths


def _resolve_workers(config: TrainConfig, on_gpu: bool, procs: int) -> int:
    if config.num_workers >= 0:
        return config.num_workers
    if not on_gpu:
        return 0  # on CPU, workers compete with the model for the same cores
    return max(0, min(6, (os.cpu_count() or 1) // max(procs, 1) - 1))


def _world(config: TrainConfig, accelerator: str) -> int:
    """Processes the run asks for (devices per node x nodes): decides whether DDP is needed."""
    devices = parse_devices(config.devices)
    if isinstance(devices, list):
        n = len(devices)
    elif devices == "auto" or devices == -1:
        if accelerator == "cpu":
            n = 1
        else:
            import torch

            n = max(torch.cuda.device_count(), 1)
    else:
        n = int(devices)
    return n * config.num_nodes


def _accelerator(config: TrainConfig) -> str:
    if config.accelerator != "auto":
        return config.accelerator
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def global_rank(trainer: Any) -> int:
    """This process's global rank, from the Trainer's cluster environment (SLURM_PROCID under SLURM, RANK
    under torchrun, NODE_RANK x devices + LOCAL_RANK for Lightning's launcher), before fit starts."""
    set_world_ranks = getattr(trainer.strategy, "set_world_ranks", None)
    if callable(set_world_ranks):  # what the strategy does itself when fit sets up its environment
        set_world_ranks()
    return int(trainer.global_rank)


def planned_steps(config: TrainConfig, scenes: int, world: int) -> int:
    """Optimiser steps of the whole run: epochs x batches per epoch after limit_train_batches (each rank
    takes ceil(scenes / world) rows, as DistributedSampler), at most max_steps."""
    batches = math.ceil(math.ceil(scenes / world) / config.batch_size)
    limit = config.limit_train_batches
    per_epoch = min(batches, limit) if isinstance(limit, int) else int(batches * limit)
    total = config.epochs * max(per_epoch, 1)
    return min(total, config.max_steps) if config.max_steps > 0 else total


def effective_drop_path(config: TrainConfig, steps: int) -> float:
    """drop_path, scaled by steps / PUBLISHED_STEPS (at most 1) with scale_drop_path."""
    if not config.scale_drop_path:
        return config.drop_path
    return config.drop_path * min(1.0, steps / PUBLISHED_STEPS)


def fit(config: TrainConfig, *, resume: bool = False, overwrite: bool = False,
        console: Console | None = None) -> RunResult:
    """Train (or fine-tune, when config.init_from is set) as `config` says; see the module doc."""
    import lightning.pytorch as pl
    import torch
    from lightning.pytorch.callbacks import ModelCheckpoint

    from emp_model.datamodule import EMPDataModule
    from emp_model.features import FeatureConfig
    from emp_model.finetuning import initial_weights
    from emp_model.lightning_module import EMPModule
    from emp_model.model import EMPConfig
    from emp_model.run_log import (
        METRICS_CSV,
        SAMPLES_DIR,
        STEPS_CSV,
        EpochProgressBar,
        LastCheckpoint,
        RunLog,
        truncate_from_epoch,
    )

    config.validate()
    console = console or Console()
    run = Path(config.out)
    if not config.out:
        raise ConfigError("no run directory given (--out RUN_DIR)")
    train_info = inspect_dataset(config.dataset, "training")
    val_info = inspect_dataset(config.val, "validation") if config.val else None
    if val_info is not None:
        check_same_window(train_info, val_info)
    monitor = f"val_{config.best_by}" if val_info else "train_loss"

    accelerator = _accelerator(config)
    on_gpu = accelerator in ("gpu", "cuda")
    requested = _world(config, accelerator)
    strategy = config.strategy
    if strategy == "auto" and requested > 1:
        strategy = "ddp"
    ckpt_dir = run / CHECKPOINT_DIR
    best_cb = ModelCheckpoint(
        dirpath=ckpt_dir, filename="best", monitor=monitor, mode="min", save_top_k=1,
        save_last=False, enable_version_counter=False, save_on_train_epoch_end=True, auto_insert_metric_name=False,
        every_n_epochs=config.val_every_n_epochs if val_info else 1,
    )
    callbacks: list[Any] = [RunLog(run, log_samples=config.log_samples, epochs=config.epochs, console=console),
                            best_cb, LastCheckpoint(ckpt_dir / "last.ckpt")]
    if config.ema_decay > 0:
        from emp_model.weight_averaging import GrowingDecayEMA

        # updated after every optimiser step; validation and every checkpoint's state_dict hold the
        # average, the trained weights ride along for --resume (emp_model/weight_averaging.py)
        callbacks.append(GrowingDecayEMA(config.ema_decay))
    if config.progress:
        callbacks.append(EpochProgressBar(leave=False))
    logger: Any = False
    if importlib.util.find_spec("tensorboard") is not None:
        from lightning.pytorch.loggers import TensorBoardLogger

        logger = TensorBoardLogger(save_dir=str(run), name="tensorboard", version="")
    deterministic: bool | str = ("warn" if on_gpu else True) if config.deterministic else False
    # Built before anything is written: its strategy's cluster environment says which rank this is
    trainer = pl.Trainer(
        default_root_dir=str(run), max_epochs=config.epochs, max_steps=config.max_steps, accelerator=accelerator,
        devices=parse_devices(config.devices), num_nodes=config.num_nodes, strategy=strategy,
        precision=config.precision, gradient_clip_val=config.grad_clip or None,
        gradient_clip_algorithm=config.grad_clip_algorithm, deterministic=deterministic, callbacks=callbacks,
        logger=logger, enable_progress_bar=config.progress, enable_model_summary=False, num_sanity_val_steps=0,
        limit_train_batches=config.limit_train_batches,
        limit_val_batches=config.limit_val_batches if val_info else 0,
        check_val_every_n_epoch=config.val_every_n_epochs, log_every_n_steps=config.log_every_n_steps,
        use_distributed_sampler=False, sync_batchnorm=bool(config.sync_batchnorm and requested > 1 and on_gpu),
    )
    rank = global_rank(trainer)
    world = int(trainer.world_size)

    def say(*args: Any, **kwargs: Any) -> None:
        if rank == 0:
            console.print(*args, soft_wrap=True, **kwargs)

    ckpt_path = _prepare_run_dir(config, resume=resume, overwrite=overwrite, rank=rank)

    lineage: dict[str, Any] = {"train": train_info.lineage(), "val": val_info.lineage() if val_info else {}}
    if resume and (run / LINEAGE_JSON).is_file():
        _check_lineage(run / LINEAGE_JSON, lineage)
        lineage = json.loads((run / LINEAGE_JSON).read_text())

    if config.threads > 0:
        torch.set_num_threads(config.threads)
    pl.seed_everything(config.seed, workers=True, verbose=False)

    future = train_info.future_steps
    notes: list[str] = []
    if config.fit_cv_anchors and not config.cv_anchor_scales and not config.init_from:
        # fitted once, then part of the architecture: config.toml and the checkpoint hold the numbers,
        # so a resume keeps them
        config, note = _fit_anchors(config, train_info)
        notes.append(note)
    elif config.fit_cv_anchors and config.init_from and ckpt_path is None:
        if config.cv_anchor_scales:
            # a fine-tune onto other data refits the priors there (anchors hold no weights): mode k stays the
            # k-th slowest anchor, so what its score learnt still applies (docs/training.md, *Anchors*)
            config, note = _fit_anchors(config, train_info)
            notes.append(note.replace("anchors (fit_cv_anchors", "anchors refitted on the fine-tuning data "
                                      "(fit_cv_anchors", 1))
        else:
            # without anchors the modes have no order to keep: anchors now would move every mode
            notes.append("fit_cv_anchors: not fitted: a fine-tune keeps its checkpoint's architecture, which has "
                         "no anchors (train from scratch with it to get them)")
    steps = planned_steps(config, train_info.scenes, world)
    drop_path = effective_drop_path(config, steps)
    model = None
    if config.init_from and ckpt_path is None:  # fine-tuning: start from the base weights
        model, base, init_notes = initial_weights(config.updated(drop_path=drop_path), train_info)
        notes += init_notes
        lineage["init_from"] = base
    elif config.init_from and "init_from" not in lineage:
        lineage["init_from"] = {"checkpoint": config.init_from}
    model_cfg = EMPConfig(**{**config.model_kwargs(), "drop_path": drop_path},
                          history_steps=train_info.history_steps, future_steps=future)
    if drop_path != config.drop_path:
        notes.append(f"drop path {config.drop_path:g} scaled to {drop_path:.4g} for {steps:,} steps "
                     f"(scale_drop_path; the published {config.drop_path:g} is sized for {PUBLISHED_STEPS:,})")
    features = FeatureConfig()
    meta = {
        "hz": train_info.hz,
        "history_steps": train_info.history_steps,
        "future_steps": future,
        "decoder": config.decoder,
        "lineage": lineage,
        "features": {"lane_points": features.lane_points, "lane_box_m": features.lane_box_m,
                     "unsupervised_types": [int(t) for t in features.unsupervised_types]},
        "monitor": monitor,
        "train_config": config.to_dict(),
    }
    module = EMPModule(
        model_cfg, meta=meta, lr=config.lr, min_lr=config.min_lr, weight_decay=config.weight_decay,
        warmup_epochs=config.warmup_epochs, epochs=config.epochs, seed=config.seed,
        mask_missing_focal=config.mask_missing_focal, schedule=config.schedule,
        warmup_fraction=config.warmup_fraction, cls_target=config.cls_target,
        cls_temperature=config.cls_temperature, freeze=(config.freeze,) if config.freeze else (), model=model,
        trajectory_lr_scale=config.trajectory_lr_scale,
    )

    if config.keep_freed_memory and not on_gpu:
        from emp_model.cpu import keep_freed_memory

        keep_freed_memory()  # process-wide, before the first step; on GPU CUDA's own allocator does this
    data = EMPDataModule(
        train_info.store, val_info.store if val_info else None,
        batch_size=config.batch_size, val_batch_size=config.val_batch_size or None,
        num_workers=_resolve_workers(config, on_gpu, world // config.num_nodes), seed=config.seed,
        bucket_by_size=config.bucket_by_size,
    )

    if rank == 0:
        run.mkdir(parents=True, exist_ok=True)
        (run / CONFIG_TOML).write_text(to_toml(config), encoding="utf-8")
        (run / LINEAGE_JSON).write_text(json.dumps(lineage, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        start_epoch = _checkpoint_epoch(ckpt_path) + 1 if ckpt_path else 0
        # drop the rows of the epochs this run redoes (written before a kill, after the last checkpoint)
        for path in [run / METRICS_CSV, run / STEPS_CSV, *sorted((run / SAMPLES_DIR).glob("rank*.csv"))]:
            truncate_from_epoch(path, start_epoch)
        for note in notes:
            say(note, highlight=False)
        kind = "EMP-M" if config.decoder == "mlp" else "EMP-D"
        action = f"resuming from {ckpt_path} (epoch {start_epoch + 1})" if ckpt_path else (
            "fine-tuning" if config.init_from else "training")
        schedule = ("per-step warm-up + cosine" if config.schedule == "step" else "per-epoch warm-up + cosine")
        say(
            f"{action} {kind} ({module.model.num_parameters() / 1e6:.2f} M parameters) on {config.dataset}: "
            f"{train_info.scenes:,} scenarios, {train_info.history_steps}+{future} steps at {train_info.hz:g} Hz"
            + (f"; val {config.val}: {val_info.scenes:,}" if val_info else "; no validation set")
            + f"; batch {config.batch_size} x {world} process(es), {config.epochs} epochs ({steps:,} steps, "
            + f"{schedule}), {accelerator}; best by {monitor}; run dir {run}",
            highlight=False,
        )
    if resume and ckpt_path is None:
        say(f"{run}: no checkpoints/last.ckpt yet: starting from epoch 1 with the saved config", highlight=False)

    with warnings.catch_warnings():
        if config.freeze:  # frozen encoders are in eval mode on purpose
            warnings.filterwarnings("ignore", message=r".*module\(s\) in eval mode.*")
        trainer.fit(module, datamodule=data, ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)

    last = ckpt_dir / "last.ckpt"
    best = Path(best_cb.best_model_path) if best_cb.best_model_path else None
    if trainer.is_global_zero:
        score = best_cb.best_model_score
        if best is not None and score is not None:
            say(f"best {monitor} {float(score):.4f}: {best}; last: {last}", highlight=False)
    return RunResult(run, last, best, int(trainer.current_epoch), dict(module.train_epoch), dict(module.val_epoch))


def _fit_anchors(config: TrainConfig, train_info: Any) -> tuple[TrainConfig, str]:
    """The config with cv_anchor_scales and cv_anchor_lateral fitted on the training store, and a line
    saying so."""
    from emp_model.anchors import MIN_TRAVEL_M, describe_anchors, fit_cv_anchors

    fit = fit_cv_anchors(train_info.store, config.num_modes, config.cv_anchor_fit, seed=config.seed,
                         lane=config.lane_anchors)
    prior = describe_anchors(fit.scales, fit.lateral, config.lane_anchors)
    note = (f"anchors (fit_cv_anchors, {fit.method}): {prior}, from "
            f"{fit.used:,} focal agents of {fit.read:,} scenes ({fit.skipped_slow:,} moved less than "
            f"{MIN_TRAVEL_M:g} m, {fit.skipped_unobserved:,} without an observed end, left out)")
    lateral = fit.lateral if any(fit.lateral) else ()
    return config.updated(cv_anchor_scales=fit.scales, cv_anchor_lateral=lateral), note


def _checkpoint_epoch(path: Path) -> int:
    from emp_model.checkpoint import checkpoint_info, read_checkpoint

    _, meta = checkpoint_info(read_checkpoint(path), path)
    return int(meta["epoch"])


def _check_lineage(path: Path, now: dict[str, Any]) -> None:
    before = json.loads(path.read_text())
    for role in ("train", "val"):
        old = before.get(role, {}).get("content_hashes", [])
        new = now.get(role, {}).get("content_hashes", [])
        if old != new:
            raise ConfigError(
                f"the {role} dataset changed since the run started ({path}: content hashes {old} -> {new}); "
                "resuming would not continue the same run: start a new --out"
            )




def train(config: TrainConfig, *, resume: bool = False, overwrite: bool = False,
          console: Console | None = None) -> RunResult:
    """Train EMP from scratch (`emp train`)."""
    if config.init_from:
        raise ConfigError("init_from is set: use finetune() / emp finetune to start from a checkpoint")
    return fit(config, resume=resume, overwrite=overwrite, console=console)


def finetune(config: TrainConfig, *, resume: bool = False, overwrite: bool = False,
             console: Console | None = None) -> RunResult:
    """Fine-tune EMP from config.init_from (`emp finetune`; emp_model/finetuning.py)."""
    if not config.init_from:
        raise ConfigError("finetune needs init_from (emp finetune --from CHECKPOINT)")
    return fit(config, resume=resume, overwrite=overwrite, console=console)


__all__ = ["TrainConfig", "DatasetInfo", "RunResult", "fit", "train", "finetune", "global_rank", "planned_steps"]
