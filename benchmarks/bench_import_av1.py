"""AV1 import speed on generated sequences against a generated city map of >= 20,000 lanes.

Prints: the city map's parse + index time (expat reader + grid index), the per-scene lane lookup
time of the grid index vs a scan over every lane segment of the city (the baseline a per-scenario scan
would pay), and `emp import av1` scenes/s with --workers 1 and 2 (CSV read, derived motion, lanes
within 65 m, store write and commit; the map parse is reported separately). Also the time pandas'
read_csv alone takes on the same CSVs (what the official loader does per file) as a reference.

    python benchmarks/bench_import_av1.py --scenes 1000 --blocks 72

The machine is shared: figures are noisy; ratios are measured in one run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402
from av1_fixtures import grid_city, map_file_name, random_sequence, write_sequence_csv, write_vector_map  # noqa: E402

from emp_adapters.argoverse.av1 import import_av1, load_city_maps  # noqa: E402
from emp_adapters.argoverse.av1_scenario import read_av1_csv  # noqa: E402


def cpu_seconds() -> float:
    """User + system CPU of this process and its reaped children (workers): robust to a busy machine."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def scan_all_lanes(city, xy: np.ndarray, radius: float) -> np.ndarray:
    """The baseline: exact distance to every centerline segment of the city (no index)."""
    seg = city._seg_xy
    ax, ay, bx, by = seg[:, 0], seg[:, 1], seg[:, 2], seg[:, 3]
    dx, dy = bx - ax, by - ay
    den = dx * dx + dy * dy
    t = np.clip(((xy[0] - ax) * dx + (xy[1] - ay) * dy) / np.where(den > 0, den, 1.0), 0, 1)
    d = np.hypot(ax + t * dx - xy[0], ay + t * dy - xy[1])
    return np.unique(city._seg_lane[d <= radius])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=1000)
    ap.add_argument("--blocks", type=int, default=72, help="grid size: 4*b*(b-1) lanes (72 -> 20,448)")
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    import torch

    torch.set_num_threads(1)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-av1-"))
    maps = work / "maps" / "map_files"
    src = work / "train" / "data"
    for d in (maps, src):
        if d.exists():
            shutil.rmtree(d)
    t0 = time.perf_counter()
    lanes = grid_city(args.blocks)
    xml = write_vector_map(maps / map_file_name("PIT"), lanes)
    for k in range(args.scenes):
        write_sequence_csv(src / f"{k}.csv", random_sequence(k, blocks=args.blocks))
    print(f"generated {len(lanes):,} lanes ({xml.stat().st_size / 1e6:.1f} MB XML) and {args.scenes} CSVs "
          f"in {time.perf_counter() - t0:.1f} s")

    t0 = time.perf_counter()
    city_maps = load_city_maps(maps.parent, log=lambda m: None)
    t_map = time.perf_counter() - t0
    city = city_maps["PIT"]
    print(f"map parse + grid index: {t_map:.2f} s for {city.num_lanes:,} lanes, {len(city.xyz):,} points")

    anchors = [read_av1_csv(p).anchor for p in sorted(src.glob("*.csv"))[:200]]
    t0 = time.perf_counter()
    found = [city.lanes_within(a, 65.0) for a in anchors]
    t_idx = (time.perf_counter() - t0) / len(anchors)
    t0 = time.perf_counter()
    brute = [scan_all_lanes(city, a, 65.0) for a in anchors]
    t_scan = (time.perf_counter() - t0) / len(anchors)
    assert all(np.array_equal(f, b) for f, b in zip(found, brute, strict=True))
    print(f"lanes within 65 m: grid index {t_idx * 1e3:.3f} ms/scene vs scan of all lanes {t_scan * 1e3:.2f} ms "
          f"({t_scan / t_idx:.0f}x faster; {np.mean([len(f) for f in found]):.0f} lanes per scene)")

    import pandas as pd

    files = sorted(src.glob("*.csv"))
    t0 = time.perf_counter()
    for f in files:
        pd.read_csv(f)
    t_pd = (time.perf_counter() - t0) / len(files)
    print(f"reference: pandas.read_csv alone {t_pd * 1e3:.2f} ms/file ({1 / t_pd:.0f} files/s)")

    for w in (int(x) for x in args.workers.split(",")):
        out = work / f"store-w{w}.zarr"
        if out.exists():
            shutil.rmtree(out)
        t0, c0 = time.perf_counter(), cpu_seconds()
        store, report = import_av1(work / "train", maps.parent, out, workers=w, log=lambda m: None,
                                   city_maps=city_maps)
        secs, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        assert len(store) == args.scenes and report.skipped == 0, report.problems[:3]
        print(f"emp import av1 --workers {w}: {args.scenes / secs:.0f} scenes/s ({secs / args.scenes * 1e3:.2f} "
              f"ms/scene, {t_pd / (secs / args.scenes):.2f}x the speed of read_csv alone), "
              f"CPU {cpu / args.scenes * 1e3:.2f} ms/scene (all processes), "
              f"{store.size_on_disk() / args.scenes / 1e3:.1f} kB/scene; + {t_map:.1f} s map parse once per run")
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
