"""`emp simulate`: a realistic simulated fleet log from Eclipse SUMO, the toolkit's embedded default data.

One call generates (or picks) a road network, draws seeded traffic (cars, vans, trucks, buses,
motorbikes, cyclists, pedestrians with SUMO's driver and pedestrian models), runs `sumo` with floating
car data (FCD) at the target rate, and writes exactly what `emp import logs` takes:

    DIR/tracks.parquet   one row per (log, time, object): log, t_ms, object_id, x, y, angle, speed,
                         class, length, width -- in the conventions of the FCD: compass degrees, m/s,
                         and integer millisecond timestamps like a fleet logger's
    DIR/lanes.geojson    lane centre lines with successors, predecessors, neighbours, junction flag
    DIR/mapping.toml     the mapping of those columns and labels to the schema (issue-4 format)
    DIR/meta.json        network, seed, durations, counts, SUMO version
    DIR/sumo/            the network (if generated), routes, sumo config and log, to rerun in sumo-gui

The same seed gives byte-identical tracks.parquet, lanes.geojson, mapping.toml and meta.json.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import subprocess
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import polars as pl

from emp_data.errors import ConfigError, InputError
from emp_data.transforms.lanes import check_max_lane_length
from emp_sim.demand import AGENT_TYPES, CLASS_VALUES, draw_trips, write_routes
from emp_sim.env import SumoInstall, find_sumo, import_sumolib
from emp_sim.fcd_pieces import (  # noqa: F401  (EPOCH_MS: part of this module's interface)
    DEFAULT_PIECE_ROWS,
    EPOCH_MS,
    Recording,
    convert_fcd,
    pose_piece,
    type_table,
)
from emp_sim.lanes_geojson import LANE_TYPE_VALUES, write_lanes_geojson
from emp_sim.mapping import write_mapping
from emp_sim.networks import (
    ResolvedNetwork,
    add_walking_areas,
    check_network_name,
    needs_walking_areas,
    resolve_network,
)
from emp_sim.noise import NoiseConfig

# Timestamps are logger-style epoch milliseconds (EPOCH_MS: the recording starts on a Monday morning, UTC).

TRACK_COLUMNS = ("log", "t_ms", "object_id", "x", "y", "angle", "speed", "class", "length", "width")
OUTPUT_FILES = ("tracks.parquet", "lanes.geojson", "mapping.toml", "meta.json")

# progress(stage, done, total): stage is "network", "demand", "simulate" (done/total in simulated
# seconds) or "write".
ProgressFn = Callable[[str, float, float], None]


@dataclass(frozen=True)
class SimulationResult:
    out_dir: Path
    tracks: Path
    lanes: Path
    mapping: Path
    meta: Path
    network: str
    logs: list[str]
    rows: int
    objects: dict[str, int]  # class label -> distinct objects
    lane_count: int
    simulated_s: float  # recorded seconds (the warm-up is not recorded)
    elapsed_s: float
    sumo_s: float  # of which the sumo run
    sumo_cpu_s: float  # CPU seconds of the sumo process (steadier than wall time on a busy machine)

    def summary(self) -> str:
        per_class = ", ".join(f"{k} {v:,}" for k, v in sorted(self.objects.items(), key=lambda kv: -kv[1]))
        factor = self.simulated_s / self.elapsed_s if self.elapsed_s > 0 else float("inf")
        return (
            f"simulated {self.simulated_s / 60:g} min on {self.network} in {self.elapsed_s:.1f} s "
            f"({factor:.0f}x real time): {self.rows:,} rows in {len(self.logs)} log(s), "
            f"{sum(self.objects.values()):,} objects ({per_class}), {self.lane_count:,} lanes -> {self.out_dir}"
        )


def load_simulation(out_dir: Path) -> SimulationResult:
    """The result of an earlier `simulate` into out_dir, from its meta.json (timings are NaN)."""
    out_dir = Path(out_dir)
    meta_path = out_dir / "meta.json"
    if not meta_path.exists():
        raise InputError(f"{out_dir}: no simulation here (meta.json is missing)")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    nan = float("nan")
    return SimulationResult(
        out_dir=out_dir,
        tracks=out_dir / "tracks.parquet",
        lanes=out_dir / "lanes.geojson",
        mapping=out_dir / "mapping.toml",
        meta=meta_path,
        network=meta["network"]["name"],
        logs=[log["log"] for log in meta["logs"]],
        rows=meta["rows"],
        objects=meta["objects"],
        lane_count=meta["lanes"]["features"],
        simulated_s=meta["minutes"] * 60.0,
        elapsed_s=nan,
        sumo_s=nan,
        sumo_cpu_s=nan,
    )


def check_options(minutes: float, seed: int, hz: float, log_minutes: float, warmup_s: float, density: float) -> None:
    if not (minutes > 0 and math.isfinite(minutes)):
        raise ConfigError(f"--minutes must be a positive number of simulated minutes, got {minutes}")
    if not 0 <= seed < 2**31:
        raise ConfigError(f"--seed must be in [0, 2^31), got {seed}")
    step_ms = 1000.0 / hz if hz > 0 else float("nan")
    if not (hz > 0 and step_ms >= 1 and abs(step_ms - round(step_ms)) < 1e-9):
        raise ConfigError(f"--hz must give a whole number of milliseconds per step (1, 2, 5, 10, 20 ...), got {hz}")
    if not log_minutes > 0:
        raise ConfigError(f"--log-minutes must be positive, got {log_minutes}")
    if not warmup_s >= 0:
        raise ConfigError(f"--warmup must be zero or more seconds, got {warmup_s}")
    if not density > 0:
        raise ConfigError(f"--density must be positive, got {density}")


def simulate(
    out_dir: Path,
    network: str = "grid",
    minutes: float = 5.0,
    seed: int = 0,
    hz: float = 10.0,
    progress: ProgressFn | None = None,
    *,
    log_minutes: float = 5.0,
    warmup_s: float = 60.0,
    density: float = 1.0,
    overwrite: bool = False,
    fcd_format: str = "parquet",
    noise: NoiseConfig | None = None,
    max_lane_length: float | None = None,
    fcd_piece_rows: int = DEFAULT_PIECE_ROWS,
) -> SimulationResult:
    """Simulate `minutes` of traffic on `network` and write the fleet log into `out_dir`.

    network: "grid" | "spider" | "random" (netgenerate, sizes drawn from the seed), a shipped real
    network's name (see emp_sim.networks.SHIPPED_NETWORKS) or a path to a .net.xml(.gz) file.
    The first `warmup_s` seconds fill the empty network and are not recorded; the recording is cut into
    logs of `log_minutes`. fcd_format "xml" reads SUMO's XML FCD instead of its Parquet FCD (for SUMO
    builds without Parquet support). `noise` adds perception errors to the tracks (emp_sim/noise.py;
    None: SUMO's exact tracks; `emp simulate` uses NoiseConfig() unless --noise off) and
    `max_lane_length` cuts longer lanes into pieces (None: SUMO's lanes; `emp simulate`: 30 m).
    The FCD is converted in pieces of about `fcd_piece_rows` rows and one log at a time
    (emp_sim/fcd_pieces.py): memory grows with those, not with `minutes`; the tracks do not depend on it.
    """
    check_options(minutes, seed, hz, log_minutes, warmup_s, density)
    check_network_name(network)
    check_max_lane_length(max_lane_length)
    if noise is not None:
        noise.check()
    if fcd_piece_rows < 1:
        raise ConfigError(f"--fcd-piece-rows must be at least 1, got {fcd_piece_rows}")
    if fcd_format not in ("parquet", "xml"):
        raise ConfigError(f"fcd_format must be 'parquet' or 'xml', got {fcd_format!r}")
    report = progress or (lambda stage, done, total: None)
    started = time.perf_counter()
    install = find_sumo()
    sumolib = import_sumolib(install)
    out_dir = Path(out_dir)
    existing = [name for name in OUTPUT_FILES if (out_dir / name).exists()]
    if existing and not overwrite:
        raise ConfigError(f"{out_dir} already holds a simulation ({existing[0]}); pass --overwrite to replace it")
    for name in existing:  # an interrupted re-run must not leave the old files beside new inputs
        (out_dir / name).unlink()
    work = out_dir / "sumo"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)

    report("network", 0, 1)
    net_info = resolve_network(network, seed, work, install)
    net = _read_net(sumolib, net_info.path)
    if needs_walking_areas(net):
        net_info = add_walking_areas(net_info, work, install)
        net = _read_net(sumolib, net_info.path)
    report("network", 1, 1)

    step_s = round(1.0 / hz, 3)
    warmup_s = round(warmup_s * hz) / hz  # on the step grid, so the recording starts on a step
    total_s = warmup_s + minutes * 60.0
    report("demand", 0, 1)
    rng = np.random.default_rng([seed, 0x64656D])  # the demand's own stream (the network has another)
    trips, demand = draw_trips(net, total_s, step_s, rng, density)
    if not trips:
        raise InputError(f"network {net_info.path}: no edge allows any road user to start a trip")
    routes = work / "routes.rou.xml"
    write_routes(routes, trips)
    report("demand", 1, 1)

    fcd_path = work / f"fcd.{fcd_format}"
    config = _write_sumo_config(work, net_info, routes, fcd_path, total_s, step_s, seed)
    sumo_started = time.perf_counter()
    cpu_before = _children_cpu_s()
    _run_sumo(install, config, work / "sumo.log", total_s, lambda done: report("simulate", done, total_s))
    sumo_s = time.perf_counter() - sumo_started
    sumo_cpu_s = _children_cpu_s() - cpu_before

    report("write", 0, 1)
    base = net_info.name if net_info.kind == "generated" else f"{net_info.name}-s{seed}"
    recording = Recording(base, warmup_s, minutes * 60.0, log_minutes * 60.0, hz)
    try:
        conv = convert_fcd(fcd_path, _tmp(out_dir / "tracks.parquet"), work / "pieces", _type_table(), recording,
                           noise, seed, fcd_piece_rows)
    except InputError as err:
        if "no road user" not in str(err):
            raise
        raise InputError(f"network {net_info.path}: no road user was on the network during the recording "
                         f"({minutes:g} min after {warmup_s:g} s of warm-up); record longer or raise "
                         "--density") from None
    lanes_summary = write_lanes_geojson(net, _tmp(out_dir / "lanes.geojson"), net_info.name, max_lane_length)
    write_mapping(_tmp(out_dir / "mapping.toml"), hz=hz, class_values=CLASS_VALUES, lane_type_values=LANE_TYPE_VALUES)
    objects = conv.objects
    logs = [log["log"] for log in conv.logs]
    meta = {
        "tool": "emp simulate",
        "network": {
            "name": net_info.name,
            "kind": net_info.kind,
            "description": net_info.description,
            "file": _relative(net_info.path, out_dir),
            "netgenerate_args": net_info.netgenerate_args,
            "converted_from": net_info.converted_from,
        },
        "seed": seed,
        "minutes": minutes,
        "hz": hz,
        "warmup_s": warmup_s,
        "log_minutes": log_minutes,
        "density": density,
        "sumo_version": install.version,
        "rows": conv.rows,
        "objects": objects,
        "logs": conv.logs,
        "trips": demand.trips,
        "usable_km": demand.usable_km,
        "groups_without_room": demand.skipped_groups,
        "trips_without_destination": demand.unplaced,
        "sumo_statistics": _sumo_statistics(work / "stats.xml"),
        "walker_jumps_smoothed": conv.walker_jumps,
        # every FCD row is counted: recorded, or outside the recording (warm-up, after its end)
        "fcd_rows": asdict(conv.counts),
        "noise": None if noise is None else {"config": noise.as_dict(), **conv.noise.as_dict()},
        "lanes": {
            "features": lanes_summary.lanes,
            "by_type": lanes_summary.by_type,
            "in_junction": lanes_summary.in_junction,
            "walkingareas_omitted": lanes_summary.walkingareas_omitted,
            "links_to_omitted": lanes_summary.links_to_omitted,
            "bbox": list(lanes_summary.bbox),
            "split": lanes_summary.split,
        },
        "columns": {
            "log": "log id (network, seed and a running number per log_minutes of recording)",
            "t_ms": "timestamp, integer milliseconds since the Unix epoch",
            "object_id": "SUMO vehicle / person id, unique within the simulation",
            "x": "m, SUMO network frame (east); centre of the object's box",
            "y": "m, SUMO network frame (north); centre of the object's box",
            "angle": "heading of the body in degrees, compass convention (0 = north, clockwise), as SUMO's FCD",
            "speed": "m/s",
            "class": "object class label; mapping.toml maps it to the canonical object types",
            "length": "m, of the object's vehicle type",
            "width": "m, of the object's vehicle type",
        },
    }
    _tmp(out_dir / "meta.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    for name in OUTPUT_FILES:  # renamed last, together: an interrupted run leaves none of the four
        os.replace(_tmp(out_dir / name), out_dir / name)
    fcd_path.unlink(missing_ok=True)  # the raw FCD is large and fully contained in tracks.parquet
    report("write", 1, 1)
    return SimulationResult(
        out_dir=out_dir,
        tracks=out_dir / "tracks.parquet",
        lanes=out_dir / "lanes.geojson",
        mapping=out_dir / "mapping.toml",
        meta=out_dir / "meta.json",
        network=net_info.name,
        logs=logs,
        rows=conv.rows,
        objects=objects,
        lane_count=lanes_summary.lanes,
        simulated_s=minutes * 60.0,
        elapsed_s=time.perf_counter() - started,
        sumo_s=sumo_s,
        sumo_cpu_s=sumo_cpu_s,
    )


def _children_cpu_s() -> float:
    try:
        import resource
    except ImportError:  # Windows: no rusage; the benchmark then reports wall time only
        return float("nan")
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _read_net(sumolib: object, path: Path) -> object:
    try:
        return sumolib.net.readNet(str(path), withInternal=True, withPedestrianConnections=True)
    except Exception as err:  # sumolib raises bare SAX / KeyError exceptions on broken files
        raise InputError(f"network file {path}: not a readable SUMO network ({err})") from err


def _relative(path: Path, out_dir: Path) -> str:
    try:
        return path.resolve().relative_to(out_dir.resolve()).as_posix()
    except ValueError:
        return str(path)


def _tmp(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


def _write_sumo_config(
    work: Path, net: ResolvedNetwork, routes: Path, fcd: Path, total_s: float, step_s: float, seed: int
) -> Path:
    """A .sumocfg next to the inputs, so `sumo-gui -c DIR/sumo/run.sumocfg` replays the run."""
    options = {
        "net-file": net.path.name if net.path.parent.resolve() == work.resolve() else str(net.path),
        "route-files": routes.name,
        "begin": "0",
        "end": f"{total_s:g}",
        "step-length": f"{step_s:g}",
        "seed": str(seed),
        "fcd-output": fcd.name,
        "fcd-output.attributes": "id,x,y,angle,speed,type",
        "statistic-output": "stats.xml",
        "precision": "3",  # mm positions in the XML FCD, as in tracks.parquet
        "pedestrian.model": "striping",
        # Smooth lane changes (a fleet log never sees a car jump sideways by a lane width in 0.1 s).
        "lanechange.duration": "2",
        # Objects must never jump: stuck or colliding vehicles leave the scene instead of teleporting.
        "time-to-teleport": "120",
        "time-to-teleport.remove": "true",
        "collision.action": "remove",
        "max-depart-delay": "30",
        "ignore-route-errors": "true",
        "xml-validation": "never",
        "step-log.period": str(max(1, round(1.0 / step_s))),  # one progress line per simulated second
        "threads": "1",
    }
    body = "\n".join(f"    <{k} value={quoteattr(v)}/>" for k, v in options.items())
    path = work / "run.sumocfg"
    path.write_text(f"<configuration>\n{body}\n</configuration>\n", encoding="utf-8")
    return path


_STEP = re.compile(rb"Step #(\d+(?:\.\d+)?)")


def _run_sumo(install: SumoInstall, config: Path, log: Path, total_s: float, on_step: Callable[[float], None]) -> None:
    """Run sumo, turning its step log (one line per simulated second) into progress calls."""
    cmd = [str(install.binary("sumo")), "-c", config.name, "--log", log.name]
    env = {**os.environ, "SUMO_HOME": str(install.home)}
    proc = subprocess.Popen(cmd, cwd=config.parent, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env)
    assert proc.stdout is not None
    tail = b""
    try:
        while True:
            chunk = proc.stdout.read1(65536)
            if not chunk:
                break
            tail = (tail + chunk)[-4096:]
            steps = _STEP.findall(chunk)
            if steps:
                on_step(min(float(steps[-1]), total_s))
    finally:
        code = proc.wait()
    if code != 0:
        errors = (
            [line for line in log.read_text(errors="replace").splitlines() if line.startswith("Error")]
            if log.exists()
            else []
        )
        last = errors[-1] if errors else tail.decode(errors="replace").strip().splitlines()[-1:] or ["?"]
        raise InputError(f"sumo failed (exit {code}, see {log}): {last if isinstance(last, str) else last[0]}")
    on_step(total_s)


def _type_table() -> pl.DataFrame:
    return type_table(list(AGENT_TYPES.values()))


def fcd_to_tracks(
    fcd: pl.DataFrame, log_base: str, warmup_s: float, record_s: float, log_s: float, hz: float
) -> tuple[pl.DataFrame, dict]:
    """Body pose, walker jumps smoothed, the recorded window cut out and split into logs, in the
    logger's conventions, over a whole FCD frame at once (simulate converts in pieces, with the same
    result: emp_sim/fcd_pieces.py). Also returns the count of smoothed walker jumps."""
    tracks, walker_jumps, _ = pose_piece(fcd, _type_table(), Recording(log_base, warmup_s, record_s, log_s, hz))
    return tracks.sort("log", "t_ms", "object_id"), walker_jumps


def _sumo_statistics(path: Path) -> dict[str, dict[str, str]]:
    """SUMO's end-of-run counts (inserted, teleports, collisions ...), without its wall-clock timings."""
    if not path.exists():
        return {}
    root = ET.parse(path).getroot()
    keep = ("vehicles", "teleports", "safety", "persons", "personTeleports")
    return {child.tag: dict(child.attrib) for child in root if child.tag in keep}
