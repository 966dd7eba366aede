"""Quality on an unseen real city at AV2's horizon: EMP-M and EMP-D trained on simulated roads vs CV.

Usage: python benchmarks/quality.py [--out bench-out/quality] [--minutes 8] [--train-steps 160] [--epochs 4]
                                    [--val-batches 8] [--seed 2333] [--side-by-side]
                                    [--lane-types vehicle,bike,bus] [--models emp-m,emp-d]
                                    [--anchors lane|straight|off]

Makes the demo's data at AV2's horizon (`emp demo --data-only --history 5 --future 6 --radius 150`: 5 s
history, 6 s future at 10 Hz, the published 150 m filter with the segment lane test, lanes split into
pieces of at most 30 m, the default perception noise), then trains EMP-M and EMP-D on it, one after the
other on all cores (or with --side-by-side both at once, one torch thread each), with the demo's recipe
(cli/commands/demo.py RECIPE: per-step warm-up + cosine, drop path scaled to the run, best checkpoint by
brier-minFDE6, moving average of the weights, decoding from constant velocity, anchors fitted on the
training set by coverage along the lane ahead: `--set fit_cv_anchors=true --set lane_anchors=true`,
docs/training.md *Anchors*; `--anchors straight` fits them on the straight extrapolation instead, `--anchors
off` takes them out), and the same step budget. Both are evaluated on the held-out real city (braunschweig),
which no training scene comes from. Prints minFDE6, MR6, minFDE1 and brier-minFDE6 of both next to
constant velocity and next to the anchors alone (benchmarks/anchors_alone.py: what the six anchors give
with nothing learned), their ratios to constant velocity and the targets of issue 16
(EMP-M <= 0.70x / 0.60x / 1.0x CV in minFDE6 / MR6 / minFDE1; EMP-D <= EMP-M in minFDE6), each phase's
wall and CPU time, the CPU and the load average.

Why one after the other by default: a training run at this horizon and filter holds 10.9 GB (EMP-M) and
16.7 GB (EMP-D) at its peak (batches of 32 scenes with up to ~500 lane tokens each), more than a 24 GB
machine has for both. --side-by-side keeps both cores busy with one thread each where memory allows.
Why 160 steps: measured on this 2-core AMD EPYC (AVX2) with nothing beside it, data, both models and the
evaluations took 51.9 minutes (EMP-M 24.3, EMP-D 23.4), within the 60-minute budget; 200 steps would be
about 64 (docs/training.md, *Quality at AV2's horizon*). Both models were best after their first epoch in
that run: what the steps add on top of the anchors is the scores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from emp_cli.commands.demo import RECIPE  # noqa: E402  (EMP-D trains like the demo's EMP-M)

TARGETS = {"minFDE6": 0.70, "MR6": 0.60, "minFDE1": 1.0}
# the demo's RECIPE fits anchors for the modes on the training set (docs/training.md, *Anchors*)
ANCHORS = ["--set", "fit_cv_anchors=true"]
LANE_ANCHORS = ["--set", "lane_anchors=true"]  # ... along the lane ahead (emp_model/lane_paths.py)
MODELS = {"emp-m": "mlp", "emp-d": "detr"}


def emp_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "emp_cli.app", *args]


def without(recipe: list[str], option: list[str]) -> list[str]:
    """The recipe with `option` (e.g. `--set fit_cv_anchors=true`) taken out."""
    out = list(recipe)
    for i in range(len(out) - 1):
        if out[i:i + 2] == option:
            return out[:i] + out[i + 2:]
    raise SystemExit(f"the demo's RECIPE no longer has {' '.join(option)}: --anchors has nothing to take out")


def one_thread(recipe: list[str]) -> list[str]:
    """The demo's recipe with its `--threads` (all cores) set to 1."""
    out = list(recipe)
    i = out.index("--threads")
    out[i + 1] = "1"
    return out


