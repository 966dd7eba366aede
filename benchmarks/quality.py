"""Quality on an unseen real city at AV2's horizon: EMP-M and EMP-D trained on simulated roads vs CV.

Usage: python benchmarks/quality.py [--out bench-out/quality] [--minutes 8] [--train-steps 1000] [--epochs 10]

Runs `emp demo` at AV2's horizon (5 s history, 6 s future at 10 Hz, the published 150 m filter with the
segment lane test, lanes split into pieces of at most 30 m) and a larger scale (longer EMP-M training),
then trains EMP-D on the same stores with the same recipe and step budget (cli/commands/demo.py RECIPE:
per-step warm-up + cosine, drop path scaled to the run, best checkpoint by brier-minFDE6, moving average
of the weights). Both are evaluated on the held-out real city (braunschweig), which no training scene
comes from. Prints minFDE6, MR6, minFDE1 and brier-minFDE6 of both next to constant velocity, their
ratios to it and the targets of issue 16 (EMP-M <= 0.70x / 0.60x / 1.0x CV in minFDE6 / MR6 / minFDE1;
EMP-D <= EMP-M in minFDE6), the CPU and the load average. Torch uses all cores. The budget is 60
minutes on 2 idle cores.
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
from emp_cli.commands.demo import RECIPE, VAL_BATCHES  # noqa: E402  (EMP-D trains like the demo's EMP-M)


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
    load_before = os.getloadavg()
    emp("demo", "--out", str(out), "--minutes", f"{args.minutes:g}", "--train-steps", str(args.train_steps),
        "--epochs", str(args.epochs), "--history", "5", "--future", "6", "--radius", "150", "--overwrite", env=env)
    demo_s = time.perf_counter() - t0
    # EMP-D with the same data, schedule and step budget as the demo's EMP-M run
    m_config = (out / "runs" / "emp-m" / "config.toml").read_text()
    limit = next(line.split("=")[1].strip() for line in m_config.splitlines()
                 if line.startswith("limit_train_batches"))
    t1 = time.perf_counter()
    emp("train", "--dataset", "demo-train", "--val", "demo-val", "--decoder", "detr", "--out",
        str(out / "runs" / "emp-d"), "--epochs", str(args.epochs), "--limit-train-batches", str(int(float(limit))),
        "--limit-val-batches", str(VAL_BATCHES), *RECIPE, "--overwrite", "--no-progress", env=env)
    detr_s = time.perf_counter() - t1
    reports = {}
    for name in ("emp-m", "emp-d"):
        text = emp("eval", "--checkpoint", str(out / "runs" / name / "checkpoints" / "best.ckpt"), "--dataset",
                   "demo-test", "--json", capture=True, env=env)
        reports[name] = json.loads(text)
        (out / f"eval_test_{name}.json").write_text(text)
    cv = reports["emp-m"]["metrics"]["constant_velocity"]["overall"]
    print(f"\nheld-out city: {reports['emp-m']['scenarios']} scenarios; demo + EMP-M {demo_s / 60:.1f} min, "
          f"EMP-D {detr_s / 60:.1f} min, total {(time.perf_counter() - t0) / 60:.1f} min; "
          f"load average {load_before[0]:.1f} before, {os.getloadavg()[0]:.1f} after")
    targets = {"minFDE6": 0.70, "MR6": 0.60, "minFDE1": 1.0}
    print(f"{'metric':16s} {'const. vel.':>12s} {'EMP-M':>10s} {'x CV':>6s} {'EMP-D':>10s} {'x CV':>6s} target")
    for key in ("minADE6", "minFDE6", "MR6", "brier-minFDE6", "minFDE1"):
        m = reports["emp-m"]["metrics"]["model"]["overall"][key]
        d = reports["emp-d"]["metrics"]["model"]["overall"][key]
        b = cv[key]
        target = ""
        if key in targets:
            target = f"EMP-M <= {targets[key]:.2f}x: {'met' if m <= targets[key] * b else 'NOT met'}"
        print(f"{key:16s} {b:12.3f} {m:10.3f} {m / b:6.2f} {d:10.3f} {d / b:6.2f} {target}")
    m6, d6 = (reports[n]["metrics"]["model"]["overall"]["minFDE6"] for n in ("emp-m", "emp-d"))
    print(f"EMP-D <= EMP-M in minFDE6: {'met' if d6 <= m6 else 'NOT met'} ({d6:.3f} vs {m6:.3f})")


if __name__ == "__main__":
    main()
