"""`emp finetune`: continue training a checkpoint on another dataset (pre-train on AV2, tune on a fleet)."""

from __future__ import annotations

import typer

from emp_cli.commands.train import parse_set, quiet_lightning
from emp_cli.console import console

HELP = (
    "Fine-tune an EMP checkpoint on another normalized store. The architecture comes from the checkpoint; "
    "the dataset must have the checkpoint's rate (hz) and history length (clear error otherwise). A "
    "different future horizon re-initialises the output heads' last layers (and says so). --freeze "
    "encoders trains only the heads (dense predictor and decoder). Defaults: lr 1e-4, 10 epochs, the "
    "per-step schedule (warm-up over 10 % of the steps, cosine to min_lr at the last step), the "
    "checkpoint's drop path; every `emp train` option is accepted through --set or --config.\n\n"
    "RUN_DIR has the layout of `emp train` (config.toml, lineage.json with the base checkpoint, "
    "checkpoints/, metrics.csv); --resume continues it.\n\n"
    "Examples:\n\n"
    "    emp finetune --from runs/av2-emp-m/checkpoints/best.ckpt --dataset fleet-train --val fleet-val "
    "--out runs/fleet-ft\n\n"
    "    emp finetune --from base.ckpt --dataset fleet-train --freeze encoders --lr 3e-4 --epochs 5 "
    "--out runs/fleet-heads"
)


def register(app: typer.Typer) -> None:
    @app.command("finetune", help=HELP)
    def finetune(
        from_: str = typer.Option(None, "--from", help="Checkpoint to start from (best.ckpt / last.ckpt)."),
        dataset: str = typer.Option(None, "--dataset", "-d", help="Normalized training store: path or name."),
        val: str = typer.Option(None, "--val", help="Normalized validation store."),
        out: str = typer.Option(None, "--out", "-o", help="Run directory (created)."),
        freeze: str = typer.Option(None, "--freeze", help="'encoders': train only the heads."),
        config: str = typer.Option(None, "--config", "-c", help="TOML file of options (keys as in config.toml)."),
        resume: bool = typer.Option(False, "--resume", help="Continue the fine-tuning run in --out."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Delete a previous run in --out and start over."),
        lr: float = typer.Option(None, "--lr", help="Peak learning rate. [default: 1e-4]"),
        epochs: int = typer.Option(None, "--epochs", help="Epochs. [default: 10]"),
        warmup_epochs: int = typer.Option(None, "--warmup-epochs", help="Warm-up epochs (--schedule epoch). [1]"),
        schedule: str = typer.Option(None, "--schedule", help="step (per optimiser step) or epoch (published). [step]"),
        warmup_fraction: float = typer.Option(None, "--warmup-fraction", help="Warm-up share of the steps. [0.1]"),
        max_steps: int = typer.Option(None, "--max-steps", help="Stop after this many optimiser steps (-1 = none)."),
        limit_train_batches: str = typer.Option(None, "--limit-train-batches", help="Batches (int) or fraction."),
        drop_path: float = typer.Option(None, "--drop-path", help="Drop path. [default: the checkpoint's]"),
        best_by: str = typer.Option(None, "--best-by", help="minFDE6 | brier-minFDE6 | minFDE1 | ... [minFDE6]"),
        batch_size: int = typer.Option(None, "--batch-size", "-b", help="Scenarios per step per process (96)."),
        seed: int = typer.Option(None, "--seed", help="Random seed. [default: 2333]"),
        accelerator: str = typer.Option(None, "--accelerator", help="auto | cpu | gpu."),
        devices: str = typer.Option(None, "--devices", help="auto, a count (2) or ids (0,1)."),
        precision: str = typer.Option(None, "--precision", help="32-true | bf16-mixed | 16-mixed."),
        num_workers: int = typer.Option(None, "--num-workers", "-j", help="DataLoader workers (-1 = auto)."),
        threads: int = typer.Option(None, "--threads", help="torch CPU threads per process (0 = default)."),
        no_progress: bool = typer.Option(False, "--no-progress", help="No progress bar."),
        set_: list[str] = typer.Option(None, "--set", help="Any other option as KEY=VALUE, repeatable."),
    ) -> None:
        from emp_model.finetuning import finetune_config
        from emp_model.training import finetune as run_finetune

        quiet_lightning()
        explicit = {
            "init_from": from_, "dataset": dataset, "val": val, "out": out, "freeze": freeze, "lr": lr,
            "epochs": epochs, "warmup_epochs": warmup_epochs, "schedule": schedule, "warmup_fraction": warmup_fraction,
            "max_steps": max_steps, "limit_train_batches": limit_train_batches, "drop_path": drop_path,
            "best_by": best_by, "batch_size": batch_size, "seed": seed,
            "accelerator": accelerator, "devices": devices, "precision": precision, "num_workers": num_workers,
            "threads": threads, "progress": False if no_progress else None,
        }
        options = {**parse_set(set_), **{k: v for k, v in explicit.items() if v is not None}}
        cfg = finetune_config(options, config, resume=resume)
        run_finetune(cfg, resume=resume, overwrite=overwrite, console=console)
