"""The training loader reading a store on an S3-protocol server against the same store on local disk.

Builds a normalized store of `--scenes` scenes, uploads it to an S3 server (moto, started here in its own
process on 127.0.0.1 and stopped at the end), and measures the loader's scenarios/s over one epoch of
batches of 32, with 0 and 2 workers, local and remote, in alternating order. moto is a small Python
server on this same machine: its per-request cost (~ms) stands in for an object store's latency, and it
shares the CPU with the loader, so the remote figures are a floor for a real object store on a network.

    python benchmarks/bench_remote.py --scenes 512
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

from bench_scaleout import cpu_model  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_moto(port: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    sys.exit("the moto server did not start")


def epoch_rate(spec, workers: int) -> float:
    from emp_model.dataset import make_dataloader

    loader = make_dataloader(spec, batch_size=32, seed=0, num_workers=workers)
    t0 = time.perf_counter()
    n = sum(len(b["agent_positions"]) if "agent_positions" in b else 32 for b in loader)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=512)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    from train_fixtures import normalized_store

    from emp_data.objstore import filesystem, upload_store

    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores")
    work = Path(tempfile.mkdtemp(prefix="bench-remote-"))
    port = free_port()
    os.environ.update(AWS_ENDPOINT_URL=f"http://127.0.0.1:{port}", AWS_ACCESS_KEY_ID="bench",
                      AWS_SECRET_ACCESS_KEY="bench", AWS_DEFAULT_REGION="us-east-1")
    moto = start_moto(port)
    try:
        local = normalized_store(work / "train.zarr", args.scenes, n_agents=30, n_lanes=40, steps=110)
        fs, _ = filesystem("s3://bench")
        fs.mkdir("bench")
        url = "s3://bench/train.zarr"
        t0 = time.perf_counter()
        upload_store(local, url)
        size = sum(f.stat().st_size for f in local.rglob("*") if f.is_file())
        print(f"{args.scenes} scenes, {size / 1e6:.1f} MB, uploaded in {time.perf_counter() - t0:.1f} s")
        rates: dict[tuple[str, int], list[float]] = {}
        for r in range(args.rounds):
            sides = [("local", str(local)), ("remote", url)]
            for side, spec in sides if r % 2 == 0 else sides[::-1]:
                for workers in (0, 2):
                    rates.setdefault((side, workers), []).append(epoch_rate(spec, workers))
        for workers in (0, 2):
            lo, re = max(rates[("local", workers)]), max(rates[("remote", workers)])
            print(f"loader, {workers} workers: local {lo:.0f} scenarios/s, remote (S3 protocol) {re:.0f} scenarios/s: "
                  f"{re / lo:.2f}x  [best of {args.rounds}]")
    finally:
        moto.terminate()
        moto.wait(timeout=10)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
