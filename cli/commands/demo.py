"""`emp demo`: the embedded default, end to end, with the same commands a user types.

Simulated fleets (SUMO, with the default perception noise and lanes split to AV2's scale) on generated
road networks give the training and validation data, a real city network SUMO ships gives the held-out
test city. Each split goes through `emp simulate`, `emp import
logs` and `emp shape` (window, filter and normalize in one pass), the splits side by side on as many cores
as there are; EMP-M trains on the CPU for a few minutes and `emp
eval` compares it with constant velocity on the unseen city. Every step prints the command it runs, so
the demo doubles as a tutorial. The registry is kept inside the demo folder, not the user's.
"""

from __future__ import annotations

import io
import json
import os
import shlex
import subprocess
import sys
import threading
import time
from contextlib import redirect_stdout
from dataclasses import dataclass
from pathlib import Path

import typer
from rich.rule import Rule
from rich.table import Table

from emp_cli.console import console
from emp_data.errors import EmpError

# (split, network, seed, share of --minutes, focal agents per window): training on four generated
# networks and one real city (Berlin), validation on another generated network, test on a second real
# city (Braunschweig) that no training or validation scene comes from; no other shipped city is used.
# Training takes few focal agents from many windows of more simulated traffic: scenarios of the same
# window share their whole scene, so more minutes and networks give more distinct data for the same
# number of scenarios. Validation and test keep 6 focal agents per window, as the figures before them
# (docs/demo.md). Berlin runs a quarter of --minutes: its network jams as traffic builds up, and its
# simulation time grows much faster than its minutes (8 minutes took 20 minutes on a loaded machine, 2 about one).
SPLITS = [
    ("train", "grid", 11, 1.0, 3),
    ("train", "spider", 12, 1.0, 3),
    ("train", "grid", 21, 0.5, 3),
    ("train", "spider", 22, 0.5, 3),
    ("train", "berlin", 14, 0.25, 3),
    ("val", "random", 13, 0.5, 6),
    ("test", "braunschweig", 15, 0.5, 6),
]

# Validation batches per epoch: bounds the time spent choosing the best checkpoint (256 scenarios).
VAL_BATCHES = 8

# The training recipe for a run of a few hundred steps (docs/training.md), shared with
# benchmarks/quality.py and benchmarks/finetune_table.py.
RECIPE = [
    "--batch-size", "32",
    # the learning rate warms up over the first 10 % of the steps and anneals to its minimum at the last
    "--schedule", "step", "--warmup-fraction", "0.1",
    # drop path scaled to the run's length: 0.2 is sized for the published 125k steps and keeps the mode
    # classifier from fitting in a few hundred
    "--scale-drop-path",
    # the best checkpoint by AV2's ranking metric, which also scores the mode probabilities
    "--best-by", "brier-minFDE6",
    # scenes from several road networks differ 5x in lane count: similar-size batches halve the padding
    # work
    "--bucket-by-size", "--threads", str(max(os.cpu_count() or 1, 1)),
    # a moving average of the weights with a decay growing with the step: short runs at lr 1e-3 otherwise
    # end wherever the last steps land (docs/demo.md)
    "--set", "ema_decay=0.99",
    # trajectories decoded as offsets from constant velocity: a few hundred steps go to corrections (turns,
    # braking, the spread of the modes), not to learning that vehicles keep moving (docs/model.md)
    "--set", "residual_to_cv=true",
    # each mode's score also sees its own trajectory, so the scores keep up while the modes move
    "--set", "scores_see_modes=true",
    # each mode decodes from its own anchor (a speed and a slight turn of constant velocity) fitted on the
    # training set by coverage: the modes start spread instead of all on one line (docs/training.md, *Anchors*)
    "--set", "fit_cv_anchors=true",
    # ... along the lane ahead instead of the straight extrapolation: the anchors alone then miss 0.42x as
    # often as constant velocity on the quality benchmark's test city, against 0.72x (emp_model/lane_paths.py)
    "--set", "lane_anchors=true",
]


@dataclass
class Step:
    title: str
    args: list[str]
    seconds: float = 0.0


