"""`emp eval`: a checkpoint and the constant-velocity baseline on the same scenarios, table or JSON."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from emp_cli.console import console, err_console, progress, rate_text
from emp_data.errors import InputError

JSON_SCHEMA = "emp-eval/1"
DECODER_LABELS = {"mlp": "EMP-M", "detr": "EMP-D"}
COMMON_HELP = {
    "checkpoint": "Checkpoint from `emp train` / `emp finetune` (last.ckpt, best.ckpt).",
    "dataset": "Normalized store: a path or a name registered with `emp datasets add`.",
    "batch_size": "Scenarios per forward pass.",
    "workers": "DataLoader worker processes reading the store (0 = in this process).",
    "device": "auto (CUDA when available), cpu, cuda or cuda:N.",
    "threads": "torch CPU threads (0 = torch's default, all cores); 1 on a machine other jobs share.",
    "bf16": "Run the model under bf16 autocast (~1.4x faster on CPUs with AMX/AVX-512 bf16; metrics "
            "within 1 % of fp32, docs/model.md).",
}


def set_threads(threads: int) -> None:
    """torch's CPU threads for this process (0 leaves torch's default)."""
    if threads > 0:
        import torch

        torch.set_num_threads(threads)


def model_label(meta_or_config: dict[str, Any]) -> str:
    return DECODER_LABELS.get(str(meta_or_config.get("decoder")), "EMP")


def load_for_dataset(checkpoint: Path, dataset: str, device: str, bf16: bool = False):
    """(model, config, meta, store, EMPDataset, torch device): the checkpoint checked against the store;
    `bf16` switches the model's forward to bf16 autocast (outputs stay fp32)."""
    import dataclasses

    from emp_data.store import open_store
    from emp_model.checkpoint import load_model
    from emp_model.evaluate import check_compatible, model_dataset, resolve_device

    dev = resolve_device(device)
    model, config, meta = load_model(checkpoint, map_location="cpu")
    if bf16:
        config = model.cfg = dataclasses.replace(model.cfg, autocast_bf16=True)
    store = open_store(dataset)
    check_compatible(
        {**meta, "history_steps": config.history_steps, "future_steps": config.future_steps},
        store.attrs,
        str(dataset),
        str(checkpoint),
    )
    return model, config, meta, store, model_dataset(store, model), dev


def eval_document(result, *, checkpoint: Path, dataset: str, store, config, meta: dict, plots: list[Path]) -> dict:
    """The stable --json document (schema emp-eval/1, described in docs/training.md)."""
    from emp_model.evaluate import reported_names

    names = reported_names(config.num_modes)
    return {
        "schema": JSON_SCHEMA,
        "checkpoint": str(checkpoint),
        "dataset": {
            "name": str(dataset),
            "path": str(store.path),
            "content_hash": (store.attrs.get("lineage") or {}).get("content_hash", ""),
            "scenes": len(store),
        },
        "model": {
            "label": model_label({"decoder": config.decoder}),
            "decoder": config.decoder,
            "num_modes": config.num_modes,
            "hz": meta.get("hz"),
            "history_steps": config.history_steps,
            "future_steps": config.future_steps,
            "epoch": meta.get("epoch"),
            "precision": "bf16-autocast" if config.autocast_bf16 else "fp32",
        },
        "scenarios": result.scenarios,
        "skipped": dict(result.skipped),
        "ks": list(result.ks),
        "metric_names": names,
        "metrics": {
            "model": result.metrics_json(result.model, names),
            "constant_velocity": result.metrics_json(result.baseline, names),
        },
        "horizon": {
            "seconds": result.horizon_s,
            **{k: [None if not math.isfinite(v) else v for v in vals] for k, vals in result.horizon_error.items()},
        },
        "plots": [str(p) for p in plots],
    }


def _fmt(v: float | None, name: str) -> str:
    if v is None:
        return "-"
    return f"{100 * v:.1f}%" if name.startswith("MR") else f"{v:.3f}"


def render(doc: dict) -> Table:
    """The eval document as one table: per group (all, then each focal type) the model and the baseline."""
    names = doc["metric_names"]
    label = doc["model"]["label"]
    t = Table(
        title=f"{label} vs constant velocity on {doc['dataset']['name']} ({doc['scenarios']:,} scenarios)",
        title_justify="left",
        caption=_caption(doc),
        caption_justify="left",
    )
    t.add_column("focal type")
    t.add_column("scenarios", justify="right")
    t.add_column("predictor")
    for n in names:
        t.add_column(n, justify="right")
    model, base = doc["metrics"]["model"], doc["metrics"]["constant_velocity"]
    groups = [("all", doc["scenarios"], model["overall"], base["overall"])]
    for typ, row in model["by_type"].items():
        groups.append((typ, row["count"], row, base["by_type"][typ]))
    for i, (typ, count, m, b) in enumerate(groups):
        t.add_row(typ, f"{count:,}", label, *[_fmt(m.get(n), n) for n in names])
        t.add_row("", "", "const. velocity", *[_fmt(b.get(n), n) for n in names], end_section=i < len(groups) - 1)
    return t


