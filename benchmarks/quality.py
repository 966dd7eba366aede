"""Quality on an unseen real city: EMP-M and EMP-D trained on simulated roads vs constant velocity.

Usage: python benchmarks/quality.py [--out bench-out/quality] [--minutes 8] [--train-steps 1000] [--epochs 10]

Runs `emp demo` at a larger scale (more simulated traffic on the generated training networks, longer
EMP-M training), then trains EMP-D on the same stores with the same budget and evaluates both on the
held-out real city (braunschweig), which no training scene comes from. Prints minFDE_6, MR_6 and
brier-minFDE_6 of both models next to constant velocity, and the relative improvement. Threads: torch
uses all cores (--threads in `emp train`); the figure to read is quality, not speed. The defaults fit the
issue's 30 minutes on 2 idle cores (data ~3 min, each model ~12 min with size-bucketed batches).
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
from emp_cli.commands.demo import VAL_BATCHES  # noqa: E402  (EMP-D validates like the demo's EMP-M)


def emp(*args: str, capture: bool = False, env: dict | None = None) -> str:
    cmd = [sys.executable, "-m", "emp_cli.app", *args]
    print("$ emp " + " ".join(args), flush=True)
    res = subprocess.run(cmd, check=True, text=True, capture_output=capture, env=env)
    return res.stdout if capture else ""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="bench-out/quality")
    ap.add_argument("--minutes", type=float, default=8.0, help="simulated minutes per training network")
    ap.add_argument("--train-steps", type=int, default=1000)
    ap.add_argument("--epochs", type=int, default=10)
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    out = Path(args.out).absolute()
    env = {**os.environ, "EMP_HOME": str(out / "emp_home")}
    t0 = time.perf_counter()
    emp("demo", "--out", str(out), "--minutes", f"{args.minutes:g}", "--train-steps", str(args.train_steps),
        "--epochs", str(args.epochs), "--overwrite", env=env)
    demo_s = time.perf_counter() - t0
    # EMP-D with the same data, schedule and step budget as the demo's EMP-M run
    m_config = (out / "runs" / "emp-m" / "config.toml").read_text()
    limit = next(line.split("=")[1].strip() for line in m_config.splitlines()
                 if line.startswith("limit_train_batches"))
    t1 = time.perf_counter()
    emp("train", "--dataset", "demo-train", "--val", "demo-val", "--decoder", "detr", "--out",
        str(out / "runs" / "emp-d"), "--epochs", str(args.epochs), "--warmup-epochs", "1", "--batch-size", "32",
        "--limit-train-batches", str(int(float(limit))), "--limit-val-batches", str(VAL_BATCHES), "--bucket-by-size",
        "--threads", str(os.cpu_count() or 1),
        "--overwrite", "--no-progress", env=env)
    detr_s = time.perf_counter() - t1
    reports = {}
    for name in ("emp-m", "emp-d"):
        text = emp("eval", "--checkpoint", str(out / "runs" / name / "checkpoints" / "best.ckpt"), "--dataset",
                   "demo-test", "--json", capture=True, env=env)
        reports[name] = json.loads(text)
        (out / f"eval_test_{name}.json").write_text(text)
    cv = reports["emp-m"]["metrics"]["constant_velocity"]["overall"]
    print(f"\nheld-out city: {reports['emp-m']['scenarios']} scenarios; demo + EMP-M {demo_s / 60:.1f} min, "
          f"EMP-D {detr_s / 60:.1f} min, total {(time.perf_counter() - t0) / 60:.1f} min")
    print(f"{'metric':16s} {'const. vel.':>12s} {'EMP-M':>10s} {'vs CV':>8s} {'EMP-D':>10s} {'vs CV':>8s}")
    for key in ("minADE6", "minFDE6", "MR6", "brier-minFDE6", "minFDE1"):
        m = reports["emp-m"]["metrics"]["model"]["overall"][key]
        d = reports["emp-d"]["metrics"]["model"]["overall"][key]
        b = cv[key]
        print(f"{key:16s} {b:12.3f} {m:10.3f} {(m - b) / b * 100:+7.0f}% {d:10.3f} {(d - b) / b * 100:+7.0f}%")


if __name__ == "__main__":
    main()
