"""Training throughput (scenarios/s) of the full-size EMP-M and EMP-D on this CPU, batch 32.

    python benchmarks/bench_train.py                       # simulated fleet store (built once, cached)
    python benchmarks/bench_train.py --threads 2 --steps 6 --synthetic

The store: a short `emp simulate` (SUMO grid, 1 minute) -> `emp import logs` -> `emp window` (5 s + 6 s,
10 Hz) -> `emp filter` -> `emp normalize`, cached in --work; with --synthetic (or without SUMO),
AV2-sized synthetic scenes (benchmarks/synthetic.py, 60 agents, 120 lanes) normalized the same way.

Measured in this run, per decoder, with torch threads set explicitly (--threads, printed):
- `emp train`'s real Lightning loop (emp_model.training.fit: loader, loss, AdamW, clipping, logging):
  the median step time of epoch 1 of 2 (--steps batches each; epoch 0 is the warm-up), from steps.csv;
- a bare PyTorch loop over the same loader, model, loss and optimiser, median step time after as many
  warm-up steps (the baseline: the ratio is Lightning's and the run log's overhead);
Per step both wall time and this process's CPU time (all threads) are taken; the figures are medians
over the measured steps of --rounds interleaved rounds (M, D, M, D, ...), because other processes on this
machine stall single steps for seconds. The CPU-time figure is no cure for a busy machine: OpenMP
threads spin while they wait for a core, so contention inflates CPU time too; read the wall figures.
- `emp train --bucket-by-size` (size-bucketed batches, emp_model/samplers.py), same store and steps;
- the loader alone (store read + features + collate), to show how much of a step is data.
All of them with `keep_freed_memory()` (what `emp train` does on CPU by default).
The machine is shared: figures are noisy; compare the ratios within one run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def emp(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "emp_cli.app", *args], cwd=REPO, check=True, stdout=subprocess.DEVNULL)


def simulated_store(work: Path) -> Path:
    norm = work / "sim-norm"
    if norm.exists():
        return norm
    raw = work / "sim-raw"
    emp("simulate", "--out", str(raw), "--network", "grid", "--minutes", "1", "--seed", "7", "--overwrite")
    emp("import", "logs", "--tracks", str(raw / "tracks.parquet"), "--mapping", str(raw / "mapping.toml"),
        "--map", str(raw / "lanes.geojson"), "--out", str(work / "sim-store"))
    emp("window", str(work / "sim-store"), "--out", str(work / "sim-win"), "--history", "5", "--future", "6",
        "--stride", "2", "--hz", "10")
    emp("filter", str(work / "sim-win"), "--out", str(work / "sim-filt"))
    emp("normalize", str(work / "sim-filt"), "--out", str(norm))
    return norm


def synthetic_store(work: Path, n: int) -> Path:
    from benchmarks.synthetic import av2_sized_scene
    from emp_data.store import StoreWriter
    from emp_data.transforms.normalize import normalize_scene

    path = work / f"synthetic-{n}"
    if path.exists():
        return path
    scenes = []
    for i in range(n):
        s = av2_sized_scene(i)
        s.current_step, s.focal_agent = 49, 0
        scenes.append(normalize_scene(s))
    attrs = {"frame": "focal", "hz": 10.0, "history_steps": 50, "future_steps": 60, "source": "synthetic",
             "lineage": {}}
    with StoreWriter(path, attrs) as w:
        w.append(scenes)
    return path


def lightning_steps(store: Path, decoder: str, work: Path, args, bucket: bool = False) -> list[tuple[float, float]]:
    """(wall s, CPU s) of the measured steps of a real `emp train` run (epoch 1 of 2, from steps.csv)."""
    from emp_model.config import TrainConfig
    from emp_model.run_log import read_csv
    from emp_model.training import fit

    run = work / f"run-{decoder}{'-bucket' if bucket else ''}"
    cfg = TrainConfig(dataset=str(store), out=str(run), decoder=decoder, epochs=2,
                      warmup_epochs=1, batch_size=args.batch_size, limit_train_batches=args.steps,
                      accelerator="cpu", devices="1", threads=args.threads, num_workers=0, progress=False,
                      bucket_by_size=bucket)
    fit(cfg, overwrite=True)
    rows = [r for r in read_csv(run / "steps.csv") if r["epoch"] == "1"]
    return [(float(r["seconds"]), float(r["cpu_seconds"])) for r in rows]


def plain_steps(store: Path, decoder: str, args) -> tuple[list[tuple[float, float]], float, float]:
    """(wall s, CPU s) of the measured steps of a bare torch loop, mean agents and lanes per scene."""
    import torch

    from emp_model.datamodule import EMPDataModule
    from emp_model.loss import emp_loss
    from emp_model.model import EMP, EMPConfig
    from emp_model.optim import build_optimizer
    from emp_model.training_data import inspect_dataset

    info = inspect_dataset(str(store), "bench")
    torch.manual_seed(0)
    model = EMP(EMPConfig(decoder=decoder, history_steps=info.history_steps, future_steps=info.future_steps))
    model.train()
    opt = build_optimizer(model)
    # the very batches of the Lightning run: its loader, epoch 0 to warm up, epoch 1 measured
    loader = EMPDataModule(str(store), batch_size=args.batch_size).train_dataloader()
    times, agents, lanes = [], 0.0, 0.0
    for step in range(2 * args.steps):
        if step % args.steps == 0:
            loader.sampler.set_epoch(step // args.steps)
            it = iter(loader)
        t0, c0 = time.perf_counter(), time.process_time()
        batch = next(it)
        out = model(batch)
        loss = emp_loss(out, batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 3.0)
        opt.step()
        times.append((time.perf_counter() - t0, time.process_time() - c0))
        agents += float(batch["num_actors"].float().mean())
        lanes += float(batch["num_lanes"].float().mean())
    return times[args.steps :], agents / (2 * args.steps), lanes / (2 * args.steps)


def rates(steps: list[tuple[float, float]], batch: int) -> tuple[float, float]:
    """(scenarios/s wall, scenarios per CPU-second) from the median step."""
    return batch / statistics.median(w for w, _ in steps), batch / statistics.median(c for _, c in steps)


def loader_rate(store: Path, args) -> float:
    from emp_model.dataset import make_dataloader

    it = iter(make_dataloader(str(store), batch_size=args.batch_size, shuffle=True, seed=2))
    next(it)
    times = []
    for _ in range(2 * args.steps):
        t0 = time.perf_counter()
        next(it)
        times.append(time.perf_counter() - t0)
    return args.batch_size / statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "emp-bench-train")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (set explicitly)")
    ap.add_argument("--steps", type=int, default=5, help="measured steps per configuration (after as many warm-up)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds of (M, D)")
    ap.add_argument("--synthetic", action="store_true", help="AV2-sized synthetic scenes instead of a simulation")
    ap.add_argument("--fresh", action="store_true", help="rebuild the cached store")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from

    import torch

    from emp_model.cpu import keep_freed_memory

    torch.set_num_threads(args.threads)
    # what `emp train` does on CPU (keep_freed_memory = true); set here so the bare loop has it too
    print(f"keep_freed_memory: {keep_freed_memory()}")
    args.work.mkdir(parents=True, exist_ok=True)
    if args.fresh:
        for p in args.work.iterdir():
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    need = 2 * args.steps * args.batch_size
    kind = "synthetic AV2-sized"
    if args.synthetic:
        store = synthetic_store(args.work, need)
    else:
        try:
            store = simulated_store(args.work)
            kind = "simulated (SUMO grid -> import logs -> window -> filter -> normalize)"
        except (subprocess.CalledProcessError, FileNotFoundError) as err:
            print(f"simulation pipeline failed ({err}); using synthetic scenes")
            store = synthetic_store(args.work, need)
    from emp_data.store import open_store

    n = len(open_store(store))
    print(f"store: {store} ({n:,} scenarios, {kind})")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()} (set), os cpus {os.cpu_count()}, "
          f"batch {args.batch_size}, {args.steps} measured steps after {args.steps} warm-up steps")
    load = loader_rate(store, args)
    print(f"loader alone: {load:,.1f} scenarios/s")
    steps: dict[tuple[str, str], list[tuple[float, float]]] = {}
    shape = ""
    for _ in range(args.rounds):
        for decoder in ("mlp", "detr"):
            plain, agents, lanes = plain_steps(store, decoder, args)
            steps.setdefault((decoder, "plain"), []).extend(plain)
            steps.setdefault((decoder, "lightning"), []).extend(lightning_steps(store, decoder, args.work, args))
            steps.setdefault((decoder, "bucket"), []).extend(
                lightning_steps(store, decoder, args.work, args, bucket=True))
            shape = f"{agents:.0f} agents, {lanes:.0f} lanes per scene"
    print(f"\nbatches of {args.batch_size}: {shape}; medians over {args.rounds} x {args.steps} steps each")
    wall = {}
    for decoder, label in (("mlp", "EMP-M"), ("detr", "EMP-D")):
        lw, lc = rates(steps[(decoder, "lightning")], args.batch_size)
        pw, pc = rates(steps[(decoder, "plain")], args.batch_size)
        bw, bc = rates(steps[(decoder, "bucket")], args.batch_size)
        wall[label] = (lw, lc)
        print(f"{label}: emp train {lw:5.2f} scenarios/s ({lc:5.2f} per CPU-s) | bare torch loop {pw:5.2f} "
              f"scenarios/s ({pc:5.2f} per CPU-s) | emp train / bare: {lw / pw:.2f} wall, {lc / pc:.2f} CPU")
        print(f"{label}: emp train --bucket-by-size {bw:5.2f} scenarios/s ({bc:5.2f} per CPU-s): "
              f"{bw / lw:.2f}x the random batches")
    print(f"EMP-D / EMP-M: {wall['EMP-D'][0] / wall['EMP-M'][0]:.2f} wall, "
          f"{wall['EMP-D'][1] / wall['EMP-M'][1]:.2f} CPU")
    print("(shared 2-core machine: noisy; compare ratios within this run)")


if __name__ == "__main__":
    main()
