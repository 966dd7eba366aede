"""`emp train`: train EMP-M / EMP-D on a normalized store with Lightning (resumable, DDP-ready).

Also home of what `emp finetune` shares with it: the `--set KEY=VALUE` parser and the quieting of
Lightning's start-up chatter.
"""

from __future__ import annotations

import logging
import warnings
from typing import Any

import typer

from emp_cli.console import console
from emp_data.errors import ConfigError

HELP = (
    "Train EMP on a normalized store (`emp normalize`), with the published recipe: AdamW lr 1e-3, weight "
    "decay 1e-4, 10 warm-up epochs then cosine decay, gradient clipping 3.0, 60 epochs, batch 96, seed "
    "2333. Every option also comes from a TOML file (--config); options on the command line win. For "
    "short runs, --schedule step warms up over a fraction of the steps and anneals to --min-lr at the last "
    "step actually run (--limit-train-batches, --max-steps); see docs/training.md.\n\n"
    "RUN_DIR gets config.toml (the resolved options), lineage.json (the datasets' content hashes), "
    "checkpoints/last.ckpt (every epoch) and checkpoints/best.ckpt (best val minFDE6, or --best-by), "
    "metrics.csv (per "
    "epoch) and steps.csv (per step). --resume continues an interrupted run to the result an "
    "uninterrupted one gives.\n\n"
    "Examples:\n\n"
    "    emp train --dataset fleet-train --val fleet-val --decoder mlp --out runs/emp-m\n\n"
    "    emp train --dataset fleet-train --out runs/emp-m --config train.toml --epochs 5 --batch-size 32\n\n"
    "    emp train --out runs/emp-m --resume\n\n"
    "    emp train --dataset av2-train --val av2-val --decoder detr --out runs/emp-d --accelerator gpu "
    "--devices 4 --precision bf16-mixed\n\n"
    "    emp train --dataset fleet-train --val fleet-val --out runs/short --epochs 5 --schedule step "
    "--scale-drop-path --best-by brier-minFDE6\n\n"
    "    torchrun --nnodes 2 --nproc-per-node 4 ... $(which emp) train --devices 4 --num-nodes 2 ...\n\n"
    "    srun --nodes 2 --ntasks-per-node 4 emp train --devices 4 --num-nodes 2 ... (docs/training.md)"
)


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """--set key=value (repeatable) -> {key: "value"}; typed later by TrainConfig."""
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: use KEY=VALUE, e.g. --set min_lr=1e-5")
        out[key.strip().replace("-", "_")] = value.strip()
    return out


def quiet_lightning() -> None:
    """Keep Lightning's tips and device banners out of the run's output (warnings still show)."""
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero",
                 "lightning.pytorch.accelerators.cuda"):
        logging.getLogger(name).setLevel(logging.WARNING)
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    warnings.filterwarnings("ignore", message=r".*exists and is not empty.*")


