"""What a training run writes besides checkpoints: metrics.csv per epoch, steps.csv per step, the
per-rank sample log, throughput in the progress bar and a one-line summary per epoch.

Only global rank 0 writes the shared files. A resumed run first drops the rows of the epochs it will
redo (`truncate_from_epoch`), so a run killed after writing a row but before its checkpoint has no
duplicate rows.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
from lightning.pytorch.callbacks import Checkpoint, RichProgressBar
from rich.console import Console

METRICS_CSV = "metrics.csv"
STEPS_CSV = "steps.csv"
SAMPLES_DIR = "samples"
STEP_FIELDS = ["epoch", "global_step", "loss", "reg_loss", "cls_loss", "others_reg_loss", "lr", "scenarios",
               "seconds", "cpu_seconds"]
# wall and CPU time of the step (CPU time of this process, all threads: less sensitive to a busy machine)
TIMING_FIELDS = ("seconds", "cpu_seconds", "train_seconds", "scenarios_per_s")  # differ between identical runs


def truncate_from_epoch(path: Path, epoch: int) -> None:
    """Drop the rows of `path` (a CSV with an 'epoch' column) whose epoch is >= `epoch`."""
    if not path.exists():
        return
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
        fields = list(rows[0].keys()) if rows else None
    if fields is None:
        return
    keep = [r for r in rows if int(r["epoch"]) < epoch]
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(keep)
    tmp.replace(path)


def read_csv(path: Path) -> list[dict[str, str]]:
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))


def _fmt(v: Any) -> str:
    return repr(float(v)) if isinstance(v, float) else str(v)


class RunLog(pl.Callback):
    """Writes RUN_DIR/metrics.csv, RUN_DIR/steps.csv and (optionally) RUN_DIR/samples/rank<R>.csv, shows
    the throughput (scenarios/s over all ranks) in the progress bar and prints one line per epoch."""

    def __init__(self, run_dir: Path, *, log_samples: bool = False, epochs: int = 0, console: Console | None = None):
        self.run_dir = Path(run_dir)
        self.log_samples = log_samples
        self.epochs = epochs
        self.console = console
        self._t0 = 0.0
        self._scenes = 0
        self._steps: list[dict[str, str]] = []
        self._samples: list[str] = []
        self._metric_fields: list[str] | None = None
        self._lr = self._epoch_lr = float("nan")
        self._t_last = self._cpu_last = 0.0

    # --- throughput -------------------------------------------------------------------------------------
    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._t0 = self._t_last = time.perf_counter()
        self._cpu_last = time.process_time()
        self._scenes = 0
        # the lr this epoch starts with (Lightning steps an epoch scheduler right after the last batch)
        self._epoch_lr = self._lr = float(trainer.optimizers[0].param_groups[0]["lr"])

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        # the lr this step trains with (a per-step schedule changes it after every optimiser step)
        self._lr = float(trainer.optimizers[0].param_groups[0]["lr"])

    def on_train_batch_end(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        b = int(batch["x"].shape[0])
        self._scenes += b
        world = trainer.world_size
        now = time.perf_counter()
        seconds, self._t_last = now - self._t_last, now  # the whole step: data, forward, backward, update
        cpu = time.process_time()
        cpu_seconds, self._cpu_last = cpu - self._cpu_last, cpu
        rate = self._scenes * world / max(now - self._t0, 1e-9)
        pl_module.log("scen/s", rate, prog_bar=True, logger=False, on_step=True, on_epoch=False, batch_size=b)
        losses = {k: outputs[k].detach() for k in ("loss", "reg_loss", "cls_loss", "others_reg_loss")}
        if world > 1:  # the mean over ranks: what the global batch's loss would be, up to per-rank means
            losses = {k: trainer.strategy.reduce(v, reduce_op="mean") for k, v in losses.items()}
        if trainer.is_global_zero:
            row = {k: repr(float(v)) for k, v in losses.items()}
            row.update(
                epoch=str(trainer.current_epoch),
                global_step=str(trainer.global_step),
                lr=repr(self._lr),
                scenarios=str(b * world),
                seconds=f"{seconds:.6f}",
                cpu_seconds=f"{cpu_seconds:.6f}",
            )
            self._steps.append(row)
        if self.log_samples:
            idx = " ".join(str(int(i)) for i in batch["index"].tolist())
            self._samples.append(f"{trainer.current_epoch},{trainer.global_step},{idx}\n")

    # --- epoch end --------------------------------------------------------------------------------------
    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        seconds = time.perf_counter() - self._t0
        pl_module.finish_train_epoch()
        if self.log_samples:
            d = self.run_dir / SAMPLES_DIR
            d.mkdir(parents=True, exist_ok=True)
            path = d / f"rank{trainer.global_rank}.csv"
            new = not path.exists()
            with path.open("a") as f:
                if new:
                    f.write("epoch,global_step,indices\n")
                f.writelines(self._samples)
            self._samples = []
        if not trainer.is_global_zero:
            return
        self._flush_steps()
        row: dict[str, Any] = {
            "epoch": trainer.current_epoch,
            "global_step": trainer.global_step,
            "lr": self._epoch_lr,
            **pl_module.train_epoch,
            "train_seconds": seconds,
            "scenarios_per_s": pl_module.train_epoch.get("train_scenarios", 0.0) / max(seconds, 1e-9),
        }
        if pl_module.val_epoch_index == trainer.current_epoch:
            row.update(pl_module.val_epoch)
        self._write_metrics(row)
        self._summary(trainer, row)

    def _flush_steps(self) -> None:
        path = self.run_dir / STEPS_CSV
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=STEP_FIELDS)
            if new:
                w.writeheader()
            w.writerows(self._steps)
        self._steps = []

    def _write_metrics(self, row: dict[str, Any]) -> None:
        path = self.run_dir / METRICS_CSV
        if self._metric_fields is None and path.exists():
            with path.open(newline="") as f:
                self._metric_fields = next(csv.reader(f), None)
        fields = self._metric_fields or list(row)
        if set(row) - set(fields):  # new columns (e.g. validation appears later): rewrite with the union
            old = read_csv(path) if path.exists() else []
            fields = fields + [k for k in row if k not in fields]
            with path.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=fields)
                w.writeheader()
                w.writerows(old)
        self._metric_fields = fields
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, restval="")
            if new:
                w.writeheader()
            w.writerow({k: _fmt(v) for k, v in row.items()})

    def _summary(self, trainer: pl.Trainer, row: dict[str, Any]) -> None:
        parts = [f"epoch {row['epoch'] + 1}/{self.epochs or trainer.max_epochs}"]
        if "train_loss" in row:
            parts.append(f"loss {row['train_loss']:.4f}")
        for key, label in (
            ("val_minFDE6", "val minFDE6"),
            ("val_minFDE1", "minFDE1"),
            ("val_MR6", "MR6"),
            ("val_brier-minFDE6", "brier6"),
            ("val_minADE6", "minADE6"),
        ):
            if key in row and row[key] == row[key]:
                parts.append(f"{label} {row[key]:.3f}")
        parts += [f"lr {row['lr']:.2e}", f"{row['scenarios_per_s']:.1f} scen/s", f"{row['train_seconds']:.1f} s"]
        # through the live progress bar's console when there is one, so the line does not break the bar
        console = getattr(trainer.progress_bar_callback, "_console", None) or self.console or Console()
        console.print(" | ".join(parts), highlight=False, soft_wrap=True)


class LastCheckpoint(Checkpoint):
    """Writes checkpoints/last.ckpt at the end of every training epoch (after validation and the epoch's
    metrics), atomically: what --resume continues from, also after a SIGKILL.

    Lightning's own save_last only saves when a top-k checkpoint was saved in the same step, and once
    more when training ends; this callback saves every epoch, and only at epoch ends, so a resumed run
    always restarts at an epoch boundary. Being a `Checkpoint`, Lightning runs it after the module's
    on_train_epoch_end."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        trainer.save_checkpoint(self.path, weights_only=False)  # every rank calls it; rank 0 writes


class EpochProgressBar(RichProgressBar):
    """Lightning's rich bar (step loss and scenarios/s in its metrics), epochs counted from 1 as in the
    one-line summaries ("epoch 3/60") instead of Lightning's 0-based "Epoch 2/59"."""

    def _get_train_description(self, current_epoch: int) -> str:
        total = self.trainer.max_epochs
        return f"epoch {current_epoch + 1}/{total}" if total and total > 0 else f"epoch {current_epoch + 1}"