def _caption(doc: dict) -> str:
    k = doc["ks"][1]
    m = doc["metrics"]["model"]["overall"].get(f"minFDE{k}")
    b = doc["metrics"]["constant_velocity"]["overall"].get(f"minFDE{k}")
    parts = []
    if m is not None and b:
        parts.append(f"minFDE{k}: {100 * (m - b) / b:+.1f}% vs constant velocity")
    skipped = {k_: v for k_, v in doc["skipped"].items() if v}
    if skipped:
        parts.append("left out (no complete focal future): " + ", ".join(f"{v:,} {k_}" for k_, v in skipped.items()))
    parts.append("exact scenario means; minADE = ADE of the min-FDE mode (AV2 rule); MR threshold 2 m")
    return "; ".join(parts)


def register(app: typer.Typer) -> None:
    @app.command("eval")
    def eval_(
        checkpoint: Path = typer.Option(..., "--checkpoint", "-c", help=COMMON_HELP["checkpoint"]),
        dataset: str = typer.Option(..., "--dataset", "-d", help=COMMON_HELP["dataset"]),
        as_json: bool = typer.Option(False, "--json", help="Print the stable JSON document (schema emp-eval/1)."),
        plots: Path = typer.Option(None, "--plots", help="Write PNGs here: horizon.png and scenario_*.png."),
        num_plots: int = typer.Option(8, "--num-plots", help="Scenario PNGs with --plots (the first N scenarios)."),
        batch_size: int = typer.Option(32, "--batch-size", help=COMMON_HELP["batch_size"]),
        workers: int = typer.Option(0, "--workers", help=COMMON_HELP["workers"]),
        device: str = typer.Option("auto", "--device", help=COMMON_HELP["device"]),
        bf16: bool = typer.Option(False, "--bf16", help=COMMON_HELP["bf16"]),
        threads: int = typer.Option(0, "--threads", min=0, help=COMMON_HELP["threads"]),
    ) -> None:
        """Evaluate a checkpoint next to the constant-velocity baseline on the same scenarios.

        Reports minADE_1, minFDE_1, minADE_6, minFDE_6, MR_6 and brier-minFDE_6 (AV2 definitions, exact
        scenario means) overall and per focal object type, as a table or, with --json, as a stable JSON
        document on stdout. --plots writes the displacement error against horizon and the first
        --num-plots scenarios (lanes, history, ground truth, the K modes with their probabilities).

        Example: emp eval --checkpoint runs/emp-m/checkpoints/best.ckpt --dataset av2-val --plots eval-plots
        """
        from emp_model.evaluate import evaluate

        set_threads(threads)
        model, config, meta, store, ds, dev = load_for_dataset(checkpoint, dataset, device, bf16)
        if store.attrs.get("future_steps") == 0:  # before the progress bar: a refusal is one line
            raise InputError(
                f"{dataset}: the store has no ground-truth future (future_steps = 0, a test split?): "
                "`emp eval` needs futures; use `emp predict` for predictions only"
            )
        hz = float(store.attrs.get("hz") or meta.get("hz") or 10.0)
        t0 = time.perf_counter()
        with progress("scenarios") as bar:
            task = bar.add_task("emp eval", total=len(ds), rate="")
            done = 0

            def on_batch(n: int) -> None:
                nonlocal done
                done += n
                bar.update(task, advance=n, rate=rate_text(done, time.perf_counter() - t0, "scenarios"))

            result = evaluate(
                model, ds, hz=hz, batch_size=batch_size, device=dev, num_workers=workers,
                keep_examples=num_plots if plots is not None else 0, on_batch=on_batch,
            )
        if result.scenarios == 0:
            raise InputError(
                f"{dataset}: no scenario has a complete focal future to evaluate "
                f"(left out: {', '.join(f'{v} {k}' for k, v in result.skipped.items())})"
            )
        written: list[Path] = []
        if plots is not None:
            from emp_model.plots import write_plots

            written = write_plots(store, result, plots, model_label({"decoder": config.decoder}))
        doc = eval_document(result, checkpoint=checkpoint, dataset=dataset, store=store, config=config, meta=meta,
                            plots=written)
        seconds = time.perf_counter() - t0
        if as_json:
            print(json.dumps(doc, indent=2))
        else:
            console.print(render(doc))
            if written:
                console.print(f"wrote {len(written)} plots to {plots}", highlight=False)
        err_console.print(f"evaluated {result.scenarios:,} scenarios in {seconds:.1f} s", highlight=False)
