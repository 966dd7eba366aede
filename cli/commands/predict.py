"""`emp predict`: a checkpoint's predictions in the global frame, as parquet or an AV2 submission."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from emp_cli.commands.eval import COMMON_HELP, load_for_dataset, set_threads
from emp_cli.console import console, progress, rate_text
from emp_data.errors import ConfigError


def register(app: typer.Typer) -> None:
    @app.command("predict")
    def predict(
        checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help=COMMON_HELP["checkpoint"]),
        dataset: str = typer.Option(..., "--dataset", "-d", help=COMMON_HELP["dataset"]),
        out: Path = typer.Option(..., "--out", "-o", help="Output parquet file."),
        fmt: str = typer.Option(
            "parquet", "--format", help="parquet: one row per scenario and mode; av2: the AV2 challenge submission."
        ),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
        batch_size: int = typer.Option(32, "--batch-size", help=COMMON_HELP["batch_size"]),
        workers: int = typer.Option(0, "--workers", help=COMMON_HELP["workers"]),
        device: str = typer.Option("auto", "--device", help=COMMON_HELP["device"]),
        bf16: bool = typer.Option(False, "--bf16", help=COMMON_HELP["bf16"]),
        threads: int = typer.Option(0, "--threads", min=0, help=COMMON_HELP["threads"]),
    ) -> None:
        """Predict the focal agent of every scenario and write the K modes in the global frame.

        Each scene's stored origin (x, y, heading) maps the focal-frame output back to the global
        frame. --format parquet writes scenario_id, track_id, mode (0 = most probable), probability
        (softmax of the mode logits) and trajectory_x / trajectory_y (lists of F positions, m).
        --format av2 writes the Argoverse 2 challenge submission with av2's ChallengeSubmission (needs
        60 future steps at 10 Hz). Ground truth is not needed: test splits work.

        Example: emp predict --checkpoint runs/emp-m/best.ckpt --dataset av2-test --out sub.parquet --format av2
        """
        from emp_model.predict import FORMATS, check_av2, write_predictions

        if fmt not in FORMATS:
            raise ConfigError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
        from emp_data.paths import check_output_paths
        from emp_data.registry import resolve_paths

        # --overwrite must never replace the checkpoint or write into the store being predicted
        check_output_paths([checkpoint, *resolve_paths(dataset)], out)
        if out.exists() and not overwrite:
            raise ConfigError(f"{out}: already exists (pass --overwrite to replace it)")
        set_threads(threads)
        model, config, meta, store, ds, dev = load_for_dataset(checkpoint, dataset, device, bf16)
        hz = store.attrs.get("hz") or meta.get("hz")
        if fmt == "av2":
            check_av2(model, hz)  # before the progress bar: a refusal is one line
        t0 = time.perf_counter()
        with progress("scenarios") as bar:
            task = bar.add_task("emp predict", total=len(ds), rate="")
            done = 0

            def on_batch(n: int) -> None:
                nonlocal done
                done += n
                bar.update(task, advance=n, rate=rate_text(done, time.perf_counter() - t0, "scenarios"))

            n = write_predictions(
                model, ds, out, fmt=fmt, hz=hz, batch_size=batch_size, device=dev, num_workers=workers,
                on_batch=on_batch,
            )
        seconds = time.perf_counter() - t0
        console.print(
            f"[green]wrote[/] {out}: {n:,} scenarios x {config.num_modes} modes ({fmt}) in {seconds:.1f} s",
            highlight=False,
        )
