"""EMP speed on this CPU: forward latency (eval) and one training step (forward + loss + backward +
AdamW), EMP-M and EMP-D, batch of 32 copies of the real AV2 sample (A=20 agents, L=71 lanes, H=50,
F=60), 2 threads, median of 20 after warm-up.

Printed beside each figure, measured in the same process: the straightforward published-style
implementation (emp_model/reference.py: nn.MultiheadAttention, Conv1d, mask-multiplying DropPath) as the
baseline ratio; the forward's FLOPs (torch.utils.flop_counter) and the GFLOP/s achieved against a
4096^3 fp32 matrix product; the temporal agent encoder's share; the optional bf16 autocast mode and its
output difference. Each allocator setting runs in its own process, because PyTorch reads
THP_MEM_ALLOC_ENABLE once at start-up:

    default      glibc malloc as is (large blocks are mmap'ed and returned on free)
    thp          THP_MEM_ALLOC_ENABLE=1
    thp+keep     THP_MEM_ALLOC_ENABLE=1 and emp_model.cpu.keep_freed_memory() (no mmap, no trim)

Usage:
    python benchmarks/bench_model.py                          # all settings, EMP-M and EMP-D
    python benchmarks/bench_model.py --configs thp+keep --iters 10 --ref-iters 3
    python benchmarks/bench_model.py --synthetic              # random scenes of the same size
    python benchmarks/bench_model.py --repeat 3               # best and spread over 3 rounds

The machine is shared: figures are noisy, so the load average is printed with every run, and the CPU
model with its vector units (benchmarks/machine.py). bf16 is timed only where it means something: not
with --no-bf16, and not on a CPU without bf16 units (no avx512_bf16 / amx_bf16 flag), where torch
emulates it (a 4096^3 bf16 matmul then takes minutes); --force-bf16 times it emulated anyway. What is
skipped is said in the output.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from machine import bf16_hardware, describe

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
AV2_SAMPLE = SHARED / "data" / "av2" / "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
CONFIGS = {
    "default": ({}, False),
    "thp": ({"THP_MEM_ALLOC_ENABLE": "1"}, False),
    "thp+keep": ({"THP_MEM_ALLOC_ENABLE": "1"}, True),
}


# --- child: one allocator setting ----------------------------------------------------------------


def real_sample_batch(copies: int):
    """32 copies of the real AV2 sample through the project's own pipeline (import, filter, normalize,
    features, collate); None when ../shared or a pipeline stage is missing."""
    try:
        from emp_adapters.argoverse.av2_map import read_av2_map
        from emp_adapters.argoverse.av2_scenario import read_av2_scenario
        from emp_data.transforms.filter import FilterConfig, filter_scene
        from emp_data.transforms.normalize import normalize_scene
        from emp_model.dataset import collate
        from emp_model.features import scene_features
    except ImportError:
        return None
    if not AV2_SAMPLE.exists():
        return None
    map_data, _ = read_av2_map(next(AV2_SAMPLE.glob("log_map_archive_*.json")))
    scene = read_av2_scenario(next(AV2_SAMPLE.glob("scenario_*.parquet")), map_data)
    f = scene_features(normalize_scene(filter_scene(scene, FilterConfig())))
    return collate([f] * copies)


def synthetic_batch(copies: int, agents: int, lanes: int, h: int, f: int):
    import torch

    from emp_model.testing import random_batch

    one = random_batch(1, agents, lanes, h, f, seed=0, full=True)
    return {
        k: (v.expand(copies, *v.shape[1:]).contiguous() if torch.is_tensor(v) else v * copies) for k, v in one.items()
    }


def timed(fn, iters: int, warmup: int) -> tuple[list[float], list[float]]:
    """Wall-clock seconds and process CPU seconds per thread of each call."""
    import torch

    threads = torch.get_num_threads()
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(iters):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append((time.process_time() - c0) / threads)
    return wall, cpu


def summary(times: tuple[list[float], list[float]]) -> dict:
    wall, cpu = times
    return {
        "median": statistics.median(wall),
        "min": min(wall),
        "max": max(wall),
        "n": len(wall),
        "cpu_median": statistics.median(cpu),
        "cpu_min": min(cpu),
    }


def matmul_rate(dtype_name: str) -> float:
    import torch

    dtype = getattr(torch, dtype_name)
    a = torch.randn(4096, 4096).to(dtype)
    b = torch.randn(4096, 4096).to(dtype)
    wall, cpu = timed(lambda: a @ b, 3, 1)
    return 2 * 4096**3 / min(wall) / 1e9, 2 * 4096**3 / min(cpu) / 1e9


def interleaved(fns: dict, warmup: int) -> dict:
    """Time several (fn, iters) in alternation, so that load changes on a shared machine hit them alike.
    Returns {name: summary}."""
    for fn, _ in fns.values():
        for _ in range(warmup):
            fn()
    times: dict = {k: ([], []) for k in fns}
    for i in range(max(n for _, n in fns.values())):
        for name, (fn, n) in fns.items():
            if i < n:
                wall, cpu = timed(fn, 1, 0)
                times[name][0].extend(wall)
                times[name][1].extend(cpu)
    return {k: summary(v) for k, v in times.items()}


def bf16_plan(args: argparse.Namespace) -> tuple[bool, str]:
    """(time bf16?, why not): the flags first, then the hardware."""
    if args.no_bf16:
        return False, "skipped (--no-bf16)"
    if not bf16_hardware() and not args.force_bf16:
        return False, ("skipped: this CPU has no bf16 units (no avx512_bf16 / amx_bf16 flag), torch would "
                       "emulate it; --force-bf16 times it anyway")
    return True, "" if bf16_hardware() else "emulated (--force-bf16 on a CPU without bf16 units)"


def progress(message: str) -> None:
    """A line on stderr, which the driver passes through: a long run shows where it is."""
    print(f"   ... {message}", file=sys.stderr, flush=True)


def measure(decoder: str, batch: dict, h: int, f: int, args: argparse.Namespace) -> dict:
    """Forward, train step, FLOPs, bf16 and reference timings of one EMP variant; the fast model, the
    reference and the bf16 variant are timed in alternation."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from emp_model.loss import emp_loss
    from emp_model.model import EMP, EMPConfig
    from emp_model.optim import build_optimizer
    from emp_model.reference import reference_from

    use_bf16 = bf16_plan(args)[0]
    cfg = EMPConfig(decoder=decoder, history_steps=h, future_steps=f)
    model = EMP(cfg)
    ref = reference_from(model)
    models = [model, ref]
    if use_bf16:
        bf = EMP(EMPConfig(**{**cfg.to_dict(), "autocast_bf16": True}))
        bf.load_state_dict(model.state_dict())
        models.append(bf)
    r: dict = {"params": model.num_parameters()}

    progress(f"{decoder}: forward")
    for m in models:
        m.eval()
    # With autograd on (and so without the fused kernels, which the counter would not see): the
    # counter's module hooks need autograd tensors. Same matmuls as the inference forward.
    with FlopCounterMode(display=False) as fc:
        model(batch)
    r["forward_gflop"] = fc.get_total_flops() / 1e9
    with torch.inference_mode():
        out32 = model(batch)
        fns = {
            "forward": (lambda: model(batch), args.iters),
            "agent_encoder": (lambda: model.encode_agents(batch), args.iters),
        }
        if args.ref_iters:
            fns["ref_forward"] = (lambda: ref(batch), args.ref_iters)
        if use_bf16:
            out16 = bf(batch)
            r["bf16_max_abs_diff_m"] = {k: (out16[k] - out32[k]).abs().max().item() for k in out32}
            r["y_hat_abs_max_m"] = out32["y_hat"].abs().max().item()
            fns["bf16_forward"] = (lambda: bf(batch), args.iters)
        r.update(interleaved(fns, args.warmup))

    def stepper(m: torch.nn.Module):
        opt = build_optimizer(m)

        def step() -> None:
            opt.zero_grad(set_to_none=True)
            loss = emp_loss(m(batch), batch)["loss"]
            loss.backward()
            opt.step()

        return step

    progress(f"{decoder}: train step")
    for m in models:
        m.train()
    with FlopCounterMode(display=False) as fc:
        emp_loss(model(batch), batch)["loss"].backward()
    r["train_gflop"] = fc.get_total_flops() / 1e9
    fns = {"train_step": (stepper(model), args.iters)}
    if args.ref_iters:
        fns["ref_train_step"] = (stepper(ref), args.ref_iters)
    if use_bf16:
        fns["bf16_train_step"] = (stepper(bf), args.iters)
    r.update(interleaved(fns, args.warmup))
    return r