def run_logged(commands: dict[str, list[str]], logs: Path, env: dict, side_by_side: bool) -> dict[str, float]:
    """Run the commands one after another, or all at once with `side_by_side`, each one's stdout to
    `<name>.log` and its stderr to `<name>.err`; stop the others at the first failure and name its logs.
    Returns the wall seconds from the start to each command's end."""
    if not side_by_side:
        seconds, started = {}, time.perf_counter()
        for name, cmd in commands.items():
            run_logged({name: cmd}, logs, env, side_by_side=True)
            seconds[name] = time.perf_counter() - started
        return seconds
    logs.mkdir(parents=True, exist_ok=True)
    started, procs = time.perf_counter(), {}
    for name, cmd in commands.items():
        print("$ emp " + " ".join(cmd[3:]) + f"  > {logs / name}.log", flush=True)
        with open(logs / f"{name}.log", "w") as stdout, open(logs / f"{name}.err", "w") as stderr:
            procs[name] = subprocess.Popen(cmd, env=env, stdout=stdout, stderr=stderr)
    seconds = {}
    for name, proc in procs.items():
        if proc.wait() != 0:
            for other in procs.values():
                other.kill()
            raise SystemExit(f"{name} failed (exit {proc.returncode}): see {logs / name}.log and .err")
        seconds[name] = time.perf_counter() - started
    return seconds


