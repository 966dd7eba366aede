"""What lane splitting does to the lanes a filtered scenario keeps: the demo's shaping on a short SUMO run.

Simulates `--minutes` on a network, imports it twice (lanes as SUMO gives them, and split at 30 m),
windows both like the demo (2 s + 3 s, 6 moving focal agents) and filters both with the segment lane
test in a 60 m region. Prints, per variant, the kept lanes per scenario, the distance from the focal
agent to the centre of each kept lane's 20 resampled points (the published lane token's position), the
same for the lane under the focal agent (its nearest centre line), and scenarios without lanes; also the
split's time on the network's map.

    python benchmarks/bench_lane_split.py                          # grid, 1 min, seed 5
    python benchmarks/bench_lane_split.py --network braunschweig --minutes 1
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("POLARS_MAX_THREADS", "2")


def token_distances(scenes) -> tuple[list[int], list[float], list[float], int]:
    """Kept lanes per scene; focal-to-token-centre distances (the centre of 20 points resampled over the
    centre line, where the published features place a lane) of every kept lane and of the lane under the
    focal agent (its nearest centre line); scenes without lanes."""
    import numpy as np

    from emp_adapters.argoverse.av2_map import interp_arc
    from emp_data.transforms.filter import distance_to_centerlines
    from emp_data.transforms.select import state_rows_at

    counts, dists, under, empty = [], [], [], 0
    for s in scenes:
        ok, rows = state_rows_at(s, s.current_step)
        r = rows[s.focal_agent]
        fx, fy = s.states["x"][r], s.states["y"][r]
        counts.append(s.map.num_lanes)
        empty += s.map.num_lanes == 0
        if s.map.num_lanes == 0:
            continue
        own = []
        for i in range(s.map.num_lanes):
            line = s.map.polyline(i)
            centre = (interp_arc(20, line) if len(line) > 1 else line).mean(axis=0)
            dists.append(float(np.hypot(centre[0] - fx, centre[1] - fy)))
            own.append(distance_to_centerlines(s, np.array([i]), np.array([fx]), np.array([fy]))[0])
        under.append(dists[len(dists) - s.map.num_lanes + int(np.argmin(own))])
    return counts, dists, under, empty


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--network", default="grid")
    parser.add_argument("--minutes", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()

    import numpy as np

    from emp_adapters.logs.importer import import_logs
    from emp_data.store import open_store
    from emp_data.transforms.filter import FilterConfig, filter_scene
    from emp_data.transforms.lanes import LaneSplitReport, split_map
    from emp_data.transforms.window import WindowConfig, window_scenes
    from emp_sim.sumo import simulate

    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.machine()
    print(f"CPU: {cpu}; emp simulate --network {args.network} --minutes {args.minutes:g} --seed {args.seed} "
          "(default noise), demo shaping: window 2 s + 3 s, filter 60 m, segment lane test")
    window = WindowConfig(history_s=2, future_s=3, stride_s=2, focal="moving", min_motion=5, max_focal_per_window=6)
    cfg = FilterConfig(radius=60.0, lane_radius=60.0)
    with tempfile.TemporaryDirectory(prefix="emp-lanesplit-") as tmp:
        from emp_sim.noise import NoiseConfig

        sim = simulate(Path(tmp) / "sim", args.network, args.minutes, args.seed, warmup_s=30, noise=NoiseConfig())
        for label, length in (("lanes as SUMO gives them", None), ("split at 30 m", 30.0)):
            store, _ = import_logs(str(sim.tracks), sim.mapping, Path(tmp) / f"{length}.emp", map_path=sim.lanes,
                                   max_lane_length=length)
            scenes = [filter_scene(w, cfg) for w in window_scenes(store.iter_scenes(), window)]
            counts, dists, under, empty = token_distances(scenes)
            q, u = np.quantile(dists, [0.5, 0.9, 1.0]), np.quantile(under, [0.5, 0.9, 1.0])
            print(f"{label}: {len(scenes)} scenarios, {empty} without lanes; lanes kept per scenario: median "
                  f"{np.median(counts):.0f}; focal -> token centre of every kept lane: median {q[0]:.0f} m, p90 "
                  f"{q[1]:.0f} m, max {q[2]:.0f} m; of the lane under the focal agent: median {u[0]:.1f} m, "
                  f"p90 {u[1]:.1f} m, max {u[2]:.1f} m")
        raw = open_store(Path(tmp) / "None.emp")[0].map
        t0 = time.perf_counter()
        report = LaneSplitReport()
        split_map(raw, 30.0, report)
        print(f"split of the map: {report.summary()} in {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
