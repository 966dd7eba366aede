"""`emp simulate` time for 10 simulated minutes on a real city network (issue 4's figure).

Prints the wall time of the whole call, of the sumo run inside it and sumo's CPU time (steadier than
wall time on a shared machine), the rows and objects produced, and two ratios measured in this run:
simulated seconds per wall second (x real time) and the share of the time that is ours (network
parsing, demand, FCD -> tracks.parquet, lanes.geojson) rather than SUMO's.

    python benchmarks/bench_simulate.py                       # braunschweig, 10 min, seed 0
    python benchmarks/bench_simulate.py --network berlin --minutes 10
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # nothing here uses torch; keep numpy/polars polite too
os.environ.setdefault("POLARS_MAX_THREADS", "2")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--network", default="braunschweig")
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hz", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=None, help="keep the output here (default: a temp dir)")
    args = parser.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from

    from emp_sim.sumo import simulate

    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "sim"
        started = time.perf_counter()
        cpu_started = time.process_time()
        result = simulate(out, args.network, args.minutes, args.seed, args.hz, overwrite=True)
        wall = time.perf_counter() - started
        own_cpu = time.process_time() - cpu_started
        meta = json.loads(result.meta.read_text())
        size_mb = result.tracks.stat().st_size / 1e6
    simulated = result.simulated_s + meta["warmup_s"]
    print(f"emp simulate --network {args.network} --minutes {args.minutes:g} --seed {args.seed} --hz {args.hz:g}")
    print(f"  network            {result.network}: {result.lane_count:,} lanes, SUMO {meta['sumo_version']}")
    print(f"  simulated          {result.simulated_s:.0f} s recorded + {meta['warmup_s']:.0f} s warm-up "
          f"at {args.hz:g} Hz")
    print(f"  rows               {result.rows:,} ({size_mb:.1f} MB parquet) in {len(result.logs)} log(s)")
    print(f"  objects            {sum(result.objects.values()):,} " + str(result.objects))
    print(f"  wall time          {wall:.1f} s total, {result.sumo_s:.1f} s of it in sumo")
    print(f"  CPU time           sumo {result.sumo_cpu_s:.1f} s, this process {own_cpu:.1f} s")
    print(f"  ratio              {simulated / wall:.1f}x real time (simulated s per wall s); "
          f"rows/s {result.rows / wall:,.0f}")
    print(f"  ratio              our share of the wall time {(wall - result.sumo_s) / wall:.0%} "
          f"(network, demand, FCD conversion, lanes)")
    print("  (2 shared CPU cores: wall times are noisy, CPU times less so)")


if __name__ == "__main__":
    main()