def cpu_seconds(run_dir: Path) -> float:
    """Training CPU seconds, summed from the run's per-step log."""
    lines = (run_dir / "steps.csv").read_text().splitlines()
    col = lines[0].split(",").index("cpu_seconds")
    return sum(float(line.split(",")[col]) for line in lines[1:])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="bench-out/quality")
    ap.add_argument("--minutes", type=float, default=8.0, help="simulated minutes (emp demo --minutes)")
    ap.add_argument("--train-steps", type=int, default=160, help="optimizer steps of each model (batch 32)")
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--val-batches", type=int, default=8, help="validation batches per epoch")
    ap.add_argument("--seed", type=int, default=2333, help="training seed of both models")
    ap.add_argument("--lane-types", default=None,
                    help="keep only these lane types (emp demo --lane-types), e.g. vehicle,bike,bus: AV2's maps "
                         "hold no sidewalks; default: every type")
    ap.add_argument("--models", default=",".join(MODELS), help="which of emp-m,emp-d to train and evaluate")
    ap.add_argument("--anchors", choices=("lane", "straight", "off"), default="lane",
                    help="lane: the demo's recipe, anchors along the lane ahead fitted on the training set "
                         "(fit_cv_anchors, lane_anchors, docs/training.md), and a row for the anchors alone; straight: "
                         "anchors on the straight extrapolation; off: every mode decodes from the same extrapolation")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="one more training option for both models, on top of the recipe (repeatable; e.g. "
                         "--set start_at_anchors=true)")
    ap.add_argument("--side-by-side", action="store_true",
                    help="train and evaluate both models at once, one torch thread each (about 11 + 17 GB)")
    args = ap.parse_args()
    models = {m: MODELS[m] for m in args.models.split(",") if m}
    if not models or set(models) - set(MODELS):
        ap.error(f"--models: choose from {', '.join(MODELS)}")
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    out = Path(args.out).absolute()
    env = {**os.environ, "EMP_HOME": str(out / "emp_home")}
    t0, load_before = time.perf_counter(), os.getloadavg()
    print("$ emp demo --data-only ...", flush=True)
    subprocess.run(emp_cmd("demo", "--out", str(out), "--minutes", f"{args.minutes:g}", "--history", "5",
                           "--future", "6", "--radius", "150", "--data-only", "--overwrite",
                           *(["--lane-types", args.lane_types] if args.lane_types else [])), check=True, env=env)
    data_s = time.perf_counter() - t0
    info = json.loads(subprocess.run(emp_cmd("datasets", "info", "demo-train", "--json"), check=True, text=True,
                                     capture_output=True, env=env).stdout)
    scenarios = int(info["counts"]["scenes"])
    batches = max(1, min(args.train_steps // max(args.epochs, 1), scenarios // 32))
    print(f"{scenarios:,} training scenarios; each model: {args.epochs} epochs x {batches} steps of 32", flush=True)
    recipe = one_thread(RECIPE) if args.side_by_side else list(RECIPE)
    if args.anchors != "lane":
        recipe = without(recipe, LANE_ANCHORS)
    if args.anchors == "off":
        recipe = without(recipe, ANCHORS)
    recipe += [a for kv in args.extra for a in ("--set", kv)]
    threads = "1" if args.side_by_side else str(os.cpu_count() or 1)
    trains = {name: emp_cmd("train", "--dataset", "demo-train", "--val", "demo-val", "--decoder", decoder,
                            "--out", str(out / "runs" / name), "--epochs", str(args.epochs), "--seed", str(args.seed),
                            "--limit-train-batches", str(batches), "--limit-val-batches", str(args.val_batches),
                            *recipe, "--overwrite", "--no-progress")
              for name, decoder in models.items()}
    t1 = time.perf_counter()
    train_s = run_logged(trains, out / "logs", env, args.side_by_side)
    t2 = time.perf_counter()
    evals = {f"eval-{name}": emp_cmd("eval", "--checkpoint", str(out / "runs" / name / "checkpoints" / "best.ckpt"),
                                     "--dataset", "demo-test", "--threads", threads, "--json")
             for name in models}
    run_logged(evals, out / "logs", env, args.side_by_side)
    reports = {}
    for name in models:
        reports[name] = json.loads((out / "logs" / f"eval-{name}.log").read_text())
        (out / f"eval_test_{name}.json").write_text(json.dumps(reports[name], indent=1))
    alone = None  # what the anchors give without training: one training set, so the same scales for both models
    if args.anchors != "off":
        first_run = out / "runs" / next(iter(models)) / "checkpoints" / "best.ckpt"
        alone = json.loads(subprocess.run(
            [sys.executable, str(Path(__file__).with_name("anchors_alone.py")), "--checkpoint", str(first_run),
             "--dataset", "demo-test", "--threads", threads], check=True, text=True, capture_output=True,
            env=env).stdout)
        (out / "anchors_alone.json").write_text(json.dumps(alone, indent=1))
    eval_s = time.perf_counter() - t2  # the evaluations, and the anchors alone
    total = time.perf_counter() - t0
    first = next(iter(models))
    each = "; ".join(f"{n.upper()} ends at {train_s[n] / 60:.1f} min, {cpu_seconds(out / 'runs' / n) / 60:.1f} CPU-min"
                     for n in models)
    print(f"\nheld-out city: {reports[first]['scenarios']} scenarios; data {data_s / 60:.1f} min, training "
          f"{'side by side ' if args.side_by_side else ''}{(t2 - t1) / 60:.1f} min ({each}), evaluation "
          f"{eval_s / 60:.1f} min; total {total / 60:.1f} min (budget 60: {'met' if total <= 3600 else 'NOT met'}"
          f"{'' if len(models) == len(MODELS) else ', for ' + ' and '.join(n.upper() for n in models) + ' only'}); "
          f"lane types: {args.lane_types or 'all'}; load average {load_before[0]:.1f} before, "
          f"{os.getloadavg()[0]:.1f} after")
    cv = reports[first]["metrics"]["constant_velocity"]["overall"]
    columns = {n.upper(): reports[n]["metrics"]["model"]["overall"] for n in models}
    if alone:
        from emp_model.anchors import describe_anchors

        prior = describe_anchors(alone["scales"], alone["lateral"] or [0.0] * len(alone["scales"]),
                                 lane=args.anchors == "lane")
        print(f"anchors: {prior}, fitted on the training set; 'anchors' = these six with equal scores, nothing "
              "learned")
        columns["anchors"] = alone["anchors_alone"]
    print(f"{'metric':16s} {'const. vel.':>12s}" + "".join(f" {c:>10s} {'x CV':>6s}" for c in columns) + " target")
    for key in ("minADE6", "minFDE6", "MR6", "brier-minFDE6", "minFDE1"):
        b = cv[key]
        got = {c: m[key] for c, m in columns.items()}
        target = ""
        if key in TARGETS and "EMP-M" in got:
            target = f"EMP-M <= {TARGETS[key]:.2f}x: {'met' if got['EMP-M'] <= TARGETS[key] * b else 'NOT met'}"
        print(f"{key:16s} {b:12.3f}" + "".join(f" {v:10.3f} {v / b:6.2f}" for v in got.values()) + f" {target}")
    if set(models) == set(MODELS):
        m6, d6 = (reports[n]["metrics"]["model"]["overall"]["minFDE6"] for n in MODELS)
        print(f"EMP-D <= EMP-M in minFDE6: {'met' if d6 <= m6 else 'NOT met'} ({d6:.3f} vs {m6:.3f})")

if __name__ == "__main__":
    main()
