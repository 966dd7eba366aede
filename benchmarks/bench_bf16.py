"""bf16 CPU autocast against fp32 on trained weights: metrics and forward time on a real evaluation set.

    emp demo --out emp-demo                                   # a trained EMP-M and a test store
    python benchmarks/bench_bf16.py --checkpoint emp-demo/runs/emp-m/checkpoints/best.ckpt \\
        --dataset emp-demo/stores/test-braunschweig-normalized [--threads 2]

Runs `emp eval`'s evaluation (emp_model.evaluate.evaluate) twice on the same scenarios and weights, once
in fp32 and once with `autocast_bf16` (EMPConfig; the forward under torch.autocast(bfloat16), outputs
returned in fp32), timed in alternation (fp32, bf16, fp32, bf16; the best of each is printed). Prints
every metric of both and their relative difference, and the largest trajectory difference. Threads are
set explicitly (--threads) and printed.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dataset", required=True, help="normalized store (path or registered name)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--force", action="store_true", help="run even on a CPU without bf16 units (emulated: slow)")
    args = ap.parse_args()
    from machine import bf16_hardware, describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    if not bf16_hardware() and not args.force:
        print("skipped: this CPU has no bf16 units (no avx512_bf16 / amx_bf16 flag), so torch would emulate bf16 "
              "and the timing would say nothing of bf16 hardware; --force runs it anyway")
        return

    import torch

    from emp_data.store import open_store
    from emp_model.checkpoint import load_model
    from emp_model.evaluate import evaluate, iter_predictions, model_dataset

    torch.set_num_threads(args.threads)
    model = load_model(args.checkpoint)[0]
    store = open_store(args.dataset)
    dataset = model_dataset(store, model)
    hz = float(store.attrs["hz"])
    configs = {"fp32": model.cfg, "bf16": dataclasses.replace(model.cfg, autocast_bf16=True)}
    results, best = {}, {}
    for _round in range(2):
        for name, cfg in configs.items():
            model.cfg = cfg
            t0 = time.perf_counter()
            results[name] = evaluate(model, dataset, hz=hz, batch_size=args.batch_size)
            best[name] = min(best.get(name, float("inf")), time.perf_counter() - t0)
    outputs = {}
    for name, cfg in configs.items():
        model.cfg = cfg
        outputs[name] = [out["y_hat"].float() for _rows, _batch, out in
                         iter_predictions(model, dataset, batch_size=args.batch_size)]
    diff = max(float((a - b).abs().max()) for a, b in zip(outputs["fp32"], outputs["bf16"], strict=True))
    scale = max(float(a.abs().max()) for a in outputs["fp32"])

    print(f"checkpoint {args.checkpoint}; dataset {args.dataset} ({len(dataset):,} scenarios); "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads (set)")
    m32 = results["fp32"].model["overall"]
    m16 = results["bf16"].model["overall"]
    print(f"{'metric':16s} {'fp32':>10s} {'bf16':>10s} {'rel. diff':>10s}")
    for key in m32:
        a, b = m32[key], m16[key]
        rel = (b - a) / a * 100 if a else float("nan")
        print(f"{key:16s} {a:10.4f} {b:10.4f} {rel:+9.2f}%")
    print(f"largest |y_hat| difference {diff * 100:.2f} cm (|y_hat| up to {scale:.1f} m)")
    print(f"evaluation wall time (best of 2): fp32 {best['fp32']:.2f} s, bf16 {best['bf16']:.2f} s, "
          f"bf16 speed-up {best['fp32'] / best['bf16']:.2f}x")


if __name__ == "__main__":
    main()