@dataclass
class Pipeline:
    """The commands that make one split's store, run one after another in their own processes."""

    title: str
    log: Path
    commands: list[list[str]]


def _run_pipelines(pipelines: list[Pipeline], parallel: int) -> list[Step]:
    """Run the splits' pipelines `parallel` at a time: each split's simulation is one SUMO process on one
    core, so on 2 cores two splits at a time halve the data phase. Each command's output goes to its
    pipeline's log; the console shows the commands of each pipeline when it is done, and a bar. The first
    failure stops the others and names the command and its log."""
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    running: set[subprocess.Popen] = set()
    lock = threading.Lock()
    stopping = threading.Event()

    def run(pipe: Pipeline) -> list[Step]:
        pipe.log.parent.mkdir(parents=True, exist_ok=True)
        done = []
        with pipe.log.open("w") as log:
            for args in pipe.commands:
                if stopping.is_set():
                    return done
                log.write(f"$ emp {shlex.join(args)}\n")
                log.flush()
                t0 = time.perf_counter()
                with lock:  # checked again under the lock: a failure elsewhere terminates what is running
                    if stopping.is_set():
                        return done
                    proc = subprocess.Popen([sys.executable, "-m", "emp_cli.app", *args], stdout=log,
                                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
                    running.add(proc)
                code = proc.wait()
                with lock:
                    running.discard(proc)
                if code and not stopping.is_set():
                    raise EmpError(f"demo step failed: emp {shlex.join(args)} (exit {code}); its output: {pipe.log}")
                done.append(Step(f"{pipe.title}: {args[0]}", args, time.perf_counter() - t0))
        return done

    console.print(Rule(f"[bold]data: {len(pipelines)} simulated fleets, {parallel} at a time (logs: "
                       f"{pipelines[0].log.parent})"))
    steps: list[Step] = []
    columns = (TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn())
    with Progress(*columns, console=console, transient=True) as bar, ThreadPoolExecutor(parallel) as pool:
        task = bar.add_task("splits simulated, imported and shaped", total=len(pipelines))
        futures = {pool.submit(run, pipe): pipe for pipe in pipelines}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in finished:
                if future.exception() is not None:
                    stopping.set()
                    with lock:
                        for proc in running:
                            proc.terminate()
                    raise future.exception()
                pipe = futures[future]
                done = future.result()
                steps.extend(done)
                bar.console.print(Rule(f"{pipe.title} ({sum(s.seconds for s in done):.0f} s)"))
                for st in done:
                    bar.console.print(f"[dim]$ emp {shlex.join(st.args)}[/]", highlight=False)
                bar.advance(task)
    return steps


def _run(app: typer.Typer, args: list[str], capture: bool = False) -> str:
    """Run one `emp` command in this process; a failing command stops the demo with its own message."""
    import typer.main

    command = typer.main.get_command(app)
    buffer = io.StringIO()
    try:
        if capture:
            with redirect_stdout(buffer):
                command.main(args, standalone_mode=False)
        else:
            command.main(args, standalone_mode=False)
    except SystemExit as e:
        if e.code:
            raise EmpError(f"demo step failed: emp {shlex.join(args)} (exit {e.code})") from e
    return buffer.getvalue()


def register(app: typer.Typer) -> None:
    @app.command("demo")
    def demo(
        out: Path = typer.Option(Path("emp-demo"), "--out", "-o", help="Folder for everything the demo makes."),
        minutes: float = typer.Option(
            8.0, "--minutes", "-m",
            help="Simulated minutes on the first grid and spider training networks "
                 "(the other generated ones and the test city: half, Berlin: a quarter)."),
        train_steps: int = typer.Option(
            250, "--train-steps",
            help="Optimizer steps of EMP-M (batch 32). 250 fit the 10-minute budget on 2 cores; more steps still "
                 "help (355: 0.65x constant velocity in minFDE6 instead of 0.69x, docs/demo.md)."),
        epochs: int = typer.Option(5, "--epochs", help="Epochs the training steps are spread over."),
        seed: int = typer.Option(0, "--seed", help="Added to every simulation seed (other roads, other traffic)."),
        train_seed: int = typer.Option(2333, "--train-seed", help="Seed of EMP-M's training (same data)."),
        history: float = typer.Option(2.0, "--history", help="History seconds (AV2: 5)."),
        future: float = typer.Option(3.0, "--future", help="Future seconds (AV2: 6)."),
        radius: float = typer.Option(
            60.0, "--radius", help="Filter region around the focal agent, metres (the published filter: 150)."),
        lane_types: str = typer.Option(
            None, "--lane-types",
            help="Keep only these lane types in the filter, e.g. vehicle,bike,bus (AV2's: no sidewalks); "
                 "default: every type, sidewalks included (what the demo's figures were measured with)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier demo in --out."),
        data_only: bool = typer.Option(
            False, "--data-only",
            help="Stop after the stores are made and registered (demo-train, demo-val, demo-test in "
                 "--out/emp_home): train and evaluate yourself, as benchmarks/quality.py does."),
    ) -> None:
        """Run the embedded default end to end on this machine's CPU (what it costs and gives: docs/demo.md).

        Simulates fleets with SUMO (training on four generated networks and Berlin, validation on a fifth
        generated network, test on the Braunschweig city network, never seen in training), imports and
        shapes them (2 s history, 3 s future at 10 Hz by default; window, filter and normalize in one pass of
        `emp shape`), the splits side by side on the machine's cores, trains EMP-M, evaluates
        it on the held-out city next to constant velocity, writes plots, and prints where everything is.

        Example: emp demo --out emp-demo
        """
        from emp_cli.app import app as root

        out = out.absolute()
        if out.exists() and any(out.iterdir()) and not overwrite:
            raise EmpError(f"{out}: already exists and is not empty (pass --overwrite or another --out)")
        out.mkdir(parents=True, exist_ok=True)
        os.environ["EMP_HOME"] = str(out / "emp_home")  # the demo's dataset names stay in the demo folder
        force = ["--overwrite"] if overwrite else []
        started = time.perf_counter()
        steps: list[Step] = []

        def step(title: str, args: list[str], capture: bool = False) -> str:
            console.print(Rule(f"[bold]{title}"))
            console.print(f"[dim]$ emp {shlex.join(args)}[/]", highlight=False)
            t0 = time.perf_counter()
            text = _run(root, args, capture)
            steps.append(Step(title, args, time.perf_counter() - t0))
            return text

        normalized: dict[str, list[str]] = {"train": [], "val": [], "test": []}
        pipelines: list[Pipeline] = []
        for split, network, net_seed, share, focal in SPLITS:
            generated = network in {"grid", "spider", "random"}  # one network per seed: name it by its seed
            name = f"{split}-{network}{net_seed}" if generated else f"{split}-{network}"
            sim = out / "sim" / name
            stores = out / "stores"
            pipelines.append(Pipeline(f"{name}: {minutes * share:g} min on '{network}'", out / "logs" / f"{name}.log", [
                # the default perception noise (calibrated on AV2's tracks) and lanes cut into pieces of at most
                # 30 m (AV2's lane scale): docs/simulate.md, docs/transforms.md
                ["simulate", "--out", str(sim), "--network", network, "--minutes", f"{minutes * share:g}",
                 "--seed", str(net_seed + seed), "--noise", "default", "--max-lane-length", "30", *force],
                ["import", "logs", "--tracks", str(sim / "tracks.parquet"), "--mapping", str(sim / "mapping.toml"),
                 "--map", str(sim / "lanes.geojson"), "--out", str(stores / f"{name}-logs"), *force],
                # window, filter and normalize in one pass (the same arrays as the three commands in a row).
                # 3 s futures cover at most ~50 m: a 60 m region keeps what matters at a third of the lanes of
                # the published 150 m. The segment lane test (the default): with lanes split into pieces of
                # at most 30 m, every kept lane token is centred within the region plus half a piece
                # (docs/demo.md).
                ["shape", str(stores / f"{name}-logs"), "--out", str(stores / f"{name}-normalized"), "--history",
                 f"{history:g}", "--future", f"{future:g}", "--stride", "2", "--focal", "moving", "--min-motion", "5",
                 "--max-focal-per-window", str(focal), "--radius", f"{radius:g}", "--lane-radius", f"{radius:g}",
                 "--lane-test", "segments", *(["--lane-types", lane_types] if lane_types else []), *force],
            ]))
            normalized[split].append(str(stores / f"{name}-normalized"))
        steps.extend(_run_pipelines(pipelines, parallel=max(1, min(len(pipelines), os.cpu_count() or 1))))

        for split, paths in normalized.items():
            step(f"register demo-{split}", ["datasets", "add", f"demo-{split}", *paths, "--replace"])
        if data_only:
            console.print(f"datasets demo-train, demo-val, demo-test registered in {out / 'emp_home'} "
                          f"(EMP_HOME={out / 'emp_home'} emp datasets list); "
                          f"{(time.perf_counter() - started) / 60:.1f} min", highlight=False)
            return

        run_dir = out / "runs" / "emp-m"
        info = json.loads(_run(root, ["datasets", "info", "demo-train", "--json"], capture=True))
        scenarios = int(info["counts"]["scenes"])
        batches = max(1, min(train_steps // max(epochs, 1), max(scenarios // 32, 1)))
        step(f"train EMP-M on {scenarios:,} training scenarios ({epochs} epochs x {batches} steps of 32)",
             ["train", "--dataset", "demo-train", "--val", "demo-val", "--decoder", "mlp", "--out", str(run_dir),
              "--epochs", str(epochs), "--seed", str(train_seed), "--limit-val-batches", str(VAL_BATCHES),
              "--limit-train-batches", str(batches), *RECIPE,
              *(["--overwrite"] if overwrite else [])])
        ckpt = run_dir / "checkpoints" / "best.ckpt"
        report = step("evaluate on the held-out real city (braunschweig) against constant velocity",
                      ["eval", "--checkpoint", str(ckpt), "--dataset", "demo-test", "--plots", str(out / "plots"),
                       "--json"], capture=True)
        (out / "eval_test.json").write_text(report)
        _summary(out, run_dir, json.loads(report), steps, time.perf_counter() - started)


def _summary(out: Path, run_dir: Path, report: dict, steps: list[Step], seconds: float) -> None:
    console.print(Rule("[bold]done"))
    metrics = report.get("metrics", {})
    model = metrics.get("model", {}).get("overall", {})
    baseline = metrics.get("constant_velocity", {}).get("overall", {})
    t = Table(title=f"held-out city: {report.get('scenarios', '?')} scenarios never seen in training")
    t.add_column("metric")
    t.add_column("EMP-M", justify="right")
    t.add_column("constant velocity", justify="right")
    t.add_column("EMP-M vs CV", justify="right")
    for key in report.get("metric_names", []):
        m, b = model.get(key), baseline.get(key)
        if m is None or b is None:
            continue
        t.add_row(key, f"{m:.3f}", f"{b:.3f}", f"{(m - b) / b * 100:+.0f} %" if b else "")
    console.print(t)
    where = Table(show_header=False, title=f"everything is in {out}")
    where.add_column("what", style="bold")
    where.add_column("where", overflow="fold")
    where.add_row("simulated logs", str(out / "sim"))
    where.add_row("stores (logs, windows, filtered, normalized)", str(out / "stores"))
    where.add_row("datasets (registry)", f"{out / 'emp_home'}  (EMP_HOME={out / 'emp_home'} emp datasets list)")
    where.add_row("training run", str(run_dir))
    where.add_row("plots", str(out / "plots"))
    where.add_row("metrics (JSON)", str(out / "eval_test.json"))
    console.print(where)
    slowest = sorted(steps, key=lambda s: -s.seconds)[:3]
    console.print(
        f"total {seconds / 60:.1f} min; slowest steps: " + ", ".join(f"{s.title} {s.seconds:.0f} s" for s in slowest),
        highlight=False,
    )
