"""ONNX export of the published-size EMP-M and EMP-D: onnxruntime against PyTorch eager on this CPU.

Inputs: batches of the real AV2 sample (imported, filtered, normalized, featurised) in which scene i
keeps the focal agent and a varying number of the other 19 agents and of the 71 lanes, so every batch
has padded agents and lanes (the case the export mode exists for). Per model: export time, file size,
the largest |onnxruntime - PyTorch| over the batches, and the median forward time of both at the given
batch size and thread count, interleaved round by round in the same process (the machine is shared,
so the ratio is the figure to read; the load average is printed).

Usage:
    python benchmarks/bench_export.py                      # batch 32, 2 threads, 10 rounds
    python benchmarks/bench_export.py --batch 8 --threads 1 --rounds 5
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
SAMPLE = REPO.parent / "shared" / "data" / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


def real_batches(batch: int, n_batches: int) -> list[dict]:
    from emp_adapters.argoverse.av2_map import read_av2_map
    from emp_adapters.argoverse.av2_scenario import read_av2_scenario
    from emp_data.transforms.filter import FilterConfig, filter_scene
    from emp_data.transforms.normalize import normalize_scene
    from emp_data.transforms.select import subset_map, take_agents
    from emp_model.dataset import collate
    from emp_model.features import scene_features

    map_data, _ = read_av2_map(next(SAMPLE.glob("log_map_archive_*.json")))
    scene = normalize_scene(filter_scene(read_av2_scenario(next(SAMPLE.glob("scenario_*.parquet")), map_data),
                                         FilterConfig()))
    others = [a for a in range(scene.num_agents) if a != scene.focal_agent]
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n_batches):
        samples = []
        for _ in range(batch):
            k = int(rng.integers(1, len(others) + 1))
            m = int(rng.integers(10, scene.map.num_lanes + 1))
            sub = take_agents(scene, np.array([scene.focal_agent, *others[: k - 1]]))
            lanes = subset_map(scene.map, np.arange(m), np.arange(0))
            samples.append(scene_features(dataclasses.replace(sub, map=lanes)))
        out.append(collate(samples))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    if not SAMPLE.exists():
        sys.exit(f"the real AV2 sample is not at {SAMPLE}")
    import onnxruntime as ort
    import torch

    from emp_model.export import OUTPUT_NAMES, export_onnx, max_differences, numpy_inputs
    from emp_model.model import EMP, EMPConfig

    torch.set_num_threads(args.threads)
    batches = real_batches(args.batch, 3)
    pad = float(np.mean([b["x_key_padding_mask"].float().mean() for b in batches]))
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; batch {args.batch}, "
          f"{args.threads} threads, {pad:.0%} of agent rows are padding")
    for decoder in ("mlp", "detr"):
        torch.manual_seed(0)
        model = EMP(EMPConfig(decoder=decoder, history_steps=50, future_steps=60)).eval()
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "emp.onnx"
            t0 = time.perf_counter()
            export_onnx(model, path, batches[0])
            export_s = time.perf_counter() - t0
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = args.threads
            opts.inter_op_num_threads = 1
            opts.log_severity_level = 3
            session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
            diffs = max_differences(model, session, batches)
            feeds = [numpy_inputs(b) for b in batches]
            t_torch, t_ort = [], []
            with torch.inference_mode():
                for r in range(args.rounds + 1):  # round 0 warms both up
                    b = r % len(batches)
                    t0 = time.perf_counter()
                    model(batches[b])
                    t1 = time.perf_counter()
                    session.run(list(OUTPUT_NAMES), feeds[b])
                    t2 = time.perf_counter()
                    if r:
                        t_torch.append(t1 - t0)
                        t_ort.append(t2 - t1)
            size = path.stat().st_size / 1e6
        mt, mo = statistics.median(t_torch), statistics.median(t_ort)
        label = "EMP-M" if decoder == "mlp" else "EMP-D"
        print(f"{label}: export {export_s:.1f} s, {size:.1f} MB; max |ORT - PyTorch| "
              + ", ".join(f"{k} {v:.1e}" for k, v in diffs.items()))
        print(f"  forward, batch {args.batch}: PyTorch {1e3 * mt:.0f} ms ({args.batch / mt:.0f} scenarios/s), "
              f"onnxruntime {1e3 * mo:.0f} ms ({args.batch / mo:.0f} scenarios/s); onnxruntime / PyTorch time "
              f"{mo / mt:.2f}x")


if __name__ == "__main__":
    main()
