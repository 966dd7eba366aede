"""Does fine-tuning on a small custom set pay off? Zero-shot, from scratch and fine-tuned, on the test city.

Usage: python benchmarks/finetune_table.py --checkpoint emp-demo/runs/emp-m/checkpoints/best.ckpt
           [--out bench-out/finetune] [--minutes 20] [--sizes 0.05,0.2] [--steps 150] [--lr 3e-4]

The checkpoint is one trained on simulated roads only (`emp demo`'s EMP-M: generated networks and
Berlin). The custom set is a fresh SUMO simulation of the Braunschweig city network, shaped exactly as
the demo's test split (2 s history, 3 s future, 60 m, segment lane test). It is split by time with no
overlap, in interleaved blocks of a minute (`split_by_time`): the small training sets come from every
fourth block, the test part from the others (the same for every size, at least a window's length from
any training block). For each size three predictors are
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

BLOCK_S = 60.0  # the recording is cut into blocks of a minute
TRAIN_EVERY = 4  # blocks 1, 5, 9, ... are training blocks, the others (minus GAP_S around those) the test part
HZ = 10.0  # emp simulate's default rate: distinct timestamps / HZ = recorded seconds
WARMUP_S = 60.0  # emp simulate's default: the time blocks, not the warm-up, make the parts alike
GAP_S = 10.0  # seconds left out between the training and the test part: longer than a 5 s window
METRICS = ("minFDE6", "MR6", "minFDE1", "brier-minFDE6")


def emp(*args: str, capture: bool = False) -> str:
    print("$ emp " + " ".join(args), flush=True)
    res = subprocess.run([sys.executable, "-m", "emp_cli.app", *args], check=True, text=True, capture_output=capture)
    return res.stdout if capture else ""


def split_by_time(tracks: Path, sizes: list[float], out: Path) -> dict[str, Path]:
    """tracks.parquet cut into interleaved time blocks of BLOCK_S: every TRAIN_EVERY-th block (1, 5, 9, ...)
    is a training block, the others hold the test part. 'train-<size>' is the first size x (recorded time)
    / (training blocks) seconds of every training block, so each small set holds that share of the
    recorded time, spread over the whole recording; 'test' is the other blocks' rows farther than GAP_S
    from every training block. Traffic in a SUMO city is not steady (Braunschweig still fills after
    minutes), and blocks spread over the recording give the small sets the test part's mix of traffic;
    a cut at one time would not. Each block of each part gets its own log id (a suffix), so no window
    spans two blocks."""
    df = pl.read_parquet(tracks)
    t0, t1 = int(df["t_ms"].min()), int(df["t_ms"].max())
    block_ms, gap_ms = int(BLOCK_S * 1000), int(GAP_S * 1000)
    rel = pl.col("t_ms") - t0
    block = rel // block_ms
    train_blocks = [b for b in range((t1 - t0) // block_ms + 1) if b % TRAIN_EVERY == 1]
    if not train_blocks:
        raise SystemExit(f"the recording is shorter than {2 * BLOCK_S:g} s: simulate more --minutes")
    near_training = pl.lit(False)
    for b in train_blocks:
        near_training = near_training | rel.is_between(b * block_ms - gap_ms, (b + 1) * block_ms + gap_ms,
                                                       closed="left")
    parts = {"test": df.filter(~near_training)}
    for size in sizes:
        span_ms = size * (t1 - t0) / len(train_blocks)
        if span_ms > block_ms:
            raise SystemExit(f"size {size:g} needs {span_ms / 1000:.0f} s of every training block, longer than "
                             f"its {BLOCK_S:g} s")
        parts[f"train-{size:g}"] = df.filter(block.is_in(train_blocks) & (rel - block * block_ms < span_ms))
    paths = {}
    out.mkdir(parents=True, exist_ok=True)
    for name, part in parts.items():
        path = out / f"tracks-{name}.parquet"
        suffix = pl.lit(f"-{name}-b") + ((pl.col("t_ms") - t0) // block_ms).cast(pl.Utf8)
        part.with_columns(pl.col("log") + suffix).write_parquet(path)
        paths[name] = path

    def seconds(part: pl.DataFrame) -> float:
        return part["t_ms"].n_unique() / HZ

    # observations per recorded second show whether each part holds the same traffic
    print("parts: " + ", ".join(f"{k} {seconds(v):.0f} s of the recording, {v.height:,} rows "
                                f"({v.height / max(seconds(v), 1e-3):,.0f}/s)" for k, v in parts.items()))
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
    --out by the same command (checkpoint, recipe and steps included) is reused (delete it to redo)."""
    epochs = max(1, math.ceil(steps / max(1, math.ceil(n / 32))))
    args = [command, "--dataset", str(small), "--out", str(run), "--epochs", str(epochs), "--max-steps", str(steps),
            "--no-progress", "--overwrite", *options]
    done = run / "finetune_table.done"  # last.ckpt alone is written after every epoch, also by a killed run
    if done.is_file() and done.read_text() == " ".join(args) + "\n":
        print(f"reusing {run}", flush=True)
        return
    emp(*args)
    done.write_text(" ".join(args) + "\n")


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
    ap.add_argument("--minutes", type=float, default=20.0, help="simulated minutes of the custom set")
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
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="one more training option for the scratch and fine-tuning runs, on top of the recipe "
                         "(repeatable; e.g. --set start_at_anchors=true)")
    ap.add_argument("--phase", choices=("data", "scratch", "all"), default="all",
                    help="stop after simulating and shaping (data) or after the scratch runs (scratch)")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py: the CPU these figures come from

    sizes = [float(s) for s in args.sizes.split(",")]
    recipe = list(RECIPE) + [a for kv in args.extra for a in ("--set", kv)]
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

    print(f"\n{args.network}: test part {counts['test']:,} scenarios (the blocks of {BLOCK_S:g} s between the "
          f"training blocks of {args.minutes:g} simulated minutes); {args.steps} steps of 32, fine-tuning lr "
          f"{args.lr:g}"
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
