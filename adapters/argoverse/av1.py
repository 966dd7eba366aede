"""Argoverse 1 forecasting adapter: `emp import av1 SRC --map-dir DIR --out STORE`.

Reads every `<seq>.csv` under SRC (train/val/test_obs at any depth), derives velocity and heading from
positions (av1_kinematics.py), and gives each scene the lanes of its city within `--radius` metres of
the focal agent's last observed position, looked up in a grid index built once per city from the
vector-map XML (av1_map.py). The city maps are parsed once in the parent and shared with forked
workers. docs/adapters.md has the field map.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

from emp_adapters.argoverse.av1_kinematics import MIN_SPEED
from emp_adapters.argoverse.av1_map import CityMap, find_city_maps, read_vector_map
from emp_adapters.argoverse.av1_scenario import AV1_HZ, AV1_OBS_STEPS, AV1_RADIUS_M, attach_map, read_av1_csv
from emp_adapters.argoverse.walk import walk_files
from emp_adapters.base import Adapter, ImportReport, ProgressCallback
from emp_adapters.import_loop import Item, dedupe, inputs_digest, parse_shard, run_import, select_shard
from emp_data.errors import ConfigError, InputError
from emp_data.lineage import make_lineage
from emp_data.objstore import is_url
from emp_data.paths import check_output_paths
from emp_data.scene import Scene
from emp_data.store import ScenarioStore

AV1_FUTURE_STEPS = 30
SPLIT_NAMES = {"train": "train", "val": "val", "test": "test", "test_obs": "test", "sample": "sample",
               "forecasting_sample": "sample"}
ADAPTER_VERSION = 1

_CITY_MAPS: dict[str, CityMap] = {}
_MAP_DIR = ""


def _set_city_maps(maps: dict[str, CityMap], map_dir: str) -> None:
    global _CITY_MAPS, _MAP_DIR
    _CITY_MAPS, _MAP_DIR = maps, map_dir


def infer_split(path: Path, src: Path) -> str:
    parts = (src.name, *path.relative_to(src).parts[:-1]) if path.is_relative_to(src) else ()
    for part in reversed(parts):
        if part in SPLIT_NAMES:
            return SPLIT_NAMES[part]
    return ""


def find_av1_inputs(src: Path, split: str = "", report: ImportReport | None = None) -> list[Item]:
    src = Path(src)
    if not src.exists():
        raise InputError(f"{src}: no such folder")
    items: list[Item] = []
    for root, files in walk_files(src, report):
        for name in files:
            if name.endswith(".csv"):
                path = Path(root) / name
                items.append(Item(path.stem, str(path), (split or infer_split(path, src),)))
    return items


def load_city_maps(map_dir: Path, log=print) -> dict[str, CityMap]:
    files = find_city_maps(Path(map_dir))
    if not files:
        raise InputError(
            f"{map_dir}: no AV1 vector maps (pruned_argoverse_<CITY>_<ID>_vector_map.xml) here or in map_files/"
        )
    maps = {}
    for city, path in files.items():
        t0 = time.perf_counter()
        maps[city] = read_vector_map(path, city)
        log(f"map {city}: {maps[city].num_lanes:,} lanes from {path.name} in {time.perf_counter() - t0:.1f} s")
    return maps


def convert_av1(item: Item, radius: float = AV1_RADIUS_M, min_speed: float = MIN_SPEED) -> tuple[Scene, dict]:
    (split,) = item.args[:1]
    seq = read_av1_csv(Path(item.file), split=split, min_speed=min_speed)
    city_map = _CITY_MAPS.get(seq.city)
    if city_map is None:
        raise InputError(
            f"missing map file for city {seq.city!r}: no pruned_argoverse_{seq.city}_*_vector_map.xml in "
            f"{_MAP_DIR} (cities there: {', '.join(sorted(_CITY_MAPS)) or 'none'})"
        )
    scene, dangling = attach_map(seq, city_map, radius)
    counters = {"dangling lane links": dangling, "lanes": scene.map.num_lanes}
    if seq.underivable_steps:
        counters["states with underivable velocity/heading (stored as 0)"] = seq.underivable_steps
    return scene, counters


class _Convert:
    """Picklable converter carrying the radius and speed options."""

    def __init__(self, radius: float, min_speed: float) -> None:
        self.radius, self.min_speed = radius, min_speed

    def __call__(self, item: Item) -> tuple[Scene, dict]:
        return convert_av1(item, self.radius, self.min_speed)


def _map_fingerprint(map_dir: Path) -> list[dict]:
    out = []
    for city, path in sorted(find_city_maps(map_dir).items()):
        h = hashlib.blake2b(path.read_bytes(), digest_size=16).hexdigest()
        out.append({"city": city, "file": path.name, "blake2b": h})
    return out


def import_av1(
    src: Path,
    map_dir: Path,
    out: Path,
    *,
    split: str = "",
    radius: float = AV1_RADIUS_M,
    min_speed: float = MIN_SPEED,
    workers: int = 1,
    scheduler: str | None = None,
    shard: str | None = None,
    shards: bool = False,
    strict: bool = False,
    overwrite: bool = False,
    resume: bool = True,
    on_progress: ProgressCallback | None = None,
    log=print,
    city_maps: dict[str, CityMap] | None = None,
) -> tuple[ScenarioStore | None, ImportReport]:
    """Import an AV1 forecasting folder (`shards`: a dataset of shard stores and its manifest); the status
    table is written next to the store whatever happens."""
    if radius <= 0:
        raise ConfigError(f"--radius {radius}: must be positive")
    report = ImportReport(strict=strict)
    store = None
    started = False
    try:
        found = find_av1_inputs(Path(src), split, report)
        if not found:
            raise InputError(f"{src}: no AV1 forecasting CSVs (*.csv) found at any depth")
        shard_spec = parse_shard(shard)
        items = select_shard(dedupe(found, report), shard_spec)
        maps = city_maps if city_maps is not None else load_city_maps(Path(map_dir), log)
        all_test = all(it.args[0] == "test" for it in items) and bool(items)
        config = {
            "src": str(Path(src).absolute()),
            "map_dir": str(Path(map_dir).absolute()),
            "maps": _map_fingerprint(Path(map_dir)),
            "split": split,
            "radius_m": radius,
            "heading_min_speed": min_speed,
            "shard": f"{shard_spec[0]}/{shard_spec[1]}" if shard_spec else None,
            "inputs": len(items),
            "inputs_digest": inputs_digest(items),
            "adapter_version": ADAPTER_VERSION,
        }
        attrs = {
            "frame": "global",
            "hz": AV1_HZ,
            "history_steps": AV1_OBS_STEPS,
            "future_steps": 0 if all_test else AV1_FUTURE_STEPS,
            "source": "av1",
            "radius_m": radius,
            "motion": {
                "velocity": "derived: 3-point non-uniform central difference of positions, one-sided at "
                "ends and gaps",
                "heading": f"derived: atan2(vy, vx) where speed >= {min_speed} m/s, else nearest moving step",
                "underivable": "isolated steps and never-moving tracks: stored as 0, counted at import",
            },
            "lineage": make_lineage([str(Path(src).absolute())], "emp import av1", config),
        }
        check_output_paths([src, map_dir], out)  # before `started`: a refused output leaves no status table
        started = True
        store = run_import(
            items,
            _Convert(radius, min_speed),
            out=out if is_url(out) else Path(out),
            sources=[src, map_dir],
            attrs=attrs,
            report=report,
            workers=workers,
            scheduler=scheduler,
            shards=shards,
            resume=resume,
            overwrite=overwrite,
            init=_set_city_maps,
            initargs=(maps, str(map_dir)),
            on_progress=on_progress,
            log=log,
        )
    finally:
        # written once inputs were read (it then lists what went wrong); a run that failed before reading
        # anything (no such folder, no inputs, a bad option) leaves no status table behind
        if (started or report.problems) and Path(out).parent.exists():
            report.write(out)
    return store, report


ADAPTER = Adapter(
    name="av1",
    help="Argoverse 1 forecasting (CSV sequences + city vector-map XML).",
    run=import_av1,
)