def child(args: argparse.Namespace) -> None:
    env_keep = CONFIGS[args.child][1]
    import torch

    from emp_model import cpu

    kept = cpu.keep_freed_memory() if env_keep else False
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    res: dict = {
        "config": args.child,
        "thp": cpu.thp_enabled(),
        "keep_freed_memory": kept,
        "threads": torch.get_num_threads(),
        "load_start": os.getloadavg()[0],
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", "default"),
    }
    batch = None if args.synthetic else real_sample_batch(args.batch)
    res["data"] = "real AV2 sample" if batch is not None else "synthetic (emp_model.testing.random_batch)"
    if batch is None:
        batch = synthetic_batch(args.batch, args.agents, args.lanes, args.history, args.future)
    h = batch["x"].shape[2]
    f = batch["x_padding_mask"].shape[2] - h
    res["shape"] = {
        "B": batch["x"].shape[0],
        "A": batch["x"].shape[1],
        "L": batch["lane_positions"].shape[1],
        "H": h,
        "F": f,
    }
    use_bf16, why = bf16_plan(args)
    res["cpu"] = describe()
    res["bf16"] = why or "timed"
    progress("4096^3 matmul rate" + (" (fp32, bf16)" if use_bf16 else " (fp32)"))
    res["matmul_gflops"] = {"fp32": matmul_rate("float32")}
    if use_bf16:
        res["matmul_gflops"]["bf16"] = matmul_rate("bfloat16")

    for decoder in args.models.split(","):
        res[{"mlp": "EMP-M", "detr": "EMP-D"}[decoder]] = measure(decoder, batch, h, f, args)
    res["load_end"] = os.getloadavg()[0]
    print("RESULT " + json.dumps(res))


