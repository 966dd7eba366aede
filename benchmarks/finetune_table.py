"""Does fine-tuning on a small custom set pay off? Zero-shot, from scratch and fine-tuned, on the test city.

Usage: python benchmarks/finetune_table.py --checkpoint emp-demo/runs/emp-m/checkpoints/best.ckpt
           [--out bench-out/finetune] [--minutes 10] [--sizes 0.05,0.2] [--steps 150] [--lr 3e-4]

The checkpoint is one trained on simulated roads only (`emp demo`'s EMP-M: generated networks and
Berlin). The custom set is a fresh SUMO simulation of the Braunschweig city network, shaped exactly as
the demo's test split (2 s history, 3 s future, 60 m, segment lane test). It is split by time with no
overlap: the recording up to the time that holds the first `size` share of its observations is the small
training set, the recording after the time that leaves the last 75 % of them is the test part (the same for
every size; at least a window's length apart). For each size three predictors are
evaluated on the test part next to constant velocity:

- zero-shot: the checkpoint as it is;
- scratch: EMP-M trained from random weights on the small set, the demo's recipe, `--steps` steps;
- fine-tuned: `emp finetune --from CHECKPOINT` on the small set, the same steps, peak lr `--lr`.

No validation set is carved from the small set (it is small): both trained predictors are evaluated at
their last step (the moving average of the weights the demo's recipe keeps). Prints a markdown table of
minFDE6, MR6, minFDE1 and brier-minFDE6 (docs/training.md, "Fine-tuning on a small custom set").
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from emp_cli.commands.demo import RECIPE  # noqa: E402  (the demo's training recipe)

TEST_SHARE = 0.75  # the last 75 % of the recorded time is the test part, for every size
# SUMO's network starts empty: after `emp simulate`'s default minute of warm-up, Braunschweig still
# fills for minutes (the first 83 s of the recording held 3.5x fewer observations per second than its
# last 75 %), so a small set cut from the start of the recording would be sparse traffic the test part
# does not have. Five minutes of warm-up make the recording's traffic steady from its first second.
WARMUP_S = 300.0
GAP_S = 10.0  # seconds left out between the training and the test part: longer than a 5 s window
METRICS = ("minFDE6", "MR6", "minFDE1", "brier-minFDE6")


def emp(*args: str, capture: bool = False) -> str:
    print("$ emp " + " ".join(args), flush=True)
    res = subprocess.run([sys.executable, "-m", "emp_cli.app", *args], check=True, text=True, capture_output=capture)
    return res.stdout if capture else ""


def split_by_time(tracks: Path, sizes: list[float], out: Path) -> dict[str, Path]:
    """tracks.parquet cut by time: 'train-<size>' the recording up to the time that holds the first size
    share of its rows (the traffic fills the network in the first minutes, so a share of the time would
    give far fewer scenarios), 'test' the rows after the time that leaves TEST_SHARE of them. Each part
    gets its own log ids (a suffix), so no window spans the cut; GAP_S separates the parts at least."""
    df = pl.read_parquet(tracks)
    t = df["t_ms"].sort()
    test_from = int(t[int((1 - TEST_SHARE) * len(t))])
    cuts = {size: int(t[int(size * len(t))]) for size in sizes}
    if max(cuts.values()) + GAP_S * 1000 > test_from:
        raise SystemExit(f"sizes {sizes} leave no {GAP_S:g} s gap before the test part (the last {TEST_SHARE:.0%})")
    parts = {"test": df.filter(pl.col("t_ms") >= test_from)}
    for size, cut in cuts.items():
        parts[f"train-{size:g}"] = df.filter(pl.col("t_ms") < cut)
    paths = {}
    out.mkdir(parents=True, exist_ok=True)
    for name, part in parts.items():
        path = out / f"tracks-{name}.parquet"
        part.with_columns(pl.col("log") + f"-{name}").write_parquet(path)
        paths[name] = path
    t0 = int(t[0])
    def span_s(part: pl.DataFrame) -> float:
        return max((int(part["t_ms"].max()) - int(part["t_ms"].min())) / 1000, 1e-3)

    # observations per second show whether each part holds the same traffic (a filling network does not)
    print("parts (seconds of the recording): " + ", ".join(
        f"{k} {(int(v['t_ms'].min()) - t0) / 1000:.0f}-{(int(v['t_ms'].max()) - t0) / 1000:.0f} s, {v.height:,} rows "
        f"({v.height / span_s(v):,.0f}/s)" for k, v in parts.items()))
    return paths


def shape(sim: Path, tracks: Path, name: str, stores: Path) -> Path:
    """The demo's test-split shaping (cli/commands/demo.py) of one part."""
    s = stores / name
    if Path(f"{s}-normalized").is_dir():  # shaped by an earlier run in the same --out (delete --out to redo)
        return Path(f"{s}-normalized")
    emp("import", "logs", "--tracks", str(tracks), "--mapping", str(sim / "mapping.toml"), "--map",
        str(sim / "lanes.geojson"), "--out", f"{s}-logs", "--overwrite")
    emp("window", f"{s}-logs", "--out", f"{s}-windows", "--history", "2", "--future", "3", "--stride", "2",
        "--focal", "moving", "--min-motion", "5", "--max-focal-per-window", "6", "--overwrite")
    emp("filter", f"{s}-windows", "--out", f"{s}-filtered", "--radius", "60", "--lane-radius", "60",
        "--lane-test", "segments", "--overwrite")
    emp("normalize", f"{s}-filtered", "--out", f"{s}-normalized", "--overwrite")
    return Path(f"{s}-normalized")


