"""AV2 import speed and size vs av2's own loaders, on copies of the real sample (each with its own id).

Prints, per scenario: the time of av2's two loading calls alone (load_argoverse_scenario_parquet +
ArgoverseStaticMap.from_json, measured twice, before and after our runs, on the same files), the full
`emp import av2` time (parse + map + store write + commit) with --workers 1 and 2, their ratio to av2's
(target <= 0.25), and store bytes per scenario vs the source files' bytes (target <= 25 %).

    python benchmarks/bench_import_av2.py --copies 500

The machine is shared: figures are noisy; the ratios are measured in one run on the same files.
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

from av2_fixtures import SAMPLE_MAP, SAMPLE_PARQUET, make_copies  # noqa: E402

from emp_adapters.argoverse.av2 import find_av2_inputs, import_av2  # noqa: E402


def cpu_seconds() -> float:
    """User + system CPU of this process and its reaped children (workers): robust to a busy machine."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def av2_loading_time(src: Path) -> tuple[float, float]:
    """(wall, cpu) seconds for av2's two loading calls over every scenario under `src`."""
    from av2.datasets.motion_forecasting import scenario_serialization as ss
    from av2.map.map_api import ArgoverseStaticMap

    items = find_av2_inputs(src)
    t0, c0 = time.perf_counter(), cpu_seconds()
    for it in items:
        ss.load_argoverse_scenario_parquet(Path(it.file))
        ArgoverseStaticMap.from_json(Path(it.args[0]))
    return time.perf_counter() - t0, cpu_seconds() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=500)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--workdir", type=Path, default=None, help="where to put copies and stores (default: temp)")
    args = ap.parse_args()
    from machine import describe  # benchmarks/machine.py

    print(describe())  # the CPU these figures come from
    if not SAMPLE_PARQUET.exists():
        sys.exit(f"real AV2 sample not found at {SAMPLE_PARQUET.parent}")
    import torch

    torch.set_num_threads(1)  # nothing here uses torch; pin it anyway in case a dependency does

    work = Path(args.workdir or tempfile.mkdtemp(prefix="bench-av2-"))
    src = work / "src" / "val"
    if src.exists():
        shutil.rmtree(src)
    t0 = time.perf_counter()
    make_copies(src, args.copies)
    print(f"{args.copies} copies of the sample written in {time.perf_counter() - t0:.1f} s under {src}")
    n = args.copies
    source_bytes = sum(f.stat().st_size for f in src.rglob("*") if f.is_file())
    orig_bytes = SAMPLE_PARQUET.stat().st_size + SAMPLE_MAP.stat().st_size

    av2_loading_time(src.parent)  # warm the page cache and av2's imports, untimed
    base = [av2_loading_time(src.parent)]
    ours: dict[int, tuple[float, float]] = {}
    size = 0
    for w in (int(x) for x in args.workers.split(",")):
        out = work / f"store-w{w}.zarr"
        if out.exists():
            shutil.rmtree(out)
        t0, c0 = time.perf_counter(), cpu_seconds()
        store, report = import_av2(src.parent, out, workers=w, log=lambda m: None)
        ours[w] = (time.perf_counter() - t0, cpu_seconds() - c0)
        assert len(store) == n and report.skipped == 0, report.problems[:3]
        size = store.size_on_disk()
    base.append(av2_loading_time(src.parent))
    av2_ms = sum(b[0] for b in base) / len(base) / n * 1e3
    av2_cpu = sum(b[1] for b in base) / len(base) / n * 1e3

    runs = ", ".join(f"{b[0] / n * 1e3:.1f}" for b in base)
    print(f"\nav2 loaders alone: {av2_ms:.1f} ms/scenario wall (runs: {runs}), {av2_cpu:.1f} ms CPU")
    for w, (secs, cpu) in ours.items():
        ms = secs / n * 1e3
        print(f"emp import av2 --workers {w}: {ms:.1f} ms/scenario wall, {n / secs:.0f} scenes/s, "
              f"ratio to av2 {ms / av2_ms:.3f}x (target <= 0.25); CPU {cpu / n * 1e3:.1f} ms/scenario "
              f"(all processes), CPU ratio {cpu / n * 1e3 / av2_cpu:.3f}x")
    print(f"store: {size / n / 1e3:.1f} kB/scenario vs source {source_bytes / n / 1e3:.1f} kB "
          f"({100 * size / source_bytes:.1f} %; vs the original fastparquet sample {orig_bytes / 1e3:.1f} kB: "
          f"{100 * size / n / orig_bytes:.1f} %) (target <= 25 %)")
    if args.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
