"""Argoverse 2 motion-forecasting adapter: `emp import av2 SRC --out STORE`.

Finds `<id>/scenario_<id>.parquet` + `<id>/log_map_archive_<id>.json` at any depth under SRC (as the
dataset ships train/val/test), converts each pair with the direct readers in av2_scenario.py and
av2_map.py (no av2 import on the hot path; tests prove equality with av2's own loaders), and writes a
global-frame store through the shared import loop (emp_adapters.import_loop). docs/adapters.md has the field map.
"""

from __future__ import annotations

from pathlib import Path

from emp_adapters.argoverse.av2_map import read_av2_map
from emp_adapters.argoverse.av2_scenario import AV2_HZ, AV2_OBS_STEPS, read_av2_scenario
from emp_adapters.argoverse.walk import walk_files
from emp_adapters.base import Adapter, ImportReport, ProgressCallback
from emp_adapters.import_loop import Item, dedupe, inputs_digest, parse_shard, run_import, select_shard
from emp_data.errors import InputError
from emp_data.lineage import make_lineage
from emp_data.objstore import is_url
from emp_data.paths import check_output_paths
from emp_data.scene import Scene
from emp_data.store import ScenarioStore

AV2_FUTURE_STEPS = 60
SPLIT_NAMES = {"train", "val", "test"}
ADAPTER_VERSION = 1  # bump when the conversion changes: it is part of the lineage (and resume check)


def infer_split(path: Path, src: Path) -> str:
    """The nearest enclosing folder named train / val / test (SRC itself included), else ''."""
    for part in reversed((src.name, *path.relative_to(src).parts[:-1]) if path.is_relative_to(src) else ()):
        if part in SPLIT_NAMES:
            return part
    return ""


def find_av2_inputs(src: Path, split: str = "", report: ImportReport | None = None) -> list[Item]:
    """Every scenario parquet under `src` (any depth) with its map path and split, unsorted."""
    src = Path(src)
    if not src.exists():
        raise InputError(f"{src}: no such folder")
    items: list[Item] = []
    for root, files in walk_files(src, report):
        for name in files:
            if not (name.startswith("scenario_") and name.endswith(".parquet")):
                continue
            sid = name[len("scenario_") : -len(".parquet")]
            parquet = Path(root) / name
            map_path = parquet.parent / f"log_map_archive_{sid}.json"
            items.append(Item(sid, str(parquet), (str(map_path), split or infer_split(parquet, src))))
    return items


def convert_av2(item: Item) -> tuple[Scene, dict[str, int]]:
    """One AV2 scenario + its map -> Scene (InputError on bad input)."""
    map_path, split = item.args
    if not Path(map_path).exists():  # the reason first, so the status table groups these together
        raise InputError(f"missing map file {map_path}")
    map_data, stats = read_av2_map(Path(map_path))
    counters = {"dangling lane links": stats.dangling_links, "lanes": stats.lanes}
    scene = read_av2_scenario(Path(item.file), map_data, split=split, counters=counters)
    if stats.computed_centerlines:
        counters["lanes without JSON centerline (midpoint computed)"] = stats.computed_centerlines
    if scene.scene_id != item.scene_id:
        counters["scenario_id column differs from file name"] = 1
    return scene, counters


def av2_attrs(src: Path, items: list[Item], shard: tuple[int, int] | None, split: str) -> dict:
    all_test = bool(items) and all(it.args[1] == "test" for it in items)
    config = {
        "src": str(Path(src).absolute()),
        "split": split,
        "shard": f"{shard[0]}/{shard[1]}" if shard else None,
        "inputs": len(items),
        "inputs_digest": inputs_digest(items),
        "adapter_version": ADAPTER_VERSION,
    }
    return {
        "frame": "global",
        "hz": AV2_HZ,
        "history_steps": AV2_OBS_STEPS,
        "future_steps": 0 if all_test else AV2_FUTURE_STEPS,
        "source": "av2",
        "lineage": make_lineage([str(Path(src).absolute())], "emp import av2", config),
    }


def import_av2(
    src: Path,
    out: Path,
    *,
    split: str = "",
    workers: int = 1,
    scheduler: str | None = None,
    shard: str | None = None,
    shards: bool = False,
    strict: bool = False,
    overwrite: bool = False,
    resume: bool = True,
    on_progress: ProgressCallback | None = None,
    log=print,
) -> tuple[ScenarioStore | None, ImportReport]:
    """Import an AV2 folder into a store (`shards`: a dataset of shard stores and its manifest); the status
    table is written next to it whatever happens."""
    report = ImportReport(strict=strict)
    store = None
    started = False
    try:
        found = find_av2_inputs(Path(src), split, report)
        if not found:
            raise InputError(f"{src}: no AV2 scenarios (scenario_<id>.parquet) found at any depth")
        shard_spec = parse_shard(shard)
        items = select_shard(dedupe(found, report), shard_spec)
        check_output_paths([src], out)  # before `started`: a refused output leaves no status table
        started = True
        store = run_import(
            items,
            convert_av2,
            out=out if is_url(out) else Path(out),
            sources=[src],
            attrs=av2_attrs(Path(src), items, shard_spec, split),
            report=report,
            workers=workers,
            scheduler=scheduler,
            shards=shards,
            resume=resume,
            overwrite=overwrite,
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
    name="av2",
    help="Argoverse 2 motion forecasting (scenario parquet + map JSON).",
    run=import_av2,
)
