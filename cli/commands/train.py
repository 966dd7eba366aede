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
    "2333. Every option also comes from a TOML file (--config); options on the command line win.\n\n"
    "RUN_DIR gets config.toml (the resolved options), lineage.json (the datasets' content hashes), "
    "checkpoints/last.ckpt (every epoch) and checkpoints/best.ckpt (best val minFDE6), metrics.csv (per "
    "epoch) and steps.csv (per step). --resume continues an interrupted run to the result an "
    "uninterrupted one gives.\n\n"
    "Examples:\n\n"
    "    emp train --dataset fleet-train --val fleet-val --decoder mlp --out runs/emp-m\n\n"
    "    emp train --dataset fleet-train --out runs/emp-m --config train.toml --epochs 5 --batch-size 32\n\n"
    "    emp train --out runs/emp-m --resume\n\n"
    "    emp train --dataset av2-train --val av2-val --decoder detr --out runs/emp-d --accelerator gpu "
    "--devices 4 --precision bf16-mixed\n\n"
    "    torchrun --nnodes 2 --nproc-per-node 4 ... $(which emp) train --devices 4 --num-nodes 2 ..."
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
        weight_decay: float = typer.Option(None, "--weight-decay", help="AdamW weight decay. [default: 1e-4]"),
        warmup_epochs: int = typer.Option(None, "--warmup-epochs", help="Linear warm-up epochs. [default: 10]"),
        grad_clip: float = typer.Option(None, "--grad-clip", help="Gradient norm clip (0 = off). [default: 3.0]"),
        seed: int = typer.Option(None, "--seed", help="Random seed. [default: 2333]"),
        dim: int = typer.Option(None, "--dim", help="Model width. [default: 128]"),
        encoder_depth: int = typer.Option(None, "--encoder-depth", help="Agent / scene encoder blocks (4)."),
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
        from emp_model.training import fit, resolve_config

        quiet_lightning()
        explicit = {
            "dataset": dataset, "val": val, "decoder": decoder, "out": out, "epochs": epochs,
            "batch_size": batch_size, "bucket_by_size": bucket_by_size, "lr": lr, "weight_decay": weight_decay,
            "warmup_epochs": warmup_epochs,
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