def register(app: typer.Typer) -> None:
    @app.command("train", help=HELP)
    def train(
        dataset: str = typer.Option(None, "--dataset", "-d", help="Normalized training store: path or name."),
        val: str = typer.Option(None, "--val", help="Normalized validation store (best.ckpt follows its minFDE6)."),
        decoder: str = typer.Option(None, "--decoder", help="mlp (EMP-M) or detr (EMP-D). [default: mlp]"),
        out: str = typer.Option(None, "--out", "-o", help="Run directory (created)."),
        config: str = typer.Option(None, "--config", "-c", help="TOML file of options (keys as in config.toml)."),
        resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from checkpoints/last.ckpt."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Delete a previous run in --out and start over."),
        epochs: int = typer.Option(None, "--epochs", help="Epochs. [default: 60]"),
        batch_size: int = typer.Option(None, "--batch-size", "-b", help="Scenarios per step per process (96)."),
        bucket_by_size: bool = typer.Option(
            None, "--bucket-by-size/--random-batches",
            help="Batch scenes of similar size (less padding, faster on mixed maps). [default: random]"),
        lr: float = typer.Option(None, "--lr", help="Peak learning rate (AdamW). [default: 1e-3]"),
        min_lr: float = typer.Option(None, "--min-lr", help="Learning rate at the end of the cosine. [default: 1e-6]"),
        schedule: str = typer.Option(
            None, "--schedule", help="epoch (published: per-epoch warm-up + cosine) or step (per optimiser step, "
            "over the steps actually run). [default: epoch]"),
        warmup_fraction: float = typer.Option(
            None, "--warmup-fraction", help="--schedule step: the warm-up's share of the steps. [default: 0.1]"),
        max_steps: int = typer.Option(None, "--max-steps", help="Stop after this many optimiser steps (-1 = none)."),
        weight_decay: float = typer.Option(None, "--weight-decay", help="AdamW weight decay. [default: 1e-4]"),
        warmup_epochs: int = typer.Option(None, "--warmup-epochs", help="Linear warm-up epochs. [default: 10]"),
        grad_clip: float = typer.Option(None, "--grad-clip", help="Gradient norm clip (0 = off). [default: 3.0]"),
        seed: int = typer.Option(None, "--seed", help="Random seed. [default: 2333]"),
        dim: int = typer.Option(None, "--dim", help="Model width. [default: 128]"),
        encoder_depth: int = typer.Option(None, "--encoder-depth", help="Agent / scene encoder blocks (4)."),
        drop_path: float = typer.Option(None, "--drop-path", help="Stochastic depth of the last block. [default: 0.2]"),
        scale_drop_path: bool = typer.Option(
            None, "--scale-drop-path/--fixed-drop-path",
            help="Scale drop path by the run's steps / the published run's 125k steps. [default: fixed]"),
        best_by: str = typer.Option(
            None, "--best-by", help="Validation metric best.ckpt follows: minFDE6, brier-minFDE6 (AV2's ranking), "
            "minFDE1, minADE6, MR6. [default: minFDE6]"),
        cls_target: str = typer.Option(
            None, "--cls-target", help="Mode scores' target: best-mode (published) or soft-fde (softmax of -FDE / "
            "cls_temperature). [default: best-mode]"),
        accelerator: str = typer.Option(None, "--accelerator", help="auto | cpu | gpu. [default: auto]"),
        devices: str = typer.Option(None, "--devices", help="auto, a count (2) or ids (0,1). [default: auto]"),
        num_nodes: int = typer.Option(None, "--num-nodes", help="Machines (DDP through torchrun). [default: 1]"),
        strategy: str = typer.Option(None, "--strategy", help="Lightning strategy; auto = ddp for >1 process."),
        precision: str = typer.Option(None, "--precision", help="32-true | bf16-mixed | 16-mixed. [default: 32-true]"),
        num_workers: int = typer.Option(None, "--num-workers", "-j", help="DataLoader workers (-1 = auto)."),
        threads: int = typer.Option(None, "--threads", help="torch CPU threads per process (0 = default)."),
        limit_train_batches: str = typer.Option(None, "--limit-train-batches", help="Batches (int) or fraction."),
        limit_val_batches: str = typer.Option(None, "--limit-val-batches", help="Batches (int) or fraction."),
        no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar (one line per epoch only)."),
        set_: list[str] = typer.Option(None, "--set", help="Any other option as KEY=VALUE (see config.toml)."),
    ) -> None:
        from emp_model.config import resolve_config
        from emp_model.training import fit

        quiet_lightning()
        explicit = {
            "dataset": dataset, "val": val, "decoder": decoder, "out": out, "epochs": epochs,
            "batch_size": batch_size, "bucket_by_size": bucket_by_size, "lr": lr, "weight_decay": weight_decay,
            "warmup_epochs": warmup_epochs, "min_lr": min_lr, "schedule": schedule, "warmup_fraction": warmup_fraction,
            "max_steps": max_steps, "drop_path": drop_path, "scale_drop_path": scale_drop_path, "best_by": best_by,
            "cls_target": cls_target,
            "grad_clip": grad_clip, "seed": seed, "dim": dim, "encoder_depth": encoder_depth,
            "accelerator": accelerator, "devices": devices, "num_nodes": num_nodes, "strategy": strategy,
            "precision": precision, "num_workers": num_workers, "threads": threads,
            "limit_train_batches": limit_train_batches, "limit_val_batches": limit_val_batches,
            "progress": False if no_progress else None,
        }
        # named options win over --set; unset ones (None) leave the config file's or default value
        options = {**parse_set(set_), **{k: v for k, v in explicit.items() if v is not None}}
        cfg = resolve_config(options, config, resume=resume)
        if cfg.init_from:
            raise ConfigError("init_from is set: use `emp finetune --from CHECKPOINT` to start from trained weights")
        fit(cfg, resume=resume, overwrite=overwrite, console=console)