def scenes(store: Path) -> int:
    return int(json.loads(emp("datasets", "info", str(store), "--json", capture=True))["counts"]["scenes"])


def train_once(command: str, small: Path, n: int, run: Path, steps: int, options: list[str]) -> None:
    """`emp train` or `emp finetune` for `steps` optimiser steps on the small set; a run already finished in
    --out is reused (delete it to redo)."""
    done = run / "finetune_table.done"  # last.ckpt alone is written after every epoch, also by a killed run
    if done.is_file():
        print(f"reusing {run}", flush=True)
        return
    epochs = max(1, math.ceil(steps / max(1, math.ceil(n / 32))))
    emp(command, "--dataset", str(small), "--out", str(run), "--epochs", str(epochs), "--max-steps", str(steps),
        "--no-progress", "--overwrite", *options)
    done.write_text(f"{steps} steps\n")


def evaluate(ckpt: Path, test: Path) -> dict:
    """`emp eval --json` of a checkpoint on the test part; kept beside the checkpoint and reused."""
    cached = ckpt.with_name(f"{ckpt.stem}.eval-{test.name}.json")
    if cached.is_file() and cached.stat().st_mtime > ckpt.stat().st_mtime:
        return json.loads(cached.read_text())
    text = emp("eval", "--checkpoint", str(ckpt), "--dataset", str(test), "--json", capture=True)
    cached.write_text(text)
    return json.loads(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", help="EMP-M trained on simulated roads (emp demo's best.ckpt)")
    ap.add_argument("--out", default="bench-out/finetune")
    ap.add_argument("--network", default="braunschweig")
    ap.add_argument("--minutes", type=float, default=10.0, help="simulated minutes of the custom set")
    ap.add_argument("--seed", type=int, default=115, help="simulation seed (the demo's test split uses 15)")
    ap.add_argument("--warmup", type=float, default=WARMUP_S,
                    help="unrecorded seconds that fill the empty network before the recording starts")
    ap.add_argument("--sizes", default="0.05,0.2", help="small training set shares of the recorded time")
    ap.add_argument("--steps", type=int, default=150, help="optimiser steps of both trained predictors")
    ap.add_argument("--lr", type=float, default=3e-4, help="peak learning rate of the fine-tuning")
    ap.add_argument("--scratch-lr", type=float, default=1e-3, help="peak learning rate from scratch (the demo's)")
    ap.add_argument("--freeze", default=None, help="'encoders': fine-tune only the heads")
    ap.add_argument("--threads", type=int, default=0,
                    help="torch threads of every run (0: the demo's, all cores; 1 on a machine others load)")
    ap.add_argument("--phase", choices=("data", "scratch", "all"), default="all",
                    help="stop after simulating and shaping (data) or after the scratch runs (scratch)")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py: the CPU these figures come from

    sizes = [float(s) for s in args.sizes.split(",")]
    recipe = list(RECIPE)
    if args.threads:
        recipe[recipe.index("--threads") + 1] = str(args.threads)
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    os.environ["EMP_HOME"] = str(out / "emp_home")
    started = time.perf_counter()

    sim = out / "sim"
    if not (sim / "tracks.parquet").is_file():
        emp("simulate", "--out", str(sim), "--network", args.network, "--minutes", f"{args.minutes:g}", "--seed",
            str(args.seed), "--warmup", f"{args.warmup:g}", "--noise", "default", "--max-lane-length", "30",
            "--overwrite")
    parts = split_by_time(sim / "tracks.parquet", sizes, out / "parts")
    stores = {name: shape(sim, path, name, out / "stores") for name, path in parts.items()}
    if args.phase == "data":
        return
    test = stores["test"]
    counts = {name: scenes(s) for name, s in stores.items()}

    runs = out / "runs"
    for size in sizes:  # the scratch runs first: they need no checkpoint (--phase scratch)
        n = counts[f"train-{size:g}"]
        train_once("train", stores[f"train-{size:g}"], n, runs / f"scratch-{size:g}", args.steps,
                   ["--decoder", "mlp", "--lr", f"{args.scratch_lr:g}", *recipe])
    if args.phase == "scratch":
        for size in sizes:
            evaluate(runs / f"scratch-{size:g}" / "checkpoints" / "last.ckpt", test)
        return
    if not args.checkpoint:
        raise SystemExit("--checkpoint is required (unless --phase data or scratch)")
    # emp finetune takes the options emp train has no short flag for through --set
    ft_recipe = [{"--bucket-by-size": "--set=bucket_by_size=true", "--scale-drop-path": "--set=scale_drop_path=true"}
                 .get(a, a) for a in recipe]
    zero = evaluate(Path(args.checkpoint), test)
    cv = zero["metrics"]["constant_velocity"]["overall"]
    rows: list[tuple[str, str, dict]] = []
    for size in sizes:
        n = counts[f"train-{size:g}"]
        ft_dir = runs / f"finetune-{size:g}"
        train_once("finetune", stores[f"train-{size:g}"], n, ft_dir, args.steps,
                   ["--from", args.checkpoint, "--lr", f"{args.lr:g}",
                    *(["--freeze", args.freeze] if args.freeze else []), *ft_recipe])
        label = f"{size:.0%} ({n:,} scenarios)"
        rows.append((label, "zero-shot", zero["metrics"]["model"]["overall"]))
        for name, run in (("from scratch", runs / f"scratch-{size:g}"), ("fine-tuned", ft_dir)):
            rows.append((label, name, evaluate(run / "checkpoints" / "last.ckpt", test)["metrics"]["model"]["overall"]))

    print(f"\n{args.network}: test part {counts['test']:,} scenarios (the last {TEST_SHARE:.0%} of the "
          f"observations of {args.minutes:g} simulated minutes); {args.steps} steps of 32, fine-tuning lr {args.lr:g}"
          f"{', heads only' if args.freeze else ''}; {(time.perf_counter() - started) / 60:.1f} min; "
          f"{describe()}; load average {os.getloadavg()[0]:.1f}\n")
    print("| small training set | predictor | " + " | ".join(METRICS) + " |")
    print("|---|---|" + "---|" * len(METRICS))
    print("| - | constant velocity | " + " | ".join(f"{cv[k]:.3f}" for k in METRICS) + " |")
    for label, name, m in rows:
        print(f"| {label} | {name} | " + " | ".join(f"{m[k]:.3f} ({m[k] / cv[k]:.2f}x)" for k in METRICS) + " |")
    (out / "table.json").write_text(json.dumps({"cv": cv, "rows": rows, "counts": counts, "args": vars(args)},
                                               indent=1))


if __name__ == "__main__":
    main()