# --- driver: one child per setting, then a table ---------------------------------------------------


def fmt_s(d: dict) -> str:
    return f"{d['median']:.3f} s (min {d['min']:.3f}, max {d['max']:.3f}, n={d['n']}; CPU/thread {d['cpu_median']:.3f})"


def report(res: dict) -> None:
    print(
        f"\n== {res['config']}: THP={res['thp']} keep_freed_memory={res['keep_freed_memory']} "
        f"threads={res['threads']} OMP_WAIT_POLICY={res['omp_wait_policy']}  "
        f"load avg {res['load_start']:.1f} -> {res['load_end']:.1f}"
    )
    s = res["shape"]
    print(f"   {res['cpu']}")
    print(f"   data: {res['data']}, B={s['B']} A={s['A']} L={s['L']} H={s['H']} F={s['F']}")
    mm = res["matmul_gflops"]
    if "bf16" in mm:
        print(
            f"   4096^3 matmul: {mm['fp32'][0]:.0f} GFLOP/s fp32, {mm['bf16'][0]:.0f} GFLOP/s bf16 (wall); "
            f"{mm['fp32'][1]:.0f} / {mm['bf16'][1]:.0f} by CPU time per thread"
        )
    else:
        print(f"   4096^3 matmul: {mm['fp32'][0]:.0f} GFLOP/s fp32 (wall), {mm['fp32'][1]:.0f} by CPU time per thread")
    if res["bf16"] != "timed":
        print(f"   bf16: {res['bf16']}")
    # The uncontended matmul rate: CPU time per thread is what the machine's load does not inflate.
    peak = max(mm["fp32"])
    for name in ("EMP-M", "EMP-D"):
        if name not in res:
            continue
        r = res[name]
        fwd, tr = r["forward"], r["train_step"]
        gf, tg = r["forward_gflop"], r["train_gflop"]
        print(f"   {name} ({r['params']:,} params)")
        print(
            f"     forward       {fmt_s(fwd)}\n"
            f"                   {gf:.1f} GFLOP -> {gf / fwd['median']:.0f} GFLOP/s median "
            f"({gf / fwd['median'] / peak:.0%} of the {peak:.0f} GFLOP/s fp32 matmul, "
            f"{gf / fwd['median'] / 180:.0%} of 180), {gf / fwd['min']:.0f} best run, "
            f"{gf / fwd['cpu_median']:.0f} by CPU time"
        )
        share = r["agent_encoder"]["median"] / fwd["median"]
        print(f"     agent encoder {fmt_s(r['agent_encoder'])} ({share:.0%} of the forward)")
        print(
            f"     train step    {fmt_s(tr)}\n"
            f"                   fwd+bwd {tg:.1f} GFLOP -> {tg / tr['median']:.0f} GFLOP/s median, "
            f"{tg / tr['cpu_median']:.0f} by CPU time"
        )
        if "ref_forward" in r:
            rf, rt = r["ref_forward"], r["ref_train_step"]
            print(
                f"     reference     forward {fmt_s(rf)} = {rf['median'] / fwd['median']:.2f}x "
                f"(CPU time {rf['cpu_median'] / fwd['cpu_median']:.2f}x)\n"
                f"                   train step {fmt_s(rt)} = {rt['median'] / tr['median']:.2f}x "
                f"(CPU time {rt['cpu_median'] / tr['cpu_median']:.2f}x)"
            )
        if "bf16_forward" in r:
            d, b16 = r["bf16_max_abs_diff_m"], r["bf16_forward"]
            print(
                f"     bf16 autocast forward {fmt_s(b16)} -> speed-up {fwd['median'] / b16['median']:.2f}x\n"
                f"                   max |bf16 - fp32|: y_hat {d['y_hat']:.3g} m (|y_hat| up to "
                f"{r['y_hat_abs_max_m']:.1f} m), y_hat_others {d['y_hat_others']:.3g} m, pi {d['pi']:.3g}"
            )
            bt = r["bf16_train_step"]
            print(f"     bf16 autocast train step {fmt_s(bt)} -> speed-up {tr['median'] / bt['median']:.2f}x")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", default="default,thp,thp+keep", help="allocator settings, comma-separated")
    p.add_argument("--models", default="mlp,detr", help="decoders: mlp (EMP-M), detr (EMP-D)")
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--ref-iters", type=int, default=5, help="iterations of the reference (0 = skip it)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--synthetic", action="store_true", help="random scenes instead of the real sample")
    p.add_argument("--agents", type=int, default=20)
    p.add_argument("--lanes", type=int, default=71)
    p.add_argument("--history", type=int, default=50)
    p.add_argument("--future", type=int, default=60)
    p.add_argument("--no-bf16", action="store_true", help="skip the bf16 autocast timings")
    p.add_argument("--force-bf16", action="store_true",
                   help="time bf16 even on a CPU without bf16 units (emulated: slow)")
    p.add_argument("--json", type=Path, help="also write the raw results here")
    p.add_argument("--repeat", type=int, default=1, help="run every setting this many times, round-robin")
    p.add_argument(
        "--passive",
        action="store_true",
        help="OMP_WAIT_POLICY=PASSIVE: idle threads sleep, so CPU time per thread approximates the wall time "
        "of an unloaded machine (useful when the machine is shared)",
    )
    p.add_argument("--child", choices=sorted(CONFIGS), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        child(args)
        return
    names = args.configs.split(",")
    for name in names:
        if name not in CONFIGS:
            raise SystemExit(f"unknown --configs entry {name!r}; choose from {', '.join(CONFIGS)}")
    print(describe())
    print(f"bf16: {bf16_plan(args)[1] or 'timed (this CPU has bf16 units)'}")
    results = []
    for round_ in range(args.repeat):  # round-robin, so that every setting sees the machine's moods
        for name in names:
            env = {k: v for k, v in os.environ.items() if k != "THP_MEM_ALLOC_ENABLE"}
            env.update(CONFIGS[name][0])
            if args.passive:
                env["OMP_WAIT_POLICY"] = "PASSIVE"
            env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
            cmd = [sys.executable, __file__, "--child", name, *sys.argv[1:]]
            print(f"running {name} (round {round_ + 1}/{args.repeat}) ...", flush=True)
            # stdout carries the result; stderr (progress, errors) goes straight to the terminal
            proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True)
            line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
            if proc.returncode or line is None:
                raise SystemExit(f"benchmark child {name} failed (exit {proc.returncode})")
            res = json.loads(line[len("RESULT ") :])
            results.append(res)
            report(res)
    if args.repeat > 1:
        print("\n== over all rounds: best / worst median (wall s)")
        for name in names:
            runs = [r for r in results if r["config"] == name]
            for model in ("EMP-M", "EMP-D"):
                if model not in runs[0]:
                    continue
                parts = []
                for key in ("forward", "train_step", "ref_forward", "ref_train_step"):
                    if key in runs[0][model]:
                        med = [r[model][key]["median"] for r in runs]
                        parts.append(f"{key} {min(med):.3f} / {max(med):.3f}")
                print(f"   {name:9s} {model}: " + ", ".join(parts))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
