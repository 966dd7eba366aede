"""`emp export`: a checkpoint as ONNX with dynamic batch, agent and lane counts, checked with onnxruntime."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from emp_cli.console import console
from emp_data.errors import ConfigError, EmpError

CHECK_TOLERANCE = 1e-4


def _samples(model, dataset: str | None, hz: float | None) -> tuple[dict, list[dict]]:
    """(trace sample, check batches): real scenes when --dataset is given, else random valid batches.
    The check batches differ from the sample in batch size and agent / lane counts."""
    from emp_model.testing import random_batch

    h, f = model.cfg.history_steps, model.cfg.future_steps
    if dataset is None:
        sample = random_batch(2, 5, 8, h, f, seed=0, with_y=False)
        return sample, [sample, random_batch(3, 9, 4, h, f, seed=1, with_y=False), random_batch(1, 1, 1, h, f, seed=2)]
    from emp_data.store import open_store
    from emp_model.dataset import collate
    from emp_model.evaluate import check_compatible, model_dataset

    store = open_store(dataset)
    check_compatible({"hz": hz, "history_steps": h, "future_steps": f}, store.attrs, dataset)
    ds = model_dataset(store, model)
    n = len(ds)
    if n == 0:
        raise ConfigError(f"{dataset}: the store has no scenes to trace the export with")
    sample = collate(ds.__getitems__(list(range(min(2, n)))))
    checks = [sample, collate(ds.__getitems__(list(range(min(2, n), min(5, n))) or [0]))]
    return sample, checks


def register(app: typer.Typer) -> None:
    @app.command("export")
    def export(
        checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help="Checkpoint from emp train / finetune."),
        out: Path = typer.Option(..., "--out", "-o", help="Output .onnx file."),
        dataset: str = typer.Option(
            None, "--dataset", "-d", help="Trace and check on these scenes (normalized store) instead of random ones."
        ),
        opset: int = typer.Option(17, "--opset", help="ONNX opset version."),
        check: bool = typer.Option(True, "--check/--no-check", help="Compare onnxruntime with PyTorch after export."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
    ) -> None:
        """Export a checkpoint to ONNX with dynamic batch, agent and lane counts.

        Inputs (by name, the batch contract's tensors): x, x_velocity_diff, x_padding_mask, x_attr,
        x_centers, x_angles, lane_positions, lane_centers, lane_angles, lane_padding_mask. Outputs:
        y_hat [B,K,F,2], pi [B,K] (logits), y_hat_others [B,N-1,F,2]. Padded agents and lanes are
        handled inside the graph (no NaN). With --check (default) onnxruntime is compared with PyTorch
        on batches of other sizes than the trace sample; a difference above 1e-4 is an error.

        Example: emp export --checkpoint runs/emp-m/checkpoints/best.ckpt --out emp-m.onnx --dataset av2-val
        """
        from emp_data.paths import check_output_paths
        from emp_model.checkpoint import load_model
        from emp_model.export import export_onnx, max_differences

        check_output_paths([checkpoint], out)  # --overwrite must never replace the checkpoint itself
        if out.exists() and not overwrite:
            raise ConfigError(f"{out}: already exists (pass --overwrite to replace it)")
        model, config, meta = load_model(checkpoint, map_location="cpu")
        sample, checks = _samples(model, dataset, meta.get("hz"))
        t0 = time.perf_counter()
        export_onnx(
            model, out, sample, opset=opset,
            meta={"hz": meta.get("hz"), "checkpoint": str(checkpoint), "epoch": meta.get("epoch")},
        )
        seconds = time.perf_counter() - t0
        size_mb = out.stat().st_size / 1e6
        console.print(
            f"[green]wrote[/] {out} ({size_mb:.1f} MB, opset {opset}) in {seconds:.1f} s: dynamic batch / agents / "
            f"lanes; H={config.history_steps}, F={config.future_steps}, K={config.num_modes}", highlight=False,
        )
        if check:
            diffs = max_differences(model, out, checks)
            shapes = ", ".join(f"{b['x'].shape[0]}x{b['x'].shape[1]}x{b['lane_positions'].shape[1]}" for b in checks)
            text = ", ".join(f"{k} {v:.2g}" for k, v in diffs.items())
            worst = max(diffs.values())
            if not worst <= CHECK_TOLERANCE:
                raise EmpError(f"{out}: onnxruntime differs from PyTorch by {worst:.3g} (> {CHECK_TOLERANCE}): {text}")
            console.print(f"checked with onnxruntime on batches (B x agents x lanes) {shapes}: max |diff| {text}",
                          highlight=False)
