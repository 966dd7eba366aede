"""Peak memory of turning SUMO's floating car data into tracks: in pieces (what `emp simulate` does) against
the whole frame at once (what it did before), on prefixes of one real recording, each in a fresh process.

    python benchmarks/bench_fcd_pieces.py --sim DIR [--minutes 2,8] [--piece-rows 2000000]

DIR is an `emp simulate --log-minutes M` output (one log). Its FCD is made again by re-running SUMO
from DIR/sumo/run.sumocfg (simulate deletes it; the seed makes SUMO repeat itself) unless
DIR/sumo/fcd.parquet is there. For each --minutes m, the FCD's first warm-up + m minutes are converted
as an m-minute recording, one log, with the simulation's noise: peak RSS of each path, and whether the
two wrote the same tracks.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import polars as pl

CHILD = """
import json, resource, sys, time
from pathlib import Path
import polars as pl
from emp_sim.fcd_pieces import Recording, convert_fcd, read_fcd
from emp_sim.noise import NoiseConfig, add_noise
from emp_sim.sumo import _type_table, fcd_to_tracks
a = json.loads(sys.argv[1])
rec = Recording(**a["rec"])
noise = None if a["noise"] is None else NoiseConfig(**{{**a["noise"], "occlusion_s": tuple(a["noise"]["occlusion_s"])}})
t = time.perf_counter()
if a["path"] == "pieces":
    conv = convert_fcd(Path(a["fcd"]), Path(a["out"]), Path(a["out"] + ".scratch"), _type_table(), rec, noise,
                       a["seed"], a["piece_rows"])
    rows = conv.rows
else:
    tracks, _ = fcd_to_tracks(read_fcd(Path(a["fcd"])), rec.log_base, rec.warmup_s, rec.record_s, rec.log_s, rec.hz)
    if noise is not None:
        tracks, _ = add_noise(tracks, noise, a["seed"], rec.hz)
    tracks.write_parquet(a["out"], compression="zstd", statistics=True)
    rows = tracks.height
print(json.dumps({{"rows": rows, "seconds": time.perf_counter() - t,
                  "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}}))
"""


def regenerate_fcd(sim: Path) -> Path:
    from emp_sim.env import find_sumo

    fcd = sim / "sumo" / "fcd.parquet"
    if not fcd.exists():
        install = find_sumo()
        t = time.perf_counter()
        subprocess.run(["nice", "-n", "10", str(install.binary("sumo")), "-c", "run.sumocfg", "--log", "rerun.log"],
                       cwd=sim / "sumo", check=True, capture_output=True,
                       env={**os.environ, "SUMO_HOME": str(install.home)})
        print(f"re-ran SUMO for the FCD in {time.perf_counter() - t:.0f} s")
    return fcd


def prefix(fcd: Path, out: Path, until_s: float) -> int:
    time_col = next(c for c in pl.read_parquet_schema(fcd) if c.endswith("_time"))
    pl.scan_parquet(fcd).filter(pl.col(time_col).cast(pl.Float64) < until_s).sink_parquet(out)
    return pl.scan_parquet(out).select(pl.len()).collect().item()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sim", type=Path, required=True)
    ap.add_argument("--minutes", default="2,8")
    ap.add_argument("--piece-rows", type=int, default=2_000_000)
    ap.add_argument("--paths", default="whole,pieces")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())
    meta = json.loads((args.sim / "meta.json").read_text())
    fcd = regenerate_fcd(args.sim)
    name = meta["network"]["name"]
    base = name if meta["network"]["kind"] == "generated" else f"{name}-s{meta['seed']}"
    noise = meta["noise"]["config"] if meta["noise"] else None
    for minutes in [float(m) for m in args.minutes.split(",")]:
        part = args.sim / f"fcd-{minutes:g}min.parquet"
        n = prefix(fcd, part, meta["warmup_s"] + minutes * 60)
        rec = {"log_base": base, "warmup_s": meta["warmup_s"], "record_s": minutes * 60, "log_s": minutes * 60,
               "hz": meta["hz"]}
        outs = {}
        for path in args.paths.split(","):
            out = args.sim / f"tracks-{minutes:g}-{path}.parquet"
            spec = {"path": path, "fcd": str(part), "out": str(out), "rec": rec, "noise": noise, "seed": meta["seed"],
                    "piece_rows": args.piece_rows}
            res = subprocess.run([sys.executable, "-c", CHILD.format(), json.dumps(spec)], capture_output=True,
                                 text=True, check=True)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            outs[path] = out
            print(f"{minutes:g} min ({n:,} FCD rows -> {r['rows']:,} track rows), {path}: peak RSS "
                  f"{r['rss_kb'] / 1024:,.0f} MiB, {r['seconds']:.1f} s"
                  + (f" (pieces of {args.piece_rows:,} rows)" if path == "pieces" else ""))
        if len(outs) == 2:
            a, b = (pl.read_parquet(p) for p in outs.values())
            print(f"  the same tracks from both paths: {a.equals(b)}")
        for p in [part, *outs.values()]:
            p.unlink(missing_ok=True)


if __name__ == "__main__":
    main()
