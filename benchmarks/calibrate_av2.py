"""What the real AV2 sample says about lane lengths and track noise, next to `emp simulate`'s output.

Prints (1) the AV2 sample's lane-segment lengths (the default of lane splitting comes from them) and
(2) `emp_sim.noise.measure_tracks` on the AV2 sample's tracks and, with --simulate, on a short
SUMO run imported without noise and with the default noise (docs/simulate.md's table).

    python benchmarks/calibrate_av2.py                 # AV2 only (seconds)
    python benchmarks/calibrate_av2.py --simulate      # + 2 min of SUMO on 'grid', clean and noisy (~1 min)
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("POLARS_MAX_THREADS", "2")

SAMPLE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "av2"


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def av2_scene():
    from emp_adapters.argoverse.av2 import convert_av2, find_av2_inputs

    items = find_av2_inputs(SAMPLE)
    if not items:
        raise SystemExit(f"no AV2 sample under {SAMPLE}")
    return convert_av2(items[0])[0]


def network_lane_lengths(network: str, seed: int, tmp: Path):
    """Centre-line lengths of a SUMO network's lanes as `emp simulate` writes them, unsplit."""
    import numpy as np

    from emp_data.transforms.lanes import polyline_length
    from emp_sim.env import find_sumo, import_sumolib
    from emp_sim.lanes_geojson import lane_features
    from emp_sim.networks import add_walking_areas, needs_walking_areas, resolve_network
    from emp_sim.sumo import _read_net

    install = find_sumo()
    sumolib = import_sumolib(install)
    info = resolve_network(network, seed, tmp, install)
    net = _read_net(sumolib, info.path)
    if needs_walking_areas(net):  # as emp simulate does: its lanes.geojson comes from the rebuilt network
        net = _read_net(sumolib, add_walking_areas(info, tmp, install).path)
    features, _ = lane_features(net)
    return np.array([polyline_length(np.asarray(f["geometry"]["coordinates"], dtype=float)) for f in features])


def simulated_scenes(tmp: Path, noise, minutes: float, seed: int) -> list:
    from emp_adapters.logs.importer import import_logs
    from emp_data.store import open_store
    from emp_sim.sumo import simulate

    name = "noisy" if noise is not None else "clean"
    sim = simulate(tmp / name, "grid", minutes, seed, warmup_s=30, noise=noise)
    import_logs(str(sim.tracks), sim.mapping, tmp / f"{name}.emp", map_path=sim.lanes)
    store = open_store(tmp / f"{name}.emp")
    return list(store.iter_scenes())


def row(label: str, stats) -> str:
    return (f"{label:<22} {stats.parked_vehicles:>6} {stats.parked_jitter_m:>9.3f} {stats.parked_step_m:>9.3f} "
            f"{stats.parked_heading_step_deg:>9.2f} {stats.moving_vehicles:>6} {stats.speed_step_mps:>9.3f} "
            f"{stats.position_speed_step_mps:>9.3f} {stats.track_median_s:>8.1f} {stats.gaps_per_track_min:>7.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--simulate", action="store_true", help="also measure a short SUMO run, clean and noisy")
    parser.add_argument("--minutes", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--networks", default="", help="also SUMO networks' lane lengths, e.g. grid,braunschweig")
    args = parser.parse_args()

    import numpy as np

    from emp_data.transforms.lanes import DEFAULT_MAX_LANE_LENGTH, lane_lengths, piece_counts
    from emp_sim.noise import NoiseConfig, measure_tracks

    print(f"CPU: {cpu_model()}")
    scene = av2_scene()
    lengths = lane_lengths(scene.map)
    q = np.quantile(lengths, [0.1, 0.5, 0.9])
    print(f"AV2 sample {scene.scene_id}: {len(lengths)} lane segments, centre-line length (m): "
          f"p10 {q[0]:.1f}, median {q[1]:.1f}, mean {lengths.mean():.1f}, p90 {q[2]:.1f}, max {lengths.max():.1f}")
    k = piece_counts(lengths, DEFAULT_MAX_LANE_LENGTH)
    print(f"  split at the default {DEFAULT_MAX_LANE_LENGTH:g} m: {int((k > 1).sum())} of {len(lengths)} "
          f"segments would be cut ({int(k.sum())} pieces)")
    for network in [n for n in args.networks.split(",") if n]:
        with tempfile.TemporaryDirectory(prefix="emp-calibrate-") as tmp:
            ln = network_lane_lengths(network, args.seed, Path(tmp))
        q = np.quantile(ln, [0.5, 0.9])
        k = piece_counts(ln, DEFAULT_MAX_LANE_LENGTH)
        print(f"SUMO '{network}' (seed {args.seed}): {len(ln)} lanes, median {q[0]:.1f}, p90 {q[1]:.1f}, "
              f"max {ln.max():.1f} m; at {DEFAULT_MAX_LANE_LENGTH:g} m {int((k > 1).sum())} lanes split into "
              f"{int(k[k > 1].sum())} pieces, {int(k.sum())} lanes after")
    header = (f"{'tracks':<22} {'parked':>6} {'jitter_m':>9} {'step_m':>9} {'hstep_deg':>9} {'moving':>6} "
              f"{'dv_mps':>9} {'dv_pos':>9} {'median_s':>8} {'gaps/min':>7}")
    print(header)
    print(row("AV2 sample", measure_tracks([scene])))
    if args.simulate:
        with tempfile.TemporaryDirectory(prefix="emp-calibrate-") as tmp:
            print(row("emp simulate, clean", measure_tracks(simulated_scenes(Path(tmp), None, args.minutes,
                                                                             args.seed))))
            print(row("emp simulate, noise", measure_tracks(simulated_scenes(Path(tmp), NoiseConfig(),
                                                                             args.minutes, args.seed))))
    print("parked: 110-step windows (AV2's scenario length) of a vehicle with >= 20 states, all within 2 m of "
          "their median position, mean speed < 0.5 m/s; "
          "jitter_m: median RMS distance from that median; step_m / hstep_deg: median RMS step-to-step "
          "displacement / heading change; dv_mps: RMS step-to-step change of the reported speed of moving "
          "vehicles (> 2 m/s), dv_pos: the same of the speed from positions; median_s: median track "
          "duration; gaps/min: missing runs inside tracks per track-minute")


if __name__ == "__main__":
    main()
